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
