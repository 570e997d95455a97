"""``make generalize``'s figures (curves, difficulty, held-out success, the gallery of walks, size
generalization), from its ``results.json`` document; the labels and picks they share with
``summary.md`` are ``jaxplan.report.generalize``'s."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxplan.report import plotting
from jaxplan.report.generalize import (
    alg_color,
    alg_label,
    best_paper,
    cell_count,
    scored_sizes,
    trained_label,
    with_baselines,
)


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
            paper = best_paper(entry)
            if paper:
                ax.axhline(
                    paper[1][key]["value"],
                    color="black",
                    ls=":",
                    lw=1.4,
                    label=f"paper's fixed-map agent on held-out maps ({alg_label(paper[0])})",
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
        rows = with_baselines(entry)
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
        rows = with_baselines(doc["sizes"][name])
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
        paper = best_paper(entry)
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
                    color=alg_color(best),
                    lw=2.0,
                    alpha=0.9,
                    label=f"{alg_label(best)} (seed 0)",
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
            x = [cell_count(n) for n in names]
            v = np.array([row[n]["success"]["value"] or 0.0 for n in names])
            lo = np.array([row[n]["success"]["lo"] if row[n]["success"]["lo"] is not None else np.nan for n in names])
            hi = np.array([row[n]["success"]["hi"] if row[n]["success"]["hi"] is not None else np.nan for n in names])
            ax.errorbar(
                x,
                v,
                yerr=[v - lo, hi - v],
                color=alg_color(alg),
                ls=styles[i % 4],
                marker="o",
                capsize=2,
                label=f"{alg_label(alg)}, trained on {trained_label(doc, size)}",
            )
            own = [k for k, n in enumerate(names) if row[n]["trained_on"]]
            ax.plot([x[k] for k in own], v[own], "s", ms=9, mfc="none", color=alg_color(alg))
    names = scored_sizes(doc)
    ax.set_xscale("log")
    ax.set_xticks([cell_count(n) for n in names])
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


def figure_by_length(path: Path, doc: dict) -> Path:
    """Held-out success by BFS length from the start, one panel per scored size, one line per
    trained agent (the imitation baseline included)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = scored_sizes(doc)
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), layout="constrained", squeeze=False)
    for ax in axes.flat[len(names) :]:
        ax.set_visible(False)
    styles = ("-", "--", ":", "-.")
    for ax, n in zip(axes.flat, names, strict=False):
        for i, (size, by_alg) in enumerate(doc["size_generalization"].items()):
            for alg, row in by_alg.items():
                buckets = (row.get(n) or {}).get("by_length") or []
                if not buckets:
                    continue
                v = [b["success"]["value"] or 0.0 for b in buckets]
                label = f"{alg_label(alg)}, trained on {trained_label(doc, size)}"
                ax.plot(range(len(v)), v, marker="o", ms=3, color=alg_color(alg), ls=styles[i % 4], label=label)
                ax.set_xticks(range(len(v)))
                ax.set_xticklabels([b["bucket"] for b in buckets], fontsize=7, rotation=45)
        ax.set_title(f"held-out {n}", fontsize=9)
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
        ax.set_xlabel("BFS length from the start", fontsize=8)
    for row in axes:
        row[0].set_ylabel("reaches the goal (mean over seeds)", fontsize=8)
    axes.flat[len(names) - 1].legend(fontsize=6)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
