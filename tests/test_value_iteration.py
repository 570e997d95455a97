"""The value iteration network's fused Bellman steps (``agents.value_iteration``) against the
plain unrolled steps, a case worked by hand, and the network's one-plan readout at every cell."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flat_draw, jitted

from jaxplan.agents import networks
from jaxplan.agents.networks import ValueIterationNetwork, make_network, reference_value_iteration
from jaxplan.agents.value_iteration import value_iteration

KEY = jax.random.key(0)


def _inputs(seed, shape):
    k1, k2 = jax.random.split(jax.random.key(seed))
    from_r = flat_draw(jax.random.normal, k1, shape)
    weights = 0.9 * jax.nn.softmax(jax.random.normal(k2, (9, shape[-1])), axis=0)
    return from_r, weights


@pytest.mark.parametrize("shape", [(3, 5, 7, 8), (2, 8, 8, 4), (1, 1, 6, 2), (4, 3, 3, 1)])
@pytest.mark.parametrize("iterations", [1, 2, 5, 20])
def test_fused_steps_equal_the_plain_steps_in_value_and_gradient(shape, iterations):
    from_r, weights = _inputs(sum(shape) + iterations, shape)
    np.testing.assert_allclose(
        value_iteration(from_r, weights, iterations),
        reference_value_iteration(from_r, weights, iterations),
        rtol=1e-5,
        atol=1e-6,
    )
    probe = flat_draw(jax.random.normal, jax.random.key(7), shape)

    def loss(fn):
        return lambda r, w: jnp.sum(jnp.sin(fn(r, w, iterations)) * probe)

    got = jax.grad(loss(value_iteration), argnums=(0, 1))(from_r, weights)
    want = jax.grad(loss(reference_value_iteration), argnums=(0, 1))(from_r, weights)
    for g, w in zip(got, want, strict=True):  # sums over every cell and step: float rounding scales with them
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6 * max(1.0, float(jnp.abs(w).max())))


def test_fused_steps_by_hand_on_a_corridor():
    # One row of 3 cells, one channel; each cell takes 0.5 x its right neighbour's value (k = 5,
    # offset (0, +1)), reward 1 at the right end: v = (0, 0, 1) -> (0, 0.5, 1) -> (0.25, 0.5, 1).
    from_r = jnp.array([0.0, 0.0, 1.0]).reshape(1, 1, 3, 1)
    weights = jnp.zeros((9, 1)).at[5, 0].set(0.5)
    q = value_iteration(from_r, weights, 3)
    np.testing.assert_allclose(q.ravel(), [0.25, 0.5, 1.0])
    # d q[0] / d from_r: q0 = r0 + 0.5 (r1 + 0.5 r2) -> (1, 0.5, 0.25)
    g = jax.grad(lambda r: value_iteration(r, weights, 3)[0, 0, 0, 0])(from_r)
    np.testing.assert_allclose(g.ravel(), [1.0, 0.5, 0.25])
    # d q[0] / d weights[5]: q0 = r0 + w r1 + w^2 r2 -> r1 + 2 w r2 = 1.0 at w = 0.5
    gw = jax.grad(lambda w: value_iteration(from_r, w, 3)[0, 0, 0, 0])(weights)
    np.testing.assert_allclose(gw[5, 0], 1.0)
    np.testing.assert_allclose(np.delete(np.asarray(gw).ravel(), 5), 0.0)


def test_tied_channels_share_the_gradient_like_jnp_max():
    # Every channel ties at every step: the max's gradient splits equally, as jnp.max's does.
    from_r = jnp.zeros((1, 4, 4, 3))
    weights = jnp.full((9, 3), 0.1)
    probe = jnp.arange(3.0)

    def grad(fn):
        return jax.grad(lambda r: jnp.sum(fn(r, weights, 4) * probe))(from_r)

    np.testing.assert_allclose(grad(value_iteration), grad(reference_value_iteration), rtol=1e-6, atol=1e-7)


def test_fused_steps_compose_with_vmap_and_jit():
    from_r, weights = _inputs(3, (2, 3, 5, 5, 4))
    weights = jnp.stack([weights, 0.5 * weights])  # one set per vmapped lane
    batched = jax.jit(jax.vmap(lambda r, w: value_iteration(r, w, 7)))(from_r, weights)
    for i in range(2):
        np.testing.assert_allclose(batched[i], value_iteration(from_r[i], weights[i], 7), rtol=1e-6, atol=1e-6)


def test_fused_steps_reject_bad_input():
    from_r, weights = _inputs(0, (1, 3, 3, 2))
    with pytest.raises(ValueError, match="iterations: 0; rule: at least 1"):
        value_iteration(from_r, weights, 0)
    with pytest.raises(AssertionError):
        value_iteration(from_r, weights[:, :1], 3)


def _grid_obs(key, n, shape):
    layout = flat_draw(jax.random.bernoulli, key, (n, *shape, 3), 0.3).astype(jnp.float32)
    return jnp.concatenate([layout, jnp.zeros((n, *shape, 1))], axis=-1)


@pytest.mark.parametrize("dueling", [False, True])
def test_one_plan_read_out_at_every_cell_equals_one_call_per_cell(dueling):
    h, w = 5, 6
    net = ValueIterationNetwork(hidden=(8,), dueling=dueling)
    init, apply = jitted(net)
    maps = _grid_obs(KEY, 2, (h, w))
    params = init(jax.random.key(5), maps[0])
    every = jitted(net.clone(every_cell=True))[1](params, maps)  # (2, H, W, 4)
    assert every.shape == (2, h, w, 4)
    agent = jnp.eye(h * w).reshape(h * w, h, w, 1)
    for m in range(2):
        per_cell = apply(params, jnp.concatenate([jnp.broadcast_to(maps[m, ..., :3], (h * w, h, w, 3)), agent], -1))
        np.testing.assert_allclose(every[m], per_cell.reshape(h, w, 4), rtol=1e-5, atol=1e-6)


def test_the_reference_switch_is_read_when_the_network_is_made(monkeypatch):
    assert not make_network("vin", (8,), False, "default").reference
    monkeypatch.setenv(networks.VIN_REFERENCE_ENV, "1")
    net = make_network("vin", (8,), False, "default")
    assert net.reference
    obs = _grid_obs(KEY, 3, (5, 5)).at[:, 2, 2, 3].set(1.0)
    params = net.init(KEY, obs[0])
    fused = net.clone(reference=False).apply(params, obs)
    np.testing.assert_allclose(net.apply(params, obs), fused, rtol=1e-5, atol=1e-6)


def _with_agent(maps, cells):
    """maps (N, H, W, 4) with the agent channel set to one-hot ``cells`` (N,) (row-major)."""
    n, h, w, _ = maps.shape
    agent = jax.nn.one_hot(cells, h * w).reshape(n, h, w, 1)
    return jnp.concatenate([maps[..., :3], agent], axis=-1)


@pytest.mark.parametrize("dueling", [False, True])
@pytest.mark.parametrize("network", ["vin", "mlp"])
def test_q_pair_is_two_calls_in_value_and_in_the_first_ones_gradient(network, dueling):
    """One plan for a transition's two observations: the same Q bitwise and the same gradient
    through the first as two calls (the loss stops the second's)."""
    maps = _grid_obs(KEY, 6, (5, 6))
    obs = _with_agent(maps, jnp.arange(6) * 4)
    other = _with_agent(maps, jnp.arange(6) * 5 + 1)
    net = make_network(network, (8,), dueling, "default", obs_rank=3)
    params = net.init(jax.random.key(3), obs[:1])
    pair = jax.jit(lambda p: networks.q_pair(net, p, obs, other))(params)
    two = jax.jit(lambda p: (net.apply(p, obs), net.apply(p, other)))(params)
    for got, want in zip(pair, two, strict=True):
        np.testing.assert_array_equal(got, want)

    def loss(p, pair_fn):
        q, q_other = pair_fn(p)
        return jnp.sum(q**2 + q * jax.lax.stop_gradient(q_other))

    g_pair = jax.jit(jax.grad(lambda p: loss(p, lambda p: networks.q_pair(net, p, obs, other))))(params)
    g_two = jax.jit(jax.grad(lambda p: loss(p, lambda p: (net.apply(p, obs), net.apply(p, other)))))(params)
    jax.tree.map(np.testing.assert_array_equal, g_pair, g_two)


def test_q_pair_reads_only_the_agent_channel_of_the_other_observation():
    maps = _grid_obs(KEY, 2, (5, 5))
    obs, other = _with_agent(maps, jnp.array([0, 7])), _with_agent(maps, jnp.array([3, 12]))
    net = ValueIterationNetwork(hidden=(8,))
    params = net.init(KEY, obs)
    scrambled = other.at[..., :3].set(1.0 - other[..., :3])  # other maps: ignored, the plan is obs's
    np.testing.assert_array_equal(net.apply(params, obs, other)[1], net.apply(params, obs, scrambled)[1])
    with pytest.raises(AssertionError):
        net.apply(params, obs, other[:1])
