"""Scan carries batched from the start under ``vmap``: a trace-time speed-up, values unchanged.

JAX's scan batching rule finds which carry leaves vary along the vmapped axis by a fixpoint: it
batches the scan's body, and whenever a leaf that entered unbatched (a zero-initialised return, a
replay buffer, Adam's moments, a constant bias) comes out batched, it batches the whole body once
more; a scan inside a scan's body repeats that for every pass of the outer one. ``batched_like``
broadcasts such leaves on entry, which is what the rule ends up doing, so every scan is batched in
one pass and the program is the same. Give it only those leaves: one that stays shared through the
scan (a step counter, a buffer's write slot) would become per lane and change the program.
Measured on the ``paper`` preset at 256 seeds (2-core EPYC, 2026-12-18): the trainer's trace
2.2 -> 1.7 s, its optimized HLO the same instruction for instruction.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


@jax.custom_batching.custom_vmap
def _batched_like(x: chex.Array, like) -> chex.Array:
    del like
    return x


@_batched_like.def_vmap
def _batched_like_vmap(axis_size: int, in_batched: list, x: chex.Array, like):
    x = jnp.asarray(x)  # a constant leaf can arrive as a Python scalar
    if not in_batched[0]:
        x = jnp.broadcast_to(x, (axis_size, *x.shape))
    # Again for the vmaps outside this one: the rule sees one vmapped axis at a time.
    return _batched_like(x, like), True


def batched_like(tree, like):
    """``tree`` itself, but under ``vmap`` every leaf carries the vmapped axis wherever some leaf
    of the pytree ``like`` carries it (an unbatched leaf is broadcast: one copy per vmapped lane).
    Outside ``vmap``, or where ``like`` does not vary along it, the identity.

    Give it a scan's initial carry and a value that varies per lane (a key's data, a Q table).
    """
    # custom_vmap calls its rule only when some argument is batched: ``like`` is what makes it run
    # for a leaf that is not.
    return jax.tree.map(lambda x: _batched_like(x, like), tree)
