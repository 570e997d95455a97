"""The default preset's budget, from the map: how many env steps, how long epsilon anneals, the
discount and the episode limit (``map_budget``), and whole metrics rows (``fit_total_steps``).

``jaxplan.config.preset(..., "default")`` applies it unless the user sets the fields.
"""

from __future__ import annotations

import math
from typing import Any

from jaxplan.env import check_map
from jaxplan.env.bfs import bfs_distances_host
from jaxplan.env.constants import EMPTY
from jaxplan.env.random_maps import random_map_shape


def fit_total_steps(steps: int, learning_starts: int, log_every: int) -> int:
    """The ``total_steps`` nearest ``steps`` that a config allows: ``learning_starts`` plus a
    positive whole number of ``log_every`` rows."""
    return learning_starts + max(1, round((steps - learning_starts) / log_every)) * log_every


# The budget is BUDGET_PER_MOVE2 * L**2 env steps for a start L BFS moves from the goal (above every
# worst case measured on the map suite), rounded up to a tier MIN_BUDGET * 2**k so maps of one shape
# and tier share a compiled program; epsilon anneals over EPS_DECAY_FRACTION of it; the discount
# sqrt((L_far - 1) / (L_far + 1)) in [0.9, 0.99] maximises the value gap between the best move and
# a detour at the farthest free cell; episodes last 2 moves per free cell (at least 100).
# paper-5x5 and tutorial-4x4 get exactly the old fixed budget. The measurements: docs/decisions.md,
# "The default preset's budget".
BUDGET_PER_MOVE2 = 400  # env steps per squared BFS move from the start
MIN_BUDGET = 25_000  # env steps
EPS_DECAY_FRACTION = 0.4  # of total_steps
ROWS_PER_BUDGET = 25  # metrics rows of a budget (log_every = tier / 25: 1000 env steps at 25k)
BUDGET_FIELDS = ("total_steps", "eps_decay_steps", "discount", "max_steps", "log_every")


def map_budget(map_name: Any, learning_starts: int = 1_000) -> dict[str, Any]:
    """The default preset's ``BUDGET_FIELDS`` for a map (preset name, ASCII or ``GridMap``): see
    the comment above. ``{}`` for random maps or an invalid map (validation reports it later)."""
    if isinstance(map_name, str) and random_map_shape(map_name) is not None:
        return {}
    grid_map, problems = check_map(map_name)
    if problems or grid_map is None:
        return {}
    dist = bfs_distances_host(grid_map.cells, grid_map.goal)
    free = (grid_map.cells == EMPTY) & (dist >= 0)
    moves = int(dist[grid_map.start])
    farthest = max(int(dist[free].max()) if free.any() else moves, moves, 1)
    steps = MIN_BUDGET
    while steps < BUDGET_PER_MOVE2 * moves**2:
        steps *= 2
    log_every = steps // ROWS_PER_BUDGET
    gamma = math.sqrt((farthest - 1) / (farthest + 1))
    return dict(
        total_steps=fit_total_steps(steps, learning_starts, log_every),
        eps_decay_steps=int(EPS_DECAY_FRACTION * steps),
        discount=round(min(0.99, max(0.9, gamma)), 3),
        max_steps=max(100, 2 * int((grid_map.cells == EMPTY).sum())),
        log_every=log_every,
    )
