"""The rules of the grid world as pure functions of one position: the single source of truth.

The env's ``step`` and the planning oracles (value iteration, rollouts) both call these, so
they share one transition, reward and termination semantics.
"""

from typing import NamedTuple

import chex
import jax.numpy as jnp

from jaxplan.env import constants as C
from jaxplan.env.types import EnvParams


class Outcome(NamedTuple):
    """The result of one move from one position."""

    pos: chex.Array  # (2,) int32, position after the move
    reward: chex.Array  # () float32
    terminated: chex.Array  # () bool, the goal or a hazard was entered
    reached_goal: chex.Array  # () bool
    hit_hazard: chex.Array  # () bool
    bumped: chex.Array  # () bool, the move hit a wall or the border and the agent stayed


def move(cells: chex.Array, pos: chex.Array, action: chex.Array) -> tuple[chex.Array, chex.Array]:
    """Apply ``action`` at ``pos`` on ``cells`` (H, W): returns (new_pos (2,), bumped ())."""
    h, w = cells.shape
    target = pos + jnp.asarray(C.MOVES)[action]  # C.MOVES: (4, 2), order up, down, left, right
    inside = (target[0] >= 0) & (target[0] < h) & (target[1] >= 0) & (target[1] < w)
    # Clip before indexing: out-of-bounds reads clamp silently in JAX.
    safe = jnp.clip(target, 0, jnp.array([h - 1, w - 1], dtype=target.dtype))
    blocked = (~inside) | (cells[safe[0], safe[1]] == C.WALL)
    return jnp.where(blocked, pos, safe), blocked


def outcome(params: EnvParams, pos: chex.Array, action: chex.Array) -> Outcome:
    """Move, then score the cell entered: the full one-step rule."""
    new_pos, bumped = move(params.cells, pos, action)
    cell = params.cells[new_pos[0], new_pos[1]]
    reached_goal = cell == C.GOAL
    hit_hazard = cell == C.HAZARD
    reward = (
        params.reward_step
        + jnp.where(bumped, params.reward_bump, 0.0)
        + jnp.where(reached_goal, params.reward_goal, 0.0)
        + jnp.where(hit_hazard, params.reward_hazard, 0.0)
    )
    return Outcome(
        pos=new_pos,
        reward=reward.astype(jnp.float32),
        terminated=reached_goal | hit_hazard,
        reached_goal=reached_goal,
        hit_hazard=hit_hazard,
        bumped=bumped,
    )
