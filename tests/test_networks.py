"""Q-networks: shapes, the dueling identity, the Q table and the tutorial initializer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.networks import QNetwork, QTable, make_network

KEY = jax.random.key(0)


def _with_intermediates(module, params, obs):
    """(Q, intermediates): each sublayer's output, captured."""
    q, state = module.apply(params, obs, capture_intermediates=True, mutable=["intermediates"])
    return q, state["intermediates"]


@pytest.mark.parametrize("init", ["default", "tutorial"])
def test_dueling_head_centres_q_like_the_advantage(init):
    module = QNetwork(hidden=(16,), dueling=True, init_scheme=init)
    obs = jax.random.normal(KEY, (5, 2))
    params = module.init(jax.random.key(1), obs)
    q, inter = _with_intermediates(module, params, obs)
    (advantage,) = inter["advantage"]["__call__"]
    (value,) = inter["value"]["__call__"]
    assert q.shape == advantage.shape == (5, 4) and value.shape == (5, 1)
    np.testing.assert_allclose(
        q - q.mean(-1, keepdims=True), advantage - advantage.mean(-1, keepdims=True), rtol=1e-5, atol=1e-6
    )
    # The advantage is not already centred (so the identity above is not trivially 0 == 0) ...
    assert float(jnp.abs(advantage.mean(-1)).max()) > 1e-4
    # ... and Q = V + (A - mean A) with V the 'value' sublayer's output.
    np.testing.assert_allclose(q, value + advantage - advantage.mean(-1, keepdims=True), rtol=1e-5, atol=1e-6)


def test_dueling_identity_from_params_by_hand():
    # Apply the sublayers by hand from the parameters (no flax introspection).
    module = QNetwork(hidden=(8,), dueling=True)
    obs = jax.random.normal(KEY, (7, 2))
    params = module.init(jax.random.key(2), obs)["params"]
    h = jax.nn.relu(obs @ params["Dense_0"]["kernel"] + params["Dense_0"]["bias"])
    adv = h @ params["advantage"]["kernel"] + params["advantage"]["bias"]
    val = h @ params["value"]["kernel"] + params["value"]["bias"]
    q = module.apply({"params": params}, obs)
    np.testing.assert_allclose(q - q.mean(-1, keepdims=True), adv - adv.mean(-1, keepdims=True), atol=1e-5)
    np.testing.assert_allclose(q.mean(-1, keepdims=True), val, atol=1e-5)


@pytest.mark.parametrize("dueling", [False, True])
def test_mlp_maps_offset_batch_to_four_q_values(dueling):
    net = make_network("mlp", (64, 64), dueling, "default", obs_rank=1)
    obs = jnp.zeros((6, 2))
    params = net.init(KEY, obs[0])
    assert net.apply(params, obs).shape == (6, 4)
    assert net.apply(params, obs[0]).shape == (4,)
    assert net.apply(params, jnp.zeros((3, 5, 2))).shape == (3, 5, 4)


def test_dueling_cnn_maps_grid_batch_to_four_q_values():
    # One CNN for shapes and the dueling identity: conv compiles are the slow part here.
    net = make_network("cnn", (32,), True, "default", obs_rank=3)
    obs = jax.random.bernoulli(KEY, 0.3, (6, 5, 5, 4)).astype(jnp.float32)
    params = net.init(KEY, obs[0])
    assert "Conv_0" in params["params"] and "Conv_1" in params["params"]
    q, inter = _with_intermediates(net, params, obs)
    assert q.shape == (6, 4)
    (advantage,) = inter["advantage"]["__call__"]
    np.testing.assert_allclose(
        q - q.mean(-1, keepdims=True), advantage - advantage.mean(-1, keepdims=True), rtol=1e-5, atol=1e-6
    )
    single = net.apply(params, obs[2])
    assert single.shape == (4,)
    np.testing.assert_allclose(single, q[2], rtol=1e-5, atol=1e-6)


def test_mlp_on_grid_observation_flattens_it():
    grid = make_network("mlp", (16,), False, "default", obs_rank=3)
    flat = make_network("mlp", (16,), False, "default", obs_rank=1)
    obs = jax.random.bernoulli(KEY, 0.3, (6, 5, 5, 4)).astype(jnp.float32)
    params = grid.init(KEY, obs[0])
    assert params["params"]["Dense_0"]["kernel"].shape == (5 * 5 * 4, 16)
    q = grid.apply(params, obs)
    assert q.shape == (6, 4)
    np.testing.assert_allclose(q, flat.apply(params, obs.reshape(6, -1)), rtol=1e-6)


def test_q_table_reads_one_hot_rows():
    table = make_network("table", (), False, "default")
    assert isinstance(table, QTable)
    n = 16
    params = table.init(KEY, jnp.zeros(n))
    assert params["params"]["table"].shape == (n, 4)
    np.testing.assert_array_equal(params["params"]["table"], 0.0)  # zeros at init
    values = jnp.arange(n * 4, dtype=jnp.float32).reshape(n, 4)
    params = {"params": {"table": values}}
    obs = jax.nn.one_hot(jnp.arange(n), n)
    np.testing.assert_array_equal(table.apply(params, obs), values)
    np.testing.assert_array_equal(table.apply(params, obs[5]), values[5])


def test_tutorial_init_has_bias_point_one_and_weight_std_point_three():
    net = make_network("mlp", (64, 64), True, "tutorial")
    params = net.init(KEY, jnp.zeros(2))["params"]
    kernels, biases = [], []
    for layer in params.values():
        kernels.append(np.ravel(layer["kernel"]))
        biases.append(np.ravel(layer["bias"]))
    np.testing.assert_array_equal(np.concatenate(biases), np.float32(0.1))
    weights = np.concatenate(kernels)  # 2*64 + 64*64 + 64 + 64*4 = 4544 draws of N(0, 0.3)
    assert weights.std() == pytest.approx(0.3, abs=0.015)
    assert abs(weights.mean()) < 0.02
    # The big 64x64 layer alone is N(0, 0.3) too (not scaled by fan-in).
    assert np.asarray(params["Dense_1"]["kernel"]).std() == pytest.approx(0.3, abs=0.015)


def test_default_init_is_lecun_with_zero_biases():
    net = make_network("mlp", (64, 64), False, "default")
    params = net.init(KEY, jnp.zeros(2))["params"]
    for layer in params.values():
        np.testing.assert_array_equal(layer["bias"], 0.0)
    # lecun normal: std = 1 / sqrt(fan_in) = 1/8 for the 64x64 layer.
    assert np.asarray(params["Dense_1"]["kernel"]).std() == pytest.approx(1 / 8, rel=0.1)
