"""What the training loops share about acting: the uniforms each env step draws, the running
estimates' decay, the free cell an exploring start lands on, and an env step's episode
bookkeeping. ``exploring_start`` and ``record_step`` are of one env; PQN vmaps them over its envs."""

from __future__ import annotations

import dataclasses

import chex
import jax.numpy as jnp

from jaxplan.agents.networks import NUM_ACTIONS
from jaxplan.config import Config
from jaxplan.env import observe
from jaxplan.env.constants import EMPTY
from jaxplan.env.types import EnvParams, EnvState
from jaxplan.training.state import StepInfo

Q_RUNNING_DECAY = 0.99  # the tutorial's running Q estimate: q = 0.99 q + 0.01 max_a Q(s_t, a)
NOISE_PER_STEP = 2 + NUM_ACTIONS  # uniforms per env step: explore?, random action, tie-breaks


def noise_per_step(config: Config) -> int:
    """Uniforms per env step: ``NOISE_PER_STEP``, plus one for the next episode's start cell
    with ``exploring_starts``."""
    return NOISE_PER_STEP + int(config.exploring_starts)


def free_cell(env_params: EnvParams, u: chex.Array) -> chex.Array:
    """The ``floor(u * n)``-th of the map's ``n`` empty cells in row-major order: (2,) int32."""
    free = (env_params.cells == EMPTY).ravel()
    k = jnp.minimum(jnp.floor(u * free.sum()).astype(jnp.int32), free.sum() - 1)
    index = jnp.argmax(jnp.cumsum(free) > k)
    w = env_params.cells.shape[1]
    return jnp.stack([index // w, index % w]).astype(jnp.int32)


def exploring_start(
    config: Config, env_params: EnvParams, done: chex.Array, u: chex.Array, env_state: EnvState, obs: chex.Array
) -> tuple[EnvState, chex.Array]:
    """Where ``done``, the next episode starts at ``free_cell(env_params, u)`` instead of the
    map's start: the env state and its observation after the reset."""
    pos = jnp.where(done, free_cell(env_params, u), env_state.pos)
    return dataclasses.replace(env_state, pos=pos), jnp.where(done, observe(config.obs_mode, pos, env_params), obs)


def record_step(
    ep_return: chex.Array,
    ep_length: chex.Array,
    reward: chex.Array,
    done: chex.Array,
    q_max: chex.Array,
    v_star: chex.Array,
    info: dict,
) -> tuple[StepInfo, chex.Array, chex.Array]:
    """What an env step reports (``StepInfo``; an episode's return and length where it ended,
    0 elsewhere) and the running episode's return and length after it (0 after an end)."""
    ep_return = ep_return + reward
    ep_length = ep_length + 1
    step = StepInfo(
        q_max=q_max,
        v_star=v_star,
        done=done,
        ep_return=jnp.where(done, ep_return, 0.0),
        ep_length=jnp.where(done, ep_length, 0),
        success=info["reached_goal"],
        hazard=info["hit_hazard"],
    )
    return step, jnp.where(done, 0.0, ep_return), jnp.where(done, 0, ep_length)
