"""Random reachable maps, generated inside compiled code (``key -> EnvParams``)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxplan.env import constants as C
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
    key_start, key_goal = jax.random.split(key)
    cells = jnp.arange(num_cells)
    start = jax.random.randint(key_start, (), 0, num_cells)
    if split == "test":
        has_partner = jax.vmap(lambda s: jnp.any(held_out_pair(s, cells, num_cells) & (cells != s)))(cells)
        start = jnp.where(has_partner[start], start, jnp.argmax(has_partner))
    allowed = cells != start
    if split != "all":
        reserved = held_out_pair(start, cells, num_cells)
        allowed = allowed & (reserved if split == "test" else ~reserved)
    noise = jax.random.uniform(key_goal, (num_cells,))
    goal = jnp.argmax(jnp.where(allowed, noise, -1.0))
    return start, goal


def _candidate(key: chex.PRNGKey, shape, wall_density, hazard_density, split: str = "all"):
    """One unchecked layout: (cells (H, W) int8, start (2,), goal (2,))."""
    h, w = shape
    key_cells, key_pair = jax.random.split(key)
    # Drawn flat and reshaped: the same values, and half the XLA compile time of an (H, W) draw under vmap.
    u = jax.random.uniform(key_cells, (h * w,)).reshape(h, w)
    cells = jnp.where(u < wall_density, C.WALL, jnp.where(u < wall_density + hazard_density, C.HAZARD, C.EMPTY))
    start_index, goal_index = _start_goal(key_pair, h * w, split)
    start = jnp.stack([start_index // w, start_index % w]).astype(jnp.int32)
    goal = jnp.stack([goal_index // w, goal_index % w]).astype(jnp.int32)
    cells = cells.at[start[0], start[1]].set(C.EMPTY).at[goal[0], goal[1]].set(C.GOAL)
    return cells.astype(jnp.int8), start, goal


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


def random_params(
    key: chex.PRNGKey,
    shape: tuple[int, int],
    wall_density: float | chex.Array = 0.2,
    hazard_density: float | chex.Array = 0.1,
    max_tries: int = 8,
    max_steps: int = 100,
    split: str = "all",
    **rewards,
) -> EnvParams:
    """A random map of ``shape`` (H, W) whose goal is always reachable from its start.

    Each cell is a wall with probability ``wall_density``, else a hazard with probability
    ``hazard_density``; start and goal are two distinct uniform cells. ``max_tries``
    candidates are drawn and the first reachable one kept (rejection sampling, unbiased
    given success); if none is reachable, the first has an L-shaped corridor carved from the
    start to the goal. Jittable and vmappable over ``key`` (``shape``, ``max_tries`` and
    ``split`` are static).

    ``split`` is ``"all"`` (any start/goal pair), ``"train"`` (never a pair reserved by
    ``held_out_pair``) or ``"test"`` (only reserved pairs): train and test maps are disjoint.
    """
    h, w = shape
    if h * w < 2:
        raise ValueError(f"shape: {shape} has fewer than 2 cells; rule: room for a start and a goal")
    if split not in SPLITS:
        raise ValueError(f"split: {split!r} is unknown; rule: one of {', '.join(SPLITS)}")
    keys = jax.random.split(key, max_tries)
    cells, starts, goals = jax.vmap(lambda k: _candidate(k, shape, wall_density, hazard_density, split))(keys)

    def reachable(c, s, g):
        dist = bfs_distances(make_env_params(c, s, g))
        return dist[s[0], s[1]] >= 0

    ok = jax.vmap(reachable)(cells, starts, goals)
    pick = jnp.argmax(ok)  # first reachable candidate, 0 if none
    chosen = jnp.where(ok[pick], cells[pick], _carve(cells[0], starts[0], goals[0]))
    start, goal = starts[pick], goals[pick]
    return make_env_params(chosen, start, goal, max_steps, **rewards)
