"""A functional circular replay buffer that lives in the training carry."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from jaxplan.env import prng

PRIORITY_EPS = 1e-6  # added to |td| so that no transition's priority is 0 (Schaul et al., 2016)


class Transition(NamedTuple):
    """One step ``(s, a, r, s', terminated)``; batched transitions add a leading axis."""

    obs: chex.Array  # (*obs_shape,) float32
    action: chex.Array  # () int32
    reward: chex.Array  # () float32
    next_obs: chex.Array  # (*obs_shape,) float32, the pre-reset observation at episode ends
    terminated: chex.Array  # () bool; truncation is not termination (the target bootstraps)
    # () bool, the episode's last step (terminated or truncated); kept only by buffers for
    # n-step returns (``replay_init(..., episode_ends=True)``), else None (no leaf)
    done: chex.Array | None = None


class NStepBatch(NamedTuple):
    """Transitions of up to ``n`` steps each, from ``n_step_gather``; leading axis (B,)."""

    obs: chex.Array  # (B, *obs_shape) float32, s_t
    action: chex.Array  # (B,) int32, a_t
    reward: chex.Array  # (B,) float32, sum_{k<m} discount**k r_{t+k}
    next_obs: chex.Array  # (B, *obs_shape) float32, s_{t+m}, the observation the target bootstraps from
    discount: chex.Array  # (B,) float32, discount**m, 0 if step t+m-1 terminated
    steps: chex.Array  # (B,) int32, m in [1, n]: fewer at an episode's end or the buffer's newest step


@struct.dataclass
class Replay:
    """Circular storage of ``capacity`` transitions; slot ``ptr`` is written next."""

    data: Transition  # each field (capacity, ...)
    ptr: chex.Array  # () int32, next slot to write
    size: chex.Array  # () int32, number of filled slots (<= capacity)
    # Prioritized replay only (else None, no leaf): each slot's priority raised to alpha,
    # (|td| + PRIORITY_EPS) ** alpha, 0 while unwritten, and the largest so far (a new
    # transition gets it; 1 at first).
    priority: chex.Array | None = None  # (capacity,) float32
    max_priority: chex.Array | None = None  # () float32

    @property
    def capacity(self) -> int:
        """Number of slots (static)."""
        return self.data.action.shape[0]

    if TYPE_CHECKING:  # flax's struct.dataclass adds it

        def replace(self, **changes: Any) -> Replay: ...


def replay_init(
    capacity: int, obs_shape: tuple[int, ...], episode_ends: bool = False, prioritized: bool = False
) -> Replay:
    """An empty buffer; with ``episode_ends`` it keeps each step's ``done`` too (n-step returns),
    with ``prioritized`` each slot's priority (``prioritized_slots``)."""
    data = Transition(
        obs=jnp.zeros((capacity, *obs_shape), jnp.float32),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, *obs_shape), jnp.float32),
        terminated=jnp.zeros((capacity,), bool),
        done=jnp.zeros((capacity,), bool) if episode_ends else None,
    )
    return Replay(
        data=data,
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        priority=jnp.zeros((capacity,), jnp.float32) if prioritized else None,
        max_priority=jnp.ones((), jnp.float32) if prioritized else None,
    )


def replay_add(buffer: Replay, transition: Transition) -> Replay:
    """Write one transition at ``ptr``, overwriting the oldest once full (at the largest
    priority so far, with prioritized replay)."""
    ptr = buffer.ptr
    data = jax.tree.map(lambda store, x: store.at[ptr].set(jnp.asarray(x, store.dtype)), buffer.data, transition)
    return Replay(
        data=data,
        ptr=(ptr + 1) % buffer.capacity,
        size=jnp.minimum(buffer.size + 1, buffer.capacity),
        priority=None if buffer.priority is None else buffer.priority.at[ptr].set(buffer.max_priority),
        max_priority=buffer.max_priority,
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


def n_step_gather(buffer: Replay, slots: chex.Array, n: int, discount: chex.Array) -> NStepBatch:
    """The ``n``-step transitions that start at ``slots`` (B,) of a buffer with episode ends.

    From slot ``t`` the steps ``t, t+1, ..., t+m-1`` are summed, ``m <= n`` the most that stay in
    one episode (a step after one whose ``done`` is set is not taken) and in the buffer (none past
    the newest written step, ``ptr - 1``): the return ``sum_k discount**k r_{t+k}``, bootstrapped
    from ``next_obs`` of step ``t+m-1`` with ``discount**m``, or not at all (0) if that step
    terminated. A truncated episode bootstraps from its last observation, as a one-step target
    does. With ``n = 1`` this is the one-step transition with ``discount * (1 - terminated)``.
    """
    data, cap = buffer.data, buffer.capacity
    if data.done is None:
        raise ValueError("n_step_gather: the buffer keeps no episode ends; fix: replay_init(..., episode_ends=True)")
    offsets = jnp.arange(n, dtype=jnp.int32)  # (n,)
    idx = (slots[:, None] + offsets) % cap  # (B, n)
    age = (buffer.ptr - 1 - slots) % cap  # (B,) steps written after each start
    written = offsets <= age[:, None]  # (B, n)
    done = data.done[idx].astype(jnp.int32)  # (B, n)
    after_end = (jnp.cumsum(done, axis=1) - done) > 0  # an earlier step of the window ended the episode
    taken = written & ~after_end  # (B, n), a prefix of each row (offset 0 always)
    steps = taken.sum(axis=1).astype(jnp.int32)  # (B,) m
    last = jnp.take_along_axis(idx, (steps - 1)[:, None], axis=1)[:, 0]  # (B,)
    powers = discount ** offsets.astype(jnp.float32)  # (n,)
    reward = jnp.sum(jnp.where(taken, data.reward[idx] * powers, 0.0), axis=1)
    bootstrap = discount ** steps.astype(jnp.float32) * (1.0 - data.terminated[last].astype(jnp.float32))
    return NStepBatch(
        obs=data.obs[slots],
        action=data.action[slots],
        reward=reward,
        next_obs=data.next_obs[last],
        discount=bootstrap,
        steps=steps,
    )


# --------------------------------------------------------------------------- prioritized replay


def _priorities(buffer: Replay) -> chex.Array:
    if buffer.priority is None:
        raise ValueError("prioritized replay: the buffer keeps no priorities; fix: replay_init(..., prioritized=True)")
    return buffer.priority


def _filled_priorities(buffer: Replay) -> chex.Array:
    """The priorities of the filled slots, 0 elsewhere: (capacity,) float32."""
    return jnp.where(jnp.arange(buffer.capacity) < buffer.size, _priorities(buffer), 0.0)


def prioritized_slots(buffer: Replay, u: chex.Array) -> chex.Array:
    """Proportional prioritized sampling (Schaul et al., 2016): slot ``i`` of the filled ones with
    probability ``priority[i] / sum(priority)`` (priorities already raised to alpha), one per
    uniform of ``u`` (B,) in [0, 1), by the inverse of the priorities' running sum: int32 (B,)."""
    cdf = jnp.cumsum(_filled_priorities(buffer))  # (capacity,)
    slots = jnp.searchsorted(cdf, u * cdf[-1], side="right")
    return jnp.minimum(slots, jnp.maximum(buffer.size - 1, 0)).astype(jnp.int32)


def importance_weights(buffer: Replay, slots: chex.Array, beta: chex.Array) -> chex.Array:
    """The importance-sampling weights of prioritized ``slots`` (B,): ``(N P(i)) ** -beta`` for the
    ``N`` filled slots and ``P(i)`` the sampling probability, divided by the batch's largest (so
    that they only scale updates down): float32 (B,) in (0, 1]."""
    prob = _priorities(buffer)[slots] / jnp.sum(_filled_priorities(buffer))
    w = (buffer.size.astype(jnp.float32) * prob) ** -beta
    return w / jnp.max(w)


def update_priorities(buffer: Replay, slots: chex.Array, td: chex.Array, alpha: float) -> Replay:
    """Set the priorities of ``slots`` (B,) from their TD errors ``td`` (B,):
    ``(|td| + PRIORITY_EPS) ** alpha``, and raise the largest so far."""
    new = (jnp.abs(td) + PRIORITY_EPS) ** alpha
    priority = _priorities(buffer).at[slots].set(new)
    return buffer.replace(priority=priority, max_priority=jnp.maximum(jnp.asarray(buffer.max_priority), jnp.max(new)))
