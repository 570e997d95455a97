"""The statistics, verdicts and ``summary.md`` of the ablation (``jaxplan.experiments.ablation``):
per variant the paper comparison's final statistics (``report.compare.final_stats``), per
component and map the effect "with it minus without it" on four statistics with a bootstrap
interval and a verdict, and per component one verdict over every map and both readings.

The four statistics, each one number per seed (``seed_values``):

- ``first_optimal``: env steps at the first metrics row whose greedy walk from the start is
  BFS-optimal; a run that never gets there counts at its budget (a lower bound); lower is better;
- ``optimal_all``: share of free cells whose greedy walk is optimal, of the policy handed over;
  higher is better;
- ``peak_bias``: the largest state-averaged bias ``max_a Q(s, a) - V*(s)`` over the run's
  metrics rows (overestimation while learning when positive), compared by its size;
- ``final_bias``: the same average at the last row, compared by its size.

The verdict rule (``verdict``): the 95% percentile-bootstrap interval of the difference of means
(with - without; the seeds of each variant resampled on their own) is *negligible* when it lies
within +-``tolerance`` (one metrics row of env steps; 1 percentage point of cells; 1% of
V*(start) for the biases), *helps* when it lies wholly on the better side of 0, *hurts* when on
the worse side, *inconclusive* when it holds 0; *no difference* when both samples are one and
the same constant. A component's verdict on a statistic over maps and readings (``combine``):
helps when some reading helps and none hurts, hurts the other way round, mixed with both,
no difference when every reading is, negligible when every reading is negligible or no
difference, else inconclusive. The overall verdict combines the four statistics' verdicts the
same way, a mixed one counting as both (so the overall is mixed).
"""

from __future__ import annotations

import dataclasses
import zlib
from collections import Counter

import numpy as np

from jaxplan.report import format as fmt_
from jaxplan.report import stats
from jaxplan.report.compare import NEGLIGIBLE, final_stats, first_optimal

N_BOOT = fmt_.BOOT


@dataclasses.dataclass(frozen=True)
class Statistic:
    """One statistic of the ablation: its key in results.json, its header, and which way is better."""

    key: str
    label: str
    better: str  # "lower" or "higher" (of the compared per-seed value)
    compared: str  # what the difference is of, in words


STATISTICS = (
    Statistic("first_optimal", "env steps to the first optimal path", "lower", "mean env steps, never at the budget"),
    Statistic("optimal_all", "optimal from every free cell", "higher", "mean share of free cells"),
    Statistic("peak_bias", "peak bias against V*", "lower", "mean abs(peak bias)"),
    Statistic("final_bias", "final bias against V*", "lower", "mean abs(final bias)"),
)
VERDICTS = ("helps", "hurts", "mixed", "inconclusive", "negligible", "no difference", "no data")


def seed_for(base: int, *parts: str) -> int:
    """The bootstrap seed of one interval: fixed by the run's base seed and what it is of."""
    return (zlib.crc32("/".join(parts).encode()) + 7919 * base) % (2**32)


def seed_values(host: dict, budget: int) -> dict[str, np.ndarray]:
    """The compared per-seed values of a run (``host``: metrics (seeds, T) and evaluation
    (seeds,) as numpy): each statistic's (seeds,) float64 array, as ``STATISTICS`` describes."""
    m, ev = host["metrics"], host["evaluation"]
    first = first_optimal(host)
    return {
        "first_optimal": np.where(np.isfinite(first), first, float(budget)),
        "optimal_all": np.asarray(ev["optimal_all"], np.float64),
        "peak_bias": np.abs(np.asarray(m["bias_mean"], np.float64).max(axis=1)),
        "final_bias": np.abs(np.asarray(m["bias_mean"], np.float64)[:, -1]),
    }


def tolerances(cfg, v_start: float) -> dict[str, float]:
    """Each statistic's negligible size: one metrics row (``cfg.log_every`` env steps, the
    resolution of the first optimal path), 1 percentage point of cells, ``NEGLIGIBLE`` of V*(start)."""
    bias = NEGLIGIBLE * abs(v_start)
    return {"first_optimal": float(cfg.log_every), "optimal_all": 0.01, "peak_bias": bias, "final_bias": bias}


def variant_record(host: dict, cfg, base_seed: int, who: str) -> dict:
    """One variant on one map for results.json: the comparison's ``final`` statistics, the env
    steps it trained and its per-seed values (``None`` for a first optimal path never reached)."""
    m, ev = host["metrics"], host["evaluation"]
    first = first_optimal(host)
    bias = np.asarray(m["bias_mean"], np.float64)
    return {
        "steps_run": int(m["env_steps"][0, -1]),
        "final": final_stats(host, cfg, base_seed, who),
        "per_seed": {
            "first_optimal_steps": [stats.finite_or_none(x) for x in first],
            "optimal_all": np.asarray(ev["optimal_all"], np.float64).tolist(),
            "optimal": np.asarray(ev["optimal"]).astype(bool).tolist(),
            "peak_bias": bias.max(axis=1).tolist(),
            "final_bias": bias[:, -1].tolist(),
        },
    }


def verdict(ci: dict, better: str, tolerance: float) -> str:
    """The verdict of one difference interval (JSON form: ``value``, ``lo``, ``hi``), by the
    rule in the module docstring."""
    lo, hi = ci.get("lo"), ci.get("hi")
    if lo is None or hi is None:
        return "no data"
    if lo == hi == 0:
        return "no difference"
    if -tolerance <= lo and hi <= tolerance:
        return "negligible"
    below, above = hi < 0, lo > 0
    if not (below or above):
        return "inconclusive"
    return "helps" if below == (better == "lower") else "hurts"


def effect_record(
    component: str,
    direction: str,
    with_: tuple[str, dict],
    without: tuple[str, dict],
    tol: dict,
    base_seed: int,
    where: str,
) -> dict:
    """One reading of a component's effect on one map: per statistic the difference of means
    (with - without) with its interval, its tolerance and verdict. ``with_`` / ``without``:
    (variant label, ``seed_values``)."""
    out: dict = {"component": component, "direction": direction, "with": with_[0], "without": without[0]}
    for s in STATISTICS:
        seed = seed_for(base_seed, where, component, direction, s.key)
        d = stats.diff_ci(with_[1][s.key], without[1][s.key], "mean", n_boot=N_BOOT, seed=seed).to_dict()
        out[s.key] = {"difference": d, "tolerance": tol[s.key], "verdict": verdict(d, s.better, tol[s.key])}
    return out


def combine(verdicts: list[str]) -> str:
    """A component's verdict on one statistic over its readings, by the rule in the module docstring
    (a ``mixed`` among them, as when the four statistics are combined, counts as both)."""
    helps = "helps" in verdicts or "mixed" in verdicts
    hurts = "hurts" in verdicts or "mixed" in verdicts
    if helps and hurts:
        return "mixed"
    if helps or hurts:
        return "helps" if helps else "hurts"
    if verdicts and all(v == "no difference" for v in verdicts):
        return "no difference"
    if verdicts and all(v in ("negligible", "no difference") for v in verdicts):
        return "negligible"
    if verdicts and all(v == "no data" for v in verdicts):
        return "no data"
    return "inconclusive"


def component_verdicts(maps: dict, components: list[str]) -> dict:
    """Per component and statistic: the combined verdict and the count of each reading's verdict
    over every map and both readings; ``overall``: ``combine`` of the statistics' verdicts."""
    out: dict = {}
    for c in components:
        rows = [e for m in maps.values() for e in m["effects"] if e["component"] == c]
        entry: dict = {}
        for s in STATISTICS:
            each = [e[s.key]["verdict"] for e in rows]
            entry[s.key] = {"verdict": combine(each), "counts": dict(Counter(each)), "readings": len(each)}
        entry["overall"] = combine([entry[s.key]["verdict"] for s in STATISTICS])
        out[c] = entry
    return out


# --------------------------------------------------------------------------- summary.md


def _value(key: str, x, signed: bool = False, missing: str = fmt_.MISSING) -> str:
    """A statistic's number as summary.md prints it: env steps whole (``+inf``: never), cells in
    percent, biases to 3 significant digits; ``signed`` prints a ``+`` before a positive value."""
    if key == "optimal_all":
        return fmt_.percent(x, unit="", sign=signed, missing=missing)
    text = fmt_.number(x, 3, missing)
    return f"+{text}" if signed and not fmt_.is_missing(x) and float(x) > 0 else text


def _ci(key: str, ci: dict | None, signed: bool = False, never: bool = False) -> str:
    """``value [lo, hi]`` of a JSON interval (``never``: a missing median or bound is a run that
    never got there, as ``report.compare`` prints it); cells in percent, differences in points."""
    unit = (" pp" if signed else "%") if key == "optimal_all" else ""
    missing = fmt_.NEVER if never else fmt_.MISSING
    return fmt_.ci_text(ci, lambda x: _value(key, x, signed, missing), missing=None if never else missing, unit=unit)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _counts(entry: dict) -> str:
    parts = [f"{entry['counts'][v]} {v}" for v in VERDICTS if entry["counts"].get(v)]
    return f"**{entry['verdict']}** ({', '.join(parts)})"


def _turns_on(settings: dict) -> str:
    return ", ".join(f"`{k}={v}`" for k, v in settings.items())


def summary_markdown(doc: dict) -> str:
    """``summary.md`` of an ablation's results.json document."""
    s = doc["settings"]
    comps = s["components"]
    stop = s["stop"]
    lines = [
        "# Which component helps path planning? An ablation",
        "",
        f"Each component added to DQN alone and removed from the combination of all {len(comps)}"
        f" ({', '.join(f'`{c}`' for c in comps)}), under the `{s['preset']}` preset on"
        f" {_count(len(doc['maps']), 'map')}, {s['seeds']} seeds per variant and map; every number with a 95%"
        f" bootstrap interval across seeds ({N_BOOT} resamples).",
        "",
        "## Verdict per component",
        "",
        f"Over {_count(len(doc['maps']), 'map')} x 2 readings (added to DQN; removed from all): the combined verdict"
        " and how many readings gave each verdict (rule below).",
        "",
    ]
    head = ["component", "turns on", *(st.label for st in STATISTICS), "overall"]
    rows = []
    for c in comps:
        v = doc["verdicts"][c]
        rows.append([f"`{c}`", _turns_on(s["table"][c]), *(_counts(v[st.key]) for st in STATISTICS), v["overall"]])
    lines += [*fmt_.table_lines(head, rows), ""]
    for name, m in doc["maps"].items():
        o = m["oracle"]
        lines += [
            f"## `{name}`",
            "",
            f"{m['shape'][0]}x{m['shape'][1]}, shortest path {o['bfs_length']} moves, V*(start) ="
            f" {fmt_.number(o['v_star_start'], 4)} (discount {m['discount']}); budget {m['budget']} env steps"
            f" (prefill included), a metrics row every {m['log_every']}.",
            "",
        ]
        head = [
            "variant",
            "steps run",
            "first optimal path (median env steps)",
            "reached",
            "optimal from every free cell",
            "optimal from the start",
            "peak bias",
            "final bias",
        ]
        rows = []
        for label, v in m["variants"].items():
            f = v["final"]
            fo = f["first_optimal"]
            rows.append(
                [
                    f"`{label}`",
                    v["steps_run"],
                    _ci("first_optimal", f["first_optimal_steps"], never=True),
                    f"{fo['reached']}/{fo['n']}",
                    _ci("optimal_all", f["optimal_all"]),
                    _ci("optimal_all", f["optimal_rate"]),
                    _ci("peak_bias", f["peak_bias_mean"]),
                    _ci("final_bias", f["bias_mean"]),
                ]
            )
        lines += [*fmt_.table_lines(head, rows), ""]
        head = ["component", "reading", *(f"{st.label}: difference" for st in STATISTICS)]
        rows = []
        for e in m["effects"]:
            reading = f"`{e['with']}` - `{e['without']}`"
            cells = [f"{_ci(st.key, e[st.key]['difference'], signed=True)} {e[st.key]['verdict']}" for st in STATISTICS]
            rows.append([f"`{e['component']}`", f"{e['direction']}: {reading}", *cells])
        lines += ["With minus without: mean difference [95% CI] and verdict.", "", *fmt_.table_lines(head, rows), ""]
    lines += _method_lines(doc, stop)
    lines += _run_lines(doc)
    return "\n".join(lines)


def _method_lines(doc: dict, stop: dict | None) -> list[str]:
    s = doc["settings"]
    tested = sum(len(m["effects"]) for m in doc["maps"].values()) * len(STATISTICS)
    stop_text = (
        f"Each variant's runs end once solved: every seed's greedy walk optimal from the start for {stop['rows']}"
        " metrics rows running and the policy handed over optimal from every free cell (`outcome.SolvedStop`), or"
        " at the budget; its *final* values are those at the stop, so variants that stop earlier are read earlier"
        " (`--full-budget` trains every budget)."
        if stop
        else "Every run trains its whole budget."
    )
    return [
        "## How the numbers are computed",
        "",
        "- Variants: DQN (`dqn`), DQN plus one component (`dqn+c`), all components (`all`) and all less one"
        " (`all-c`); off, a component's fields are at their `Config` defaults. Every variant of a map uses the same"
        f" seed keys (seed {s['seed']}) and the `{s['preset']}` preset's settings for that map.",
        "- A component's effect is read twice, each as *with it minus without it*: added to DQN (`dqn+c` - `dqn`)"
        " and removed from all (`all` - `all-c`).",
        "- *first optimal path*: env steps (prefill included) at the first metrics row whose greedy walk from the"
        " start is BFS-optimal. The median counts a run that never gets there as `never`; the difference counts it"
        " at the budget (a lower bound). *optimal from every free cell*: the share of free cells whose greedy walk"
        " is optimal, for the policy handed over (the best metrics row's, `keep_best`, under the `default`"
        " preset). *peak bias*: the largest state-averaged bias `max_a Q(s, a) - V*(s)` over the rows (positive:"
        " overestimation while learning); *final bias*: the same at the last row; V* exact by value iteration;"
        " both are compared by their size (abs), closer to V* being better.",
        f"- {stop_text}",
        "- Verdict of one difference: the 95% percentile-bootstrap interval of the difference of means (with -"
        " without; each variant's seeds resampled on their own) is *negligible* when it lies within +-tolerance"
        " (one metrics row of env steps; 1 percentage point of cells; 1% of V*(start) for the biases), *helps*"
        " when it lies wholly on the better side of 0, *hurts* on the worse side, *inconclusive* when it holds 0,"
        " *no difference* when both samples are the same constant.",
        "- Verdict of a component on a statistic, over maps and both readings: *helps* when some reading helps and"
        " none hurts, *hurts* the other way round, *mixed* with both, *no difference* when every reading is,"
        " *negligible* when every reading is negligible or no difference, else *inconclusive*; *overall* combines"
        " the four statistics' verdicts the same way (a *mixed* statistic counts as both: the overall is *mixed*).",
        f"- No correction for multiple comparisons: {tested} intervals are read here, so about"
        f" {max(1, round(0.05 * tested))} of them may exclude 0 by chance alone; a verdict that rests on one reading"
        " is weak.",
        "",
    ]


def _run_lines(doc: dict) -> list[str]:
    t, sec, prov = doc["timing"], fmt_.seconds, doc["provenance"]
    lines = [
        "## Run",
        "",
        f"- Command: `{doc['command']}`",
        f"- Wall time: {sec(t['wall_s'])} in all (training {sec(t['train_wall_s'])}; CPU time {sec(t['cpu_s'])});"
        f" {t['trainer_programs']} compiled trainer programs for {len(t['calls'])} training calls,"
        f" {t['trainer_compiles']} trainer compiles ({t['cache_hits']} from the persistent cache),"
        f" {sec(t['compile_s'])} compiling.",
        f"- Device: {prov['device']} ({prov['platform']}; used: {', '.join(prov['devices_used'])}); jax"
        f" {prov['versions']['jax']}, jaxlib {prov['versions']['jaxlib']}, flax {prov['versions']['flax']}, optax"
        f" {prov['versions']['optax']}, numpy {prov['versions']['numpy']}; git commit `{prov['git_commit']}`"
        + (" (with uncommitted changes)" if prov["git_dirty"] else ""),
        "- Configs and per-seed values: `results.json`.",
    ]
    lines += [f"- Note: {note}" for note in doc["settings"]["notes"]]
    lines += ["", "## Figure", ""]
    for fname, info in doc["figures"].items():
        lines.append(f"- `{fname}` ({info['kind']}, {info['width']}x{info['height']} px): ![{info['kind']}]({fname})")
    lines.append("")
    return lines
