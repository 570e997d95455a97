"""jaxplan.env.prng: jax.random's draws, bit for bit, under nested vmaps (and jit, scan, grad),
with the vmaps run as one over the flattened batch. (jax.random's own draws under three vmaps, the
reference here, compile for seconds each: the deepest case is only lowered.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.env import prng


def _keys(*shape):
    return jax.random.split(jax.random.key(7), int(np.prod(shape))).reshape(shape)


def _same(a, b):
    a, b = jax.tree.map(lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x, (a, b))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


DRAWS = {
    "uniform": (lambda k: prng.uniform(k, (5,)), lambda k: jax.random.uniform(k, (5,))),
    "uniform-scalar": (lambda k: prng.uniform(k), lambda k: jax.random.uniform(k)),
    "uniform-2d": (lambda k: prng.uniform(k, (2, 3)), lambda k: jax.random.uniform(k, (2, 3))),
    "randint": (lambda k: prng.randint(k, (3,), 0, 7), lambda k: jax.random.randint(k, (3,), 0, 7)),
    "split": (lambda k: prng.split(k, 3), lambda k: jax.random.split(k, 3)),
}


@pytest.mark.parametrize("name", list(DRAWS))
@pytest.mark.parametrize("shape", [(), (4,), (2, 3)])  # deeper levels flatten the same way (the rule recurses)
def test_draws_equal_jax_random_at_any_depth_of_vmap(name, shape):
    ours, theirs = DRAWS[name]
    keys = _keys(*shape) if shape else jax.random.key(3)
    for _ in shape:
        ours, theirs = jax.vmap(ours), jax.vmap(theirs)
    _same(ours(keys), theirs(keys))
    _same(jax.jit(ours)(keys), theirs(keys))


def test_bounds_may_be_traced_and_batched_apart_from_the_keys():
    """Batched keys with batched bounds, one key with batched bounds, a vmap over another axis."""
    keys, hi = _keys(2, 3), jnp.arange(6).reshape(2, 3) + 2
    ours = jax.vmap(jax.vmap(lambda k, h: prng.randint(k, (2,), 0, h)))
    theirs = jax.vmap(jax.vmap(lambda k, h: jax.random.randint(k, (2,), 0, h)))
    _same(ours(keys, hi), theirs(keys, hi))
    one = jax.random.key(1)
    _same(
        jax.vmap(lambda h: prng.randint(one, (), 0, h))(jnp.arange(3, 9)),
        jax.vmap(lambda h: jax.random.randint(one, (), 0, h))(jnp.arange(3, 9)),
    )
    by_col = _keys(3, 2)
    _same(
        jax.vmap(jax.vmap(lambda k: prng.uniform(k, (3,))), in_axes=1)(by_col),
        jax.vmap(jax.vmap(lambda k: jax.random.uniform(k, (3,))), in_axes=1)(by_col),
    )


def test_draws_inside_a_vmapped_scan_and_under_grad():
    def walk(draw_split, draw_uniform):
        def body(key, _):
            key, sub = draw_split(key)
            return key, draw_uniform(sub, (2,))

        return jax.vmap(lambda k: jax.lax.scan(body, k, None, 4)[1])

    keys = _keys(3)
    _same(jax.jit(walk(prng.split, prng.uniform))(keys), walk(jax.random.split, jax.random.uniform)(keys))
    grads = jax.vmap(jax.grad(lambda w, k: (w * prng.uniform(k, (3,))).sum()))(jnp.ones(3), keys)
    np.testing.assert_array_equal(grads, jax.vmap(lambda k: jax.random.uniform(k, (3,)).sum())(keys))


def test_per_key_runs_one_vmap_over_the_flattened_batch():
    """Three levels of vmap, one batched threefry call of rank 2 (keys x draws) in the program."""
    text = jax.jit(jax.vmap(jax.vmap(jax.vmap(lambda k: prng.uniform(k, (5,)))))).lower(_keys(2, 3, 4)).as_text()
    plain = jax.jit(jax.vmap(jax.vmap(jax.vmap(lambda k: jax.random.uniform(k, (5,)))))).lower(_keys(2, 3, 4)).as_text()
    assert "tensor<24x5xui32>" in text and "tensor<2x3x4x5xui32>" not in text
    assert "tensor<2x3x4x5xui32>" in plain
