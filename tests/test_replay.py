"""The circular replay buffer: wrap-around, saturation, sampling only filled slots."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.agents.replay import Transition, replay_add, replay_gather, replay_init, replay_sample, sample_slots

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
