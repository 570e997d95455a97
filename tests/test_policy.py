"""The epsilon-greedy actor and its linear schedule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.policy import epsilon_greedy, epsilon_greedy_uniform, greedy_action, linear_epsilon

N = 8000
KEYS = jax.random.split(jax.random.key(0), N)
EPS_GREEDY = jax.jit(jax.vmap(epsilon_greedy, in_axes=(0, None, None)))
GREEDY = jax.jit(jax.vmap(greedy_action, in_axes=(0, None)))
CHI2_3DOF_P001 = 16.27


def _counts(actions):
    return np.bincount(np.asarray(actions), minlength=4)


def _chi2_uniform(counts):
    expected = counts.sum() / len(counts)
    return float(((counts - expected) ** 2 / expected).sum())


def test_epsilon_zero_is_greedy():
    q = jnp.array([0.1, -2.0, 0.7, 0.69])
    actions = EPS_GREEDY(KEYS, q, 0.0)
    assert actions.dtype == jnp.int32
    np.testing.assert_array_equal(actions, 2)


def test_epsilon_one_is_uniform():
    q = jnp.array([0.1, -2.0, 5.0, 0.69])
    counts = _counts(EPS_GREEDY(KEYS, q, 1.0))
    assert counts.sum() == N and np.all(counts > 0)
    assert _chi2_uniform(counts) < CHI2_3DOF_P001


def test_intermediate_epsilon_mixes_greedy_and_uniform():
    # P(greedy action) = (1 - eps) + eps / 4 = 0.775 at eps = 0.3; others eps / 4 = 0.075.
    q = jnp.array([0.0, 1.0, 0.0, 0.0])
    counts = _counts(EPS_GREEDY(KEYS, q, 0.3))
    np.testing.assert_allclose(counts / N, [0.075, 0.775, 0.075, 0.075], atol=0.015)


def test_random_tie_breaking_covers_all_tied_actions():
    counts = _counts(GREEDY(KEYS, jnp.zeros(4)))  # a zero Q table: all four tied
    assert np.all(counts > 0)
    assert _chi2_uniform(counts) < CHI2_3DOF_P001
    # Two tied maxima: only those two, about half each.
    counts = _counts(GREEDY(KEYS, jnp.array([0.5, 1.0, -1.0, 1.0])))
    assert counts[0] == counts[2] == 0
    assert counts[1] / N == pytest.approx(0.5, abs=0.03)
    assert counts[3] / N == pytest.approx(0.5, abs=0.03)


def test_greedy_with_a_unique_maximum_is_deterministic():
    np.testing.assert_array_equal(GREEDY(KEYS[:100], jnp.array([0.0, 0.0, 0.0, 1e-6])), 3)


def test_linear_epsilon_at_start_middle_end_and_past_end():
    eps = jax.jit(linear_epsilon)
    start, end, decay = 1.0, 0.1, 1000.0
    assert float(eps(0, start, end, decay)) == pytest.approx(1.0)
    assert float(eps(500, start, end, decay)) == pytest.approx(0.55)
    assert float(eps(250, start, end, decay)) == pytest.approx(0.775)
    assert float(eps(1000, start, end, decay)) == pytest.approx(0.1)
    assert float(eps(5000, start, end, decay)) == pytest.approx(0.1)
    steps = jnp.arange(0, 2001, 50)
    values = np.asarray(jax.vmap(eps, in_axes=(0, None, None, None))(steps, start, end, decay))
    assert np.all(np.diff(values) <= 1e-7)  # never rises
    assert values.min() == pytest.approx(0.1)


def test_linear_epsilon_constant_schedule_and_one_step_decay():
    # The paper's fixed epsilon (start == end, decay 1 step) is constant from step 0.
    for step in (0, 1, 100):
        assert float(linear_epsilon(step, 0.1, 0.1, 1.0)) == pytest.approx(0.1)
    assert float(linear_epsilon(1, 1.0, 0.0, 1.0)) == pytest.approx(0.0)
    assert float(linear_epsilon(0, 1.0, 0.0, 0.0)) == pytest.approx(1.0)  # decay 0 treated as 1: no nan


def test_epsilon_greedy_is_epsilon_greedy_uniform_of_one_uniform_draw():
    q = jnp.array([0.3, 0.3, -1.0, 0.1])
    for eps in (0.0, 0.4, 1.0):
        via_key = EPS_GREEDY(KEYS[:500], q, eps)
        u = jax.vmap(lambda k: jax.random.uniform(k, (6,)))(KEYS[:500])
        via_u = jax.vmap(epsilon_greedy_uniform, in_axes=(0, None, None))(u, q, eps)
        np.testing.assert_array_equal(via_key, via_u)


def test_epsilon_greedy_uniform_reads_coin_action_and_tie_noise():
    q = jnp.array([1.0, 1.0, 0.0, 0.0])
    # coin 0.9 >= eps 0.5: greedy; the tie between actions 0 and 1 goes to the larger noise.
    assert int(epsilon_greedy_uniform(jnp.array([0.9, 0.0, 0.1, 0.8, 0.99, 0.99]), q, 0.5)) == 1
    # coin 0.2 < eps 0.5: the random action floor(0.6 * 4) = 2.
    assert int(epsilon_greedy_uniform(jnp.array([0.2, 0.6, 0.1, 0.8, 0.0, 0.0]), q, 0.5)) == 2
