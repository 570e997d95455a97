"""Random numbers from raw PRNG bits, so one PRNG call can serve many uses.

On XLA:CPU every ``jax.random`` call compiles to a loop of its own (the threefry rounds are
rolled), which costs run time per call and compile time per call site; the trainer draws the
bits of a whole metrics row in one flat call and converts them with these.
"""

import chex
import jax
import jax.numpy as jnp

_FLOAT32_MANTISSA_BITS = 23
_ONE_BITS = 0x3F800000  # the bit pattern of float32 1.0


def unit_uniform(bits: chex.Array) -> chex.Array:
    """uint32 bits -> float32 uniforms in [0, 1) of the same shape; exactly
    ``jax.random.uniform(key, shape)`` when ``bits = jax.random.bits(key, shape)``."""
    chex.assert_type(bits, jnp.uint32)
    mantissa = jax.lax.shift_right_logical(bits, jnp.uint32(32 - _FLOAT32_MANTISSA_BITS))
    return jax.lax.bitcast_convert_type(mantissa | jnp.uint32(_ONE_BITS), jnp.float32) - 1.0


def uniform_index(bits: chex.Array, n: chex.Array) -> chex.Array:
    """uint32 bits -> int32 indices in ``[0, n)`` (``n`` >= 1, broadcast against ``bits``).

    ``bits % n``: index ``i`` has probability ``(floor(2**32 / n) + [i < 2**32 % n]) / 2**32``,
    within ``n / 2**32`` of ``1 / n`` (relative), e.g. 2.3e-6 for a buffer of 10,000.
    """
    chex.assert_type(bits, jnp.uint32)
    return (bits % jnp.asarray(n).astype(jnp.uint32)).astype(jnp.int32)


def permutation(bits: chex.Array) -> chex.Array:
    """uint32 bits (..., n) -> int32 permutations (..., n) of ``range(n)``, one per leading index.

    Fisher-Yates from the last position down: position ``i`` (n-1 .. 1) swaps with
    ``uniform_index(bits[..., i], i + 1)`` (``bits[..., 0]`` is not used), so every permutation
    is equally likely up to ``uniform_index``'s bias. A scan of n-1 swaps, where an argsort of the
    bits (also a uniform permutation) is a comparison sort that XLA:CPU runs slowly under ``vmap``
    (docs/results/2026-12-24-pqn.md). Each swap writes its two positions by ``where`` over the
    row, which XLA:CPU fuses into one pass, where a scatter at per-row positions is a loop that
    copies the whole array (docs/results/2026-12-22-components.md).
    """
    chex.assert_type(bits, jnp.uint32)
    n = bits.shape[-1]
    flat = bits.reshape(-1, n)
    cols = jnp.arange(n, dtype=jnp.int32)

    def swap(perm: chex.Array, i: chex.Array) -> tuple[chex.Array, None]:
        j = uniform_index(flat[:, i], i + 1)[:, None]  # (rows, 1)
        here, there = perm[:, i, None], jnp.take_along_axis(perm, j, axis=1)
        return jnp.where(cols == i, there, jnp.where(cols == j, here, perm)), None

    start = jnp.broadcast_to(cols, flat.shape)
    perm, _ = jax.lax.scan(swap, start, jnp.arange(n - 1, 0, -1))
    return perm.reshape(bits.shape)
