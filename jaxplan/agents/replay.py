"""A functional circular replay buffer that lives in the training carry."""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from jaxplan.env import prng


class Transition(NamedTuple):
    """One step ``(s, a, r, s', terminated)``; batched transitions add a leading axis."""

    obs: chex.Array  # (*obs_shape,) float32
    action: chex.Array  # () int32
    reward: chex.Array  # () float32
    next_obs: chex.Array  # (*obs_shape,) float32, the pre-reset observation at episode ends
    terminated: chex.Array  # () bool; truncation is not termination (the target bootstraps)


@struct.dataclass
class Replay:
    """Circular storage of ``capacity`` transitions; slot ``ptr`` is written next."""

    data: Transition  # each field (capacity, ...)
    ptr: chex.Array  # () int32, next slot to write
    size: chex.Array  # () int32, number of filled slots (<= capacity)

    @property
    def capacity(self) -> int:
        """Number of slots (static)."""
        return self.data.action.shape[0]


def replay_init(capacity: int, obs_shape: tuple[int, ...]) -> Replay:
    """An empty buffer."""
    data = Transition(
        obs=jnp.zeros((capacity, *obs_shape), jnp.float32),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, *obs_shape), jnp.float32),
        terminated=jnp.zeros((capacity,), bool),
    )
    return Replay(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def replay_add(buffer: Replay, transition: Transition) -> Replay:
    """Write one transition at ``ptr``, overwriting the oldest once full."""
    ptr = buffer.ptr
    data = jax.tree.map(lambda store, x: store.at[ptr].set(jnp.asarray(x, store.dtype)), buffer.data, transition)
    return Replay(
        data=data,
        ptr=(ptr + 1) % buffer.capacity,
        size=jnp.minimum(buffer.size + 1, buffer.capacity),
    )


def replay_sample(buffer: Replay, key: chex.PRNGKey, batch_size: int) -> Transition:
    """``batch_size`` transitions drawn uniformly, with replacement, from the filled slots only."""
    return replay_gather(buffer, sample_slots(key, buffer.size, (batch_size,)))


def sample_slots(key: chex.PRNGKey, size: chex.Array, shape: tuple[int, ...]) -> chex.Array:
    """Uniform slot indices in ``[0, size)`` (``size`` broadcasts against ``shape``; 0 counts as 1):
    int32 of ``shape``."""
    return prng.randint(key, shape, 0, jnp.maximum(size, 1))


def replay_gather(buffer: Replay, slots: chex.Array) -> Transition:
    """The transitions at ``slots`` (B,): each field (B, ...)."""
    return jax.tree.map(lambda store: store[slots], buffer.data)
