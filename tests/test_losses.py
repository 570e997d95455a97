"""TD errors and losses: hand-computed values, agreement with rlax, terminal masking."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import rlax

from jaxplan.agents.losses import action_value, double_q_learning_td, q_learning_td, td_error, td_loss

# A small fixed batch, worked out by hand below.
#   q_tm1          a   r     discount   q_t (target net)   q_t selector (online net)
#   [1, 2, 3, 4]   1   0.5   0.9        [0, 4, 2, 1]       [5, 0, 1, 6]
#   [0, 0, 0, 0]   3   1.0   0.0        [9, 9, 9, 9]       [1, 2, 3, 4]   (terminal)
#   [2, -1, 0, 1]  0  -1.0   0.5        [-2, -3, -1, -4]   [0, 1, 0, 0]
Q_TM1 = np.array([[1, 2, 3, 4], [0, 0, 0, 0], [2, -1, 0, 1]], np.float32)
A_TM1 = np.array([1, 3, 0], np.int32)
R_T = np.array([0.5, 1.0, -1.0], np.float32)
DISCOUNT_T = np.array([0.9, 0.0, 0.5], np.float32)
Q_T = np.array([[0, 4, 2, 1], [9, 9, 9, 9], [-2, -3, -1, -4]], np.float32)
Q_T_SELECTOR = np.array([[5, 0, 1, 6], [1, 2, 3, 4], [0, 1, 0, 0]], np.float32)

# DQN: td = r + discount * max_a q_t[a] - q_tm1[a_tm1]
#   row 0: 0.5 + 0.9 * 4    - 2 = 2.1
#   row 1: 1.0 + 0.0 * 9    - 0 = 1.0   (terminal: no bootstrap)
#   row 2: -1.0 + 0.5 * -1  - 2 = -3.5
DQN_TD = np.array([2.1, 1.0, -3.5], np.float32)

# Double DQN: td = r + discount * q_t[argmax_a selector[a]] - q_tm1[a_tm1]
#   row 0: argmax [5, 0, 1, 6] = 3 -> q_t[3] = 1:   0.5 + 0.9 * 1  - 2 = -0.6
#   row 1: terminal:                                1.0 + 0        - 0 = 1.0
#   row 2: argmax [0, 1, 0, 0] = 1 -> q_t[1] = -3: -1.0 + 0.5 * -3 - 2 = -4.5
DOUBLE_TD = np.array([-0.6, 1.0, -4.5], np.float32)

BATCH_DQN = jax.vmap(q_learning_td)
BATCH_DOUBLE = jax.vmap(double_q_learning_td)
BATCH_TD = jax.vmap(td_error, in_axes=(0, 0, 0, 0, 0, 0, None))


def _random_batch(seed, batch=64, actions=4):
    rng = np.random.default_rng(seed)
    return dict(
        q_tm1=rng.normal(size=(batch, actions)).astype(np.float32),
        a_tm1=rng.integers(0, actions, size=batch).astype(np.int32),
        r_t=rng.normal(size=batch).astype(np.float32),
        discount_t=(rng.uniform(size=batch) * (rng.uniform(size=batch) > 0.2)).astype(np.float32),
        q_t_value=rng.normal(size=(batch, actions)).astype(np.float32),
        q_t_selector=rng.normal(size=(batch, actions)).astype(np.float32),
    )


def test_q_learning_td_matches_hand_computed_values():
    td = BATCH_DQN(Q_TM1, A_TM1, R_T, DISCOUNT_T, Q_T)
    np.testing.assert_allclose(td, DQN_TD, rtol=1e-6, atol=1e-6)


def test_double_q_learning_td_matches_hand_computed_values():
    td = BATCH_DOUBLE(Q_TM1, A_TM1, R_T, DISCOUNT_T, Q_T, Q_T_SELECTOR)
    np.testing.assert_allclose(td, DOUBLE_TD, rtol=1e-6, atol=1e-6)


def test_double_target_uses_selector_argmax_not_value_argmax():
    # The value net prefers action 0, the selector action 2: the target must read value[2].
    td = double_q_learning_td(
        jnp.zeros(4),
        jnp.int32(0),
        jnp.float32(0.0),
        jnp.float32(1.0),
        jnp.array([10.0, 0, 3, 0]),
        jnp.array([0, 0, 1.0, 0]),
    )
    assert float(td) == pytest.approx(3.0)


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_q_learning_td_equals_rlax(seed, use_jit):
    b = _random_batch(seed)
    ours = BATCH_DQN
    theirs = jax.vmap(rlax.q_learning)  # rlax: (q_tm1, a_tm1, r_t, discount_t, q_t)
    if use_jit:
        ours, theirs = jax.jit(ours), jax.jit(theirs)
    args = (b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"])
    np.testing.assert_allclose(ours(*args), theirs(*args), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_double_q_learning_td_equals_rlax(seed, use_jit):
    b = _random_batch(seed)
    ours = BATCH_DOUBLE
    # rlax: (q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector); value = target net.
    theirs = jax.vmap(rlax.double_q_learning)
    if use_jit:
        ours, theirs = jax.jit(ours), jax.jit(theirs)
    args = (b["q_tm1"], b["a_tm1"], b["r_t"], b["discount_t"], b["q_t_value"], b["q_t_selector"])
    np.testing.assert_allclose(ours(*args), theirs(*args), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("double", [False, True])
def test_td_error_flag_selects_dqn_or_double(double):
    expected = DOUBLE_TD if double else DQN_TD
    td = BATCH_TD(Q_TM1, A_TM1, R_T, DISCOUNT_T, Q_T, Q_T_SELECTOR, double)
    np.testing.assert_allclose(td, expected, rtol=1e-6, atol=1e-6)


def test_td_error_flag_can_be_traced():
    fn = jax.jit(BATCH_TD)
    args = (Q_TM1, A_TM1, R_T, DISCOUNT_T, Q_T, Q_T_SELECTOR)
    np.testing.assert_allclose(fn(*args, jnp.array(False)), DQN_TD, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(fn(*args, jnp.array(True)), DOUBLE_TD, rtol=1e-6, atol=1e-6)


def test_terminal_transitions_do_not_bootstrap():
    b = _random_batch(3)
    huge = np.full_like(b["q_t_value"], 1e6)
    zero = np.zeros_like(b["discount_t"])
    expected = b["r_t"] - b["q_tm1"][np.arange(len(b["a_tm1"])), b["a_tm1"]]
    for double in (False, True):
        td = BATCH_TD(b["q_tm1"], b["a_tm1"], b["r_t"], zero, huge, huge, double)
        np.testing.assert_allclose(td, expected, rtol=1e-6, atol=1e-6)


def test_td_error_gradient_flows_only_through_q_tm1():
    b = _random_batch(4, batch=8)

    def loss(q_tm1, q_t):
        return jnp.sum(BATCH_TD(q_tm1, b["a_tm1"], b["r_t"], b["discount_t"], q_t, q_t, True) ** 2)

    g_tm1, g_t = jax.grad(loss, argnums=(0, 1))(b["q_tm1"], b["q_t_value"])
    assert np.all(np.asarray(g_t) == 0.0)
    # Only the taken action's entry of q_tm1 gets a gradient.
    taken = np.zeros_like(b["q_tm1"], bool)
    taken[np.arange(8), b["a_tm1"]] = True
    assert np.all(np.asarray(g_tm1)[~taken] == 0.0)
    assert np.all(np.asarray(g_tm1)[taken] != 0.0)


def test_action_value_is_indexing_in_value_and_gradient():
    """Q_TM1 at A_TM1 (by hand: 2, 0, 2), infinities in the other actions included; the gradient
    of a weighted sum is each weight at its row's action, 0 elsewhere (what indexing's is)."""
    np.testing.assert_array_equal(action_value(jnp.asarray(Q_TM1), jnp.asarray(A_TM1)), [2.0, 0.0, 2.0])
    q_inf = Q_TM1.copy()
    q_inf[0, 0], q_inf[2, 3] = np.inf, -np.inf
    np.testing.assert_array_equal(action_value(jnp.asarray(q_inf), jnp.asarray(A_TM1)), [2.0, 0.0, 2.0])
    b = _random_batch(5, batch=8)
    w = jnp.arange(1.0, 9.0)
    got = jax.grad(lambda q: jnp.sum(w * action_value(q, b["a_tm1"])))(b["q_tm1"])
    want = jax.grad(lambda q: jnp.sum(w * q[jnp.arange(8), b["a_tm1"]]))(b["q_tm1"])
    np.testing.assert_array_equal(got, want)
    assert np.asarray(got)[np.arange(8), b["a_tm1"]].tolist() == list(range(1, 9))


def test_td_loss_mse_is_mean_squared_td():
    td = jnp.array([2.1, 1.0, -3.5, 0.0])
    # (4.41 + 1 + 12.25 + 0) / 4 = 4.415
    assert float(td_loss(td, "mse")) == pytest.approx(4.415, rel=1e-6)
    rand = jax.random.normal(jax.random.key(0), (100,)) * 3
    np.testing.assert_allclose(td_loss(rand, "mse"), jnp.mean(rand**2), rtol=1e-6)


def test_td_loss_huber_matches_optax():
    td = jnp.array([2.1, 1.0, -3.5, 0.0, 0.5])
    # delta 1: 0.5 x^2 for |x| <= 1, |x| - 0.5 beyond:
    # (1.6 + 0.5 + 3.0 + 0 + 0.125) / 5 = 1.045
    assert float(td_loss(td, "huber")) == pytest.approx(1.045, rel=1e-6)
    rand = jax.random.normal(jax.random.key(1), (100,)) * 3
    np.testing.assert_allclose(td_loss(rand, "huber"), jnp.mean(optax.huber_loss(rand, delta=1.0)), rtol=1e-6)


def test_td_loss_rejects_unknown_kind():
    with pytest.raises(ValueError, match="loss"):
        td_loss(jnp.zeros(3), "l1")
