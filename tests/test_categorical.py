"""C51's pieces (``jaxplan.agents.categorical``): the projection worked out by hand, the loss
against rlax's ``categorical_q_learning`` and ``categorical_double_q_learning``, the categorical
head's shapes and its expected Q."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax

from jaxplan.agents.categorical import (
    categorical_mean,
    categorical_projection,
    categorical_q_td,
    shifted_projection,
    support,
)
from jaxplan.agents.networks import make_network

Z3 = np.array([-1.0, 0.0, 1.0], np.float32)  # three atoms, one apart
P3 = np.array([0.2, 0.3, 0.5], np.float32)


@pytest.mark.parametrize(
    "r, discount, expected",
    [
        # z_t = 0.5 + 0.5 z = [0, 0.5, 1]: 0 -> atom 0.0; 0.5 -> half to 0.0, half to 1.0; 1 -> atom 1.0
        (0.5, 0.5, [0.0, 0.2 + 0.15, 0.15 + 0.5]),
        # z_t = 1 + 0.9 z = [0.1, 1, 1.9], clipped to [0.1, 1, 1]: 0.1 -> 0.9 to 0.0, 0.1 to 1.0
        (1.0, 0.9, [0.0, 0.18, 0.02 + 0.3 + 0.5]),
        # terminal: every atom at r = -0.25 -> 0.25 to -1, 0.75 to 0
        (-0.25, 0.0, [0.25, 0.75, 0.0]),
    ],
    ids=["inside", "clipped", "terminal"],
)
def test_projection_matches_hand_worked_values(r, discount, expected):
    projected = categorical_projection(r + discount * jnp.asarray(Z3), jnp.asarray(P3), jnp.asarray(Z3))
    np.testing.assert_allclose(projected, expected, atol=1e-6)
    assert float(projected.sum()) == pytest.approx(1.0, abs=1e-6)


def test_projection_keeps_the_mean_when_no_mass_is_clipped():
    z = support(51, -1.0, 1.0)
    p = jax.nn.softmax(jax.random.normal(jax.random.key(0), (51,)))
    projected = categorical_projection(0.05 + 0.5 * z, p, z)  # inside [-0.45, 0.55]
    assert float(projected @ z) == pytest.approx(float(0.05 + 0.5 * (p @ z)), abs=1e-6)


def _batch(seed: int, batch: int = 32, actions: int = 4, atoms: int = 11):
    rng = np.random.default_rng(seed)
    return dict(
        logits_tm1=rng.normal(size=(batch, actions, atoms)).astype(np.float32),
        a_tm1=rng.integers(0, actions, size=batch).astype(np.int32),
        r_t=rng.uniform(-1.5, 1.5, size=batch).astype(np.float32),  # some targets fall off the support
        discount_t=(rng.uniform(size=batch) * (rng.uniform(size=batch) > 0.2)).astype(np.float32),
        logits_t=rng.normal(size=(batch, actions, atoms)).astype(np.float32),
        q_t_selector=rng.normal(size=(batch, actions)).astype(np.float32),
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_loss_equals_rlax_categorical_q_learning(seed):
    b = _batch(seed)
    z = support(11, -1.0, 1.0)
    q_t_target = categorical_mean(jnp.asarray(b["logits_t"]), z)  # C51 picks the target net's own argmax
    ours = jax.vmap(categorical_q_td, in_axes=(0, 0, 0, 0, 0, 0, None))(
        b["logits_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["logits_t"], q_t_target, z
    )
    theirs = jax.vmap(rlax.categorical_q_learning, in_axes=(None, 0, 0, 0, 0, None, 0))(
        z, b["logits_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], z, b["logits_t"]
    )
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_double_loss_equals_rlax_categorical_double_q_learning(seed):
    b = _batch(seed)
    z = support(11, -1.0, 1.0)
    ours = jax.vmap(categorical_q_td, in_axes=(0, 0, 0, 0, 0, 0, None))(
        b["logits_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["logits_t"], b["q_t_selector"], z
    )
    theirs = jax.vmap(rlax.categorical_double_q_learning, in_axes=(None, 0, 0, 0, 0, None, 0, 0))(
        z, b["logits_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], z, b["logits_t"], b["q_t_selector"]
    )
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)


def test_loss_gradient_is_softmax_minus_target_at_the_action_only():
    b = _batch(3, batch=1)
    z = support(11, -1.0, 1.0)
    args = [jnp.asarray(b[k][0]) for k in ("logits_tm1", "a_tm1", "r_t", "discount_t", "logits_t", "q_t_selector")]
    grad = jax.grad(categorical_q_td)(*args, z)
    a = int(b["a_tm1"][0])
    p_t = jax.nn.softmax(args[4][jnp.argmax(args[5])])
    target = categorical_projection(args[2] + args[3] * z, p_t, z)
    np.testing.assert_allclose(grad[a], jax.nn.softmax(args[0][a]) - target, atol=1e-6)
    assert np.all(np.delete(np.asarray(grad), a, axis=0) == 0)
    assert np.all(jax.grad(categorical_q_td, argnums=4)(*args, z) == 0)  # no gradient into the target


@pytest.mark.parametrize("dueling", [False, True], ids=["plain", "dueling"])
def test_the_categorical_head_gives_logits_and_their_expected_q(dueling):
    network = make_network("mlp", (8,), dueling, "default", num_atoms=5, v_min=-2.0, v_max=2.0)
    obs = jax.random.normal(jax.random.key(1), (3, 6))
    params = network.init(jax.random.key(0), obs)
    logits = network.clone(logits=True).apply(params, obs)
    q = network.apply(params, obs)
    assert logits.shape == (3, 4, 5) and q.shape == (3, 4)
    np.testing.assert_allclose(q, (jax.nn.softmax(logits, -1) * jnp.linspace(-2, 2, 5)).sum(-1), atol=1e-6)
    if dueling:  # Rainbow's dueling logits: value + advantage - mean over actions, per atom
        inner = params["params"]
        h = jax.nn.relu(obs @ inner["Dense_0"]["kernel"] + inner["Dense_0"]["bias"])
        value = h @ inner["value"]["kernel"] + inner["value"]["bias"]  # (3, 5)
        adv = (h @ inner["advantage"]["kernel"] + inner["advantage"]["bias"]).reshape(3, 4, 5)
        np.testing.assert_allclose(logits, value[:, None] + adv - adv.mean(1, keepdims=True), atol=1e-5)


@pytest.mark.parametrize("atoms, v_min, v_max", [(3, -1.0, 1.0), (51, -1.0, 1.0), (11, -10.0, 10.0), (101, -1.0, 1.0)])
def test_the_shifted_projection_equals_the_general_one(atoms, v_min, v_max):
    """The scatter-add projection of ``r + discount * z`` (the one the loss uses) against the N x N
    weights: returns inside and outside the support, on an atom, discounts 0, tiny, 0.9 and 1."""
    z = support(atoms, v_min, v_max)
    rng = np.random.default_rng(atoms)
    cases = [(float(z[k]), d) for k in (0, atoms // 2, atoms - 1) for d in (0.0, 0.9)]
    cases += [(rng.uniform(2 * v_min, 2 * v_max), d) for d in (0.0, 1e-5, 0.3, 0.9, 1.0) for _ in range(8)]
    for r, d in cases:
        p = jax.nn.softmax(jnp.asarray(rng.normal(size=atoms) * 3, jnp.float32))
        general = categorical_projection(r + d * z, p, z)
        shifted = shifted_projection(jnp.float32(r), jnp.float32(d), p, z)
        np.testing.assert_allclose(shifted, general, atol=2e-5, err_msg=f"r={r}, discount={d}")
