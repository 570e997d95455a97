"""Random numbers from raw PRNG bits: the same uniforms as jax.random, unbiased indices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.noise import permutation, uniform_index, unit_uniform

CHI2_P001 = {4: 16.27, 10: 27.88, 24: 49.73}  # chi-square 0.999 quantiles, dof = n - 1


@pytest.mark.parametrize("shape", [(7,), (3, 5), (2, 4, 6)])
def test_unit_uniform_equals_jax_random_uniform_bitwise(shape):
    for seed in range(3):
        key = jax.random.key(seed)
        np.testing.assert_array_equal(unit_uniform(jax.random.bits(key, shape)), jax.random.uniform(key, shape))


def test_unit_uniform_covers_zero_up_to_but_excluding_one():
    bits = jnp.array([0, 2**9 - 1, 2**9, 2**32 - 1], jnp.uint32)
    u = np.asarray(unit_uniform(bits))
    assert u[0] == 0.0 and u[1] == 0.0  # the low 9 bits are dropped
    assert u[2] == 2.0**-23
    assert u[3] == 1.0 - 2.0**-23 and u.dtype == np.float32


@pytest.mark.parametrize("n", [4, 10])
def test_uniform_index_is_in_range_and_uniform(n):
    idx = np.asarray(uniform_index(jax.random.bits(jax.random.key(n), (40_000,)), n))
    assert idx.dtype == np.int32 and idx.min() == 0 and idx.max() == n - 1
    counts = np.bincount(idx, minlength=n)
    expected = len(idx) / n
    assert ((counts - expected) ** 2 / expected).sum() < CHI2_P001[n]


def test_uniform_index_broadcasts_a_bound_per_row():
    bits = jax.random.bits(jax.random.key(1), (5, 2_000))
    bounds = jnp.array([1, 2, 3, 7, 500])[:, None]
    idx = np.asarray(uniform_index(bits, bounds))
    for row, n in zip(idx, [1, 2, 3, 7, 500], strict=True):
        assert row.min() == 0 and row.max() == n - 1


def test_uniform_index_is_modulo_of_the_bits():
    bits = jnp.array([0, 1, 6, 7, 2**32 - 1], jnp.uint32)
    np.testing.assert_array_equal(uniform_index(bits, 7), [0, 1, 6, 0, (2**32 - 1) % 7])


def test_permutation_by_hand():
    """Fisher-Yates from the last position: for n = 3, position 2 swaps with bits[2] % 3, then
    position 1 with bits[1] % 2; bits[0] is not used."""
    bits = jnp.array([[9, 1, 2], [9, 0, 0], [0, 3, 4], [0, 0, 3]], jnp.uint32)
    # [9,1,2]: 2 % 3 = 2 and 1 % 2 = 1, no swaps; [9,0,0]: 2<->0 gives [2,1,0], then 1<->0 [1,2,0];
    # [0,3,4]: 4 % 3 = 1, 2<->1 gives [0,2,1], then 3 % 2 = 1, no swap; [0,0,3]: 3 % 3 = 0, as [9,0,0]
    want = [[0, 1, 2], [1, 2, 0], [0, 2, 1], [1, 2, 0]]
    got = permutation(bits)
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(got, want)


def test_permutations_are_permutations_of_any_leading_shape_and_uniform():
    bits = jax.random.bits(jax.random.key(0), (3, 5, 200))
    perms = np.asarray(permutation(bits))
    assert perms.shape == (3, 5, 200)
    np.testing.assert_array_equal(np.sort(perms, axis=-1), np.broadcast_to(np.arange(200), perms.shape))
    # every one of the 24 permutations of 4 about equally often (chi-square, p = 0.001)
    four = np.asarray(permutation(jax.random.bits(jax.random.key(1), (24_000, 4))))
    codes = four @ np.array([64, 16, 4, 1])
    counts = np.unique(codes, return_counts=True)[1]
    assert len(counts) == 24
    assert ((counts - 1000) ** 2 / 1000).sum() < CHI2_P001[24]
