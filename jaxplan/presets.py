"""Named presets (``paper``, ``default``, ``rainbow``, ``pqn``, the tabular baseline) and the ``default`` preset's
budget from the map: how many env steps, how long epsilon anneals, the discount and the episode
limit (``map_budget``), in whole metrics rows (``fit_total_steps``).

The measurements behind the presets and the budget: docs/decisions.md.
"""

from __future__ import annotations

import math
from typing import Any

from jaxplan.config import ALIASES, Config, field_names, prefill_steps
from jaxplan.env import check_map
from jaxplan.env.bfs import bfs_distances_host
from jaxplan.env.constants import EMPTY
from jaxplan.env.random_maps import random_map_shape

__all__ = ["BUDGET_FIELDS", "PRESETS", "fit_total_steps", "map_budget", "preset"]


# Table I of the paper with the tutorial's run loop (see REFERENCE.md): gamma 0.9, greedy
# probability 0.9 (epsilon 0.1, fixed), memory 500, hard target copy every 200 learn steps,
# batch 32, learn after 200 env steps then every 5, RMSProp lr 0.001, one 10-unit hidden
# layer with the tutorial's N(0, 0.3) init, mean squared TD error, the 2 offset features.
_PAPER = dict(
    obs_mode="offset",
    network="mlp",
    hidden=(10,),
    init="tutorial",
    loss="mse",
    optimizer="rmsprop",
    lr=1e-3,
    discount=0.9,
    eps_start=0.1,
    eps_end=0.1,
    eps_decay_steps=1,
    buffer_size=500,
    batch_size=32,
    learning_starts=200,
    train_freq=5,
    target_period=200,
    tau=1.0,
    max_grad_norm=0.0,
    total_steps=20_200,
    log_every=200,
)

# What learns reliably here: Adam at 3e-4, Huber, 64x64, epsilon annealed from 1.0, one-hot cells,
# exploring starts and keep_best on fixed maps. The measurements behind each: docs/decisions.md,
# "The default preset's learning settings".
_DEFAULT = dict(
    obs_mode="onehot",
    network="mlp",
    hidden=(64, 64),
    init="default",
    loss="huber",
    optimizer="adam",
    lr=3e-4,
    discount=0.9,
    eps_start=1.0,
    eps_end=0.05,
    eps_decay_steps=10_000,
    buffer_size=10_000,
    batch_size=64,
    learning_starts=1_000,
    train_freq=4,
    target_period=100,
    tau=1.0,
    max_grad_norm=10.0,
    total_steps=25_000,
    log_every=1_000,
    exploring_starts=True,
    keep_best=True,
)

# Classic tabular Q-learning on one-hot cells, in the same loop: a one-slot buffer holding the
# latest transition, one update per env step, SGD on 0.5 * td**2 (Q[s, a] += lr * td), target
# refreshed every update. The tutorial's Q table: lr 0.01, gamma 0.9, greedy 0.9.
_TABULAR = dict(
    obs_mode="onehot",
    network="table",
    hidden=(),
    loss="huber",
    optimizer="sgd",
    lr=0.1,
    discount=0.9,
    eps_start=1.0,
    eps_end=0.05,
    eps_decay_steps=10_000,
    buffer_size=1,
    batch_size=1,
    learning_starts=1,
    train_freq=1,
    target_period=1,
    tau=1.0,
    max_grad_norm=0.0,
    total_steps=25_001,
    log_every=1_000,
)

# Rainbow (Hessel et al., 2018) on the default preset: its Double + Dueling learner with
# three-step returns, prioritized replay, the C51 head and noisy layers, at the default preset's
# settings and map budget otherwise. Epsilon keeps the default's schedule: with noisy layers
# alone (epsilon 0, as in Rainbow) no seed of 8 found the paper map's path (docs/decisions.md).
_RAINBOW = dict(_DEFAULT, n_step=3, prioritized=True, distributional=True, noisy=True)

# PQN (Gallici et al., 2025) on the default preset's map budget and epsilon schedule: no buffer
# and no target network, 20 envs per seed in rollouts of 10 steps, 4 passes of 4 minibatches
# over each (50 transitions per update), Q(0.65) returns, LayerNorm, the squared loss.
_PQN = dict(
    _DEFAULT,
    pqn=True,
    num_envs=20,
    rollout_steps=10,
    epochs=4,
    minibatches=4,
    q_lambda=0.65,
    layer_norm=True,
    loss="mse",
)

PRESETS = {"paper": _PAPER, "default": _DEFAULT, "rainbow": _RAINBOW, "pqn": _PQN}
# Presets whose budget follows the map (``map_budget``).
MAP_BUDGET_PRESETS = ("default", "rainbow", "pqn")


def preset(algorithm: str = "double_dueling", name: str = "default", **overrides: Any) -> Config:
    """The ``name`` preset (``"paper"``, ``"default"``, ``"rainbow"`` or ``"pqn"``) for ``algorithm``, with overrides.

    ``"rainbow"`` is ``"default"`` with every component of issue 37's ablation on (three-step
    returns, prioritized replay, C51, noisy layers); with ``algorithm="double_dueling"`` (the
    default) it is Rainbow, with another algorithm Rainbow less the Double target or the Dueling
    head. ``"pqn"`` is PQN on the default preset's budget (``algorithm`` ``"dqn"`` or ``"dueling"``:
    PQN has no target network for the Double target). ``"default"``, ``"rainbow"`` and ``"pqn"``
    take their budget from the map (``map_budget``: total steps, epsilon schedule,
    discount, time limit, row length); fields given in ``overrides`` still win, and with a
    ``total_steps`` of the user's only the discount and the time limit come from the map.
    ``algorithm="tabular"`` gives the tabular Q-learning baseline (its own settings; under
    ``"paper"`` it uses the paper's discount and epsilon).
    """
    if name not in PRESETS:
        raise ValueError(f"preset: {name!r} is unknown; rule: one of {', '.join(PRESETS)}")
    algorithm = ALIASES.get(algorithm, algorithm)
    base: dict[str, Any]
    if algorithm == "tabular":
        base = dict(_TABULAR)
        if name == "paper":
            base.update(eps_start=0.1, eps_end=0.1, eps_decay_steps=1, total_steps=20_001, log_every=200)
    else:
        base = dict(PRESETS[name])
    if isinstance(overrides.get("map"), str) and random_map_shape(overrides["map"]) is not None:
        base["exploring_starts"] = False  # random maps start anywhere already
        base["keep_best"] = False  # a sample of validation maps ranks rows only roughly (see _DEFAULT)
    if name in MAP_BUDGET_PRESETS:
        prefill = prefill_steps(base.get("pqn", False), overrides.get("learning_starts", base["learning_starts"]))
        budget = map_budget(overrides.get("map", Config.map), prefill)
        if "total_steps" in overrides:  # the user's budget: only the map's discount and time limit follow the map
            budget = {k: v for k, v in budget.items() if k in ("discount", "max_steps")}
        base.update(budget)
    unknown = sorted(set(overrides) - set(field_names()))
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown config key; rule: one of {', '.join(field_names())}")
    base.update(overrides)
    return Config(algorithm=algorithm, **base)


# --------------------------------------------------------------------------- the default preset's budget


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
