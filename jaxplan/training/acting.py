"""What the training loops share about acting: the uniforms each env step draws, the running
estimates' decay, and the free cell an exploring start lands on."""

from __future__ import annotations

import chex
import jax.numpy as jnp

from jaxplan.agents.networks import NUM_ACTIONS
from jaxplan.config import Config
from jaxplan.env.constants import EMPTY
from jaxplan.env.types import EnvParams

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
