"""Pytrees of the grid world: the per-episode state and the (vmappable) parameters."""

import chex
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EnvState:
    """What changes within an episode."""

    pos: chex.Array  # (2,) int32, the agent's (row, col)
    time: chex.Array  # () int32, steps taken in this episode


@struct.dataclass
class EnvParams:
    """Everything about one environment that may vary across a vmap.

    The layout lives here, not on the env object, so a batch of different maps of the
    same shape is simply a batch of ``EnvParams``.
    """

    cells: chex.Array  # (H, W) int8, cell codes from ``constants`` (EMPTY/WALL/HAZARD/GOAL)
    start: chex.Array  # (2,) int32, (row, col) where every episode starts
    goal: chex.Array  # (2,) int32, (row, col) of the goal cell
    max_steps: chex.Array  # () int32, time limit in steps; reaching it truncates
    reward_goal: chex.Array  # () float32, reward for stepping onto the goal
    reward_hazard: chex.Array  # () float32, reward for stepping onto a hazard
    reward_step: chex.Array  # () float32, added to every step (a step cost when < 0)
    reward_bump: chex.Array  # () float32, added when a move hits a wall or the border

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the map (static)."""
        return self.cells.shape[-2:]


def make_env_params(
    cells,
    start,
    goal,
    max_steps: int = 100,
    reward_goal: float = 1.0,
    reward_hazard: float = -1.0,
    reward_step: float = 0.0,
    reward_bump: float = 0.0,
) -> EnvParams:
    """Build ``EnvParams`` from array-likes, with the dtypes the env expects (no validation)."""
    return EnvParams(
        cells=jnp.asarray(cells, dtype=jnp.int8),
        start=jnp.asarray(start, dtype=jnp.int32),
        goal=jnp.asarray(goal, dtype=jnp.int32),
        max_steps=jnp.asarray(max_steps, dtype=jnp.int32),
        reward_goal=jnp.asarray(reward_goal, dtype=jnp.float32),
        reward_hazard=jnp.asarray(reward_hazard, dtype=jnp.float32),
        reward_step=jnp.asarray(reward_step, dtype=jnp.float32),
        reward_bump=jnp.asarray(reward_bump, dtype=jnp.float32),
    )
