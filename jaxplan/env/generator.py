"""Random reachable maps, generated inside compiled code (``key -> EnvParams``)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxplan.env import constants as C
from jaxplan.env import prng
from jaxplan.env.bfs import bfs_distances
from jaxplan.env.types import EnvParams, make_env_params

SPLITS = ("all", "train", "test")
HELD_OUT_BUCKETS = 10  # one (start, goal) pair in 10 is reserved for held-out test maps


def held_out_pair(start_index: chex.Array, goal_index: chex.Array, num_cells: int) -> chex.Array:
    """Whether the (start, goal) pair (flat cell indices) is reserved for the test split.

    A fixed multiplicative hash of the pair: about 1 pair in ``HELD_OUT_BUCKETS``. Maps in the
    ``"train"`` split never use a reserved pair and maps in ``"test"`` always do, so the two
    splits can never share a map, whatever their walls and hazards.
    """
    pair = (start_index * num_cells + goal_index).astype(jnp.uint32)
    mixed = pair * jnp.uint32(2654435761)  # Knuth's multiplicative hash, wraps mod 2**32
    return (mixed >> jnp.uint32(16)) % jnp.uint32(HELD_OUT_BUCKETS) == 0


def _start_goal(key: chex.PRNGKey, num_cells: int, split: str) -> tuple[chex.Array, chex.Array]:
    """Two distinct flat cell indices: a uniform start, then a uniform goal among the cells
    that ``split`` allows with that start (O(H*W) work, not O((H*W)**2)).

    Under ``"test"`` a start with no reserved partner is replaced by the first start that has
    one, so the pair is always reserved.
    """
    key_start, key_goal = prng.split(key)
    cells = jnp.arange(num_cells)
    start = prng.randint(key_start, (), 0, num_cells)
    if split == "test":
        has_partner = jax.vmap(lambda s: jnp.any(held_out_pair(s, cells, num_cells) & (cells != s)))(cells)
        start = jnp.where(has_partner[start], start, jnp.argmax(has_partner))
    allowed = cells != start
    if split != "all":
        reserved = held_out_pair(start, cells, num_cells)
        allowed = allowed & (reserved if split == "test" else ~reserved)
    noise = prng.uniform(key_goal, (num_cells,))
    goal = jnp.argmax(jnp.where(allowed, noise, -1.0))
    return start, goal


def _draw_cells(key: chex.PRNGKey, shape, wall_density, hazard_density) -> chex.Array:
    """(H, W) int32 codes: each cell a wall with probability ``wall_density``, else a hazard
    with probability ``hazard_density``, else empty."""
    h, w = shape
    # Drawn flat and reshaped: the same values, and half the XLA compile time of an (H, W) draw under vmap.
    u = prng.uniform(key, (h * w,)).reshape(h, w)
    return jnp.where(u < wall_density, C.WALL, jnp.where(u < wall_density + hazard_density, C.HAZARD, C.EMPTY))


def _place(cells: chex.Array, start_index: chex.Array, goal_index: chex.Array):
    """(cells (H, W) int8 with an empty start and the goal, start (2,) int32, goal (2,) int32)
    from flat cell indices."""
    w = cells.shape[1]
    start = jnp.stack([start_index // w, start_index % w]).astype(jnp.int32)
    goal = jnp.stack([goal_index // w, goal_index % w]).astype(jnp.int32)
    cells = cells.at[start[0], start[1]].set(C.EMPTY).at[goal[0], goal[1]].set(C.GOAL)
    return cells.astype(jnp.int8), start, goal


def _candidate(key: chex.PRNGKey, shape, wall_density, hazard_density, split: str = "all"):
    """One unchecked layout: (cells (H, W) int8, start (2,), goal (2,))."""
    h, w = shape
    key_cells, key_pair = prng.split(key)
    cells = _draw_cells(key_cells, shape, wall_density, hazard_density)
    start_index, goal_index = _start_goal(key_pair, h * w, split)
    return _place(cells, start_index, goal_index)


# --------------------------------------------------------------------------- maps of mixed sizes


def window_mask(corner: chex.Array, size: chex.Array, shape: tuple[int, int]) -> chex.Array:
    """(H, W) bool: the cells of the window of ``size`` (2,) (rows, cols) whose top-left cell
    is ``corner`` (2,), inside a frame of ``shape`` (H, W)."""
    rr, cc = jnp.meshgrid(jnp.arange(shape[0]), jnp.arange(shape[1]), indexing="ij")
    end = corner + size
    return (rr >= corner[0]) & (rr < end[0]) & (cc >= corner[1]) & (cc < end[1])


def _draw_window(key: chex.PRNGKey, shape: tuple[int, int], min_shape: tuple[int, int]):
    """(corner (2,) int32, size (2,) int32): rows uniform in min_shape[0]..H and, independently,
    cols in min_shape[1]..W, at a uniform offset inside the (H, W) frame."""
    key_size, key_corner = prng.split(key)
    lo, hi = jnp.asarray(min_shape, jnp.int32), jnp.asarray(shape, jnp.int32)
    size = prng.randint(key_size, (2,), lo, hi + 1, jnp.int32)
    corner = prng.randint(key_corner, (2,), 0, hi - size + 1, jnp.int32)
    return corner, size


def _reserved_prefix(shape: tuple[int, int]) -> chex.Array:
    """(N, H+1, W+1) int32 for N = H*W: ``t[s, i, j]`` counts the goals g != s in rows < i and
    cols < j whose pair (s, g) is reserved (``held_out_pair``, frame-flat indices). Independent of
    any key, so computed once per call even under vmap (about N**2 int32: 70 MB at 64x64)."""
    h, w = shape
    cells = jnp.arange(h * w)
    reserved = held_out_pair(cells[:, None], cells[None, :], h * w) & (cells[:, None] != cells[None, :])
    counts = jnp.cumsum(jnp.cumsum(reserved.reshape(h * w, h, w).astype(jnp.int32), axis=1), axis=2)
    return jnp.pad(counts, ((0, 0), (1, 0), (1, 0)))


def _partner_counts(
    corner: chex.Array, size: chex.Array, shape: tuple[int, int], split: str, table: chex.Array | None = None
) -> chex.Array:
    """(N,) int32: for each frame cell as the start, how many goals inside the window ``split``
    allows with it (0 for starts outside). O(N) given ``table``, the ``_reserved_prefix`` of
    ``shape`` (made here if None; O(N**2) but key-free)."""
    inside = window_mask(corner, size, shape).reshape(-1)
    others = size[0] * size[1] - 1
    if split == "all":
        return jnp.where(inside, others, 0)
    t = _reserved_prefix(shape) if table is None else table
    (r0, c0), (r1, c1) = corner, corner + size
    reserved = t[:, r1, c1] - t[:, r0, c1] - t[:, r1, c0] + t[:, r0, c0]
    return jnp.where(inside, reserved if split == "test" else others - reserved, 0)


def _allowed_window(corner, size, shape: tuple[int, int], split: str):
    """(corner (2,), size (2,), counts (N,)): the window if some start inside it has a goal inside
    that ``split`` allows, else the whole frame (the largest allowed window).

    Only a window of a few cells can lack one (under ``"test"`` about 1 pair in
    ``HELD_OUT_BUCKETS`` is reserved; a 2x2 window has 12 pairs): falling back to the frame keeps
    every promise of the split, at a small bias of the size distribution towards the frame's size.
    """
    if split == "all":  # a window of >= 2 cells always has a pair
        return corner, size, _partner_counts(corner, size, shape, split)
    table = _reserved_prefix(shape)
    counts = _partner_counts(corner, size, shape, split, table)
    ok = jnp.any(counts > 0)
    frame = jnp.asarray(shape, jnp.int32)
    zero = jnp.zeros(2, jnp.int32)
    frame_counts = _partner_counts(zero, frame, shape, split, table)
    return jnp.where(ok, corner, zero), jnp.where(ok, size, frame), jnp.where(ok, counts, frame_counts)


def _window_candidate(key: chex.PRNGKey, shape, inside, counts, wall_density, hazard_density, split: str):
    """One unchecked layout inside a window: (cells (H, W) int8, start (2,), goal (2,)).

    ``inside`` (H, W) bool is the window, ``counts`` (N,) its ``_partner_counts``. Cells inside
    are drawn as in ``_candidate``, every other cell is a wall; the start is uniform among the
    window's starts with a goal the split allows, the goal uniform among those goals.
    """
    h, w = shape
    key_cells, key_start, key_goal = prng.split(key, 3)
    cells = jnp.where(inside, _draw_cells(key_cells, shape, wall_density, hazard_density), C.WALL)
    flat = jnp.arange(h * w)
    start_noise = prng.uniform(key_start, (h * w,))
    start = jnp.argmax(jnp.where(counts > 0, start_noise, -1.0))
    allowed = inside.reshape(-1) & (flat != start)
    if split != "all":
        reserved = held_out_pair(start, flat, h * w)
        allowed = allowed & (reserved if split == "test" else ~reserved)
    goal = jnp.argmax(jnp.where(allowed, prng.uniform(key_goal, (h * w,)), -1.0))
    return _place(cells, start, goal)


def _carve(cells: chex.Array, start: chex.Array, goal: chex.Array) -> chex.Array:
    """Clear an L-shaped corridor (along the start's row, then the goal's column)."""
    h, w = cells.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    lo_c, hi_c = jnp.minimum(start[1], goal[1]), jnp.maximum(start[1], goal[1])
    lo_r, hi_r = jnp.minimum(start[0], goal[0]), jnp.maximum(start[0], goal[0])
    on_row = (rr == start[0]) & (cc >= lo_c) & (cc <= hi_c)
    on_col = (cc == goal[1]) & (rr >= lo_r) & (rr <= hi_r)
    carved = jnp.where(on_row | on_col, C.EMPTY, cells)
    return carved.at[goal[0], goal[1]].set(C.GOAL).astype(jnp.int8)


def check_shapes(shape: tuple[int, int], split: str, min_shape: tuple[int, int] | None) -> None:
    """Raise ``ValueError`` for a frame or window without room for a start and a goal, a window
    side outside 1..the frame's side, or an unknown split."""
    h, w = shape
    if h * w < 2:
        raise ValueError(f"shape: {shape} has fewer than 2 cells; rule: room for a start and a goal")
    if split not in SPLITS:
        raise ValueError(f"split: {split!r} is unknown; rule: one of {', '.join(SPLITS)}")
    if min_shape is not None:
        min_h, min_w = min_shape
        if not (1 <= min_h <= h and 1 <= min_w <= w):
            raise ValueError(f"min_shape: {min_shape} does not fit shape {shape}; rule: 1..the frame's side per side")
        if min_h * min_w < 2:
            raise ValueError(f"min_shape: {min_shape} has fewer than 2 cells; rule: room for a start and a goal")


def _first_reachable(cells, starts, goals, max_steps, rewards) -> EnvParams:
    """The first of the (T, ...) candidates whose goal is reachable; if none is, the first with
    an L-shaped corridor carved from its start to its goal."""

    def reachable(c, s, g):
        dist = bfs_distances(make_env_params(c, s, g))
        return dist[s[0], s[1]] >= 0

    ok = jax.vmap(reachable)(cells, starts, goals)
    pick = jnp.argmax(ok)  # first reachable candidate, 0 if none
    chosen = jnp.where(ok[pick], cells[pick], _carve(cells[0], starts[0], goals[0]))
    start, goal = starts[pick], goals[pick]
    return make_env_params(chosen, start, goal, max_steps, **rewards)


def random_params_and_window(
    key: chex.PRNGKey,
    shape: tuple[int, int],
    wall_density: float | chex.Array = 0.2,
    hazard_density: float | chex.Array = 0.1,
    max_tries: int = 8,
    max_steps: int = 100,
    split: str = "all",
    min_shape: tuple[int, int] | None = None,
    **rewards,
) -> tuple[EnvParams, chex.Array, chex.Array]:
    """``random_params`` and the window its map lies in: ``(params, corner (2,) int32, size (2,)
    int32)``, the window being rows ``corner[0] .. corner[0] + size[0] - 1`` and likewise cols
    (the whole frame, ``(0, 0)`` and ``shape``, without ``min_shape``)."""
    shape = (int(shape[0]), int(shape[1]))
    min_shape = None if min_shape is None else (int(min_shape[0]), int(min_shape[1]))
    check_shapes(shape, split, min_shape)
    if min_shape is None or min_shape == shape:
        keys = prng.split(key, max_tries)
        cells, starts, goals = jax.vmap(lambda k: _candidate(k, shape, wall_density, hazard_density, split))(keys)
        corner, size = jnp.zeros(2, jnp.int32), jnp.asarray(shape, jnp.int32)
    else:
        key_window, key_maps = prng.split(key)
        corner, size = _draw_window(key_window, shape, min_shape)
        corner, size, counts = _allowed_window(corner, size, shape, split)
        inside = window_mask(corner, size, shape)
        keys = prng.split(key_maps, max_tries)
        cells, starts, goals = jax.vmap(
            lambda k: _window_candidate(k, shape, inside, counts, wall_density, hazard_density, split)
        )(keys)
    return _first_reachable(cells, starts, goals, max_steps, rewards), corner, size


def random_params(
    key: chex.PRNGKey,
    shape: tuple[int, int],
    wall_density: float | chex.Array = 0.2,
    hazard_density: float | chex.Array = 0.1,
    max_tries: int = 8,
    max_steps: int = 100,
    split: str = "all",
    min_shape: tuple[int, int] | None = None,
    **rewards,
) -> EnvParams:
    """A random map of ``shape`` (H, W) whose goal is always reachable from its start.

    Each cell is a wall with probability ``wall_density``, else a hazard with probability
    ``hazard_density``; start and goal are two distinct uniform cells. ``max_tries``
    candidates are drawn and the first reachable one kept (rejection sampling, unbiased
    given success); if none is reachable, the first has an L-shaped corridor carved from the
    start to the goal. Jittable and vmappable over ``key`` (``shape``, ``max_tries``,
    ``split`` and ``min_shape`` are static).

    ``split`` is ``"all"`` (any start/goal pair), ``"train"`` (never a pair reserved by
    ``held_out_pair``) or ``"test"`` (only reserved pairs): train and test maps are disjoint.

    ``min_shape`` (h, w) mixes sizes in one frame: the map is drawn inside a window of h..H rows
    and (independently) w..W cols, uniform sizes at a uniform offset (one window per map, from
    its own split of ``key``, shared by its candidates), and every frame cell outside the window
    is a wall. Start and goal lie inside; the start is uniform among the window's cells that have
    a goal the split allows (pairs are of frame-flat indices, so the splits stay disjoint), the
    goal uniform among those goals. A window with no such pair (a few cells, under ``"train"`` or
    ``"test"``) is replaced by the whole frame. ``None`` or ``shape`` itself: a map of ``shape``,
    bitwise the same as before ``min_shape`` existed. ``random_params_and_window`` also returns
    the window.
    """
    return random_params_and_window(
        key, shape, wall_density, hazard_density, max_tries, max_steps, split, min_shape, **rewards
    )[0]
