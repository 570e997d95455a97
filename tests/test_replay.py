"""The circular replay buffer: wrap-around, saturation, sampling only filled slots."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.replay import (
    Transition,
    importance_weights,
    n_step_gather,
    prioritized_slots,
    replay_add,
    replay_gather,
    replay_init,
    replay_sample,
    sample_slots,
    update_priorities,
)

ADD = jax.jit(replay_add)
SAMPLE = jax.jit(replay_sample, static_argnums=2)


def _marked(i: int) -> Transition:
    """A transition whose every field carries the marker ``i``."""
    return Transition(
        obs=jnp.full((2,), i, jnp.float32),
        action=jnp.int32(i),
        reward=jnp.float32(i),
        next_obs=jnp.full((2,), -i, jnp.float32),
        terminated=jnp.array(i % 2 == 1),
    )


def test_empty_buffer_has_capacity_slots_and_nothing_filled():
    buf = replay_init(7, (3, 3, 4))
    assert buf.capacity == 7
    assert buf.data.obs.shape == buf.data.next_obs.shape == (7, 3, 3, 4)
    assert buf.data.action.shape == (7,) and buf.data.action.dtype == jnp.int32
    assert buf.data.terminated.dtype == jnp.bool_
    assert int(buf.ptr) == 0 and int(buf.size) == 0


def test_wrap_around_overwrites_the_oldest_entry():
    buf = replay_init(3, (2,))
    sizes, ptrs = [], []
    for i in range(5):
        buf = ADD(buf, _marked(i))
        sizes.append(int(buf.size))
        ptrs.append(int(buf.ptr))
    assert sizes == [1, 2, 3, 3, 3]  # saturates at capacity
    assert ptrs == [1, 2, 0, 1, 2]
    # Markers 0 and 1 (the oldest) were overwritten by 3 and 4; 2 survives in slot 2.
    np.testing.assert_array_equal(buf.data.action, [3, 4, 2])
    np.testing.assert_array_equal(buf.data.reward, [3.0, 4.0, 2.0])
    np.testing.assert_array_equal(buf.data.obs, [[3, 3], [4, 4], [2, 2]])
    np.testing.assert_array_equal(buf.data.next_obs, [[-3, -3], [-4, -4], [-2, -2]])
    np.testing.assert_array_equal(buf.data.terminated, [True, False, False])
    # The next write lands on slot 2, the oldest remaining entry (marker 2).
    buf = ADD(buf, _marked(5))
    np.testing.assert_array_equal(buf.data.action, [3, 4, 5])
    assert int(buf.ptr) == 0 and int(buf.size) == 3


def test_size_saturates_at_capacity_under_a_scan():
    def body(buf, i):
        return replay_add(buf, _marked(i)), buf.size

    buf, sizes = jax.jit(lambda b: jax.lax.scan(body, b, jnp.arange(25)))(replay_init(10, (2,)))
    np.testing.assert_array_equal(sizes, np.minimum(np.arange(25), 10))
    assert int(buf.size) == 10 and int(buf.ptr) == 25 % 10
    # The buffer holds exactly the 10 newest markers, 15..24.
    assert sorted(np.asarray(buf.data.action).tolist()) == list(range(15, 25))


def test_sampling_never_returns_an_unfilled_slot():
    buf = replay_init(100, (2,))
    buf = ADD(buf, _marked(7))
    buf = ADD(buf, _marked(9))
    seen = set()
    for k in jax.random.split(jax.random.key(0), 20):
        batch = SAMPLE(buf, k, 500)
        actions = np.asarray(batch.action)
        assert set(actions.tolist()) <= {7, 9}
        # Every field of a sampled row comes from the same slot.
        np.testing.assert_array_equal(batch.reward, actions.astype(np.float32))
        np.testing.assert_array_equal(batch.obs, np.repeat(actions[:, None], 2, 1).astype(np.float32))
        np.testing.assert_array_equal(batch.next_obs, -batch.obs)
        seen |= set(actions.tolist())
    assert seen == {7, 9}  # both filled slots get drawn


def test_sampling_is_uniform_over_the_filled_part_of_a_full_buffer():
    buf = replay_init(8, (2,))
    for i in range(11):  # wraps: holds markers 3..10
        buf = ADD(buf, _marked(i))
    batch = SAMPLE(buf, jax.random.key(1), 8000)
    counts = np.bincount(np.asarray(batch.action), minlength=11)
    assert counts[:3].sum() == 0
    expected = 1000.0
    chi2 = float(((counts[3:] - expected) ** 2 / expected).sum())
    assert chi2 < 24.3  # chi-square, 7 dof, p = 0.001


def test_sample_has_batch_leading_axis():
    buf = replay_init(5, (4, 4, 4))
    buf = ADD(buf, Transition(jnp.ones((4, 4, 4)), 1, 0.5, jnp.ones((4, 4, 4)), False))
    batch = SAMPLE(buf, jax.random.key(2), 3)
    assert batch.obs.shape == (3, 4, 4, 4)
    assert batch.action.shape == batch.reward.shape == batch.terminated.shape == (3,)


def test_sample_slots_and_gather_match_replay_sample():
    buf = replay_init(10, (2,))
    for i in range(6):
        buf = ADD(buf, _marked(i))
    key = jax.random.key(3)
    batch = SAMPLE(buf, key, 64)
    slots = sample_slots(key, buf.size, (64,))
    assert int(slots.min()) >= 0 and int(slots.max()) < 6
    got = replay_gather(buf, slots)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(batch), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(got.action, slots)  # slot i holds the transition marked i


# --------------------------------------------------------------------------- n-step transitions

GAMMA = 0.9
N_STEP = jax.jit(n_step_gather, static_argnums=2)


def _trajectory_buffer(rewards, terminated, done, capacity=None, obs_of=lambda t: t):
    """A buffer with episode ends holding steps t = 0..T-1 (obs t, next_obs t + 0.5)."""
    capacity = capacity or len(rewards)
    buf = replay_init(capacity, (1,), episode_ends=True)
    for t, (r, term, d) in enumerate(zip(rewards, terminated, done, strict=True)):
        step = Transition(
            obs=jnp.full((1,), obs_of(t), jnp.float32),
            action=jnp.int32(t % 4),
            reward=jnp.float32(r),
            next_obs=jnp.full((1,), obs_of(t) + 0.5, jnp.float32),
            terminated=jnp.array(term),
            done=jnp.array(d),
        )
        buf = ADD(buf, step)
    return buf


def test_one_step_gather_is_the_one_step_transition():
    rewards = [0.0, 1.0, -1.0, 0.5, 0.0]
    term = [False, True, False, True, False]
    buf = _trajectory_buffer(rewards, term, term)
    slots = jnp.arange(5)
    nb = N_STEP(buf, slots, 1, jnp.float32(GAMMA))
    one = replay_gather(buf, slots)
    np.testing.assert_array_equal(nb.reward, one.reward)
    np.testing.assert_array_equal(nb.next_obs, one.next_obs)
    np.testing.assert_array_equal(nb.discount, GAMMA * (1.0 - np.asarray(term, np.float32)))
    np.testing.assert_array_equal(nb.steps, 1)


def test_n_step_targets_by_hand():
    # steps 0..5; step 2 terminates (an episode end), step 4 is truncated (an end, not terminal)
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    term = [False, False, True, False, False, False]
    done = [False, False, True, False, True, False]
    buf = _trajectory_buffer(rewards, term, done, capacity=8)
    nb = N_STEP(buf, jnp.arange(6), 3, jnp.float32(GAMMA))
    g = GAMMA
    np.testing.assert_allclose(
        nb.reward, [1 + g * 2 + g * g * 3, 2 + g * 3, 3, 4 + g * 5, 5, 6], rtol=1e-6
    )  # each stops at its episode's end; step 5 is the newest written step
    np.testing.assert_array_equal(nb.steps, [3, 2, 1, 2, 1, 1])
    np.testing.assert_allclose(nb.discount, [0.0, 0.0, 0.0, g * g, g, g], rtol=1e-6)  # truncation bootstraps
    np.testing.assert_array_equal(nb.next_obs[:, 0], [2.5, 2.5, 2.5, 4.5, 4.5, 5.5])
    np.testing.assert_array_equal(nb.obs[:, 0], np.arange(6))


def _rlax_returns(rewards, term, values, n):
    import rlax

    discount = GAMMA * (1.0 - np.asarray(term, np.float32))
    return np.asarray(rlax.n_step_bootstrapped_returns(jnp.asarray(rewards), jnp.asarray(discount), values, n))


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("capacity", [None, 13])  # 13: the buffer wrapped (the oldest 7 steps gone)
def test_n_step_targets_equal_rlax(n, capacity):
    rng = np.random.default_rng(n)
    t_len = 20
    rewards = rng.normal(size=t_len).astype(np.float32)
    term = rng.random(t_len) < 0.2  # terminal steps end episodes (rlax: a zero discount)
    buf = _trajectory_buffer(rewards, term, term, capacity=capacity, obs_of=float)
    values = jnp.asarray(rng.normal(size=t_len).astype(np.float32))  # V(s_{t+1}) of step t
    first = t_len - (capacity or t_len)  # the oldest step still in the buffer
    slots = jnp.arange(first, t_len) % buf.capacity
    nb = N_STEP(buf, slots, n, jnp.float32(GAMMA))
    last = (np.asarray(nb.next_obs[:, 0]) - 0.5).astype(int)  # the step whose next_obs bootstraps
    ours = np.asarray(nb.reward) + np.asarray(nb.discount) * np.asarray(values)[last]
    theirs = _rlax_returns(rewards, term, values, n)[first:]
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)


def test_n_step_gather_needs_episode_ends():
    with pytest.raises(ValueError, match="episode_ends=True"):
        n_step_gather(replay_init(4, (1,)), jnp.arange(2), 3, jnp.float32(GAMMA))


# --------------------------------------------------------------------------- prioritized replay


def _prioritized(priorities, capacity=8):
    """A prioritized buffer with ``len(priorities)`` transitions at those priorities (** alpha)."""
    buf = replay_init(capacity, (1,), prioritized=True)
    for i in range(len(priorities)):
        buf = ADD(buf, Transition(jnp.full((1,), i, jnp.float32), jnp.int32(0), jnp.float32(0), jnp.zeros(1), False))
    priority = jnp.zeros(capacity).at[: len(priorities)].set(jnp.asarray(priorities, jnp.float32))
    return buf.replace(priority=priority)


def test_prioritized_sampling_frequencies_match_the_priorities():
    from scipy.stats import chisquare

    priorities = np.array([1.0, 2.0, 3.0, 4.0, 0.5, 1.5])  # slots 6 and 7 unwritten
    buf = _prioritized(priorities)
    n = 200_000
    u = jax.random.uniform(jax.random.key(7), (n,))
    slots = np.asarray(jax.jit(prioritized_slots)(buf, u))
    counts = np.bincount(slots, minlength=8)
    assert counts[6:].sum() == 0  # never an unwritten slot
    expected = n * priorities / priorities.sum()
    stat, p_value = chisquare(counts[:6], expected)
    assert p_value > 1e-3, (counts[:6], expected.round(), stat)


def test_importance_weights_worked_example():
    buf = _prioritized([1.0, 2.0, 3.0, 4.0])  # P = 0.1, 0.2, 0.3, 0.4 over N = 4 filled slots
    w = importance_weights(buf, jnp.asarray([0, 3, 1]), jnp.float32(0.5))
    # (N P) ** -0.5 = 0.4 ** -0.5, 1.6 ** -0.5, 0.8 ** -0.5 = 1.5811, 0.7906, 1.1180; / the largest
    np.testing.assert_allclose(w, [1.0, 0.5, (0.8 / 0.4) ** -0.5], rtol=1e-6)
    np.testing.assert_allclose(importance_weights(buf, jnp.asarray([0, 3]), jnp.float32(0.0)), [1.0, 1.0])


def test_priorities_follow_td_errors_and_new_transitions_get_the_largest():
    buf = replay_init(4, (1,), prioritized=True)
    step = Transition(jnp.zeros(1), jnp.int32(0), jnp.float32(0), jnp.zeros(1), False)
    buf = ADD(ADD(buf, step), step)
    np.testing.assert_array_equal(buf.priority, [1.0, 1.0, 0.0, 0.0])  # at max_priority, 1 at first
    buf = update_priorities(buf, jnp.asarray([0, 1]), jnp.asarray([0.5, -3.0]), 0.5)
    np.testing.assert_allclose(buf.priority[:2], [(0.5 + 1e-6) ** 0.5, (3.0 + 1e-6) ** 0.5], rtol=1e-6)
    assert float(buf.max_priority) == pytest.approx(3.0**0.5)
    buf = ADD(buf, step)
    assert float(buf.priority[2]) == float(buf.max_priority)
    uniform = replay_init(4, (1,))
    assert uniform.priority is None and uniform.max_priority is None  # no leaves without it
