"""The epsilon-greedy actor and its schedule."""

import chex
import jax
import jax.numpy as jnp


def linear_epsilon(step: chex.Array, start: chex.Array, end: chex.Array, decay_steps: chex.Array) -> chex.Array:
    """Epsilon at env ``step``: ``start`` falling linearly to ``end`` over ``decay_steps``, then flat.

    Written out (rather than ``optax.linear_schedule``) so that ``decay_steps`` can be traced.
    """
    frac = jnp.clip(step / jnp.maximum(decay_steps, 1), 0.0, 1.0)
    return start + (end - start) * frac


def greedy_action(key: chex.PRNGKey, q: chex.Array) -> chex.Array:
    """argmax of ``q`` (4,), ties broken uniformly at random (a zero Q table is not 'always up')."""
    noise = jax.random.uniform(key, q.shape)
    return jnp.argmax(jnp.where(q >= jnp.max(q), noise, -1.0)).astype(jnp.int32)


def epsilon_greedy(key: chex.PRNGKey, q: chex.Array, epsilon: chex.Array) -> chex.Array:
    """A uniform random action with probability ``epsilon``, else a greedy one: () int32."""
    key_explore, key_random, key_tie = jax.random.split(key, 3)
    random_action = jax.random.randint(key_random, (), 0, q.shape[-1], dtype=jnp.int32)
    explore = jax.random.uniform(key_explore) < epsilon
    return jnp.where(explore, random_action, greedy_action(key_tie, q))
