"""The statistics, verdicts, figures and ``summary.md`` of the paper comparison
(``jaxplan.experiments.compare``): per algorithm the final rates, bias against V* and steps to
the first optimal path with bootstrap intervals; the improved DQN against DQN as probabilities
of improvement; plain-language verdicts on the paper's two claims; Figs. 4-9."""

from __future__ import annotations

import dataclasses
import zlib
from pathlib import Path

import numpy as np

from jaxplan.config import ALGORITHMS
from jaxplan.report import format as fmt_
from jaxplan.report import plotting, stats
from jaxplan.report.plotting import Paths, Series

BASELINE, IMPROVED = "dqn", "double_dueling"
N_BOOT = fmt_.BOOT  # bootstrap resamples (the one count, stats.DEFAULT_BOOT)
NEVER = fmt_.NEVER
NULL_IS_NEVER = ("first_optimal_steps",)  # in results.json, null there means "never" (censored, infinite)
# The per-algorithm table: (key in results.json "final", column header).
TABLE_COLUMNS = (
    ("success_rate", "success rate"),
    ("optimal_rate", "optimal-path rate"),
    ("bias_start", "bias at start"),
    ("bias_mean", "bias over states"),
    ("final_loss", "final loss"),
    ("first_optimal_steps", "first optimal path (median env steps)"),
)


def _seed_for(base: int, *parts: str) -> int:
    return (zlib.crc32("/".join(parts).encode()) + 7919 * base) % (2**32)


def first_optimal(host: dict) -> np.ndarray:
    """Env steps at the first metrics row whose greedy walk is optimal; inf if never."""
    m = host["metrics"]
    return fmt_.first_optimal_steps(m["greedy_optimal"], m["env_steps"])


def final_stats(host: dict, cfg, base_seed: int, who: str) -> dict:
    m, ev = host["metrics"], host["evaluation"]

    def ci(x, metric, stat="mean"):
        return fmt_.bootstrap(x, stat, seed=_seed_for(base_seed, who, metric)).to_dict()

    steps = first_optimal(host)
    reached = int(np.isfinite(steps).sum())
    n = int(steps.size)
    at_budget = np.where(np.isfinite(steps), steps, float(cfg.total_steps))
    return {
        "success_rate": ci(ev["success"].astype(float), "success"),
        "optimal_rate": ci(ev["optimal"].astype(float), "optimal"),
        "bias_start": ci(m["bias_start"][:, -1], "bias_start"),
        "bias_mean": ci(m["bias_mean"][:, -1], "bias_mean"),
        "peak_bias_mean": ci(m["bias_mean"].max(axis=1), "peak_bias_mean"),
        "final_loss": ci(m["loss"][:, -1], "loss"),
        "first_optimal_steps": ci(steps, "first_optimal", "median"),
        "first_optimal": {
            "reached": reached,
            "n": n,
            "reached_rate": reached / n,
            "budget": int(cfg.total_steps),
            "resolution": int(cfg.log_every),
            "mean_never_at_budget": ci(at_budget, "first_optimal_budget"),
        },
        "optimal_all": ci(ev["optimal_all"].astype(float), "optimal_all"),
        "success_all": ci(ev["success_all"].astype(float), "success_all"),
    }


def _sign_text(ci: dict) -> str:
    lo, hi = ci["lo"], ci["hi"]
    if lo is None or hi is None:
        return "unknown"
    if lo > 0:
        return "overestimates"
    if hi < 0:
        return "underestimates"
    return "no clear bias (interval contains 0)"


def compare(hosts: dict, cfgs: dict, base_seed: int, preset_name: str) -> dict:
    """Improved DQN against DQN: probabilities of improvement and differences, with verdicts."""
    imp, base = hosts[IMPROVED], hosts[BASELINE]

    def pci(x, y, tag, lower=True):
        return stats.prob_improvement_ci(x, y, lower, n_boot=N_BOOT, seed=_seed_for(base_seed, preset_name, tag))

    def dci(x, y, tag):
        return stats.diff_ci(x, y, "mean", n_boot=N_BOOT, seed=_seed_for(base_seed, preset_name, tag, "diff"))

    rows = []

    def add(key, label, x, y, tag, diff_x=None, diff_y=None):
        p = pci(x, y, tag)
        d = dci(x if diff_x is None else diff_x, y if diff_y is None else diff_y, tag)
        rows.append(
            {
                "key": key,
                "label": label,
                "p_improved_better": p.to_dict(),
                "difference": d.to_dict(),
                "status": stats.verdict(p),
            }
        )
        return p, d

    b_imp, b_base = imp["metrics"]["bias_mean"][:, -1], base["metrics"]["bias_mean"][:, -1]
    s_imp, s_base = imp["metrics"]["bias_start"][:, -1], base["metrics"]["bias_start"][:, -1]
    add("lower_bias_mean", "lower final bias over states (less overestimation)", b_imp, b_base, "bias_mean")
    add("lower_bias_start", "lower final bias at the start state", s_imp, s_base, "bias_start")
    add(
        "smaller_abs_bias_mean",
        "smaller abs(bias) over states (more accurate)",
        np.abs(b_imp),
        np.abs(b_base),
        "abs_bias",
    )
    # Overestimation while learning (the paper's Fig. 9 is over training): the peak of the
    # state-averaged bias over the metrics rows.
    peak_imp, peak_base = imp["metrics"]["bias_mean"].max(axis=1), base["metrics"]["bias_mean"].max(axis=1)
    add("lower_peak_bias_mean", "lower peak bias over states during training", peak_imp, peak_base, "peak_bias")
    f_imp, f_base = first_optimal(imp), first_optimal(base)
    budget_imp = np.where(np.isfinite(f_imp), f_imp, cfgs[IMPROVED].total_steps)
    budget_base = np.where(np.isfinite(f_base), f_base, cfgs[BASELINE].total_steps)
    add(
        "earlier_first_optimal",
        "earlier first optimal greedy path (faster convergence)",
        f_imp,
        f_base,
        "first_optimal",
        budget_imp,
        budget_base,
    )
    return {"baseline": BASELINE, "improved": IMPROVED, "rows": rows}


def _fmt_ci(ci: dict | None, digits: int = 3, none: str = fmt_.MISSING) -> str:
    """``value [lo, hi]`` of a JSON interval, each part by ``fmt`` (a missing part prints ``none``)."""
    return fmt_.ci_text(ci, lambda x: fmt(x, digits, none), missing=None)


def fmt(x, digits: int = 3, none: str = fmt_.MISSING) -> str:
    """How summary.md prints a number: ``jaxplan.report.format.number`` (``none`` for missing, 3
    significant digits, whole env steps at 1000 and above, ``+inf`` as ``never``)."""
    return fmt_.number(x, digits, none)


NEGLIGIBLE = 0.01  # a bias difference whose interval lies within +-1% of V*(start) is negligible in size


def verdicts(preset_name: str, cmp: dict, final: dict, v_start: float) -> dict:
    """Plain-language verdicts on the paper's two claims for one preset."""
    rows = {r["key"]: r for r in cmp["rows"]}
    base_bias = final[BASELINE]["bias_mean"]
    over = _sign_text(base_bias)

    def p_text(r):
        return f"P(improved better) = {_fmt_ci(r['p_improved_better'])}"

    # Claim: less overestimation.
    r = rows["lower_bias_mean"]
    status = r["status"]
    if status == "supported" and over != "overestimates":
        status = "not supported"
        why = (
            f"the improved DQN's final bias over states is lower ({p_text(r)}), but DQN itself {over} here,"
            " so there is no overestimation to reduce"
        )
    elif status == "supported":
        why = f"the improved DQN's final bias over states is lower than DQN's ({p_text(r)}, interval above 0.5)"
    elif status == "contradicted":
        why = f"the improved DQN's final bias over states is higher than DQN's ({p_text(r)}, interval below 0.5)"
    elif status == "no data":
        why = "no data"
    else:
        why = f"{p_text(r)}; the interval contains 0.5 (no detectable difference)"
    acc, peak = rows["smaller_abs_bias_mean"], rows["lower_peak_bias_mean"]
    d = r["difference"]
    tol = NEGLIGIBLE * abs(v_start)
    negligible = d["lo"] is not None and d["hi"] is not None and -tol <= d["lo"] and d["hi"] <= tol
    size = (
        f" In size the difference is negligible: its interval lies within +-{NEGLIGIBLE:.0%} of V*(start) ="
        f" {fmt(v_start, 4)}."
        if negligible
        else ""
    )
    label = _status_label(status)
    if negligible and status in ("supported", "contradicted"):
        label += " statistically, but negligible in size"
    overest = {
        "status": status,
        "label": label,
        "negligible": bool(negligible),
        "text": (
            f"{label}: {why}.{size} Mean difference (improved - DQN) {_fmt_ci(r['difference'])};"
            f" DQN's own final bias {_fmt_ci(base_bias)} ({over}). Accuracy (abs(bias) smaller):"
            f" {_status_label(acc['status'])} ({p_text(acc)}). Peak bias during training lower:"
            f" {_status_label(peak['status'])} ({p_text(peak)})."
        ),
    }
    # Claim: faster convergence.
    r = rows["earlier_first_optimal"]
    fi, fb = final[IMPROVED]["first_optimal"], final[BASELINE]["first_optimal"]
    reach = f"reached by {fi['reached']}/{fi['n']} improved vs {fb['reached']}/{fb['n']} DQN runs"
    status = r["status"]
    if fi["reached"] == 0 and fb["reached"] == 0:
        status = "inconclusive"
        why = f"no run of either reached an optimal greedy path within {fb['budget']} env steps"
    elif status == "supported":
        why = (
            f"the improved DQN reaches its first optimal greedy path earlier ({p_text(r)}, interval above 0.5; {reach})"
        )
    elif status == "contradicted":
        why = f"DQN reaches its first optimal greedy path earlier ({p_text(r)}, interval below 0.5; {reach})"
    else:
        why = f"{p_text(r)}; the interval contains 0.5 ({reach})"
    conv = {
        "status": status,
        "label": _status_label(status),
        "text": (
            f"{_status_label(status)}: {why}. Median env steps to the first optimal path:"
            f" improved {_fmt_ci(final[IMPROVED]['first_optimal_steps'], none=NEVER)}, DQN"
            f" {_fmt_ci(final[BASELINE]['first_optimal_steps'], none=NEVER)}; difference of means with 'never'"
            f" counted at the budget (improved - DQN) {_fmt_ci(r['difference'])}."
        ),
    }
    return {"faster_convergence": conv, "less_overestimation": overest}


ROW_RESULT = {
    "supported": "improved better",
    "contradicted": "DQN better",
    "inconclusive": "no detectable difference",
    "no data": "no data",
}


def _status_label(status: str) -> str:
    return {
        "supported": "SUPPORTED",
        "contradicted": "CONTRADICTED (the opposite holds)",
        "inconclusive": "NOT SUPPORTED at this sample size",
        "not supported": "NOT SUPPORTED",
        "no data": "NO DATA",
    }[status]


# --------------------------------------------------------------------------- figures


def make_figures(folder: Path, configs, results, orc, base_seed: int) -> dict:
    grid = orc["grid"]
    figs: dict[str, dict] = {}

    def record(kind, path):
        h, w = plotting.pixel_size(kind)
        figs[Path(path).name] = {"kind": kind, "height": h, "width": w}

    first = next(iter(orc["per_preset"].values()))
    record(
        "map", plotting.figure_map(folder / "map.png", grid.cells, grid.start, grid.goal, grid.name, first["shortest"])
    )
    for name, by_alg in configs.items():
        o = orc["per_preset"][name]
        bfs_len = float(o["bfs"][grid.start])
        tag = f"'{name}' preset, {len(next(iter(results.values()))['evaluation']['success'])} seeds"

        def series(alg, field, transform=None, name=name):
            m = results[(name, alg)]["metrics"]
            y = m[field] if transform is None else transform(m)
            return Series(alg, m["env_steps"][0].astype(float), np.asarray(y, dtype=float))

        runs = []
        for alg in (BASELINE, IMPROVED):
            h = results[(name, alg)]
            runs.append(
                Paths(
                    alg, h["walk"]["positions"], h["walk"]["lengths"], h["walk"]["reached"], h["evaluation"]["optimal"]
                )
            )
        record(
            "paths",
            plotting.figure_paths(
                folder / f"{name}_paths.png",
                grid.cells,
                grid.start,
                grid.goal,
                runs,
                o["shortest"],
                f"Learned greedy paths after training ({tag}; cf. Figs. 5-6)",
            ),
        )
        loss_name = {"mse": "MSE, (reward units)^2", "huber": "Huber, ~(reward units)^2 / 2"}[by_alg[BASELINE].loss]
        record(
            "cost",
            plotting.figure_cost(
                folder / f"{name}_cost.png",
                [series(BASELINE, "loss"), series(IMPROVED, "loss")],
                f"TD loss per update ({loss_name})",
                f"Cost curves: mean TD loss of each metrics row's updates ({tag}; cf. Figs. 7-8)",
            ),
        )
        v_start = float(o["v_star"][grid.start])
        v_run = [
            dataclasses.replace(series(a, "v_running"), label=f"{plotting.LABELS[a]}: same average of V*")
            for a in (BASELINE, IMPROVED)
        ]
        record(
            "q_estimate",
            plotting.figure_q_estimate(
                folder / f"{name}_q_estimate.png",
                [series(BASELINE, "q_start"), series(IMPROVED, "q_start")],
                v_start,
                [series(BASELINE, "q_running"), series(IMPROVED, "q_running")],
                v_run,
                f"Q estimates against exact values from value iteration ({tag}; cf. Fig. 9)",
            ),
        )
        record(
            "bias",
            plotting.figure_bias(
                folder / f"{name}_bias.png",
                [series(a, "bias_start") for a in ALGORITHMS],
                [series(a, "bias_mean") for a in ALGORITHMS],
                f"Overestimation bias against V* over training ({tag})",
            ),
        )

        def ratio(m, bfs_len=bfs_len):
            return np.where(m["greedy_success"], m["greedy_length"] / max(bfs_len, 1.0), np.nan)

        record(
            "success",
            plotting.figure_success(
                folder / f"{name}_success.png",
                [series(a, "greedy_success", lambda m: m["greedy_success"].astype(float)) for a in ALGORITHMS],
                [series(a, "greedy_optimal", lambda m: m["greedy_optimal"].astype(float)) for a in ALGORITHMS],
                [series(a, "greedy_length", ratio) for a in ALGORITHMS],
                f"Greedy policy from the start over training ({tag})",
            ),
        )
    return figs


# --------------------------------------------------------------------------- summary.md


def summary_markdown(doc: dict) -> str:
    s = doc["settings"]
    lines = [
        f"# DQN vs the improved DQN (Double + Dueling) on `{s['map_name']}`",
        "",
        "Section IV of *Research on Virtual Path Planning Based on Improved DQN*, redone with"
        f" {s['seeds']} seeds per algorithm and preset and 95% bootstrap intervals across seeds."
        " The paper's two claims: the improved DQN **converges faster** and **overestimates Q less** than DQN.",
        "",
        "## Verdict",
        "",
    ]
    for name, p in doc["presets"].items():
        lines.append(f"**`{name}` preset** ({PRESET_BLURB[name]}):")
        lines.append("")
        lines.append(f"- Faster convergence — {p['verdict']['faster_convergence']['text']}")
        lines.append(f"- Less overestimation — {p['verdict']['less_overestimation']['text']}")
        lines.append("")
    for name, p in doc["presets"].items():
        cfg = p["configs"][BASELINE]
        lines += [
            f"## `{name}` preset: per algorithm",
            "",
            f"Mean [95% bootstrap CI] across seeds; {_steps_text(s, name, p)} (prefill"
            f" {cfg['learning_starts']} included); V*(start) = {fmt(p['oracle']['v_star_start'], 5)},"
            f" shortest path {p['oracle']['bfs_length']} moves.",
            "",
        ]
        rows = []
        for alg, a in p["algorithms"].items():
            f, fo = a["final"], a["final"]["first_optimal"]
            cells = [_fmt_ci(f[k], none=NEVER if k in NULL_IS_NEVER else fmt_.MISSING) for k, _ in TABLE_COLUMNS]
            rows.append([alg, a["seeds"], *cells, f"{fo['reached']}/{fo['n']}"])
        lines += fmt_.table_lines(["algorithm", "seeds", *(h for _, h in TABLE_COLUMNS), "reached optimal"], rows)
        lines += ["", f"### `{name}` preset: improved DQN (`{IMPROVED}`) vs DQN (`{BASELINE}`)", ""]
        head = ["comparison", "P(improved better) [95% CI]", "mean difference improved - DQN [95% CI]"]
        rows = [
            [r["label"], _fmt_ci(r["p_improved_better"]), _fmt_ci(r["difference"]), ROW_RESULT[r["status"]]]
            for r in p["comparison"]["rows"]
        ]
        lines += [*fmt_.table_lines([*head, "P interval vs 0.5"], rows), ""]
    t, sec = doc["timing"], fmt_.seconds
    prov = doc["provenance"]
    lines += [
        "## How the numbers are computed",
        "",
        "- *success rate* / *optimal-path rate*: share of seeds whose final greedy policy walks from the start to"
        " the goal / does so in the BFS-shortest number of moves (`TrainResult.evaluation`).",
        "- *bias*: `max_a Q(s, a) - V*(s)` of the final network, V* exact by value iteration with the config's"
        " discount; *at start* is s = start, *over states* averages the non-terminal cells (last metrics row).",
        "- *final loss*: the mean TD loss of the last metrics row (MSE for `paper`, Huber for `default`; not"
        " comparable across presets).",
        "- *peak bias*: the largest state-averaged bias over all metrics rows of a run (overestimation while"
        " learning, which the paper's Fig. 9 is about; the final bias is what the verdict uses).",
        "- *first optimal path*: env steps (prefill included) at the first metrics row whose greedy walk from the"
        f" start is optimal, resolution one row (`log_every` = {doc['settings']['log_every']} env steps for every"
        " config here, finer than the `default` preset's own 1000; rows only observe, training is unchanged)."
        " Runs that never get there are censored: the"
        " median counts them as `never` (infinite), so it is `never` when half the runs or more never get there,"
        " and its interval bound is `never` when resamples can be; the comparison's mean difference counts"
        " `never` at the budget (`total_steps`), a lower bound on the true time.",
        "- *P(improved better)*: over all pairs of an improved-DQN seed and a DQN seed, the probability that the"
        " improved one is better (lower bias / earlier first optimal path), ties counted half; 0.5 is no"
        f" difference. Intervals: percentile bootstrap with {N_BOOT} resamples of the seeds (seeded, reproducible)."
        " A claim is SUPPORTED only when the whole interval lies on its side of 0.5; a bias difference whose"
        f" interval lies within +-{NEGLIGIBLE:.0%} of V*(start) is called negligible in size.",
        '- The paper\'s "convergence" is read off cost curves; loss levels of different networks do not measure'
        ' convergence, so this uses the first optimal greedy path. Its "Q estimate" figure is the tutorial\'s'
        " running average of `max_a Q(s_t, a)`; the figures show it next to the same average of exact V*.",
        "",
        "## Run",
        "",
        f"- Command: `{doc['command']}`",
        f"- Wall time: {sec(t['wall_s'])} in all (training {sec(t['train_wall_s'])}, statistics and figures"
        f" {sec(t['post_s'])}; CPU time {sec(t['cpu_s'])}); {t['trainer_programs']} compiled trainer programs for"
        f" {len(t['calls'])} training calls, {t['trainer_compiles']} trainer compiles"
        f" ({t['cache_hits']} from the persistent cache), {sec(t['compile_s'])} compiling.",
        f"- Device: {prov['device']} ({prov['platform']}; used: {', '.join(prov['devices_used'])}); jax"
        f" {prov['versions']['jax']}, jaxlib {prov['versions']['jaxlib']}, flax {prov['versions']['flax']}, optax"
        f" {prov['versions']['optax']}, numpy {prov['versions']['numpy']}; git commit `{prov['git_commit']}`"
        + (" (with uncommitted changes)" if prov["git_dirty"] else ""),
        "- Configs, per-seed values and curves: `results.json`.",
    ]
    for note in doc["settings"]["notes"]:
        lines.append(f"- Note: {note}")
    lines += ["", "## Figures", ""]
    for fname, info in doc["figures"].items():
        lines.append(f"- `{fname}` ({info['kind']}, {info['width']}x{info['height']} px): ![{info['kind']}]({fname})")
    lines.append("")
    return "\n".join(lines)


def _steps_text(settings: dict, name: str, p: dict) -> str:
    """How long a preset's runs trained: the budget, or the stop rule and the env steps run."""
    budget = p["configs"][BASELINE]["total_steps"]
    stop = settings.get("stop")
    if not stop or name not in stop["presets"]:
        return f"{budget} env steps per run"
    run = ", ".join(f"{alg} {a['steps_run']}" for alg, a in p["algorithms"].items())
    return (
        f"each DQN run stopped once solved — every seed's greedy walk optimal from the start for {stop['rows']}"
        f" metrics rows running and the policy handed over optimal from every free cell — or at its budget of"
        f" {budget} env steps (the Q table trains its whole budget); env steps run: {run}; *final* values are"
        " those at the stop (`--full-budget` trains the whole budget)"
    )


PRESET_BLURB = {
    "paper": "the paper's Table I: 10-unit MLP, RMSProp, MSE, fixed epsilon 0.1",
    "default": "64x64 MLP, Adam, Huber, epsilon annealed 1.0 -> 0.05",
}


def curves(host: dict, base_seed: int, who: str) -> dict:
    m = host["metrics"]
    out = {"env_steps": m["env_steps"][0].astype(int).tolist()}
    for field in ("loss", "q_start", "q_running", "bias_start", "bias_mean", "greedy_success", "greedy_optimal"):
        v, lo, hi = stats.bootstrap_columns(
            m[field].astype(float), "mean", n_boot=500, seed=_seed_for(base_seed, who, "curve", field)
        )
        out[field] = {k: [stats.finite_or_none(x) for x in arr] for k, arr in (("mean", v), ("lo", lo), ("hi", hi))}
    return out


def per_seed(host: dict) -> dict:
    m, ev = host["metrics"], host["evaluation"]
    steps = first_optimal(host)
    return {
        "success": ev["success"].astype(bool).tolist(),
        "optimal": ev["optimal"].astype(bool).tolist(),
        "bias_start": m["bias_start"][:, -1].astype(float).tolist(),
        "bias_mean": m["bias_mean"][:, -1].astype(float).tolist(),
        "final_loss": m["loss"][:, -1].astype(float).tolist(),
        "first_optimal_steps": [stats.finite_or_none(x) for x in steps],
    }
