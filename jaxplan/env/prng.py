"""``jax.random`` draws whose compile time does not grow with the number of ``vmap``s around them.

Under ``vmap`` a draw's threefry runs over the whole batched shape, and XLA:CPU's compile time
grows steeply with that shape's rank (seconds per draw site at rank 3-4; the figures are in
``docs/results/2026-12-22-quick-to-trust.md``). ``per_key`` turns a function of one key into one
whose ``vmap``s, however deeply nested, run as a single ``vmap`` over the flattened batch; the
values are the same bit for bit (threefry is elementwise in its keys and counters). ``split``,
``uniform`` and ``randint`` are ``jax.random``'s, drawn that way.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import custom_batching


def per_key(fn: Callable) -> Callable:
    """``fn(key, *args) -> pytree of arrays``, with the same signature and values, whose ``vmap``
    (nested any number of times, over ``key`` or ``args`` or both) runs as one ``vmap`` of ``fn``
    over the flattened batch instead of one per level. ``args`` are arrays (bounds, not shapes:
    close over static arguments)."""

    @custom_batching.custom_vmap
    def many(keys, *args):  # keys (K,), each arg (K, ...): fn per row
        return jax.vmap(fn)(keys, *args)

    @many.def_vmap
    def flattened(axis_size, in_batched, keys, *args):
        def flat(x, batched):  # (axis_size, K, ...) or (K, ...) -> (axis_size * K, ...)
            x = x if batched else jnp.broadcast_to(x, (axis_size, *x.shape))
            return x.reshape((axis_size * x.shape[1], *x.shape[2:]))

        out = many(*(flat(x, b) for x, b in zip((keys, *args), in_batched, strict=True)))
        out = jax.tree.map(lambda y: y.reshape((axis_size, -1, *y.shape[1:])), out)
        return out, jax.tree.map(lambda _: True, out)

    def one(key, *args):
        rows = many(key[None], *(jnp.asarray(a)[None] for a in args))
        return jax.tree.map(lambda y: y[0], rows)

    return one


def split(key: jax.Array, num: int = 2) -> jax.Array:
    """``jax.random.split(key, num)``: (num,) keys."""
    return per_key(lambda k: jax.random.split(k, num))(key)


def uniform(key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
    """``jax.random.uniform(key, shape)``: float32 in [0, 1)."""
    return per_key(lambda k: jax.random.uniform(k, shape))(key)


def randint(key: jax.Array, shape: tuple[int, ...], minval, maxval, dtype=jnp.int32) -> jax.Array:
    """``jax.random.randint(key, shape, minval, maxval, dtype)`` (the bounds may be traced)."""
    return per_key(lambda k, lo, hi: jax.random.randint(k, shape, lo, hi, dtype))(key, minval, maxval)
