"""The report of ``make generalize`` (``jaxplan.experiments.generalize``): its figures (curves,
difficulty, held-out rates, a gallery of held-out maps with the planned paths) and
``summary.md`` (the verdict against the target, what generalizes and what does not, what
limited it, measured, and the tables). Everything reads the assembled ``results.json``
document; the gallery also takes the held-out maps (objects with ``cells``, ``start``,
``goal`` and ``params()``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxplan.report import plotting
from jaxplan.training.loggers import clock

# --------------------------------------------------------------------------- labels and picks


def _label(alg: str) -> str:
    return plotting.LABELS.get(alg, alg)


def _color(alg: str) -> str:
    return plotting.COLORS.get(alg, "tab:purple")


def _best_paper(entry: dict) -> tuple[str, dict] | None:
    paper = entry["baselines"].get("paper_fixed_map") or {}
    if not paper:
        return None
    alg = max(paper, key=lambda a: paper[a]["success"]["value"] or 0.0)
    return alg, paper[alg]


def _with_baselines(entry: dict) -> list[tuple[str, dict, str, str]]:
    """(label, summary, color, marker) of every algorithm and baseline of one size."""
    rows = [(_label(a), s, _color(a), "o") for a, s in entry["algorithms"].items()]
    rw = entry["baselines"]["random_walk"]
    rows.append((f"random policy ({rw['env_limit']['max_steps']}-step limit)", rw["env_limit"], "0.5", "s"))
    rows.append((f"random policy ({rw['hw_limit']['max_steps']}-step limit)", rw["hw_limit"], "0.75", "s"))
    paper = _best_paper(entry)
    if paper:
        rows.append((f"paper's fixed-map agent ({_label(paper[0])})", paper[1], "black", "x"))
    return rows


def _v(ci: dict | None) -> float:
    return math.nan if not ci or ci.get("value") is None else float(ci["value"])


def _hundredfold(ci: dict | None, spec: str, unit: str) -> str:
    """A rate's interval times 100: ``value{unit} [lo, hi]`` (``spec`` formats each number)."""
    if not ci or ci.get("value") is None:
        return "n/a"
    if ci.get("lo") is None or ci.get("hi") is None or ci["lo"] == ci["hi"]:
        return f"{100 * ci['value']:{spec}}{unit}"
    return f"{100 * ci['value']:{spec}}{unit} [{100 * ci['lo']:{spec}}, {100 * ci['hi']:{spec}}]"


def pct(ci: dict | None) -> str:
    return _hundredfold(ci, ".1f", "%")


def _points(ci: dict | None) -> str:
    """A difference of rates in percentage points, signed, with its interval."""
    return _hundredfold(ci, "+.1f", "")


def fmt_ci(ci: dict | None, digits: int = 2) -> str:
    if not ci or ci.get("value") is None:
        return "n/a"
    v, lo, hi = ci["value"], ci["lo"], ci["hi"]
    if lo is None or hi is None or lo == hi:
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


# --------------------------------------------------------------------------- figures


def figure_curves(path: Path, doc: dict) -> Path:
    """Greedy success (top) and optimal-path rate (bottom) on the validation maps vs env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(doc["sizes"])
    fig, axes = plt.subplots(2, len(sizes), figsize=(5.5 * len(sizes), 7.5), squeeze=False, layout="constrained")
    for j, name in enumerate(sizes):
        entry = doc["sizes"][name]
        for i, field in enumerate(("greedy_success", "greedy_optimal")):
            ax = axes[i][j]
            for alg, a in entry["algorithms"].items():
                c = a["curves"]
                y = np.array([[np.nan if v is None else v for v in row] for row in c[field]], np.float64)
                plotting.band(ax, plotting.Series(alg, np.asarray(c["env_steps"]), y))
            rw = entry["baselines"]["random_walk"]["env_limit"]
            key = "success" if field == "greedy_success" else "optimal"
            ax.axhline(
                rw[key]["value"],
                color="0.5",
                ls="--",
                lw=1.2,
                label=f"random policy on held-out maps ({rw['max_steps']}-step limit)",
            )
            paper = _best_paper(entry)
            if paper:
                ax.axhline(
                    paper[1][key]["value"],
                    color="black",
                    ls=":",
                    lw=1.4,
                    label=f"paper's fixed-map agent on held-out maps ({_label(paper[0])})",
                )
            if field == "greedy_success" and name == doc["target"]["size"]:
                ax.axhline(doc["target"]["success"], color="tab:red", lw=0.8, alpha=0.6, label="target (90%)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.set_xlabel("environment steps per seed (prefill included)")
            what = "reaches the goal" if i == 0 else "takes a BFS-shortest path"
            ax.set_ylabel("fraction of validation maps")
            ax.set_title(f"{name} random maps: greedy walk {what}", fontsize=10)
            ax.legend(fontsize=6.5, loc="upper left")
    fig.suptitle(
        "Training on a fresh random map every episode; scored on maps of the held-out split"
        " (line: mean over seeds; band: 95% bootstrap CI)",
        fontsize=10,
    )
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def figure_difficulty(path: Path, doc: dict) -> Path:
    """Success rate (top) and path-length ratio (bottom) on held-out maps by BFS length."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(doc["sizes"])
    fig, axes = plt.subplots(2, len(sizes), figsize=(5.5 * len(sizes), 7.5), squeeze=False, layout="constrained")
    for j, name in enumerate(sizes):
        entry = doc["sizes"][name]
        rows = _with_baselines(entry)
        for i, key in enumerate(("success", "length_ratio")):
            ax = axes[i][j]
            for k, (label, summ, color, marker) in enumerate(rows):
                b = summ["buckets"]
                x = np.arange(len(b)) + (k - len(rows) / 2) * 0.04
                v = np.array([np.nan if r[key]["value"] is None else r[key]["value"] for r in b])
                lo = np.array([np.nan if r[key]["lo"] is None else r[key]["lo"] for r in b])
                hi = np.array([np.nan if r[key]["hi"] is None else r[key]["hi"] for r in b])
                ax.errorbar(
                    x, v, yerr=[v - lo, hi - v], color=color, marker=marker, ms=4, lw=1.2, capsize=2, label=label
                )
            buckets = entry["algorithms"][next(iter(entry["algorithms"]))]["buckets"] if entry["algorithms"] else []
            ax.set_xticks(range(len(buckets)))
            ax.set_xticklabels([f"{r['bucket']}\n({r['maps']} maps)" for r in buckets], fontsize=8)
            ax.set_xlabel("BFS length from the start (moves)")
            ax.grid(alpha=0.3)
            if key == "success":
                ax.set_ylim(-0.02, 1.02)
                ax.set_ylabel("fraction of held-out maps where the goal is reached")
                ax.set_title(f"{name} held-out maps: success by difficulty", fontsize=10)
            else:
                ax.axhline(1.0, color="black", lw=0.8)
                ax.axhline(doc["target"]["length_ratio"], color="tab:red", lw=0.8, alpha=0.6)
                ax.set_ylabel("path length / BFS length (maps reached)")
                ax.set_title(f"{name} held-out maps: path-length ratio by difficulty", fontsize=10)
            ax.legend(fontsize=6.5)
    fig.suptitle("Held-out maps by difficulty (mean over seeds; bars: 95% bootstrap CI)", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def figure_heldout(path: Path, doc: dict) -> Path:
    """Held-out success / optimal / hazard rates of every algorithm and baseline, per size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(doc["sizes"])
    fig, axes = plt.subplots(1, len(sizes), figsize=(6 * len(sizes), 4.6), squeeze=False, layout="constrained")
    for j, name in enumerate(sizes):
        ax = axes[0][j]
        rows = _with_baselines(doc["sizes"][name])
        keys = ("success", "optimal", "hazard")
        width = 0.8 / len(rows)
        for k, (label, summ, color, _) in enumerate(rows):
            v = np.array([summ[key]["value"] or 0.0 for key in keys])
            lo = np.array([summ[key]["lo"] if summ[key]["lo"] is not None else np.nan for key in keys])
            hi = np.array([summ[key]["hi"] if summ[key]["hi"] is not None else np.nan for key in keys])
            x = np.arange(len(keys)) + (k - (len(rows) - 1) / 2) * width
            ax.bar(x, v, width, color=color, label=label, yerr=[v - lo, hi - v], capsize=2)
        if name == doc["target"]["size"]:
            ax.axhline(doc["target"]["success"], color="tab:red", lw=0.8, label="target success (90%)")
        ax.set_xticks(range(len(keys)))
        ax.set_xticklabels(["reaches goal", "shortest path", "hits hazard"])
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("fraction of held-out maps (mean over seeds)")
        ax.set_title(f"{name}: {doc['sizes'][name]['test_set']['maps']} held-out maps", fontsize=10)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=6.5)
    fig.suptitle("Greedy policy from the start of each held-out map (bars: 95% bootstrap CI over seeds)", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _outcome(path: list, cells: np.ndarray, goal) -> str:
    from jaxplan.env import constants as C

    r, c = path[-1]
    if (r, c) == tuple(int(v) for v in goal):
        return "reaches goal"
    if cells[r, c] == C.HAZARD:
        return "hits hazard"
    return "loops, never arrives"


def figure_gallery(path: Path, doc: dict, test_sets: dict) -> Path:
    """A few held-out maps per size with the best algorithm's greedy path (seed 0), the paper
    agent's (seed 0) and a BFS-shortest path."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxplan import planning

    sizes = [n for n in doc["sizes"] if doc["sizes"][n]["test_set"]["gallery"]]
    ncols = max(len(doc["sizes"][n]["test_set"]["gallery"]) for n in sizes) if sizes else 1
    fig, axes = plt.subplots(
        max(len(sizes), 1), ncols, figsize=(3.6 * ncols, 4.0 * max(len(sizes), 1)), squeeze=False, layout="constrained"
    )
    for i, name in enumerate(sizes):
        entry, ts = doc["sizes"][name], test_sets[name]
        best = entry.get("best", {}).get("algorithm")
        paper = _best_paper(entry)
        idx = entry["test_set"]["gallery"]
        sub = jax.tree.map(lambda x, idx=idx: x[np.asarray(idx)], ts.params())
        sp = jax.device_get(jax.jit(jax.vmap(planning.shortest_path))(sub))
        for g, m in enumerate(idx):
            ax = axes[i][g]
            plotting.draw_grid(ax, ts.cells[m], tuple(ts.start[m]), tuple(ts.goal[m]))
            n = int(sp.length[g])
            pts = np.asarray(sp.positions[g][: n + 1])
            ax.plot(pts[:, 1], pts[:, 0], "--", color="tab:green", lw=2.2, label=f"BFS-shortest ({n} moves)")
            lines = [f"map {m}: BFS {n}"]
            if paper:
                pp = np.asarray(paper[1]["paths"][0][g])
                jitter = 0.12
                ax.plot(
                    pp[:, 1] - jitter, pp[:, 0] - jitter, ":", color="black", lw=1.5, label="paper's fixed-map agent"
                )
                lines.append(f"paper agent: {_outcome(paper[1]['paths'][0][g], ts.cells[m], ts.goal[m])}")
            if best:
                bp = np.asarray(entry["algorithms"][best]["paths"][0][g])
                ax.plot(
                    bp[:, 1] + 0.1,
                    bp[:, 0] + 0.1,
                    "-",
                    color=_color(best),
                    lw=2.0,
                    alpha=0.9,
                    label=f"{_label(best)} (seed 0)",
                )
                verdict = _outcome(entry["algorithms"][best]["paths"][0][g], ts.cells[m], ts.goal[m])
                lines.append(f"{best}: {verdict}" + (f" in {len(bp) - 1}" if verdict == "reaches goal" else ""))
            ax.set_title("\n".join(lines), fontsize=8)
            ax.set_xlabel("")
            ax.set_ylabel("")
            ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.04), frameon=False, ncol=1)
        for g in range(len(idx), ncols):
            axes[i][g].axis("off")
    fig.suptitle("Held-out maps never seen in training: planned greedy paths", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- summary.md


def _verdict_lines(doc: dict) -> list[str]:
    t = doc["target"]
    lines = []
    target_entry = doc["sizes"].get(t["size"])
    head = (
        f"**Target** (held-out {t['size']} maps: the best algorithm reaches the goal on at least"
        f" {100 * t['success']:.0f}% of maps with a mean path length within {t['length_ratio']}x of BFS): "
    )
    if not target_entry or "best" not in target_entry:
        lines.append(head + f"**not evaluated** in this run ({t['size']} not trained).")
    else:
        b = target_entry["best"]
        word = "**reached**" if b["meets_target"] else "**not reached**"
        lines.append(
            head + f"{word}. Best: {_label(b['algorithm'])}, success {pct(b['success'])}, mean path length"
            f" {fmt_ci(b['length_ratio'], 3)}x BFS over the maps it reaches (mean over seeds [95% bootstrap CI])."
        )
    lines.append("")
    gen, nogen = [], []
    for name, e in doc["sizes"].items():
        if "best" not in e:
            continue
        best = e["best"]["algorithm"]
        a = e["algorithms"][best]
        rw = e["baselines"]["random_walk"]["env_limit"]
        paper = _best_paper(e)
        margin = _v(a["success"]) - _v(rw["success"])
        clear = a["success"]["lo"] is not None and a["success"]["lo"] > _v(rw["success"]) + 0.05
        text = (
            f"{name}: {_label(best)} reaches the goal on {pct(a['success'])} of {e['test_set']['maps']} held-out"
            f" maps (shortest path on {pct(a['optimal'])}; {fmt_ci(a['length_ratio'], 3)}x BFS when it arrives),"
            " against"
            f" {pct(rw['success'])} for a random policy with a {rw['max_steps']}-step limit"
        )
        if paper:
            text += f" and {pct(paper[1]['success'])} for the paper's fixed-map agent ({_label(paper[0])})"
        if clear:
            gen.append(text + f": {100 * margin:+.1f} points over the random policy.")
        else:
            nogen.append(text + f": no clear margin over the random policy ({100 * margin:+.1f} points).")
        if paper:
            p = paper[1]
            nogen.append(
                f"{name}: the paper's fixed-map agent ({_label(paper[0])}, trained on {doc['baseline_map']} alone)"
                f" walks"
                f" its own map's shortest path for {100 * p['own_map_optimal']:.0f}% of seeds but reaches the goal on"
                f" only {pct(p['success'])} of held-out maps: it observes only its own cell, so on a new map it"
                " replays the route of the map it learned (memorisation, not planning)."
            )
        bk = [r for r in a["buckets"] if r["maps"] >= 10]
        if len(bk) >= 2:
            nogen.append(
                f"{name}: success falls with path length: {pct(bk[0]['success'])} at BFS {bk[0]['bucket']},"
                f" {pct(bk[-1]['success'])} at BFS {bk[-1]['bucket']} ({bk[-1]['maps']} maps)."
            )
    lines.append("**What generalizes.** " + (" ".join(gen) if gen else "Nothing clearly beats a random policy here."))
    lines.append("")
    lines.append("**What does not.** " + (" ".join(nogen) if nogen else "-"))
    return lines


def _limits_lines(doc: dict) -> list[str]:
    lines = []
    for name, e in doc["sizes"].items():
        if "best" not in e:
            continue
        best = e["best"]["algorithm"]
        a = e["algorithms"][best]
        d = a["diagnostics"]
        trend = d["validation_success_trend"]
        rising = trend["lo"] is not None and trend["lo"] > 0.0
        seen, fresh = a.get("seen_maps"), a.get("fresh_train_maps")
        causes = []
        lines.append(f"- **{name}, {_label(best)}** ({a['total_steps']:,} env steps per seed):")
        lines.append(
            f"  - budget: validation success over the last 20% of training minus the 20% before:"
            f" {fmt_ci(trend, 3)}"
            + (
                " - still rising, so more steps would help."
                if rising
                else " - no clear rise: at this recipe more steps of the same would help little."
            )
        )
        if rising:
            causes.append("budget")
        if fresh:
            text = (
                f"  - fit vs generalisation: success on {fresh['maps']} fresh maps of the training distribution"
                f" (training split, BFS mean {fresh['bfs_mean']:.2f}) {pct(fresh['success'])}; on the held-out"
                f" maps (BFS mean {e['test_set']['bfs_mean']:.2f}) {pct(a['success'])}, a shift of"
                f" {fmt_ci(fresh['shift_vs_heldout'], 3)} from the split's reserved (start, goal) pairs."
            )
            if seen:
                gap = seen["gap_vs_fresh_train"]
                text += (
                    f" On {seen['maps_per_seed']} maps each seed did train on (its last map pool;"
                    f" {seen.get('coinciding_with_test', 0)} equal to a held-out map) {pct(seen['success'])}:"
                    f" {fmt_ci(gap, 3)} over fresh maps of the same distribution"
                )
                if gap["lo"] is not None and gap["lo"] > 0.03:
                    text += " - part of what it learned is memorised."
                    causes.append("memorisation")
                else:
                    text += " - no sign of memorising the maps it saw."
            lines.append(text)
            if _v(fresh["success"]) < doc["target"]["success"]:
                lines.append(
                    "    It falls short of the target on the training distribution itself, so the limit is learning"
                    " the task (network capacity / optimisation at this budget), not the transfer to new maps."
                )
                causes.append("capacity/optimisation")
        tr = d["training_episode_success_last"]
        lines.append(
            f"  - exploration: epsilon anneals 1 -> {d['epsilon_final']:.2f}"
            f" over {100 * doc['recipe']['eps_fraction']:.0f}% of training; in the last 10% of rows, {pct(tr)} of the"
            " epsilon-greedy training episodes reached the goal;"
            f" {100 * (d['fresh_maps_mean'] or 0):.0f}% of episodes started on a map never used before"
            f" (min over rows {100 * (d['fresh_maps_min'] or 0):.0f}%)."
        )
        if _v(tr) < _v(a["success"]) - 0.1:
            causes.append("exploration")
        hard = [r for r in a["buckets"] if r["maps"] >= 10]
        if hard and _v(hard[-1]["success"]) < 0.5:
            lines.append(
                f"  - horizon: maps with BFS {hard[-1]['bucket']} are solved {pct(hard[-1]['success'])} of the time:"
                " long paths are where it fails (sparse reward, credit assignment over many moves)."
            )
        lines.append("  - main limits here: " + (", ".join(dict.fromkeys(causes)) if causes else "none clear") + ".")
    return lines


def _table(e: dict) -> list[str]:
    rows = [
        "| agent | success | success per seed | shortest path | hazard hit | path length / BFS (reached) | success:"
        " fresh training-split maps | success: maps trained on |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for alg, a in e["algorithms"].items():
        fresh = (a.get("fresh_train_maps") or {}).get("success")
        seen = (a.get("seen_maps") or {}).get("success")
        per_seed = ", ".join("n/a" if v is None else f"{100 * v:.1f}" for v in a["per_seed"]["success"])
        rows.append(
            f"| {_label(alg)} | {pct(a['success'])} | {per_seed} | {pct(a['optimal'])} | {pct(a['hazard'])} |"
            f" {fmt_ci(a['length_ratio'], 3)} | {pct(fresh)} | {pct(seen)} |"
        )
    for label, summ, _, _ in _with_baselines(e)[len(e["algorithms"]) :]:
        rows.append(
            f"| {label} | {pct(summ['success'])} | | {pct(summ['optimal'])} | {pct(summ['hazard'])} |"
            f" {fmt_ci(summ['length_ratio'], 3)} | n/a | n/a |"
        )
    for alg, p in (e["baselines"].get("paper_fixed_map") or {}).items():
        if _best_paper(e) and alg == _best_paper(e)[0]:
            continue
        rows.append(
            f"| paper's fixed-map agent ({_label(alg)}) | {pct(p['success'])} | | {pct(p['optimal'])} |"
            f" {pct(p['hazard'])} | {fmt_ci(p['length_ratio'], 3)} | n/a | n/a |"
        )
    return rows


def _kept_lines(e: dict) -> list[str]:
    """What ``keep_best`` changed: the kept policy's held-out success against the last row's."""
    lines = []
    for alg, a in e["algorithms"].items():
        k = a.get("kept_policy")
        if not k:
            continue
        last = ", ".join(f"{100 * v:.1f}" for v in k["last_row_per_seed"])
        steps = ", ".join(f"{v / 1000:g}k" for v in k["env_steps"])
        lines.append(
            f"- {_label(alg)}: kept the rows ending at {steps} env steps; the last row's policy would reach"
            f" {pct(k['last_row_success'])} (per seed {last}), the kept one {pct(a['success'])}"
            f" ({_points(k['gain'])} points per seed)."
        )
    if not lines:
        return []
    head = (
        "Policy kept (`keep_best`): each seed's network at its best metrics row by the validation maps'"
        " greedy success + optimal rate from the start + optimal rate from every free cell (later rows win"
        " ties), not at its last; the held-out maps played no part."
    )
    return [head, "", *lines, ""]


def _bucket_table(e: dict) -> list[str]:
    agents = _with_baselines(e)
    if not agents:
        return []
    buckets = agents[0][1]["buckets"]
    rows = [
        "| BFS length | maps | " + " | ".join(label for label, *_ in agents) + " |",
        "|---|---|" + "---|" * len(agents),
    ]
    for k, b in enumerate(buckets):
        cells = []
        for _, summ, _, _ in agents:
            r = summ["buckets"][k] if k < len(summ["buckets"]) else None
            cells.append(pct(r["success"]) if r else "n/a")
        rows.append(f"| {b['bucket']} | {b['maps']} | " + " | ".join(cells) + " |")
    return rows


# Published figures for planning networks on random grid maps, trained by imitation of shortest paths
# (supervised on expert actions, where ours learn from reward alone); their map generators, sizes
# and success definitions are their own, so they are anchors, not like-for-like comparisons.
ANCHORS = (
    ("value iteration network (Tamar et al., 2016)", "imitation of shortest paths", "8x8", "99.6% success"),
    ("gated path planning network (Lee et al., 2018)", "imitation of shortest paths", "15x15", "99.7% optimal"),
)


def _anchor_lines(doc: dict) -> list[str]:
    """The published anchors beside this run's best success per trained size."""
    lines = [
        "## Published anchors (another training regime)",
        "",
        "| agent | trained by | map size | reported |",
        "|---|---|---|---|",
        *(f"| {who} | {how} | {size} | {what} |" for who, how, size, what in ANCHORS),
    ]
    for name, e in doc["sizes"].items():
        if "best" in e:
            b = e["best"]
            lines.append(
                f"| this run: {_label(b['algorithm'])} ({doc['recipe']['network']}) | reward alone (DQN family)"
                f" | {name} | {pct(b['success'])} success, {pct(e['algorithms'][b['algorithm']]['optimal'])} optimal |"
            )
    return [*lines, ""]


def _cells(size: str) -> int:
    """Cells of a size name ``"HxW"``."""
    return math.prod(map(int, size.split("x")))


def scored_sizes(doc: dict) -> list[str]:
    """Every held-out size some trained agent was scored on, smallest first."""
    sg = doc.get("size_generalization") or {}
    return sorted({n for by_alg in sg.values() for row in by_alg.values() for n in row}, key=_cells)


def trained_label(doc: dict, size: str) -> str:
    """What agents of a trained size saw: ``"8x8"``, or with ``--mix-from 4x4`` ``"4x4..8x8 mix"``."""
    mix = doc["settings"].get("mix_from")
    return size if mix in (None, size) else f"{mix}..{size} mix"


def _size_generalization_lines(doc: dict) -> list[str]:
    """The success table of every trained agent on every held-out size (same parameters)."""
    sg = doc.get("size_generalization") or {}
    names = scored_sizes(doc)
    if len(names) < 2:
        return []
    walk = {n: (doc["sizes"].get(n) or doc["eval_sizes"][n])["baselines"]["random_walk"]["hw_limit"] for n in names}
    lines = [
        "## Size generalization",
        "",
        "Each trained agent, with the same parameters, on the held-out maps of every size (the network plans over"
        " whatever grid it is given, H+W+4 steps); **bold** where it trained. Cells: success % [95% CI over seeds]"
        " and, in brackets, the mean path length / BFS where reached. Sizes only scored, never trained on: "
        + (", ".join(doc.get("eval_sizes", {})) or "none")
        + ".",
        "",
        "| trained on | algorithm | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for size, by_alg in sg.items():
        for alg, row in by_alg.items():
            cells = []
            for n in names:
                r = row.get(n)
                text = "n/a" if r is None else f"{pct(r['success'])} ({fmt_ci(r['length_ratio'], 3)}x)"
                cells.append(f"**{text}**" if r and r["trained_on"] else text)
            lines.append(f"| {trained_label(doc, size)} | {_label(alg)} | " + " | ".join(cells) + " |")
    lines.append("| | random walk (H*W moves) | " + " | ".join(pct(walk[n]["success"]) for n in names) + " |")
    per_seed = [
        f"{trained_label(doc, size)} {alg} on {n}: " + ", ".join(f"{100 * v:.1f}%" for v in r["per_seed_success"])
        for size, by_alg in sg.items()
        for alg, row in by_alg.items()
        for n, r in row.items()
        if not r["trained_on"]
    ]
    return [*lines, "", "Per seed (success): " + "; ".join(per_seed) + ".", ""]


def figure_size_generalization(path: Path, doc: dict) -> Path:
    """Held-out success against map size (cells), one line per (training size, algorithm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.6), layout="constrained")
    styles = ("-", "--", ":", "-.")
    for i, (size, by_alg) in enumerate(doc["size_generalization"].items()):
        for alg, row in by_alg.items():
            names = list(row)
            x = [_cells(n) for n in names]
            v = np.array([row[n]["success"]["value"] or 0.0 for n in names])
            lo = np.array([row[n]["success"]["lo"] if row[n]["success"]["lo"] is not None else np.nan for n in names])
            hi = np.array([row[n]["success"]["hi"] if row[n]["success"]["hi"] is not None else np.nan for n in names])
            ax.errorbar(
                x,
                v,
                yerr=[v - lo, hi - v],
                color=_color(alg),
                ls=styles[i % 4],
                marker="o",
                capsize=2,
                label=f"{_label(alg)}, trained on {trained_label(doc, size)}",
            )
            own = [k for k, n in enumerate(names) if row[n]["trained_on"]]
            ax.plot([x[k] for k in own], v[own], "s", ms=9, mfc="none", color=_color(alg))
    names = scored_sizes(doc)
    ax.set_xscale("log")
    ax.set_xticks([_cells(n) for n in names])
    ax.set_xticklabels(names)
    ax.minorticks_off()
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("held-out map size (squares: the size trained on)")
    ax.set_ylabel("reaches the goal (mean over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6.5)
    fig.suptitle("Size generalization: the same parameters on larger (and smaller) unseen maps", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def summary_markdown(doc: dict) -> str:
    s = doc["settings"]
    t = doc.get("timing", {})
    lines = [
        "# Planning on maps never seen in training",
        "",
        f"`{doc['command'].strip()}`: {s['seeds']} seeds per algorithm and size, {s['test_maps']} held-out maps per"
        f" size, walls {s['walls']}, hazards {s['hazards']}"
        f"{' (--quick: a smoke run, not a result)' if s['quick'] else ''}."
        f" This invocation: {clock(t.get('wall_s', math.nan))} wall on {doc['provenance']['device']}"
        f" ({t.get('trained_cells', '?')} cells trained, {t.get('skipped_cells', '?')} loaded from cells/).",
        "",
        "## Verdict",
        "",
        *_verdict_lines(doc),
        "",
        "## What limited it (measured)",
        "",
        *_limits_lines(doc),
        "",
        "## Setup",
        "",
        "- Training: every episode resets onto a fresh random reachable map drawn inside the compiled loop"
        + (
            " (`map='random-HxW'`, split 'train')"
            if s.get("mix_from") is None
            else f", of a random size from {s['mix_from']} up to the trained size at a random place in that"
            " frame, the rest walls (`map='random-hxw-HxW'`, split 'train')"
        )
        + f"; observation `grid` (wall, hazard, goal, agent planes) into a"
        f" `{doc['recipe']['network']}` Q-network, hidden {doc['recipe']['hidden']}; Adam lr {doc['recipe']['lr']}"
        + (
            f" (a cosine down to {doc['recipe']['lr_decay_to']:g}x of it over the run),"
            if doc["recipe"].get("lr_decay_to", 1.0) < 1.0
            else ","
        )
        + f" discount {doc['recipe']['discount']}, hard target copy every {doc['recipe']['target_env_steps']:,} env"
        f" steps, buffer {doc['recipe']['buffer_size']:,}, batch {doc['recipe']['batch_size']}, one update per"
        f" {', '.join(f'{v} env steps on {k}' for k, v in doc['recipe']['train_freq'].items())}; epsilon 1 ->"
        f" {doc['recipe']['eps_end']} over {100 * doc['recipe']['eps_fraction']:.0f}% of training; wall bump reward"
        f" {doc['shaping']['reward_bump']} (the optimal policy is unchanged). Seeds are vmapped in one program"
        " (sharded over the CPU devices)."
        + (
            " The network scored is each seed's at its best metrics row on the trainer's validation maps"
            " (`keep_best`), not at its last."
            if doc["recipe"].get("keep_best")
            else ""
        )
        + " Why these settings: the RECIPE comment in"
        " jaxplan/experiments/generalize_setup.py (measured).",
        "- Scoring: the greedy walk from each map's start (at most H*W moves); success = reaches the goal; shortest"
        " path = in the BFS number of moves; path length / BFS over the maps reached. Per seed the rate over maps;"
        f" then mean over seeds with a 95% percentile-bootstrap interval ({doc['n_boot']} resamples).",
        "- Baselines: a uniform random policy from the start (8 walks per map; with the env's time limit and with the"
        " greedy walk's H*W limit) and the paper's fixed-map agent (trained on paper-5x5 alone, `preset(alg,"
        " 'default')`, its own one-hot"
        " observation), scored on the same held-out maps.",
        "",
    ]
    for name, e in doc["sizes"].items():
        ts, leak = e["test_set"], e["leak_check"]
        lines += [
            f"## {name}",
            "",
            f"Held-out set: {ts['maps']} maps ({ts['distinct']} distinct) from split 'test', key {ts['seed']},"
            f" BFS length mean {ts['bfs_mean']:.2f}, max {ts['bfs_max']}; files {', '.join(ts['files'])}."
            f" Leak check: {leak['train_maps_drawn']:,} maps drawn from the trainer's own training generator"
            f" ({leak['distinct_train_maps']:,} distinct): {leak['coinciding_maps']} coincide with a held-out map"
            f" (of the trainer's {leak.get('validation_maps', 'n/a')} validation maps,"
            f" {leak.get('validation_coinciding', 'n/a')});"
            f" {100 * leak['test_pairs_reserved']:.0f}% of held-out (start, goal) pairs are reserved for the test"
            " split,"
            f" {100 * leak['train_pairs_reserved']:.0f}% of training pairs are.",
            "",
            *_table(e),
            "",
            *_kept_lines(e),
            "Success by difficulty (BFS length from the start):",
            "",
            *_bucket_table(e),
            "",
        ]
        if e["algorithms"]:
            lines.append(
                "Training runs: "
                + "; ".join(
                    f"{alg} {a['total_steps']:,} steps x {s['seeds']} seeds in {a['timing']['train_s']:.0f} s"
                    for alg, a in e["algorithms"].items()
                )
                + "."
            )
            lines.append("")
    lines += _size_generalization_lines(doc)
    lines += _anchor_lines(doc)
    lines += [
        "## Figures",
        "",
        "- `curves.png`: greedy success and shortest-path rate on the validation maps vs env steps.",
        "- `difficulty.png`: held-out success and path-length ratio by BFS length.",
        "- `heldout.png`: held-out success, shortest-path and hazard rates of every agent.",
        "- `gallery.png`: held-out maps with the planned greedy paths.",
        *(
            ["- `size_generalization.png`: held-out success against map size."]
            if "size_generalization.png" in doc.get("figures", [])
            else []
        ),
        "",
        "Per-seed, per-map results are in `cells/`; everything above is in `results.json`.",
        "",
    ]
    return "\n".join(lines)
