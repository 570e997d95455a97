"""Q-networks: shapes, the dueling identity, the Q table and the tutorial initializer."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flat_draw, jitted

from jaxplan.agents.heads import (
    _dueling_combine,
    _flat_lecun_normal,
    _matmul,
    _small_matmul,
    _small_matmul_bwd,
    _sum_last,
    flat_normal,
)
from jaxplan.agents.networks import (
    PLAIN_DUELING_ENV,
    SMALL_KERNEL_ENTRIES,
    UNROLL_MAX,
    QNetwork,
    QTable,
    ValueIterationNetwork,
    make_network,
    neighbourhoods,
    vin_iterations,
)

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
    obs = flat_draw(jax.random.bernoulli, KEY, (6, 5, 5, 4), 0.3).astype(jnp.float32)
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
    obs = flat_draw(jax.random.bernoulli, KEY, (6, 5, 5, 4), 0.3).astype(jnp.float32)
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


# --------------------------------------------------------------------------- value iteration network


def _np_neighbourhoods(x):
    """(H, W, C) -> (H, W, 9C) by loops: row-major 3x3 offsets, zeros outside the map."""
    h, w, c = x.shape
    out = np.zeros((h, w, 9 * c), np.float64)
    for r in range(h):
        for col in range(w):
            for k, (dr, dc) in enumerate((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)):
                rr, cc = r + dr, col + dc
                if 0 <= rr < h and 0 <= cc < w:
                    out[r, col, k * c : (k + 1) * c] = x[rr, cc]
    return out


def test_neighbourhoods_dense_is_a_same_convolution():
    x = flat_draw(jax.random.normal, KEY, (2, 5, 6, 3))
    kernel = flat_draw(jax.random.normal, jax.random.key(3), (3, 3, 3, 7))  # HWIO
    want = jax.lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    got = neighbourhoods(x) @ kernel.reshape(27, 7)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(neighbourhoods(x)[1], _np_neighbourhoods(np.asarray(x[1])))


def _np_vin(params, obs, iterations):
    """The value iteration network's forward pass for one (H, W, 4) observation, in numpy loops."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])

    def dense(name, x):
        return x @ p[name]["kernel"] + p[name]["bias"]

    obs = np.asarray(obs, np.float64)
    layout = np.concatenate([obs[..., :3], np.ones(obs.shape[:2] + (1,))], axis=-1)
    r = dense("reward", np.maximum(dense("reward_hidden", _np_neighbourhoods(layout)), 0.0))
    v = np.zeros_like(r)
    for _ in range(iterations):
        logits = p["transition_logits"]
        soft = np.exp(logits - logits.max(0)) / np.exp(logits - logits.max(0)).sum(0)
        gamma = 1.0 / (1.0 + np.exp(-p["transition_discount"]))
        q = dense("transition_reward", _np_neighbourhoods(r)) + _np_neighbourhoods(v) @ (gamma * soft)
        v = q.max(-1, keepdims=True)
    features = np.concatenate([q, _np_neighbourhoods(np.concatenate([r, v], axis=-1))], axis=-1)
    (row,), (col,) = np.nonzero(obs[..., 3])
    y = features[row, col]
    y = np.maximum(dense("Dense_0", y), 0.0)
    return dense("q", y)


def _grid_obs(key, n, shape=(5, 5)):
    layout = flat_draw(jax.random.bernoulli, key, (n, *shape, 3), 0.3).astype(jnp.float32)
    agent = jax.nn.one_hot(jax.random.randint(jax.random.key(9), (n,), 0, shape[0] * shape[1]), shape[0] * shape[1])
    return jnp.concatenate([layout, agent.reshape(n, *shape, 1)], axis=-1)


def test_vin_matches_a_loop_reference_and_batches():
    net = ValueIterationNetwork(hidden=(8,), iterations=3)
    obs = _grid_obs(KEY, 4)
    init, apply = jitted(net)
    params = init(jax.random.key(5), obs[0])
    q = apply(params, obs)
    assert q.shape == (4, 4)
    for i in range(4):
        np.testing.assert_allclose(q[i], _np_vin(params, obs[i], 3), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(apply(params, obs[1]), q[1], rtol=1e-5, atol=1e-6)
    assert jax.eval_shape(net.apply, params, obs.reshape(2, 2, 5, 5, 4)).shape == (2, 2, 4)


def test_vin_weights_are_shared_across_iterations_and_maps():
    # The same parameters serve every iteration count and every map size.
    net = ValueIterationNetwork(hidden=(8,), dueling=True)
    small, large = _grid_obs(KEY, 3, (5, 5)), _grid_obs(KEY, 3, (8, 8))
    params = jitted(net)[0](jax.random.key(5), small[0])
    sizes = jax.tree.map(jnp.shape, params)
    assert sizes == jax.tree.map(jnp.shape, jax.eval_shape(net.init, jax.random.key(5), large[0]))
    made = make_network("vin", (8,), True, "default", obs_rank=3)
    assert jax.eval_shape(made.apply, params, large).shape == (3, 4)
    q, inter = jax.jit(functools.partial(_with_intermediates, net))(params, large)
    (advantage,) = inter["advantage"]["__call__"]
    np.testing.assert_allclose(
        q - q.mean(-1, keepdims=True), advantage - advantage.mean(-1, keepdims=True), rtol=1e-5, atol=1e-6
    )
    assert vin_iterations((8, 8)) == 20 and vin_iterations((5, 5)) == 14


def test_vin_dueling_value_stream_has_layers_of_its_own():
    obs = _grid_obs(KEY, 3, (6, 6))
    net = ValueIterationNetwork(hidden=(8,), dueling=True)
    init, apply = jitted(net)
    params = init(jax.random.key(3), obs[0])
    p = params["params"]
    assert jax.tree.map(jnp.shape, p["value_hidden_0"]) == jax.tree.map(jnp.shape, p["Dense_0"])
    with_intermediates = jax.jit(functools.partial(_with_intermediates, net))
    q, inter = with_intermediates(params, obs)
    (hidden_value,) = inter["value_hidden_0"]["__call__"]
    (value,) = inter["value"]["__call__"]
    by_hand = jax.nn.relu(hidden_value) @ p["value"]["kernel"] + p["value"]["bias"]
    np.testing.assert_allclose(value, by_hand, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q.mean(-1, keepdims=True), value, rtol=1e-5, atol=1e-6)
    # The streams are separate: the value does not read the advantage's trunk, and the value's
    # own layers move every action's Q by the same amount (the greedy action is the advantage's).
    no_trunk = {"params": {**p, "Dense_0": jax.tree.map(jnp.zeros_like, p["Dense_0"])}}
    np.testing.assert_allclose(with_intermediates(no_trunk, obs)[1]["value"]["__call__"][0], value, atol=1e-6)
    moved = {"params": {**p, "value_hidden_0": jax.tree.map(lambda x: x + 0.5, p["value_hidden_0"])}}
    q_moved = apply(moved, obs)
    assert float(jnp.abs(q_moved - q).max()) > 1e-3
    np.testing.assert_allclose(q_moved - q_moved.mean(-1, keepdims=True), q - q.mean(-1, keepdims=True), atol=1e-5)
    # One shared trunk on request, and always for the MLP (the paper's and default presets).
    shared = jax.eval_shape(
        ValueIterationNetwork(hidden=(8,), dueling=True, separate_value=False).init, jax.random.key(3), obs[0]
    )
    mlp = jax.eval_shape(make_network("mlp", (8,), True, "default").init, jax.random.key(3), jnp.zeros((2,)))
    assert "value_hidden_0" not in shared["params"] and "value_hidden_0" not in mlp["params"]
    plain = jax.eval_shape(ValueIterationNetwork(hidden=(8,)).init, jax.random.key(3), obs[0])
    assert "value_hidden_0" not in plain["params"]


def test_vin_steps_are_a_contraction():
    # However the parameters are drawn, more value-iteration steps converge instead of growing.
    obs = _grid_obs(KEY, 4, (8, 8))
    init = jitted(ValueIterationNetwork(hidden=(8,), iterations=20))[0]
    applies = {k: jitted(ValueIterationNetwork(hidden=(8,), iterations=k))[1] for k in (50, 100, 200)}
    for seed in range(4):
        params = init(jax.random.key(seed), obs[0])
        q = {k: apply(params, obs) for k, apply in applies.items()}
        assert bool(jnp.all(jnp.isfinite(q[200])))
        assert float(jnp.abs(q[200] - q[100]).max()) <= 0.5 * float(jnp.abs(q[100] - q[50]).max()) + 1e-5


@pytest.mark.parametrize("shape", [(2, 10), (10, 4), (25, 64), (64, 1), (3, 3, 4, 16), (9, 8)])
def test_flat_initializers_equal_flax_initializers_bitwise(shape):
    for seed in range(3):
        key = jax.random.key(seed)
        np.testing.assert_array_equal(_flat_lecun_normal(key, shape), nn.initializers.lecun_normal()(key, shape))
        np.testing.assert_array_equal(flat_normal(0.3)(key, shape), nn.initializers.normal(0.3)(key, shape))


@pytest.mark.parametrize("k", [1, 2, UNROLL_MAX, UNROLL_MAX + 1, 64])
def test_matmul_equals_the_plain_product_unrolled_or_not(k):
    ka, kb = jax.random.split(KEY)
    a, b = flat_draw(jax.random.normal, ka, (3, 5, k)), jax.random.normal(kb, (k, 4))
    np.testing.assert_allclose(_matmul(a, b), a @ b, rtol=1e-5, atol=1e-5)


def _dot_count(fn, *args) -> int:
    return str(jax.make_jaxpr(fn)(*args)).count("dot_general")


def test_matmul_unrolls_up_to_unroll_max_terms():
    a = jnp.ones((8, UNROLL_MAX))
    assert _dot_count(_matmul, a, jnp.ones((UNROLL_MAX, 4))) == 0
    assert _dot_count(_matmul, jnp.ones((8, UNROLL_MAX + 1)), jnp.ones((UNROLL_MAX + 1, 4))) == 1


# (lead, rows, in, out): batches of one row (the actor), of a few, of more than UNROLL_MAX rows
# (dW summed, not unrolled); a kernel with more inputs than UNROLL_MAX (a matmul forward).
@pytest.mark.parametrize(
    "lead, rows, n_in, n_out",
    [
        ((), 1, 2, 10),
        ((7,), 2, 10, 4),
        ((3, 5), 2, 10, 4),
        ((), UNROLL_MAX + 8, 10, 4),
        ((2,), 40, 64, 4),
        ((2,), 40, 64, 1),  # one output column over a long batch: dW is a dot
        ((), UNROLL_MAX, 64, 1),  # ... unrolled up to UNROLL_MAX rows
    ],
)
def test_small_matmul_value_and_gradients_match_a_plain_matmul(lead, rows, n_in, n_out):
    kx, kw, kg = jax.random.split(KEY, 3)
    x = flat_draw(jax.random.normal, kx, (*lead, rows, n_in))
    w = jax.random.normal(kw, (n_in, n_out))
    g = flat_draw(jax.random.normal, kg, (*lead, rows, n_out))

    def via(f):
        y, vjp = jax.vjp(f, x, w)
        return (y, *vjp(g))

    for a, b in zip(via(_small_matmul), via(jnp.matmul), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _weight_gradient_ops(rows: int, n_out: int) -> tuple[int, int]:
    """(dots, reduces) in the jaxpr of ``_small_matmul``'s weight gradient for a batch of ``rows``
    (64 inputs: its ``dx`` is a dot only for more than UNROLL_MAX outputs)."""
    x, w, g = jnp.ones((rows, 64)), jnp.ones((64, n_out)), jnp.ones((rows, n_out))
    jaxpr = jax.make_jaxpr(lambda cotangent: _small_matmul_bwd((x, w), cotangent)[1])(g)
    names = [e.primitive.name for e in jaxpr.jaxpr.eqns]
    return names.count("dot_general"), names.count("reduce_sum")


def test_one_output_column_takes_a_dot_for_its_weight_gradient_over_a_long_batch():
    # A dueling head's value layer (64 -> 1) on the default preset's batch of 64: dW = x.T @ g as
    # one dot (the summed product ran as a slow (N, I, 1) reduce); wider heads keep the sum and
    # short batches the unrolled adds.
    assert _weight_gradient_ops(64, 1) == (1, 0)
    assert _weight_gradient_ops(64, 4) == (0, 1)
    assert _weight_gradient_ops(UNROLL_MAX, 1) == (0, 0)


def test_paper_network_update_has_no_dot():
    # The paper preset's 2 -> 10 -> 4 network on a batch of 32: value and gradients without a
    # single dot (each contraction unrolled), so a vmapped update runs no per-seed matmul calls.
    module = QNetwork(hidden=(10,), init_scheme="tutorial")
    obs = jnp.ones((32, 2))
    params = module.init(jax.random.key(1), obs[0])
    loss = jax.value_and_grad(lambda p: jnp.sum(module.apply(p, obs) ** 2))
    assert _dot_count(jax.vmap(loss), jax.tree.map(lambda x: jnp.stack([x, x]), params)) == 0
    assert _dot_count(lambda p: module.apply(p, obs[0]), params) == 0


def test_small_kernels_take_the_small_matmul_and_gradients_match_dense():
    # A network with small kernels (2 x 10, 10 x 4) against the same parameters in plain flax Dense.
    module = QNetwork(hidden=(10,), init_scheme="tutorial")
    obs = flat_draw(jax.random.normal, KEY, (3, 32, 2))
    params = module.init(jax.random.key(1), obs[0])
    assert params["params"]["Dense_0"]["kernel"].size <= SMALL_KERNEL_ENTRIES

    def plain(p, o):
        h = nn.relu(o @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"])
        return h @ p["q"]["kernel"] + p["q"]["bias"]

    def loss(apply):
        return lambda p: jnp.sum(jax.vmap(apply, in_axes=(None, 0))(p, obs) ** 2)

    lo, grads = jax.value_and_grad(loss(lambda p, o: module.apply(p, o)))(params)
    lo_ref, grads_ref = jax.value_and_grad(loss(lambda p, o: plain(p["params"], o)))(params)
    np.testing.assert_allclose(lo, lo_ref, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- the dueling head's adds


@pytest.mark.parametrize("n", [1, 3, 4, 6, 8])
def test_sum_last_equals_the_sum_over_the_last_axis(n):
    x = flat_draw(jax.random.normal, KEY, (5, 2, n))
    got = _sum_last(x)
    assert got.shape == (5, 2, 1)
    np.testing.assert_allclose(got, x.sum(-1, keepdims=True), rtol=1e-6, atol=1e-6)


def test_sum_last_of_four_adds_halves_pairwise_by_hand():
    x = jnp.array([[1.0, 2.0, 4.0, 8.0]])
    assert float(_sum_last(x)[0, 0]) == 15.0
    # (x0 + x2) + (x1 + x3), in float32: 1e8 + (-1e8) first, then 1 + 1
    y = jnp.array([[1e8, 1.0, -1e8, 1.0]], jnp.float32)
    assert float(_sum_last(y)[0, 0]) == 2.0


@pytest.mark.parametrize("lead", [(), (7,), (3, 32)])
def test_dueling_combine_value_and_gradients_match_mean_and_autodiff(lead):
    kv, ka, kg = jax.random.split(KEY, 3)
    value = flat_draw(jax.random.normal, kv, (*lead, 1))
    advantage = flat_draw(jax.random.normal, ka, (*lead, 4))
    g = flat_draw(jax.random.normal, kg, (*lead, 4))

    def reference(v, a):
        return v + a - jnp.mean(a, axis=-1, keepdims=True)

    def via(f):
        y, vjp = jax.vjp(f, value, advantage)
        return (y, *vjp(g))

    for a, b in zip(via(_dueling_combine), via(reference), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    q = _dueling_combine(value, advantage)
    np.testing.assert_allclose(q.mean(-1), value[..., 0], rtol=1e-5, atol=1e-6)  # mean_a Q = V


def test_dueling_update_has_no_reduce_over_the_actions():
    # The paper's 2 -> 10 -> (1, 4) dueling network on a batch of 32, vmapped: the only reductions
    # left in value and gradients are the biases' sums over the batch (none over the 4 actions).
    module = QNetwork(hidden=(10,), dueling=True, init_scheme="tutorial")
    obs = jnp.ones((32, 2))
    params = jax.tree.map(lambda x: jnp.stack([x, x]), module.init(jax.random.key(1), obs[0]))
    loss = jax.vmap(jax.value_and_grad(lambda p: jnp.sum(module.apply(p, obs) ** 2)))
    hlo = jax.jit(loss).lower(params).as_text()
    reduces = [line for line in hlo.splitlines() if "stablehlo.reduce" in line]
    assert len(reduces) == 4  # the biases of Dense_0, value and advantage, and the loss's sum


def test_the_plain_dueling_switch_gives_the_mean_and_the_same_q(monkeypatch):
    module = QNetwork(hidden=(10,), dueling=True, init_scheme="tutorial")
    obs = jax.random.normal(KEY, (6, 2))
    params = module.init(jax.random.key(1), obs[0])
    fast = module.apply(params, obs)
    monkeypatch.setenv(PLAIN_DUELING_ENV, "1")
    plain = module.apply(params, obs)
    np.testing.assert_allclose(fast, plain, rtol=1e-6, atol=1e-6)
    hlo = jax.jit(module.apply).lower(params, obs).as_text()
    assert "stablehlo.reduce" in hlo  # the mean is a reduce again


@pytest.mark.parametrize("width", [4, 10, 32])
def test_the_small_layer_norm_is_flaxs_up_to_rounding(width, monkeypatch):
    """``heads.LayerNorm`` (adds over the features, its own backward pass) against flax's
    ``nn.LayerNorm`` of the same epsilon, picked by ``norm_layer`` up to ``UNROLL_MAX`` features
    and under vmap: the same parameter tree, values and gradients (in x, scale and bias)."""
    from jaxplan.agents.heads import LAYER_NORM_EPSILON, PLAIN_LAYER_NORM_ENV, LayerNorm, norm_layer

    assert isinstance(norm_layer(width), LayerNorm) and type(norm_layer(UNROLL_MAX + 1)) is nn.LayerNorm
    monkeypatch.setenv(PLAIN_LAYER_NORM_ENV, "1")
    assert type(norm_layer(width)) is nn.LayerNorm  # the reference switch
    x = flat_draw(jax.random.normal, jax.random.key(1), (3, 5, width)) * 3 + 1
    ours, flax_norm = LayerNorm(), nn.LayerNorm(epsilon=LAYER_NORM_EPSILON)
    params = flax_norm.init(KEY, x)
    assert jax.tree.structure(ours.init(KEY, x)) == jax.tree.structure(params)
    params = jax.tree.map(lambda v: v + flat_draw(jax.random.normal, jax.random.key(2), v.shape), params)
    weights = flat_draw(jax.random.normal, jax.random.key(3), x.shape)

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(module.apply(p, x)) * weights)

    got = jax.vmap(ours.apply, (None, 0))(params, x)
    np.testing.assert_allclose(got, flax_norm.apply(params, x), rtol=1e-5, atol=1e-5)
    for got, want in zip(
        jax.tree.leaves(jax.grad(loss(ours), argnums=(0, 1))(params, x)),
        jax.tree.leaves(jax.grad(loss(flax_norm), argnums=(0, 1))(params, x)),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)
