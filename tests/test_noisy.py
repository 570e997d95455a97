"""Noisy linear layers (``jaxplan.agents.heads.NoisyDense``, Fortunato et al., 2018): the paper's
init, the mean weights without noise, factorised noise of the right statistics, one draw per key,
gradients into the noise scales; and ``heads.noisy_sample``, the trainer's draw of a whole
network's noisy weights at once: the same layer weights for its e, the same statistics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.heads import NOISE_RNG, NoisyDense, noisy_sample
from jaxplan.agents.networks import make_network

FAN_IN, FEATURES, SIGMA0 = 6, 5, 0.5


@pytest.fixture(scope="module")
def layer_and_params():
    layer = NoisyDense(FEATURES, SIGMA0)
    return layer, layer.init(jax.random.key(0), jnp.zeros((1, FAN_IN)))


def _weights(layer, params, key, sampled=False):
    """The layer's (kernel (I, O), bias (O,)) under the noise of ``key`` (None: the means), read
    off by applying it to the unit vectors and to zero: drawn by the noise stream, or with
    ``sampled`` by ``noisy_sample``."""
    x = jnp.concatenate([jnp.eye(FAN_IN), jnp.zeros((1, FAN_IN))])
    if key is None:
        y = layer.apply(params, x)
    elif sampled:
        y = layer.apply(noisy_sample(params, key), x)
    else:
        y = layer.apply(params, x, rngs={NOISE_RNG: key})
    return y[:FAN_IN] - y[FAN_IN], y[FAN_IN]


def test_init_is_the_papers(layer_and_params):
    _, params = layer_and_params
    p = params["params"]
    bound = 1 / math.sqrt(FAN_IN)
    assert p["kernel"].shape == (FAN_IN, FEATURES) and p["bias"].shape == (FEATURES,)
    assert np.all(np.abs(p["kernel"]) <= bound) and np.all(np.abs(p["bias"]) <= bound)
    np.testing.assert_allclose(p["sigma_kernel"], SIGMA0 * bound)
    np.testing.assert_allclose(p["sigma_bias"], SIGMA0 * bound)


def test_without_the_noise_stream_the_layer_is_its_mean(layer_and_params):
    layer, params = layer_and_params
    kernel, bias = _weights(layer, params, None)
    np.testing.assert_allclose(kernel, params["params"]["kernel"], atol=1e-6)
    np.testing.assert_allclose(bias, params["params"]["bias"], atol=1e-6)


@pytest.mark.parametrize("sampled", [False, True], ids=["stream", "noisy_sample"])
def test_noise_is_factorised_with_the_papers_statistics(layer_and_params, sampled):
    """W - mu_W = sigma * f(e_in) f(e_out)^T, f(e) = sign(e) sqrt|e|: rank one per draw, mean 0,
    variance sigma^2 E|e|^2 = sigma^2 * 2/pi per weight, sigma^2 * sqrt(2/pi) per bias; 4,000 draws."""
    layer, params = layer_and_params
    keys = jax.random.split(jax.random.key(7), 4000)
    kernels, biases = jax.vmap(lambda k: _weights(layer, params, k, sampled))(keys)
    sigma = SIGMA0 / math.sqrt(FAN_IN)
    noise_w = (kernels - params["params"]["kernel"]) / sigma  # (K, I, O)
    noise_b = (biases - params["params"]["bias"]) / sigma  # (K, O)
    singular = np.linalg.svd(np.asarray(noise_w[:20]), compute_uv=False)
    assert np.all(singular[:, 1] < 1e-4 * singular[:, 0])  # rank one
    # the mean's standard error is sqrt(var / 4000) ~ 0.013: 5 of them
    assert np.abs(noise_w.mean(0)).max() < 0.07 and np.abs(noise_b.mean(0)).max() < 0.07
    np.testing.assert_allclose(noise_w.var(0), 2 / math.pi, rtol=0.12)
    np.testing.assert_allclose(noise_b.var(0), math.sqrt(2 / math.pi), rtol=0.12)
    # the bias's noise is the kernel's output factor f(e_out): every row of W's noise is a multiple of it
    w, b = np.asarray(noise_w[:20]), np.asarray(noise_b[:20])
    np.testing.assert_allclose(
        w[:, :, :, None] * b[:, None, None, :], w[:, :, None, :] * b[:, None, :, None], atol=1e-4
    )


def test_one_draw_per_key(layer_and_params):
    layer, params = layer_and_params
    a, b, c = (_weights(layer, params, jax.random.key(k))[0] for k in (1, 1, 2))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_gradients_reach_the_noise_scales(layer_and_params):
    layer, params = layer_and_params
    x = jnp.ones((2, FAN_IN))
    grads = jax.grad(lambda p: layer.apply(p, x, rngs={NOISE_RNG: jax.random.key(3)}).sum())(params)["params"]
    assert np.abs(grads["sigma_kernel"]).sum() > 0 and np.abs(grads["sigma_bias"]).sum() > 0
    no_noise = jax.grad(lambda p: layer.apply(p, x).sum())(params)["params"]
    assert np.all(no_noise["sigma_kernel"] == 0)  # the means alone: the scales get nothing


def test_a_noisy_network_makes_every_head_layer_noisy():
    network = make_network("mlp", (8, 8), True, "default", noisy_sigma=0.5)
    params = network.init(jax.random.key(0), jnp.zeros((1, 3)))["params"]
    assert sorted(params) == ["NoisyDense_0", "NoisyDense_1", "advantage", "value"]
    assert all("sigma_kernel" in layer for layer in params.values())


def test_noisy_sample_puts_one_draw_of_every_layers_noise_in_its_weights():
    """By hand: one flat normal draw e for all layers, in sorted-name order (NoisyDense_0's
    (3 + 4) entries, then q's (4 + 4)); each layer's kernel mu + sigma f(e_in) f(e_out)^T and bias
    mu + sigma f(e_out); the sigmas kept; a network without noisy layers keeps its params."""
    network = make_network("mlp", (4,), False, "default", noisy_sigma=0.5)
    params = network.init(jax.random.key(0), jnp.zeros((1, 3)))
    params = jax.tree.map(lambda v: v + jax.random.uniform(jax.random.key(1), v.shape), params)
    got = noisy_sample(params, jax.random.key(2))["params"]
    e = jax.random.normal(jax.random.key(2), (3 + 4 + 4 + 4,))
    f = jnp.sign(e) * jnp.sqrt(jnp.abs(e))
    for name, (start, fan_in, features) in {"NoisyDense_0": (0, 3, 4), "q": (7, 4, 4)}.items():
        mu = params["params"][name]
        e_in, e_out = f[start : start + fan_in], f[start + fan_in : start + fan_in + features]
        np.testing.assert_allclose(
            got[name]["kernel"], mu["kernel"] + mu["sigma_kernel"] * np.outer(e_in, e_out), rtol=1e-6
        )
        np.testing.assert_allclose(got[name]["bias"], mu["bias"] + mu["sigma_bias"] * e_out, rtol=1e-6)
        np.testing.assert_array_equal(got[name]["sigma_kernel"], mu["sigma_kernel"])
    plain = make_network("mlp", (4,), False, "default")
    plain_params = plain.init(jax.random.key(0), jnp.zeros((1, 3)))
    assert noisy_sample(plain_params, jax.random.key(2)) is plain_params


def test_gradients_through_noisy_sample_reach_the_noise_scales(layer_and_params):
    layer, params = layer_and_params
    x = jnp.ones((2, FAN_IN))
    grads = jax.grad(lambda p: layer.apply(noisy_sample(p, jax.random.key(3)), x).sum())(params)["params"]
    assert np.abs(grads["sigma_kernel"]).sum() > 0 and np.abs(grads["sigma_bias"]).sum() > 0
