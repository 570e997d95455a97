"""The grid-world env: scripted walks, a differential test against a plain-Python reference,
hypothesis properties, jit/vmap and the gymnax contract."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_env as ref
import strategies
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxplan.env import (
    Box,
    Discrete,
    GridMap,
    GridWorld,
    constants,
    make,
    make_env_params,
    make_params,
    observation_shape,
    random_params,
)

OBS_MODES = ("offset", "onehot", "grid")


@functools.cache
def rollout_fn(obs_mode: str):
    """A jitted ``(params, actions, explore, greedy, key) -> (obs0, state0, trajectory)``.

    Step t takes ``actions[t]`` where ``explore[t]``, else ``greedy[pos]``; the trajectory holds
    every output of ``env.step`` stacked over time (the state as ``pos`` and ``time``).
    """
    env = GridWorld(obs_mode)

    def run(params, actions, explore, greedy, key):
        key_reset, key_steps = jax.random.split(key)
        obs0, state0 = env.reset(key_reset, params)

        def body(state, xs):
            action, explore_t, key_t = xs
            action = jnp.where(explore_t, action, greedy[state.pos[0], state.pos[1]])
            obs, state, reward, terminated, truncated, info = env.step(key_t, state, action, params)
            out = {
                "action": action,
                "obs": obs,
                "pos": state.pos,
                "time": state.time,
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
                "final_obs": info["final_observation"],
                "final_pos": info["final_pos"],
                "bumped": info["bumped"],
                "reached_goal": info["reached_goal"],
                "hit_hazard": info["hit_hazard"],
            }
            return state, out

        keys = jax.random.split(key_steps, actions.shape[0])
        _, traj = jax.lax.scan(body, state0, (actions, explore, keys))
        return obs0, state0, traj

    return jax.jit(run)


def rollout(params, actions, obs_mode="offset", explore=None, greedy=None, key=0):
    """``rollout_fn`` on numpy inputs; returns numpy (obs0, pos0, trajectory)."""
    actions = np.asarray(actions, np.int32)
    explore = np.ones(actions.shape, bool) if explore is None else np.asarray(explore)
    greedy = np.zeros(params.cells.shape[-2:], np.int32) if greedy is None else np.asarray(greedy, np.int32)
    obs0, state0, traj = rollout_fn(obs_mode)(params, actions, explore, greedy, jax.random.key(key))
    return np.asarray(obs0), np.asarray(state0.pos), jax.tree.map(np.asarray, traj)


def assert_matches_reference(traj: dict, want: dict, label: str):
    """Every field of a JAX trajectory equals the reference's; names the first differing step."""
    for field, expected in want.items():
        if field == "action" and field not in traj:
            continue
        got = traj[field]
        assert got.shape == expected.shape, f"{label}: {field} shape {got.shape} != {expected.shape}"
        bad = ~np.isclose(got, expected, rtol=1e-6, atol=1e-6) if got.dtype.kind == "f" else got != expected
        bad = bad.reshape(bad.shape[0], -1).any(axis=1)
        if bad.any():
            t = int(np.argmax(bad))
            pytest.fail(f"{label}: {field} differs first at step {t}: jax {got[t]!r}, reference {expected[t]!r}")


@functools.cache
def _random_batch_fn(shape):
    return jax.jit(jax.vmap(lambda key, wall, hazard: random_params(key, shape, wall, hazard)))


RANDOM_BATCH = 16  # always generated in batches of this size, so each shape compiles once


def random_maps(seed, shape, n, wall=0.2, hazard=0.1, max_steps=100, **rewards):
    """A batch of ``n`` (<= 16) random maps of ``shape`` (one compile per shape), with the given settings."""
    keys = jax.random.split(jax.random.key(seed), RANDOM_BATCH)
    walls, hazards = jnp.full(RANDOM_BATCH, wall, jnp.float32), jnp.full(RANDOM_BATCH, hazard, jnp.float32)
    batch = jax.tree.map(lambda x: x[:n], _random_batch_fn(shape)(keys, walls, hazards))
    fields = {"max_steps": jnp.full(n, max_steps, jnp.int32)}
    fields.update({field: jnp.full(n, value, jnp.float32) for field, value in rewards.items()})
    return batch.replace(**fields)


def unbatch(tree, i):
    """Element ``i`` of a batched pytree."""
    return jax.tree.map(lambda x: x[i], tree)


def as_grid_map(params, name="random") -> GridMap:
    """An (unbatched) ``EnvParams`` layout as a numpy ``GridMap``."""
    return GridMap(
        cells=np.asarray(params.cells),
        start=tuple(np.asarray(params.start).tolist()),
        goal=tuple(np.asarray(params.goal).tolist()),
        name=name,
    )


# --------------------------------------------------------------------------- scripted walks


def test_constants__cell_codes_and_action_order_are_the_documented_ones():
    assert (constants.EMPTY, constants.WALL, constants.HAZARD, constants.GOAL) == (
        ref.EMPTY,
        ref.WALL,
        ref.HAZARD,
        ref.GOAL,
    )
    assert constants.ACTION_NAMES == ("up", "down", "left", "right")
    np.testing.assert_array_equal(constants.MOVES, np.array(ref.DELTAS))
    assert constants.NUM_ACTIONS == 4


def walk(map_text, actions, obs_mode="offset", **overrides):
    """Scripted walk on an ASCII map via the public ``make``; returns (obs0, pos0, trajectory)."""
    _, params = make(map_text, obs_mode=obs_mode, **overrides)
    return rollout(params, actions, obs_mode)


UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def test_step__each_action_moves_one_cell_in_its_direction():
    _, _, traj = walk("...\n.S.\n..G", [UP, DOWN, DOWN, LEFT, RIGHT, RIGHT])
    # From (1,1): up to (0,1), down to (1,1), down to (2,1), left to (2,0), right to (2,1), right onto G.
    np.testing.assert_array_equal(traj["final_pos"], [[0, 1], [1, 1], [2, 1], [2, 0], [2, 1], [2, 2]])


def test_step__agent_stays_put_when_moving_into_wall():
    _, _, traj = walk("S#G\n...", [RIGHT, RIGHT], reward_bump=-0.5)
    np.testing.assert_array_equal(traj["final_pos"], [[0, 0], [0, 0]])
    assert traj["bumped"].all()
    np.testing.assert_allclose(traj["reward"], [-0.5, -0.5])
    assert not traj["terminated"].any()


def test_step__agent_stays_put_when_moving_off_the_grid_on_every_side():
    _, _, traj = walk("S.\n.G", [UP, LEFT], reward_bump=-0.25, reward_step=-0.01)
    np.testing.assert_array_equal(traj["final_pos"], [[0, 0], [0, 0]])
    assert traj["bumped"].all()
    np.testing.assert_allclose(traj["reward"], [-0.26, -0.26], rtol=1e-6)
    _, _, traj = walk("G.\n.S", [DOWN, RIGHT])
    np.testing.assert_array_equal(traj["final_pos"], [[1, 1], [1, 1]])
    np.testing.assert_array_equal(traj["reward"], [0.0, 0.0])  # paper default: a bump costs nothing


def test_step__entering_the_goal_rewards_terminates_and_resets():
    obs0, pos0, traj = walk("S.G", [RIGHT, RIGHT, RIGHT], obs_mode="onehot")
    np.testing.assert_array_equal(traj["reward"], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(traj["terminated"], [False, True, False])
    assert not traj["truncated"].any()
    np.testing.assert_array_equal(traj["final_pos"][1], [0, 2])
    np.testing.assert_array_equal(traj["final_obs"][1], [0, 0, 1])  # the goal cell, before the reset
    np.testing.assert_array_equal(traj["obs"][1], obs0)  # after the reset: the start
    np.testing.assert_array_equal(traj["pos"][1], pos0)
    assert traj["time"][1] == 0 and traj["reached_goal"][1] and not traj["hit_hazard"][1]
    np.testing.assert_array_equal(traj["final_pos"][2], [0, 1])  # the next episode starts at S


def test_step__entering_a_hazard_penalises_and_terminates():
    _, _, traj = walk("SX\n.G", [RIGHT], reward_step=-0.1)
    np.testing.assert_allclose(traj["reward"], [-1.1], rtol=1e-6)
    assert traj["terminated"][0] and traj["hit_hazard"][0] and not traj["reached_goal"][0]
    np.testing.assert_array_equal(traj["pos"][0], [0, 0])


def test_step__custom_goal_and_hazard_rewards_are_used():
    _, _, traj = walk("XS.G", [RIGHT, RIGHT, LEFT], reward_goal=5.0, reward_hazard=-3.0, reward_step=-0.5)
    np.testing.assert_allclose(traj["reward"], [-0.5, 4.5, -3.5])
    np.testing.assert_array_equal(traj["terminated"], [False, True, True])


def test_step__time_limit_truncates_and_does_not_terminate():
    _, _, traj = walk("S..\n..G", [LEFT] * 7, max_steps=3)
    np.testing.assert_array_equal(traj["truncated"], [False, False, True, False, False, True, False])
    assert not traj["terminated"].any()
    np.testing.assert_array_equal(traj["time"], [1, 2, 0, 1, 2, 0, 1])


def test_step__terminating_on_the_last_allowed_step_is_not_a_truncation():
    _, _, traj = walk("S.G", [RIGHT, RIGHT], max_steps=2)
    np.testing.assert_array_equal(traj["terminated"], [False, True])
    np.testing.assert_array_equal(traj["truncated"], [False, False])


def test_step__max_steps_one_truncates_every_non_terminal_step():
    _, _, traj = walk("S.G", [RIGHT, LEFT, RIGHT, RIGHT], max_steps=1)
    np.testing.assert_array_equal(traj["truncated"], [True, True, True, True])
    np.testing.assert_array_equal(traj["final_pos"], [[0, 1], [0, 0], [0, 1], [0, 1]])


def test_observation__offset_is_agent_minus_goal_over_grid_size():
    env, params = make("tutorial-4x4", obs_mode="offset")
    obs, _ = jax.jit(env.reset)(jax.random.key(0), params)
    np.testing.assert_allclose(obs, [-0.5, -0.5])  # the tutorial's start observation
    # On a non-square map rows divide by H and columns by W (no transpose).
    _, params = make("S....\n....G", obs_mode="offset")  # 2x5, goal (1, 4)
    obs, _ = jax.jit(env.reset)(jax.random.key(0), params)
    np.testing.assert_allclose(obs, [-1 / 2, -4 / 5], rtol=1e-6)


def test_observation__onehot_marks_the_row_major_cell():
    _, params = make("...\n..S\nG..", obs_mode="onehot")
    obs, _ = GridWorld("onehot").reset(jax.random.key(0), params)
    np.testing.assert_array_equal(obs, np.eye(9)[1 * 3 + 2])


def test_observation__grid_channels_are_wall_hazard_goal_agent():
    _, params = make("S.\n#G\nX.", obs_mode="grid")
    obs, _ = GridWorld("grid").reset(jax.random.key(0), params)
    assert obs.shape == (3, 2, 4) and obs.dtype == jnp.float32
    assert constants.GRID_CHANNELS == ("wall", "hazard", "goal", "agent")
    np.testing.assert_array_equal(obs[..., 0], [[0, 0], [1, 0], [0, 0]])
    np.testing.assert_array_equal(obs[..., 1], [[0, 0], [0, 0], [1, 0]])
    np.testing.assert_array_equal(obs[..., 2], [[0, 0], [0, 1], [0, 0]])
    np.testing.assert_array_equal(obs[..., 3], [[1, 0], [0, 0], [0, 0]])


# --------------------------------------------------------------------------- differential test

# (label, map or (key, shape, wall density, hazard density), settings, probability of a random action)
REFERENCE_CASES = [
    ("paper-5x5", "paper-5x5", {}, 0.6),
    ("tutorial-4x4", "tutorial-4x4", {"max_steps": 7, "reward_step": -0.01, "reward_bump": -0.1}, 0.6),
    ("corridor-1x4", "corridor-1x4", {"max_steps": 5, "reward_bump": -0.5}, 0.7),
    ("maze-10x10", "maze-10x10", {"max_steps": 30, "reward_step": -0.05}, 0.3),
    ("rooms-16x16", "rooms-16x16", {"max_steps": 45, "reward_goal": 2.0, "reward_hazard": -3.0}, 0.25),
    ("random-6x6", (1, (6, 6), 0.2, 0.1), {"max_steps": 12}, 0.5),
    ("random-7x11", (2, (7, 11), 0.25, 0.1), {"reward_step": -0.1, "reward_bump": -0.2}, 0.4),
    ("random-7x11-dense", (3, (7, 11), 0.4, 0.05), {"max_steps": 20, "reward_goal": 0.5}, 0.4),
]
STEPS_PER_CASE = 500


def reference_case(spec, obs_mode, overrides):
    """(params, RefEnv) for one case, the map going through the public validated ``make``."""
    if isinstance(spec, str):
        grid_map = spec
    else:
        seed, shape, wall, hazard = spec
        grid_map = as_grid_map(unbatch(random_maps(seed, shape, 1, wall, hazard), 0))
    _, params = make(grid_map, obs_mode=obs_mode, **overrides)
    return params, ref.from_params(params, obs_mode)


@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_env__matches_python_reference_step_for_step(obs_mode):
    """>= 4,000 steps per observation mode (12,000 in all) on every preset and three random maps,
    with auto-resets, time limits and non-default rewards; the policy mixes random moves with
    BFS-greedy ones so that goals, hazards, bumps and truncations all happen."""
    rng = np.random.default_rng(sum(map(ord, obs_mode)))
    totals = dict.fromkeys(("steps", "reached_goal", "hit_hazard", "truncated", "bumped"), 0)
    for label, spec, case_settings, p_random in REFERENCE_CASES:
        params, ref_env = reference_case(spec, obs_mode, case_settings)
        greedy = ref.greedy_actions(ref.distances_to_goal(ref_env.cells, ref_env.goal))
        actions = rng.integers(0, 4, STEPS_PER_CASE)
        explore = rng.random(STEPS_PER_CASE) < p_random
        obs0, pos0, traj = rollout(params, actions, obs_mode, explore, greedy, key=len(label))
        np.testing.assert_allclose(obs0, ref_env.reset(), rtol=1e-6, atol=1e-6, err_msg=label)
        np.testing.assert_array_equal(pos0, ref_env.start, err_msg=label)
        want = ref.run(ref_env, actions, explore, greedy)
        assert_matches_reference(traj, want, f"{label}/{obs_mode}")
        for field in totals:
            totals[field] += STEPS_PER_CASE if field == "steps" else int(want[field].sum())
        assert want["terminated"].any() or want["truncated"].any(), f"{label}: no episode ended"
    assert totals["steps"] >= 4000
    for field, count in totals.items():
        assert count > 0, f"no step had {field} in obs mode {obs_mode}"


def test_env__vmapped_batch_of_random_maps_matches_reference():
    batch = random_maps(7, (6, 6), 12, 0.25, 0.1, max_steps=15, reward_step=-0.02)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, (12, 120)).astype(np.int32)
    explore = np.ones_like(actions, bool)
    greedy = np.zeros((12, 6, 6), np.int32)
    fn = jax.jit(jax.vmap(rollout_fn("grid"), in_axes=(0, 0, 0, 0, None)))
    obs0, _, traj = fn(batch, actions, explore, greedy, jax.random.key(0))
    traj = jax.tree.map(np.asarray, traj)
    for i in range(12):
        ref_env = ref.from_params(unbatch(batch, i), "grid")
        np.testing.assert_array_equal(obs0[i], ref_env.reset())
        want = ref.run(ref_env, actions[i])
        assert_matches_reference({k: v[i] for k, v in traj.items()}, want, f"map {i}")


# --------------------------------------------------------------------------- hypothesis properties

PROPERTY_SHAPES = ((1, 5), (3, 3), (4, 6))  # few shapes, so the jitted rollout is compiled once each
PROPERTY_STEPS = 48


def layouts(shapes=PROPERTY_SHAPES):
    """Random layouts of this module's shapes (see ``strategies.layouts``)."""
    return strategies.layouts(shapes)


finite_rewards = st.floats(-4.0, 4.0, allow_nan=False, width=32)
actions_lists = st.lists(st.integers(0, 3), min_size=PROPERTY_STEPS, max_size=PROPERTY_STEPS)


def previous_state(traj, start):
    """(pos, time) before each step, from the post-step states."""
    pos_before = np.concatenate([np.asarray(start)[None], traj["pos"][:-1]])
    time_before = np.concatenate([[0], traj["time"][:-1]])
    return pos_before, time_before


@settings(max_examples=60, deadline=None)
@given(
    layout=layouts(),
    actions=actions_lists,
    max_steps=st.integers(1, 20),
    rewards=st.tuples(finite_rewards, finite_rewards, finite_rewards, finite_rewards),
)
def test_property__agent_never_on_a_wall_or_off_grid_and_rewards_follow_the_rules(layout, actions, max_steps, rewards):
    cells, start, goal = layout
    r_goal, r_hazard, r_step, r_bump = rewards
    params = make_env_params(cells, start, goal, max_steps, r_goal, r_hazard, r_step, r_bump)
    _, _, traj = rollout(params, actions, "offset")
    h, w = cells.shape
    pos_before, _ = previous_state(traj, start)
    for key in ("pos", "final_pos"):
        rows, cols = traj[key][:, 0], traj[key][:, 1]
        assert ((rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)).all(), key
        assert (cells[rows, cols] != ref.WALL).all(), key
    target = pos_before + np.array(ref.DELTAS)[np.asarray(actions)]
    inside = (target[:, 0] >= 0) & (target[:, 0] < h) & (target[:, 1] >= 0) & (target[:, 1] < w)
    blocked = ~inside | (cells[np.clip(target[:, 0], 0, h - 1), np.clip(target[:, 1], 0, w - 1)] == ref.WALL)
    np.testing.assert_array_equal(traj["bumped"], blocked)
    np.testing.assert_array_equal(traj["final_pos"], np.where(blocked[:, None], pos_before, target))
    entered = cells[traj["final_pos"][:, 0], traj["final_pos"][:, 1]]
    is_goal, is_hazard = entered == ref.GOAL, entered == ref.HAZARD
    np.testing.assert_array_equal(traj["reached_goal"], is_goal)
    np.testing.assert_array_equal(traj["hit_hazard"], is_hazard)
    np.testing.assert_array_equal(traj["terminated"], is_goal | is_hazard)
    expected = np.float32(r_step) + blocked * np.float32(r_bump) + is_goal * np.float32(r_goal)
    expected = expected + is_hazard * np.float32(r_hazard)
    np.testing.assert_allclose(traj["reward"], expected, rtol=1e-5, atol=1e-5)
    assert traj["reward"].dtype == np.float32


@settings(max_examples=60, deadline=None)
@given(layout=layouts(), actions=actions_lists, max_steps=st.integers(1, 20))
def test_property__truncation_happens_exactly_at_the_time_limit_and_never_with_termination(layout, actions, max_steps):
    cells, start, goal = layout
    params = make_env_params(cells, start, goal, max_steps)
    _, _, traj = rollout(params, actions, "onehot")
    _, time_before = previous_state(traj, start)
    term, trunc = traj["terminated"], traj["truncated"]
    assert not (term & trunc).any()
    np.testing.assert_array_equal(trunc, (time_before + 1 == max_steps) & ~term)
    done = term | trunc
    np.testing.assert_array_equal(traj["time"], np.where(done, 0, time_before + 1))
    assert (traj["time"] < max_steps).all()
    # Episode lengths: every truncated episode lasts exactly max_steps, a terminated one at most that.
    ends = np.flatnonzero(done)
    lengths = np.diff(np.concatenate([[-1], ends]))
    assert (lengths[trunc[ends]] == max_steps).all()
    assert (lengths[term[ends]] <= max_steps).all()
    # After an episode ends the next step starts from the start.
    np.testing.assert_array_equal(traj["pos"][done], np.broadcast_to(start, (done.sum(), 2)))


@settings(max_examples=40, deadline=None)
@given(layout=layouts(), actions=actions_lists, max_steps=st.integers(1, 20))
def test_property__final_observation_is_the_pre_reset_observation(layout, actions, max_steps):
    cells, start, goal = layout
    params = make_env_params(cells, start, goal, max_steps)
    obs0, _, traj = rollout(params, actions, "grid")
    ref_env = ref.RefEnv(cells, start, goal, "grid", max_steps)
    for t in range(PROPERTY_STEPS):
        np.testing.assert_array_equal(traj["final_obs"][t], ref_env.observe(tuple(traj["final_pos"][t])))
        done = traj["terminated"][t] | traj["truncated"][t]
        np.testing.assert_array_equal(traj["obs"][t], obs0 if done else traj["final_obs"][t])


# --------------------------------------------------------------------------- jit, vmap, gymnax contract


def test_step__returns_the_gymnax_1x_six_tuple_with_final_observation():
    env, params = make("corridor-1x4")
    obs, state = env.reset(jax.random.key(0), params)
    out = jax.jit(env.step)(jax.random.key(1), state, jnp.int32(RIGHT), params)
    assert len(out) == 6
    obs, state, reward, terminated, truncated, info = out
    assert reward.shape == () and reward.dtype == jnp.float32
    assert terminated.dtype == jnp.bool_ and truncated.dtype == jnp.bool_
    assert isinstance(info, dict) and "final_observation" in info
    state = state.replace(pos=jnp.array([0, 2], jnp.int32))
    obs, state, reward, terminated, truncated, info = jax.jit(env.step)(jax.random.key(2), state, RIGHT, params)
    assert bool(terminated) and float(reward) == 1.0
    np.testing.assert_allclose(info["final_observation"], [0.0, 0.0])  # on the goal, before the reset
    np.testing.assert_allclose(obs, [0.0, -0.75])  # the start again


@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_spaces__action_and_observation_spaces_match_what_the_env_emits(obs_mode):
    env, params = make("maze-10x10", obs_mode=obs_mode)
    assert env.num_actions == 4
    space = env.action_space(params)
    assert isinstance(space, Discrete) and space.n == 4
    assert bool(space.contains(space.sample(jax.random.key(0))))
    assert not bool(space.contains(4)) and not bool(space.contains(-1))
    obs_space = env.observation_space(params)
    assert isinstance(obs_space, Box)
    obs, state = env.reset(jax.random.key(0), params)
    assert obs.shape == obs_space.shape and obs.dtype == obs_space.dtype
    assert bool(obs_space.contains(obs))
    obs, *_ = jax.jit(env.step)(jax.random.key(0), state, jnp.int32(1), params)
    assert bool(obs_space.contains(obs))
    assert obs.shape == {"offset": (2,), "onehot": (100,), "grid": (10, 10, 4)}[obs_mode]
    assert env.observation_space(None).shape == obs.shape  # None: the env's own default map
    assert GridWorld(obs_mode).observation_space(make_params("corridor-1x4")).shape == observation_shape(
        obs_mode, (1, 4)
    )


def test_env__default_params_are_the_paper_map_and_rewards():
    env = GridWorld()
    params = env.default_params
    assert params.cells.shape == (5, 5) and int(params.max_steps) == 100
    assert (float(params.reward_goal), float(params.reward_hazard)) == (1.0, -1.0)
    assert (float(params.reward_step), float(params.reward_bump)) == (0.0, 0.0)
    obs, state = env.reset(jax.random.key(0))
    np.testing.assert_array_equal(state.pos, [0, 0])
    assert len(env.step(jax.random.key(0), state, 1)) == 6


def test_env__make_returns_an_env_whose_default_params_equal_the_made_params():
    env, params = make("tutorial-4x4", max_steps=9, reward_step=-0.1)
    chex.assert_trees_all_equal(env.default_params, params)


def test_reset_and_step__vmap_over_keys():
    env, params = make("paper-5x5", obs_mode="grid")
    keys = jax.random.split(jax.random.key(0), 8)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    assert obs.shape == (8, 5, 5, 4) and state.pos.shape == (8, 2)
    actions = jnp.arange(8, dtype=jnp.int32) % 4
    out = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))(keys, state, actions, params)
    obs, state, reward, terminated, truncated, info = out
    assert obs.shape == (8, 5, 5, 4) and reward.shape == (8,) and info["final_observation"].shape == (8, 5, 5, 4)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    for i in range(8):
        single = step(keys[i], reset(keys[i], params)[1], actions[i], params)
        np.testing.assert_array_equal(single[0], obs[i])
        np.testing.assert_array_equal(single[1].pos, state.pos[i])


def test_reset_and_step__vmap_over_params_with_different_settings():
    env = GridWorld("offset")
    variants = [
        {"max_steps": 1},
        {"max_steps": 5, "reward_bump": -1.0},
        {"max_steps": 100, "reward_step": -0.5},
    ]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[make_params("corridor-1x4", **s) for s in variants])
    keys = jax.random.split(jax.random.key(0), 3)
    obs, state = jax.vmap(env.reset)(keys, batch)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None, 0)))
    obs, state, reward, terminated, truncated, info = step(keys, state, jnp.int32(LEFT), batch)
    np.testing.assert_allclose(reward, [0.0, -1.0, -0.5])
    np.testing.assert_array_equal(truncated, [True, False, False])
    np.testing.assert_array_equal(state.time, [0, 1, 1])


def test_reset_and_step__vmap_over_a_batch_of_random_maps():
    env = GridWorld("grid")
    keys = jax.random.split(jax.random.key(3), 16)
    batch = random_maps(3, (6, 6), 16)  # jit(vmap(random_params))
    obs, state = jax.jit(jax.vmap(env.reset))(keys, batch)
    assert obs.shape == (16, 6, 6, 4)
    np.testing.assert_array_equal(state.pos, batch.start)
    # Each map's own layout is in its observation: the batch really holds different maps.
    np.testing.assert_array_equal(obs[..., 0], np.asarray(batch.cells) == constants.WALL)
    assert len({np.asarray(c).tobytes() for c in batch.cells}) == 16
    obs2, state2, *_ = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None, 0)))(keys, state, jnp.int32(DOWN), batch)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    for i in range(16):
        one = unbatch(batch, i)
        single = step(keys[i], reset(keys[i], one)[1], jnp.int32(DOWN), one)
        np.testing.assert_array_equal(single[0], obs2[i])


def test_reset_and_step__compile_once_for_new_values_of_the_same_shapes():
    env = GridWorld("onehot")
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def reset(key, params):
        return env.reset(key, params)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, action, params):
        return env.step(key, state, action, params)

    randoms = random_maps(1, (6, 6), 2, 0.3, 0.1, max_steps=7)
    maps = [
        make_params("S.....\n.##...\n...X..\n......\n....#.\n.....G"),
        make_params("G.....\n......\n......\n......\n......\n.....S", max_steps=3, reward_bump=-1.0),
        unbatch(randoms, 0),
        unbatch(randoms, 1),
    ]
    for i, params in enumerate(maps):
        obs, state = reset(jax.random.key(i), params)
        for action in jnp.arange(4, dtype=jnp.int32):
            obs, state, *_ = step(jax.random.key(i), state, action, params)
    # A new shape is a new program; that is allowed, but the counted function would raise.
    with pytest.raises(AssertionError):
        reset(jax.random.key(0), make_params("tutorial-4x4"))
