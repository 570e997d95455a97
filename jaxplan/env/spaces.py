"""Minimal gymnax-style spaces (``Discrete`` with ``.n``, ``Box`` with ``.shape``/``.dtype``)."""

import chex
import jax
import jax.numpy as jnp


class Discrete:
    """Integers ``0 .. n-1``."""

    def __init__(self, n: int):
        self.n = int(n)
        self.shape = ()
        self.dtype = jnp.int32

    def sample(self, key: chex.PRNGKey) -> chex.Array:
        """A uniform random element."""
        return jax.random.randint(key, (), 0, self.n, dtype=self.dtype)

    def contains(self, x) -> chex.Array:
        """Whether ``x`` is in the space."""
        return (x >= 0) & (x < self.n)


class Box:
    """Arrays of ``shape`` with values in ``[low, high]``."""

    def __init__(self, low: float, high: float, shape: tuple[int, ...], dtype=jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, tuple(shape), dtype

    def sample(self, key: chex.PRNGKey) -> chex.Array:
        """A uniform random element."""
        return jax.random.uniform(key, self.shape, self.dtype, self.low, self.high)

    def contains(self, x) -> chex.Array:
        """Whether ``x`` is in the space."""
        return (jnp.shape(x) == self.shape) & jnp.all((x >= self.low) & (x <= self.high))
