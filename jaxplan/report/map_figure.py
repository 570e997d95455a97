"""The map as a matplotlib figure: cells like the paper's Fig. 4, a Q heat map (max_a Q per
cell, with a colorbar), arrows of argmax_a Q and a path, drawn on an ``Axes`` (``draw_map``)
and saved as a PNG with the Agg backend (``render_map_png``: ``matplotlib.figure.Figure``, never
``pyplot``); with the figure's geometry in inches and pixels."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from jaxplan.env import constants as C
from jaxplan.report.scene import (
    AGENT_INSET,
    AGENT_RED,
    GOAL_RADIUS,
    GOAL_YELLOW,
    GRID_LINE,
    HAZARD_BLACK,
    HEAT_CMAP,
    PATH_ORANGE,
    WALL_GREY,
    as_layout,
    greedy_path,
    q_array,
    rgb01,
)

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
    ax.grid(which="minor", color=rgb01(GRID_LINE), linewidth=0.8)
    ax.tick_params(which="minor", length=0)
    ax.set_facecolor("white")

    image = None
    if q_table is not None:
        q = q_array(q_table, (h, w))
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
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, color=rgb01(WALL_GREY), zorder=1))
    for r, c in zip(*np.nonzero(lay.cells == C.HAZARD), strict=True):
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, color=rgb01(HAZARD_BLACK), zorder=1))
    gr, gc = lay.goal
    ax.add_patch(Rectangle((gc - 0.5, gr - 0.5), 1, 1, color="white", zorder=1))
    ax.add_patch(Circle((gc, gr), GOAL_RADIUS, color=rgb01(GOAL_YELLOW), zorder=2))
    if show_agent:
        sr, sc = lay.start
        side = 1 - 2 * AGENT_INSET
        ax.add_patch(Rectangle((sc - side / 2, sr - side / 2), side, side, color=rgb01(AGENT_RED), alpha=0.9, zorder=2))

    if path_positions is None and q_table is not None:
        path_positions = greedy_path(lay, q_table).positions
    if path_positions is not None and len(path_positions) > 0:
        pp = np.asarray(path_positions).reshape(-1, 2)
        lw = max(1.5, 5.0 * _cell_inches((h, w)))
        ax.plot(pp[:, 1], pp[:, 0], "-", color=rgb01(PATH_ORANGE), lw=lw, alpha=0.85, zorder=3, solid_capstyle="round")
        ax.plot(pp[-1, 1], pp[-1, 0], "o", color=rgb01(PATH_ORANGE), ms=2.5 * lw, zorder=3)

    if q_table is not None:
        q = q_array(q_table, (h, w))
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
