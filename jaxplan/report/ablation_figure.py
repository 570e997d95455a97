"""The ablation's one figure (``ablation.png``), from its results.json document: every reading of
every component's effect (with minus without) on the four statistics, one panel each, a point
and its 95% bootstrap interval per map, the negligible band shaded around 0.

Each panel's axis puts the maps on one scale: env steps for the first optimal path, percentage
points of free cells, and the biases in percent of each map's |V*(start)|. Filled points are a
verdict (helps, hurts); open ones are not (inconclusive, negligible, no difference).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxplan.report import plotting
from jaxplan.report.ablation import STATISTICS

KIND = "ablation"
MAP_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
UNITS = {
    "first_optimal": ("env steps", 1.0),
    "optimal_all": ("percentage points of free cells", 100.0),
    "peak_bias": ("% of |V*(start)|", None),
    "final_bias": ("% of |V*(start)|", None),
}


def _scale(key: str, v_start: float) -> float:
    """What a difference of ``key`` is multiplied by on its panel's axis."""
    factor = UNITS[key][1]
    return factor if factor is not None else 100.0 / max(abs(v_start), 1e-12)


def figure_ablation(path: str | Path, doc: dict) -> str:
    """Write the forest plot of ``doc``'s effects to ``path`` (``plotting.pixel_size("ablation")``
    pixels); returns the path."""
    import matplotlib.pyplot as plt

    maps = list(doc["maps"])
    readings = [(e["component"], e["direction"]) for e in doc["maps"][maps[0]]["effects"]]
    fig, axes = plt.subplots(
        1, len(STATISTICS), figsize=plotting.FIGSIZES[KIND], dpi=plotting.DPI, layout="constrained", sharey=True
    )
    ys = np.arange(len(readings))[::-1].astype(float)
    offsets = (np.arange(len(maps)) - (len(maps) - 1) / 2) * (0.6 / max(len(maps), 1))
    for ax, st in zip(axes, STATISTICS, strict=True):
        band = None
        for k, name in enumerate(maps):
            m = doc["maps"][name]
            scale = _scale(st.key, m["oracle"]["v_star_start"])
            by_reading = {(e["component"], e["direction"]): e[st.key] for e in m["effects"]}
            color = MAP_COLORS[k % len(MAP_COLORS)]
            for y, reading in zip(ys, readings, strict=True):
                entry = by_reading.get(reading)
                if entry is None or entry["difference"]["value"] is None:
                    continue
                d = entry["difference"]
                v, lo, hi = (scale * float(d[x]) for x in ("value", "lo", "hi"))
                filled = entry["verdict"] in ("helps", "hurts")
                ax.errorbar(
                    v,
                    y - offsets[k],  # the first map on top
                    xerr=[[v - lo], [hi - v]],
                    fmt="o",
                    color=color,
                    mfc=color if filled else "white",
                    ms=5,
                    capsize=2,
                    lw=1.2,
                    label=name if y == ys[0] else None,
                )
            band = scale * float(m["effects"][0][st.key]["tolerance"]) if m["effects"] else band
        if band:
            ax.axvspan(-band, band, color="0.85", lw=0, zorder=0)
        ax.axvline(0.0, color="0.3", lw=0.8)
        arrow = "<- better" if st.better == "lower" else "better ->"
        ax.set_title(f"{st.label}\n({st.compared}; {arrow})", fontsize=9)
        ax.set_xlabel(f"with - without ({UNITS[st.key][0]})", fontsize=8)
        ax.grid(axis="x", alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[0].set_yticks(ys, [f"{c} {'added to DQN' if d == 'added' else 'removed from all'}" for c, d in readings])
    components = list(dict.fromkeys(c for c, _ in readings))
    for y, (c, _) in zip(ys, readings, strict=True):  # every other component's readings shaded
        if components.index(c) % 2:
            for ax in axes:
                ax.axhspan(y - 0.5, y + 0.5, color="0.95", lw=0, zorder=-1)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(maps), fontsize=8, frameon=False)
    s = doc["settings"]
    fig.suptitle(
        f"Each component's effect, with minus without: the {s['preset']} preset,"
        f" {s['seeds']} seeds per variant and map\n"
        "points: mean difference, bars: 95% bootstrap CI (filled: a verdict, open: none); grey: the negligible band",
        fontsize=10,
    )
    fig.savefig(path, dpi=plotting.DPI)
    plt.close(fig)
    return str(path)
