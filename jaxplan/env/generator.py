"""Random reachable maps, generated inside compiled code (``key -> EnvParams``)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxplan.env import constants as C
from jaxplan.env.types import EnvParams, make_env_params


def _candidate(key: chex.PRNGKey, shape, wall_density, hazard_density):
    """One unchecked layout: (cells (H, W) int8, start (2,), goal (2,))."""
    h, w = shape
    key_cells, key_cells_perm = jax.random.split(key)
    u = jax.random.uniform(key_cells, (h, w))
    cells = jnp.where(u < wall_density, C.WALL, jnp.where(u < wall_density + hazard_density, C.HAZARD, C.EMPTY))
    first_two = jax.random.permutation(key_cells_perm, h * w)[:2]
    start = jnp.stack([first_two[0] // w, first_two[0] % w]).astype(jnp.int32)
    goal = jnp.stack([first_two[1] // w, first_two[1] % w]).astype(jnp.int32)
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
    **rewards,
) -> EnvParams:
    """A random map of ``shape`` (H, W) whose goal is always reachable from its start.

    Each cell is a wall with probability ``wall_density``, else a hazard with probability
    ``hazard_density``; start and goal are two distinct uniform cells. ``max_tries``
    candidates are drawn and the first reachable one kept (rejection sampling, unbiased
    given success); if none is reachable, the first has an L-shaped corridor carved from the
    start to the goal. Jittable and vmappable over ``key`` (``shape`` and ``max_tries`` are
    static).
    """
    from jaxplan.planning import bfs_distances  # the oracle lives outside the env package

    h, w = shape
    if h * w < 2:
        raise ValueError(f"shape: {shape} has fewer than 2 cells; rule: room for a start and a goal")
    keys = jax.random.split(key, max_tries)
    cells, starts, goals = jax.vmap(lambda k: _candidate(k, shape, wall_density, hazard_density))(keys)

    def reachable(c, s, g):
        dist = bfs_distances(make_env_params(c, s, g))
        return dist[s[0], s[1]] >= 0

    ok = jax.vmap(reachable)(cells, starts, goals)
    pick = jnp.argmax(ok)  # first reachable candidate, 0 if none
    chosen = jnp.where(ok[pick], cells[pick], _carve(cells[0], starts[0], goals[0]))
    start, goal = starts[pick], goals[pick]
    return make_env_params(chosen, start, goal, max_steps, **rewards)
