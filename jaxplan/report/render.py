"""Rendering: a PNG of a map with the greedy path and the learned Q, a GIF of an episode, and
the scenes ``jaxplan render`` and ``jaxplan view`` show.

Cells are drawn like the paper's Fig. 4: a red square for the agent (at the start), black
squares for hazards, a yellow circle for the goal; walls are dark grey.

Two layers, so the map can be drawn without matplotlib:

- ``frame_rgb`` builds an RGB ``uint8`` frame in plain numpy (agent, trail, progress strip);
  the GIF writer (Pillow) and the Tk viewer (``jaxplan.report.viewer``) both show these frames.
- ``draw_map`` draws a map, a Q heat map (max_a Q per cell, with a colorbar), arrows of
  argmax_a Q and a path on a matplotlib ``Axes``; ``render_map_png`` saves it with the Agg
  backend (``matplotlib.figure.Figure``, never ``pyplot``).

The functions take a layout as a ``GridMap``, an ``EnvParams`` (one map, no batch axis) or a
preset name / ASCII map, and Q tables as (H, W, 4) array-likes (numpy or JAX). The greedy
walk is ``planning.greedy_rollout``'s, trimmed where it ends (``greedy_path``). Nothing here
imports tkinter or the viewer (``jaxplan.report.viewer`` imports this module).
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from jaxplan.env import constants as C
from jaxplan.env.maps import GridMap, get_map
from jaxplan.errors import one_line

# --------------------------------------------------------------------------- colours

WHITE = (255, 255, 255)
GRID_LINE = (190, 190, 190)
WALL_GREY = (64, 64, 64)
HAZARD_BLACK = (0, 0, 0)
GOAL_YELLOW = (255, 204, 0)
AGENT_RED = (220, 20, 20)
TRAIL = (255, 214, 170)  # cells the agent has visited (pale orange)
PATH_ORANGE = (255, 127, 14)  # the greedy path line of the PNG
PROGRESS_BG = (225, 225, 225)
PROGRESS_FG = (70, 110, 200)

CELL_RGB = {C.EMPTY: WHITE, C.WALL: WALL_GREY, C.HAZARD: HAZARD_BLACK, C.GOAL: WHITE}
HEAT_CMAP = "Blues"

AGENT_INSET = 0.15  # the agent square leaves this fraction of a cell on each side
GOAL_RADIUS = 0.38  # the goal circle's radius, in cells


def _rgb01(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(v / 255.0 for v in rgb)


# --------------------------------------------------------------------------- layouts


class Layout(NamedTuple):
    """A map in plain numpy, whatever it was given as."""

    cells: np.ndarray  # (H, W) int8 cell codes
    start: tuple[int, int]
    goal: tuple[int, int]
    name: str


def as_layout(obj: Any) -> Layout:
    """A ``Layout`` from a ``Layout``, ``GridMap``, ``EnvParams`` (one map), or a preset name / ASCII map."""
    if isinstance(obj, Layout):
        return obj
    if isinstance(obj, str):
        obj = get_map(obj)
    if isinstance(obj, GridMap):
        return Layout(np.asarray(obj.cells, np.int8), tuple(obj.start), tuple(obj.goal), obj.name)
    if all(hasattr(obj, f) for f in ("cells", "start", "goal")):
        cells = np.asarray(obj.cells)
        if cells.ndim != 2:
            raise ValueError(
                f"map: cells have shape {cells.shape}; rule: one (H, W) map, no batch axis;"
                " fix: index the batch first, e.g. jax.tree.map(lambda x: x[0], env_params)"
            )
        start = tuple(int(v) for v in np.asarray(obj.start))
        goal = tuple(int(v) for v in np.asarray(obj.goal))
        return Layout(cells.astype(np.int8), start, goal, getattr(obj, "name", "custom"))
    raise TypeError(f"map: {type(obj).__name__} is not a map; rule: a GridMap, EnvParams, preset name or ASCII map")


def _q_array(q_table, shape: tuple[int, int]) -> np.ndarray:
    q = np.asarray(q_table, dtype=np.float64)
    if q.shape != (*shape, C.NUM_ACTIONS):
        raise ValueError(
            f"q_table: shape {q.shape}; rule: (H, W, {C.NUM_ACTIONS}) = {(*shape, C.NUM_ACTIONS)} for this map"
            " (one seed, actions up, down, left, right)"
        )
    return q


# --------------------------------------------------------------------------- greedy walk


class Walk(NamedTuple):
    """A greedy walk, trimmed where it ends."""

    positions: np.ndarray  # (moves + 1, 2) int, the start first
    outcome: str  # "goal", "hazard", "loop" (a cell repeated: it never ends) or "timeout"
    moves: int  # number of moves taken

    def describe(self) -> str:
        """e.g. 'reached the goal in 6 moves'."""
        what = {
            "goal": "reached the goal",
            "hazard": "hit a hazard",
            "loop": "loops forever",
            "timeout": "stopped",
        }[self.outcome]
        return f"{what} after {self.moves} move{'s' * (self.moves != 1)}"


def greedy_path(layout, policy, start=None, max_steps: int | None = None) -> Walk:
    """Walk greedily from ``start`` (default: the map's start) with ``planning.greedy_rollout``.

    ``policy`` is a Q table (H, W, 4) (ties go to the lowest action, as ``jnp.argmax``) or an
    action table (H, W). The walk ends on the goal or a hazard; a deterministic walk that
    revisits a cell loops forever, so it stops there (outcome ``"loop"``, the repeated cell
    included). ``max_steps`` (default H*W, as ``planning.greedy_rollout``) caps the moves.
    """
    import jax
    import jax.numpy as jnp

    from jaxplan import planning
    from jaxplan.env import make_env_params
    from jaxplan.training.programs import program

    lay = as_layout(layout)
    h, w = lay.cells.shape
    table = np.asarray(policy)
    if table.ndim == 3:
        table = np.argmax(_q_array(table, (h, w)), axis=-1)
    if table.shape != (h, w):
        raise ValueError(f"policy: shape {table.shape}; rule: a Q table (H, W, 4) or an action table {(h, w)}")
    max_steps = h * w if max_steps is None else int(max_steps)
    walk_fn = program(("greedy_walk",), lambda: jax.jit(planning.greedy_rollout, static_argnums=3))
    start = lay.start if start is None else tuple(int(v) for v in start)
    params = make_env_params(lay.cells, lay.start, lay.goal)
    walk = jax.device_get(walk_fn(jnp.asarray(table, jnp.int32), params, jnp.asarray(start, jnp.int32), max_steps))
    ended = bool(walk.reached_goal or walk.hit_hazard)
    end = int(walk.length) if ended else max_steps
    positions = np.asarray(walk.path, np.int32)[: end + 1]
    seen: set[tuple[int, int]] = set()
    for i, pos in enumerate(map(tuple, positions.tolist())):
        if pos in seen:  # a deterministic walk that repeats a cell never ends
            return Walk(positions[: i + 1], "loop", i)
        seen.add(pos)
    outcome = "goal" if walk.reached_goal else ("hazard" if walk.hit_hazard else "timeout")
    return Walk(positions, outcome, end)


def episode_positions(positions, length: int | None = None) -> np.ndarray:
    """(T + 1, 2) positions of one episode: the first ``length + 1`` rows if ``length`` is
    given, else with the trailing repeats of the last cell dropped (the padding of
    ``planning.greedy_rollout`` and ``planning.shortest_path``)."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    if len(pos) == 0:
        raise ValueError("positions: empty; rule: at least the start cell")
    if length is not None:
        return pos[: int(length) + 1]
    end = len(pos)
    while end > 1 and np.array_equal(pos[end - 1], pos[end - 2]):
        end -= 1
    return pos[:end]


# --------------------------------------------------------------------------- numpy frames


def _disc(cell_px: int, radius: float) -> np.ndarray:
    yy, xx = np.mgrid[0:cell_px, 0:cell_px] + 0.5
    c = cell_px / 2.0
    return (yy - c) ** 2 + (xx - c) ** 2 <= (radius * cell_px) ** 2


def progress_height(cell_px: int) -> int:
    """Pixel rows of the progress strip under a frame."""
    return max(4, cell_px // 6)


def frame_shape(map_shape: tuple[int, int], cell_px: int = 32, progress: bool = True) -> tuple[int, int, int]:
    """(rows, cols, 3) of ``frame_rgb`` for a map of ``map_shape``."""
    h, w = map_shape
    return (h * cell_px + (progress_height(cell_px) if progress else 0), w * cell_px, 3)


def cell_center(pos, cell_px: int = 32) -> tuple[int, int]:
    """Pixel (row, col) of the centre of cell ``pos`` in a ``frame_rgb`` frame."""
    return (int(pos[0]) * cell_px + cell_px // 2, int(pos[1]) * cell_px + cell_px // 2)


def frame_rgb(layout, agent=None, trail=None, cell_px: int = 32, progress: tuple[int, int] | None = None) -> np.ndarray:
    """An RGB frame of the map: (H*cell_px [+ strip], W*cell_px, 3) uint8.

    Args:
      layout: the map (see ``as_layout``).
      agent: (row, col) of the red agent square; ``None`` draws it at the start.
      trail: positions already visited, shaded pale orange (empty cells only).
      cell_px: pixels per cell side (>= 4).
      progress: ``(t, T)`` adds a strip under the map filled to t / T (so every frame of an
        episode differs, even when the agent bumps and stays).
    """
    lay = as_layout(layout)
    cell_px = int(cell_px)
    if cell_px < 4:
        raise ValueError(f"cell_px: {cell_px}; rule: at least 4 pixels per cell")
    h, w = lay.cells.shape
    base = np.zeros((h, w, 3), np.uint8)
    for code, rgb in CELL_RGB.items():
        base[lay.cells == code] = rgb
    if trail is not None:
        tr = np.asarray(trail, dtype=np.int64).reshape(-1, 2)
        mask = np.zeros((h, w), bool)
        mask[tr[:, 0], tr[:, 1]] = True
        base[mask & (lay.cells == C.EMPTY)] = TRAIL
    img = np.repeat(np.repeat(base, cell_px, axis=0), cell_px, axis=1)
    # goal: a yellow circle
    gr, gc = lay.goal
    block = img[gr * cell_px : (gr + 1) * cell_px, gc * cell_px : (gc + 1) * cell_px]
    block[_disc(cell_px, GOAL_RADIUS)] = GOAL_YELLOW
    # grid lines between cells and around the border
    img[::cell_px, :] = GRID_LINE
    img[:, ::cell_px] = GRID_LINE
    img[-1, :] = GRID_LINE
    img[:, -1] = GRID_LINE
    # agent: a red square
    ar, ac = lay.start if agent is None else (int(agent[0]), int(agent[1]))
    if not (0 <= ar < h and 0 <= ac < w):
        raise ValueError(f"agent: {(ar, ac)} is off the {h}x{w} grid")
    # on the goal the square is smaller, so the yellow circle shows around it
    inset = max(1, round((AGENT_INSET if (ar, ac) != tuple(lay.goal) else 0.3) * cell_px))
    img[ar * cell_px + inset : (ar + 1) * cell_px - inset, ac * cell_px + inset : (ac + 1) * cell_px - inset] = (
        AGENT_RED
    )
    if progress is not None:
        t, total = progress
        strip = np.empty((progress_height(cell_px), w * cell_px, 3), np.uint8)
        strip[:] = PROGRESS_BG
        filled = round(w * cell_px * (t / total)) if total > 0 else w * cell_px
        strip[:, : max(0, min(filled, w * cell_px))] = PROGRESS_FG
        img = np.concatenate([img, strip], axis=0)
    return img


def episode_frames(layout, positions, cell_px: int = 32, length: int | None = None) -> list[np.ndarray]:
    """One ``frame_rgb`` per time step of an episode: the start, then one per move."""
    pos = episode_positions(positions, length)
    total = len(pos) - 1
    return [frame_rgb(layout, p, pos[: t + 1], cell_px, progress=(t, total)) for t, p in enumerate(pos)]


def render_episode_gif(
    layout,
    positions,
    path,
    fps: float = 4.0,
    cell_px: int = 32,
    length: int | None = None,
    hold_last: int = 3,
) -> Path:
    """Write an animated GIF of an episode: one frame per time step (the start, then one per
    move; see ``episode_positions`` for how padding is dropped), looping forever.

    ``hold_last`` multiplies the last frame's duration so the end is visible. Needs Pillow
    (a matplotlib dependency). Returns the path written.
    """
    from PIL import Image

    if fps <= 0:
        raise ValueError(f"fps: {fps}; rule: frames per second > 0")
    frames = [Image.fromarray(f, "RGB") for f in episode_frames(layout, positions, cell_px, length)]
    duration = max(20, round(1000.0 / fps))  # GIF timing has 10 ms resolution; browsers clamp < 20 ms
    durations = [duration] * len(frames)
    durations[-1] = duration * max(1, int(hold_last))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        duration=durations,
        loop=0,
        optimize=False,
        disposal=1,
    )
    return path


# --------------------------------------------------------------------------- matplotlib


def _cell_inches(map_shape: tuple[int, int]) -> float:
    return min(0.9, 7.0 / max(map_shape))


# Margins of ``render_map_png``'s figure, in inches: left (row labels), right of the map
# (gap, colorbar, its labels), bottom (column labels), top (a two-line title).
_LEFT, _GAP, _CBAR, _CBAR_LABELS, _BOTTOM, _TOP = 0.35, 0.2, 0.18, 0.8, 0.3, 0.55


def figure_inches(map_shape: tuple[int, int]) -> tuple[float, float]:
    """(width, height) in inches of ``render_map_png``'s figure for a map of ``map_shape``."""
    h, w = map_shape
    s = _cell_inches(map_shape)
    width = max(3.2, _LEFT + w * s + _GAP + _CBAR + _CBAR_LABELS)
    height = max(2.2, _BOTTOM + h * s + _TOP)
    return (width, height)


def png_shape(map_shape: tuple[int, int], dpi: int = 100) -> tuple[int, int]:
    """(rows, cols) pixels of the PNG that ``render_map_png`` writes (``imread(...).shape[:2]``)."""
    width, height = figure_inches(map_shape)
    return (round(height * dpi), round(width * dpi))


def _axes_inches(map_shape: tuple[int, int]) -> tuple[float, float, float, float]:
    """(left, bottom, width, height) in inches of the map's axes in ``render_map_png``'s figure."""
    h, w = map_shape
    s = _cell_inches(map_shape)
    fw, fh = figure_inches(map_shape)
    map_w, map_h = w * s, h * s
    left = _LEFT + max(0.0, (fw - (_LEFT + map_w + _GAP + _CBAR + _CBAR_LABELS)) / 2)
    bottom = _BOTTOM + max(0.0, (fh - (_BOTTOM + map_h + _TOP)) / 2)
    return left, bottom, map_w, map_h


def png_cell_pixel(map_shape: tuple[int, int], pos, dpi: int = 100) -> tuple[int, int]:
    """Pixel (row, col) in ``render_map_png``'s PNG of the point ``pos`` = (row, col) in cell
    units (integers are cell centres; fractions reach inside a cell)."""
    left, bottom, map_w, map_h = _axes_inches(map_shape)
    h, w = map_shape
    fh = figure_inches(map_shape)[1]
    x = left + (float(pos[1]) + 0.5) / w * map_w
    y_top = fh - (bottom + map_h) + (float(pos[0]) + 0.5) / h * map_h
    return (int(y_top * dpi), int(x * dpi))


def _figure_axes(fig, map_shape: tuple[int, int]):
    """The map's axes and the colorbar's, placed in inches so nothing is clipped."""
    fw, fh = figure_inches(map_shape)
    left, bottom, map_w, map_h = _axes_inches(map_shape)
    ax = fig.add_axes((left / fw, bottom / fh, map_w / fw, map_h / fh))
    cbar_h = max(map_h, 1.0)
    cax = fig.add_axes(((left + map_w + _GAP) / fw, (bottom + (map_h - cbar_h) / 2) / fh, _CBAR / fw, cbar_h / fh))
    return ax, cax


def draw_map(
    ax,
    layout,
    q_table=None,
    path_positions=None,
    annotate: bool | None = None,
    show_agent: bool = True,
    colorbar: bool = True,
    cax=None,
):
    """Draw a map on a matplotlib ``Axes``: cells, the Q heat map and arrows, and a path.

    Args:
      ax: the axes (its figure gets the colorbar).
      layout: the map (see ``as_layout``).
      q_table: (H, W, 4) Q values; draws max_a Q of the empty cells as a heat map with a
        colorbar, and an arrow of argmax_a Q in each empty cell (a dot where all four tie).
      path_positions: (T + 1, 2) cells of a path to draw as a line from the start;
        ``None`` draws the greedy walk of ``q_table`` when one is given.
      annotate: write max_a Q in each empty cell; default when cells are large enough.
      show_agent: draw the red agent square at the start.
      colorbar: add the heat map's colorbar (in ``cax`` if given, else next to ``ax``).

    Returns the heat map's image (``None`` without ``q_table``).
    """
    from matplotlib.patches import Circle, Rectangle

    lay = as_layout(layout)
    h, w = lay.cells.shape
    empty = lay.cells == C.EMPTY
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xticks(range(w))
    ax.set_yticks(range(h))
    ax.tick_params(length=0, labelsize=7)
    ax.set_xticks(np.arange(-0.5, w, 1.0), minor=True)
    ax.set_yticks(np.arange(-0.5, h, 1.0), minor=True)
    ax.grid(which="minor", color=_rgb01(GRID_LINE), linewidth=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_facecolor("white")

    image = None
    if q_table is not None:
        q = _q_array(q_table, (h, w))
        v = q.max(axis=-1)
        heat = np.where(empty, v, np.nan)
        finite = heat[np.isfinite(heat)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if hi - lo < 1e-9:
            lo, hi = lo - 0.5, hi + 0.5
        image = ax.imshow(
            np.ma.masked_invalid(heat), cmap=HEAT_CMAP, vmin=lo, vmax=hi, interpolation="nearest", zorder=0
        )
        if colorbar:
            if cax is None:
                cb = ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
            else:
                cb = ax.figure.colorbar(image, cax=cax)
            cb.set_label("max$_a$ Q(s, a)")
            cb.ax.tick_params(labelsize=7)

    for r, c in zip(*np.nonzero(lay.cells == C.WALL), strict=True):
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, color=_rgb01(WALL_GREY), zorder=1))
    for r, c in zip(*np.nonzero(lay.cells == C.HAZARD), strict=True):
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, color=_rgb01(HAZARD_BLACK), zorder=1))
    gr, gc = lay.goal
    ax.add_patch(Rectangle((gc - 0.5, gr - 0.5), 1, 1, color="white", zorder=1))
    ax.add_patch(Circle((gc, gr), GOAL_RADIUS, color=_rgb01(GOAL_YELLOW), zorder=2))
    if show_agent:
        sr, sc = lay.start
        side = 1 - 2 * AGENT_INSET
        ax.add_patch(
            Rectangle((sc - side / 2, sr - side / 2), side, side, color=_rgb01(AGENT_RED), alpha=0.9, zorder=2)
        )

    if path_positions is None and q_table is not None:
        path_positions = greedy_path(lay, q_table).positions
    if path_positions is not None and len(path_positions) > 0:
        pp = np.asarray(path_positions).reshape(-1, 2)
        lw = max(1.5, 5.0 * _cell_inches((h, w)))
        ax.plot(pp[:, 1], pp[:, 0], "-", color=_rgb01(PATH_ORANGE), lw=lw, alpha=0.85, zorder=3, solid_capstyle="round")
        ax.plot(pp[-1, 1], pp[-1, 0], "o", color=_rgb01(PATH_ORANGE), ms=2.5 * lw, zorder=3)

    if q_table is not None:
        q = _q_array(q_table, (h, w))
        norm = (q.max(axis=-1) - lo) / (hi - lo)
        best = np.argmax(q, axis=-1)
        tied = (q.max(axis=-1) - q.min(axis=-1)) < 1e-12
        rows, cols = np.nonzero(empty)
        if annotate is None:
            annotate = _cell_inches((h, w)) >= 0.5
        dark = norm > 0.55
        if show_agent:
            dark[lay.start] = True  # white on the red agent square
        colours = np.where(dark[rows, cols, None], 1.0, 0.0) * np.ones(3)
        arrow = ~tied[rows, cols]
        dr = C.MOVES[best[rows, cols], 0].astype(float)
        dc = C.MOVES[best[rows, cols], 1].astype(float)
        length = 0.5
        ax.quiver(
            cols[arrow],
            rows[arrow] - (0.08 if annotate else 0.0),
            dc[arrow] * length,
            dr[arrow] * length,
            color=colours[arrow],
            angles="xy",
            scale_units="xy",
            scale=1,
            pivot="middle",
            units="xy",
            width=0.06,
            headwidth=3.5,
            headlength=3.5,
            headaxislength=3.0,
            zorder=4,
        )
        ax.scatter(cols[~arrow], rows[~arrow], s=6, c=colours[~arrow], zorder=4)
        if annotate:
            size = max(5.0, 72 * _cell_inches((h, w)) * 0.16)
            for r, c, col in zip(rows, cols, colours, strict=True):
                ax.text(
                    c, r + 0.33, f"{q[r, c].max():.2f}", ha="center", va="center", fontsize=size, color=col, zorder=5
                )
    return image


def render_map_png(
    layout,
    path,
    q_table=None,
    path_positions=None,
    title: str | None = None,
    dpi: int = 100,
    annotate: bool | None = None,
) -> Path:
    """Write a PNG of a map with its greedy path and, given ``q_table``, the Q heat map and arrows.

    The image is ``png_shape(map_shape, dpi)`` pixels. ``path_positions`` defaults to the
    greedy walk of ``q_table`` (none without one); ``title`` defaults to the map's name and
    what the walk did. Uses the Agg backend only (no ``pyplot``, no display). Returns the path.
    """
    from matplotlib.figure import Figure

    lay = as_layout(layout)
    walk = None
    if path_positions is None and q_table is not None:
        walk = greedy_path(lay, q_table)
        path_positions = walk.positions
    if title is None:
        title = lay.name
        if walk is not None:
            title += f": greedy path {walk.describe()}"
        elif path_positions is not None:
            title += f": path of {len(np.asarray(path_positions).reshape(-1, 2)) - 1} moves"
    fig = Figure(figsize=figure_inches(lay.cells.shape), dpi=dpi)
    ax, cax = _figure_axes(fig, lay.cells.shape)
    draw_map(ax, lay, q_table, path_positions, annotate=annotate, cax=cax)
    if q_table is None:
        cax.set_visible(False)
    fontsize = 9
    chars = max(20, int(figure_inches(lay.cells.shape)[0] * 72 / (0.55 * fontsize)))
    fig.suptitle(
        "\n".join(textwrap.wrap(title, chars)[:2]), fontsize=fontsize, y=1 - 0.06 / fig.get_figheight(), va="top"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


# --------------------------------------------------------------------------- what to show


class Scene(NamedTuple):
    """What ``jaxplan render`` / ``jaxplan view`` show: a map, a policy's Q and its walk."""

    layout: Layout
    q_table: np.ndarray | None  # (H, W, 4), or None (a path with no Q)
    walk: Walk
    label: str  # e.g. "optimal policy (value iteration)"


POLICIES = ("optimal", "shortest", "none")


def scene_for_policy(map_name: str, policy: str = "optimal", discount: float = 0.9) -> Scene:
    """A map with an exact policy: ``optimal`` = greedy on Q* (value iteration at ``discount``),
    ``shortest`` = a BFS-shortest path (no Q), ``none`` = the map alone."""
    from jaxplan.env import make_params

    if policy not in POLICIES:
        raise ValueError(f"policy: {policy!r} is unknown; rule: one of {', '.join(POLICIES)}")
    grid_map = get_map(map_name)
    lay = as_layout(grid_map)
    if policy == "none":
        return Scene(lay, None, Walk(np.asarray([lay.start], np.int32), "timeout", 0), "map")
    import jax

    from jaxplan import planning

    params = make_params(grid_map)
    if policy == "optimal":
        if not 0.0 <= float(discount) < 1.0:
            raise ValueError(f"discount: {discount}; rule: 0 <= discount < 1 for value iteration")
        q = np.asarray(jax.jit(planning.value_iteration)(params, discount).q)
        return Scene(lay, q, greedy_path(lay, q), f"optimal policy (value iteration, gamma {discount:g})")
    sp = jax.jit(planning.shortest_path)(params)
    length = int(sp.length)
    pos = np.asarray(sp.positions)[: max(length, 0) + 1]
    walk = Walk(pos.astype(np.int32), "goal" if length >= 0 else "timeout", max(length, 0))
    return Scene(lay, None, walk, "BFS shortest path")


def _take(tree, i: int):
    import jax

    return jax.tree.map(lambda x: x[i], tree)


def scene_for_model(model_dir: str, seed_index: int = 0, map_name: str | None = None) -> Scene:
    """The greedy policy of one seed of a saved model (``jaxplan.training.checkpoint.load_run``);
    ``map_name`` evaluates the network on another map of the same shape."""
    from jaxplan.env import make_params
    from jaxplan.training.checkpoint import load_run
    from jaxplan.training.loop import policy_params, q_values

    try:
        run = load_run(model_dir)
    except (ValueError, OSError) as e:
        raise ValueError(f"--model: {model_dir}: {one_line(e)}") from None
    config, state = run.config, run.state
    n = int(np.shape(state.env_steps)[0])
    if not 0 <= seed_index < n:
        raise ValueError(f"--seed-index: {seed_index}; rule: 0 <= index < {n} (seeds in the model)")
    net_params = _take(policy_params(state), seed_index)  # keep_best: the best row's network
    if config.random_maps and map_name is None:
        raise ValueError(f"--map: {config.map} draws a new map every episode; fix: pass --map with a map of that size")
    if map_name is None:
        env_params = _take(state.env_params, seed_index)
    else:
        env_params = make_params(map_name, config.max_steps)
        if tuple(env_params.cells.shape) != tuple(config.map_shape):
            h, w = config.map_shape
            raise ValueError(
                f"--map: {map_name!r} is {env_params.cells.shape[0]}x{env_params.cells.shape[1]}; rule: the model's"
                f" map shape {h}x{w}; fix: drop --map or pick that size"
            )
    q = np.asarray(q_values(config, net_params, env_params), dtype=np.float64)
    lay = as_layout(env_params)
    name = map_name or config.map
    if "\n" not in name:
        lay = lay._replace(name=name)
    return Scene(lay, q, greedy_path(lay, q), f"{config.algorithm} (seed {seed_index})")
