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

This module holds the frames and the GIF; the layouts, colours, walks and scenes are
``jaxplan.report.scene``'s and the figure ``jaxplan.report.map_figure``'s, all importable from
here as before.

The functions take a layout as a ``GridMap``, an ``EnvParams`` (one map, no batch axis) or a
preset name / ASCII map, and Q tables as (H, W, 4) array-likes (numpy or JAX). The greedy
walk is ``planning.greedy_rollout``'s, trimmed where it ends (``greedy_path``). Nothing here
imports tkinter or the viewer (``jaxplan.report.viewer`` imports this module).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxplan.env import constants as C
from jaxplan.report.map_figure import (  # noqa: F401 (re-exported)
    draw_map,
    figure_inches,
    png_cell_pixel,
    png_shape,
    render_map_png,
)
from jaxplan.report.scene import (  # noqa: F401 (re-exported)
    AGENT_INSET,
    AGENT_RED,
    CELL_RGB,
    GOAL_RADIUS,
    GOAL_YELLOW,
    GRID_LINE,
    HAZARD_BLACK,
    HEAT_CMAP,
    PATH_ORANGE,
    POLICIES,
    PROGRESS_BG,
    PROGRESS_FG,
    TRAIL,
    WALL_GREY,
    WHITE,
    Layout,
    Scene,
    Walk,
    as_layout,
    episode_positions,
    greedy_path,
    q_array,
    rgb01,
    scene_for_model,
    scene_for_policy,
)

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
