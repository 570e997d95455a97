"""Breadth-first search distances to the goal: one relaxation rule, two drivers.

``bfs_distances`` runs it in JAX (jittable, vmappable over maps: the oracles, the random-map
generator); ``bfs_distances_host`` runs the same rule in numpy, so maps can be validated in
plain Python before anything compiles (and before JAX's backend starts, which would fix its
device count too early).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.env import constants as C
from jaxplan.env.types import EnvParams

UNREACHABLE = -1  # distance of cells with no path to the goal (walls and hazards included)


def _shift(xp, x, d_row: int, d_col: int, fill):
    """``out[r, c] = x[r + d_row, c + d_col]``, ``fill`` where that is off the grid."""
    h, w = x.shape
    padded = xp.pad(x, 1, constant_values=fill)
    return padded[1 + d_row : 1 + d_row + h, 1 + d_col : 1 + d_col + w]


def _setup(xp, cells, goal):
    """(passable, is_goal, inf, dist0) for the relaxation: (H, W) arrays and the 'infinite' distance."""
    h, w = cells.shape
    inf = h * w + 1
    passable = (cells == C.EMPTY) | (cells == C.GOAL)
    rr, cc = xp.meshgrid(xp.arange(h), xp.arange(w), indexing="ij")
    is_goal = (rr == goal[0]) & (cc == goal[1])
    dist0 = xp.where(is_goal, 0, inf).astype(xp.int32)
    return passable, is_goal, inf, dist0


def _relax(xp, dist, passable, is_goal, inf):
    """One BFS sweep: every passable non-goal cell takes 1 + its nearest neighbour's distance."""
    nearest = dist
    for d_row, d_col in C.MOVES:  # up, down, left, right
        nearest = xp.minimum(nearest, _shift(xp, dist, int(d_row), int(d_col), inf) + 1)
    return xp.where(passable & ~is_goal, xp.minimum(nearest, inf), dist).astype(xp.int32)


def bfs_distances(params: EnvParams) -> chex.Array:
    """Shortest number of moves from every cell to the goal: (H, W) int32.

    Walls and hazards are impassable; ``UNREACHABLE`` (-1) marks cells with no path and
    the walls and hazards themselves. The goal has distance 0.
    """
    passable, is_goal, inf, dist0 = _setup(jnp, params.cells, params.goal)

    def sweep(carry):
        dist, _ = carry
        new = _relax(jnp, dist, passable, is_goal, jnp.int32(inf))
        return new, jnp.any(new != dist)

    dist, _ = jax.lax.while_loop(lambda c: c[1], sweep, (dist0, jnp.array(True)))
    return jnp.where(dist >= inf, UNREACHABLE, dist)


def bfs_distances_host(cells, target) -> np.ndarray:
    """``bfs_distances`` in numpy for one map: moves between (H, W) ``cells`` and the cell
    ``target`` (row, col), normally the goal (moves are reversible, so distances from the
    start work too)."""
    passable, is_goal, inf, dist = _setup(np, np.asarray(cells), tuple(target))
    while True:
        new = _relax(np, dist, passable, is_goal, inf)
        if np.array_equal(new, dist):
            return np.where(dist >= inf, UNREACHABLE, dist)
        dist = new
