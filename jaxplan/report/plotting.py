"""Figures of the paper comparison (matplotlib, Agg backend; numpy in, PNG out).

Each ``figure_*`` function takes plain numpy arrays, writes one PNG of a fixed pixel size
(``pixel_size(kind)``: ``FIGSIZES[kind]`` inches at ``DPI``) and returns its path. Curves
are the mean across seeds with a 95% percentile-bootstrap band (``jaxplan.report.stats``).

Figures, keyed to the paper ("Research on Virtual Path Planning Based on Improved DQN"):
``map`` (Fig. 4, the environment), ``paths`` (Figs. 5-6, the learned greedy path),
``cost`` (Figs. 7-8, the loss of DQN and of the improved DQN), ``q_estimate`` (Fig. 9,
with the exact V* from value iteration), ``bias`` (overestimation against V* over training)
and ``success`` (greedy success / optimal rate and path-length ratio over training).
"""

from __future__ import annotations

import dataclasses
import os
from collections import Counter
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch, Rectangle  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from jaxplan.report import stats  # noqa: E402

DPI = 100
FIGSIZES: dict[str, tuple[float, float]] = {  # inches (width, height)
    "map": (5.0, 5.0),
    "paths": (10.0, 5.2),
    "cost": (11.0, 4.5),
    "q_estimate": (11.0, 4.5),
    "bias": (11.0, 4.5),
    "success": (11.0, 4.5),
    "ablation": (14.0, 6.5),  # report.ablation_figure
}
BAND_BOOT = 500  # bootstrap resamples per point of a band

# Cell codes (as in jaxplan.env.constants; repeated to keep this module free of JAX imports).
EMPTY, WALL, HAZARD, GOAL = 0, 1, 2, 3

COLORS = {
    "dqn": "tab:blue",
    "double": "tab:orange",
    "dueling": "tab:green",
    "double_dueling": "tab:red",
    "tabular": "0.45",
    "imitation": "tab:brown",
}
LABELS = {
    "dqn": "DQN",
    "double": "Double DQN",
    "dueling": "Dueling DQN",
    "double_dueling": "Improved DQN (Double + Dueling)",
    "tabular": "Tabular Q-learning",
    "imitation": "imitation of BFS actions",
}


def pixel_size(kind: str) -> tuple[int, int]:
    """(height, width) in pixels of a ``kind`` figure."""
    w, h = FIGSIZES[kind]
    return round(h * DPI), round(w * DPI)


@dataclasses.dataclass(frozen=True)
class Series:
    """One learning curve: per-seed values ``y`` (seeds, T) logged at env steps ``x`` (T,)."""

    name: str  # algorithm key (for color and label)
    x: np.ndarray
    y: np.ndarray
    label: str | None = None

    @property
    def color(self) -> str:
        return COLORS.get(self.name, "black")

    @property
    def text(self) -> str:
        return self.label or LABELS.get(self.name, self.name)


def _new(kind: str, ncols: int = 1, **kw):
    fig, axes = plt.subplots(1, ncols, figsize=FIGSIZES[kind], dpi=DPI, layout="constrained", squeeze=False, **kw)
    return fig, list(axes[0])


def _save(fig, path: str | os.PathLike) -> str:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return str(path)


def band(ax, s: Series, linestyle: str = "-", label: str | None = None, seed: int = 0) -> None:
    """Mean across seeds and its 95% bootstrap band (NaNs, e.g. "no successful seed", skipped)."""
    y = np.asarray(s.y, dtype=np.float64)
    with np.errstate(all="ignore"):
        mean, lo, hi = stats.bootstrap_columns(y, "mean", n_boot=BAND_BOOT, seed=seed)
    ax.plot(s.x, mean, linestyle, color=s.color, lw=1.8, label=label or f"{s.text} ({y.shape[0]} seeds)")
    ax.fill_between(s.x, lo, hi, color=s.color, alpha=0.2, lw=0)


def _steps_axis(ax) -> None:
    ax.set_xlabel("environment steps (prefill included)")
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))


BAND_NOTE = "lines: mean across seeds; bands: 95% bootstrap CI"


def _suptitle(fig, title: str) -> None:
    fig.suptitle(f"{title}\n{BAND_NOTE}", fontsize=11)


def _algo_legend(fig, names: Sequence[str], extra: Sequence = (), n: int | None = None) -> None:
    """One legend for the whole figure, below the panels: a color per algorithm."""
    handles = [Line2D([], [], color=COLORS.get(a, "black"), lw=2, label=LABELS.get(a, a)) for a in names]
    handles += list(extra)
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4), fontsize=8, frameon=False)


# --------------------------------------------------------------------------- the map


def draw_grid(ax, cells: np.ndarray, start, goal, agent: bool = True) -> None:
    """The grid world as the paper's Tkinter window draws it: white cells, black hazards,
    a yellow goal circle, a red agent square (walls, absent in the paper, dark gray)."""
    cells = np.asarray(cells)
    h, w = cells.shape
    for r in range(h):
        for c in range(w):
            code = int(cells[r, c])
            if code == HAZARD:
                ax.add_patch(Rectangle((c - 0.4, r - 0.4), 0.8, 0.8, color="black"))
            elif code == WALL:
                ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1.0, 1.0, facecolor="0.35", hatch="//", edgecolor="0.2"))
    ax.add_patch(Circle((goal[1], goal[0]), 0.38, facecolor="gold", edgecolor="darkgoldenrod", lw=1.5))
    if agent:
        ax.add_patch(Rectangle((start[1] - 0.35, start[0] - 0.35), 0.7, 0.7, facecolor="red", edgecolor="darkred"))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xticks(range(w))
    ax.set_yticks(range(h))
    ax.set_xticks(np.arange(-0.5, w, 1.0), minor=True)
    ax.set_yticks(np.arange(-0.5, h, 1.0), minor=True)
    ax.grid(which="minor", color="0.6", lw=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_aspect("equal")
    ax.set_xlabel("column (cells)")
    ax.set_ylabel("row (cells)")


def _map_legend_handles(has_walls: bool) -> list:
    handles = [
        Patch(facecolor="red", edgecolor="darkred", label="agent (start)"),
        Patch(facecolor="black", label="hazard (reward -1, ends)"),
        Line2D(
            [],
            [],
            marker="o",
            ls="",
            markerfacecolor="gold",
            markeredgecolor="darkgoldenrod",
            ms=11,
            label="goal (reward +1, ends)",
        ),
    ]
    if has_walls:
        handles.append(Patch(facecolor="0.35", hatch="//", label="wall"))
    return handles


def figure_map(path, cells, start, goal, name: str = "map", shortest: np.ndarray | None = None) -> str:
    """Fig. 4: the environment: agent, hazards and goal (and, dashed, a BFS-shortest path)."""
    cells = np.asarray(cells)
    fig, (ax,) = _new("map")
    draw_grid(ax, cells, start, goal)
    handles = _map_legend_handles(bool((cells == WALL).any()))
    if shortest is not None:
        sp = np.asarray(shortest)
        ax.plot(sp[:, 1], sp[:, 0], "--", color="tab:green", lw=2)
        handles.append(Line2D([], [], ls="--", color="tab:green", lw=2, label=f"a shortest path ({len(sp) - 1} moves)"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8, frameon=False)
    ax.set_title(f"Environment '{name}' (cf. paper Fig. 4)")
    return _save(fig, path)


# --------------------------------------------------------------------------- greedy paths


@dataclasses.dataclass(frozen=True)
class Paths:
    """The final greedy walks of one algorithm's seeds."""

    name: str
    positions: np.ndarray  # (seeds, L + 1, 2) int (row, col); entries past ``lengths`` repeat
    lengths: np.ndarray  # (seeds,) int moves
    reached: np.ndarray  # (seeds,) bool
    optimal: np.ndarray  # (seeds,) bool


def _edge_counts(p: Paths) -> Counter:
    counts: Counter = Counter()
    for pos, n in zip(p.positions, p.lengths, strict=True):
        seen = set()
        for k in range(int(n)):
            a, b = tuple(int(v) for v in pos[k]), tuple(int(v) for v in pos[k + 1])
            if a != b:
                seen.add((a, b))
        counts.update(seen)
    return counts


def figure_paths(path, cells, start, goal, runs: Sequence[Paths], shortest: np.ndarray, title: str = "") -> str:
    """Figs. 5-6: each algorithm's learned greedy path from the start, over all its seeds.

    An arrow's width is the share of seeds whose greedy walk takes that move; the dashed
    green line is a BFS-shortest path.
    """
    fig, axes = _new("paths", ncols=len(runs))
    sp = np.asarray(shortest)
    for ax, run in zip(axes, runs, strict=True):
        draw_grid(ax, cells, start, goal)
        ax.plot(sp[:, 1], sp[:, 0], "--", color="tab:green", lw=1.5, zorder=1)
        n = len(run.lengths)
        color = COLORS.get(run.name, "tab:purple")
        for (a, b), k in sorted(_edge_counts(run).items()):
            ax.annotate(
                "",
                xy=(b[1], b[0]),
                xytext=(a[1], a[0]),
                arrowprops=dict(
                    arrowstyle="-|>",
                    color=color,
                    lw=0.8 + 5.0 * k / n,
                    alpha=0.35 + 0.6 * k / n,
                    shrinkA=4,
                    shrinkB=4,
                    mutation_scale=12,
                ),
                zorder=3,
            )
        ax.set_title(
            f"{LABELS.get(run.name, run.name)}\n{int(np.sum(run.reached))}/{n} seeds reach the goal,"
            f" {int(np.sum(run.optimal))}/{n} optimally",
            fontsize=10,
        )
    handles = [
        Line2D([], [], color="0.3", lw=4, label="greedy move (width: share of seeds)"),
        Line2D([], [], ls="--", color="tab:green", lw=1.5, label=f"BFS-shortest path ({len(sp) - 1} moves)"),
        *_map_legend_handles(bool((np.asarray(cells) == WALL).any())),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(title or "Learned greedy paths at the end of training (cf. paper Figs. 5-6)")
    return _save(fig, path)


# --------------------------------------------------------------------------- learning curves


def figure_cost(path, runs: Sequence[Series], ylabel: str, title: str = "", log: bool = True) -> str:
    """Figs. 7-8: the cost (TD loss) curve of each algorithm in its own panel, shared y axis."""
    fig, axes = _new("cost", ncols=len(runs), sharey=True)
    for i, (ax, s) in enumerate(zip(axes, runs, strict=True)):
        band(ax, s, seed=i)
        fig_no = "Fig. 7" if s.name == "dqn" else ("Fig. 8" if s.name == "double_dueling" else "")
        ax.set_title(f"{s.text}" + (f" (cf. paper {fig_no})" if fig_no else ""), fontsize=10)
        _steps_axis(ax)
        ax.legend(loc="upper right", fontsize=8)
    if log and all(np.nanmin(s.y) > 0 for s in runs):
        axes[0].set_yscale("log")
    axes[0].set_ylabel(ylabel)
    _suptitle(fig, title or "Cost curves")
    return _save(fig, path)


def figure_q_estimate(
    path,
    q_start: Sequence[Series],
    v_start: float,
    q_running: Sequence[Series],
    v_running: Sequence[Series],
    title: str = "",
) -> str:
    """Fig. 9: Q estimates against the exact values.

    Left: ``max_a Q(start, a)`` with the exact ``V*(start)`` (value iteration). Right: the
    tutorial's running estimate ``q <- 0.99 q + 0.01 max_a Q(s_t, a)`` along the visited
    states (solid), with the same running average of ``V*(s_t)`` (dashed: what an exact
    learner would show on the same visits).
    """
    fig, (ax1, ax2) = _new("q_estimate", ncols=2)
    for i, s in enumerate(q_start):
        band(ax1, s, seed=i)
    ax1.axhline(v_start, color="black", ls="--", lw=1.2)
    ax1.text(
        0.01, v_start, f" exact V*(start) = {v_start:.4f}", transform=ax1.get_yaxis_transform(), va="bottom", fontsize=8
    )
    ax1.set_title("Greedy value of the start state vs exact V*(start)", fontsize=10)
    ax1.set_ylabel("max_a Q(start, a)  (discounted return)")
    for i, s in enumerate(q_running):
        band(ax2, s, seed=10 + i)
    for i, s in enumerate(v_running):
        band(ax2, s, linestyle="--", seed=20 + i)
    ax2.set_title("Running Q estimate (solid) vs same average of exact V* (dashed)", fontsize=10)
    ax2.set_ylabel("running mean over visited s_t (disc. return)")
    for ax in (ax1, ax2):
        _steps_axis(ax)
    names = list(dict.fromkeys(s.name for s in q_start))
    _algo_legend(fig, names, [Line2D([], [], color="black", ls="--", lw=1.2, label="exact values (value iteration)")])
    _suptitle(fig, title or "Q estimates")
    return _save(fig, path)


def figure_bias(path, bias_start: Sequence[Series], bias_mean: Sequence[Series], title: str = "") -> str:
    """Overestimation bias against the exact values over training: at the start state and
    averaged over the non-terminal cells. Above zero is overestimation."""
    fig, (ax1, ax2) = _new("bias", ncols=2, sharey=True)
    for i, s in enumerate(bias_start):
        band(ax1, s, seed=i)
    for i, s in enumerate(bias_mean):
        band(ax2, s, seed=10 + i)
    ax1.set_title("At the start state: max_a Q(s0, a) - V*(s0)", fontsize=10)
    ax2.set_title("Averaged over non-terminal cells: mean_s [max_a Q(s, a) - V*(s)]", fontsize=10)
    ax1.set_ylabel("bias (discounted return; > 0 overestimates)")
    for ax in (ax1, ax2):
        ax.axhline(0.0, color="black", lw=0.8)
        _steps_axis(ax)
    _algo_legend(fig, list(dict.fromkeys(s.name for s in bias_start)))
    _suptitle(fig, title or "Overestimation bias")
    return _save(fig, path)


def figure_success(
    path, success: Sequence[Series], optimal: Sequence[Series], ratio: Sequence[Series], title: str = ""
) -> str:
    """Greedy-policy quality over training: success and optimal rates (left) and the greedy
    path length over the BFS optimum among seeds whose greedy walk reaches the goal (right)."""
    fig, (ax1, ax2) = _new("success", ncols=2)
    for i, s in enumerate(success):
        band(ax1, s, seed=i)
    for i, s in enumerate(optimal):
        band(ax1, s, linestyle=":", seed=10 + i)
    ax1.set_ylim(-0.03, 1.03)
    ax1.set_ylabel("fraction of seeds")
    ax1.set_title("Greedy walk from the start: reaches the goal (solid), optimally (dotted)", fontsize=10)
    for i, s in enumerate(ratio):
        band(ax2, s, seed=20 + i)
    ax2.axhline(1.0, color="black", lw=0.8, ls="--")
    ax2.set_ylabel("greedy path length / BFS length (moves / moves)")
    ax2.set_title("Path-length ratio, over the seeds that reach the goal (1 = optimal)", fontsize=10)
    for ax in (ax1, ax2):
        _steps_axis(ax)
    _algo_legend(
        fig,
        list(dict.fromkeys(s.name for s in success)),
        [
            Line2D([], [], color="0.3", lw=2, label="reaches the goal"),
            Line2D([], [], color="0.3", lw=2, ls=":", label="optimal path"),
        ],
    )
    _suptitle(fig, title or "Greedy policy quality")
    return _save(fig, path)
