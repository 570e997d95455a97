"""The epsilon-greedy actor and its schedule."""

import chex
import jax.numpy as jnp

from jaxplan.env import prng


def linear_epsilon(step: chex.Array, start: chex.Array, end: chex.Array, decay_steps: chex.Array) -> chex.Array:
    """Epsilon at env ``step``: ``start`` falling linearly to ``end`` over ``decay_steps``, then flat.

    Written out (rather than ``optax.linear_schedule``) so that ``decay_steps`` can be traced.
    """
    frac = jnp.clip(step / jnp.maximum(decay_steps, 1), 0.0, 1.0)
    return start + (end - start) * frac


def greedy_action(key: chex.PRNGKey, q: chex.Array) -> chex.Array:
    """argmax of ``q`` (4,), ties broken uniformly at random (a zero Q table is not 'always up')."""
    noise = prng.uniform(key, q.shape)
    return jnp.argmax(jnp.where(q >= jnp.max(q), noise, -1.0)).astype(jnp.int32)


def epsilon_greedy(key: chex.PRNGKey, q: chex.Array, epsilon: chex.Array) -> chex.Array:
    """A uniform random action with probability ``epsilon``, else a greedy one (random ties): () int32.

    One draw of ``2 + num_actions`` uniforms serves the coin, the random action and the
    tie-break noise (one PRNG call per step instead of four); see ``epsilon_greedy_uniform``.
    """
    return epsilon_greedy_uniform(prng.uniform(key, (2 + q.shape[-1],)), q, epsilon)


def epsilon_greedy_uniform(u: chex.Array, q: chex.Array, epsilon: chex.Array) -> chex.Array:
    """``epsilon_greedy`` from pre-drawn uniforms ``u`` of shape (2 + num_actions,) in [0, 1):
    ``u[0]`` the explore coin, ``u[1]`` the random action, ``u[2:]`` the tie-break noise.

    Lets a trainer draw the noise of many steps in one PRNG call (on CPU each call is a loop
    of its own in the compiled program).
    """
    n = q.shape[-1]
    chex.assert_shape(u, (2 + n,))
    explore = u[0] < epsilon
    random_action = jnp.minimum((u[1] * n).astype(jnp.int32), n - 1)
    greedy = jnp.argmax(jnp.where(q >= jnp.max(q), u[2:], -1.0)).astype(jnp.int32)
    return jnp.where(explore, random_action, greedy)
