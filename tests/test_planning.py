"""Exact planning oracles against brute force, known values, and the env itself."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_env as ref
import strategies
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxplan import planning
from jaxplan.env import PRESETS, GridWorld, make_env_params, make_params, random_params
from jaxplan.env import constants as C
from jaxplan.env.bfs import bfs_distances_host

bfs = jax.jit(planning.bfs_distances)
path_of = jax.jit(planning.shortest_path)
value_iteration = jax.jit(planning.value_iteration)
evaluate = jax.jit(planning.evaluate_policy)


@functools.cache
def rollout_fn(max_steps=None):
    return jax.jit(lambda policy, params, start=None: planning.greedy_rollout(policy, params, start, max_steps))


def rollout(policy, params, start=None, max_steps=None):
    return rollout_fn(max_steps)(policy, params, start)


SHAPES = ((1, 6), (3, 4), (5, 5))


def layouts(shapes=SHAPES):
    """Random layouts of this module's shapes (see ``strategies.layouts``)."""
    return strategies.layouts(shapes)


def check_path(cells, positions, length, start, goal):
    """``positions[:length+1]`` walks from start to goal by unit moves over passable cells."""
    walk = np.asarray(positions)[: length + 1]
    assert tuple(walk[0]) == tuple(start) and tuple(walk[-1]) == tuple(goal)
    steps = np.abs(np.diff(walk, axis=0)).sum(axis=1)
    assert (steps == 1).all(), walk
    on = cells[walk[:, 0], walk[:, 1]]
    assert (on[:-1] == ref.EMPTY).all(), walk  # never a wall or hazard, and the goal only at the end
    assert on[-1] == ref.GOAL


# --------------------------------------------------------------------------- BFS


@settings(max_examples=80, deadline=None)
@given(layout=layouts())
def test_bfs_distances__agree_with_brute_force_bfs(layout):
    cells, start, goal = layout
    dist = np.asarray(bfs(make_env_params(cells, start, goal)))
    assert dist.dtype == np.int32
    np.testing.assert_array_equal(dist, ref.distances_to_goal(cells, goal))
    # The start's distance is defined iff the validator would accept the map.
    assert (dist[start] >= 0) == ref.path_exists(cells, start, goal)
    # The same relaxation rule run in numpy (map validation, before JAX starts) agrees exactly.
    host = bfs_distances_host(cells, goal)
    assert host.dtype == np.int32 and np.array_equal(host, dist)


@pytest.mark.parametrize("name", list(PRESETS))
def test_shortest_path__on_each_preset_is_valid_and_has_the_bfs_length(name):
    params = make_params(name)
    cells = np.asarray(params.cells)
    goal, start = tuple(np.asarray(params.goal)), tuple(np.asarray(params.start))
    path = path_of(params)
    length = int(path.length)
    assert length == ref.distances_to_goal(cells, goal)[start]
    assert path.positions.shape == (cells.size + 1, 2)
    check_path(cells, path.positions, length, start, goal)
    assert (np.asarray(path.positions)[length:] == goal).all()  # padded with the goal


def test_shortest_path__known_lengths():
    assert int(path_of(make_params("tutorial-4x4")).length) == 4
    assert int(path_of(make_params("paper-5x5")).length) == 6  # every 4-move path crosses a hazard
    assert int(path_of(make_params("corridor-1x4")).length) == 3


def test_shortest_path__from_another_start_and_from_a_cut_off_cell():
    params = make_env_params(np.array([[0, 0, 0, 3], [1, 1, 1, 1], [0, 0, 0, 0]], np.int8), (0, 0), (0, 3))
    path = path_of(params, jnp.array([0, 1]))
    assert int(path.length) == 2
    check_path(np.asarray(params.cells), path.positions, 2, (0, 1), (0, 3))
    cut_off = path_of(params, jnp.array([2, 2]))
    assert int(cut_off.length) == planning.UNREACHABLE
    assert (np.asarray(cut_off.positions) == [2, 2]).all()  # no path: it stays put


# --------------------------------------------------------------------------- value iteration

REWARD_SETTINGS = (
    {},
    {"reward_step": -0.1, "reward_bump": -0.5},
    {"reward_goal": 2.0, "reward_hazard": -0.2, "reward_step": -0.3},
)


@settings(max_examples=60, deadline=None)
@given(layout=layouts(), rewards=st.sampled_from(REWARD_SETTINGS), discount=st.sampled_from([0.5, 0.9, 0.95]))
def test_value_iteration__agrees_with_brute_force_value_iteration(layout, rewards, discount):
    cells, start, goal = layout
    params = make_env_params(cells, start, goal, **rewards)
    got = value_iteration(params, discount)
    q, v = ref.value_iteration(cells, discount, **rewards)
    np.testing.assert_allclose(got.q, q, atol=2e-5, rtol=1e-5)
    np.testing.assert_allclose(got.v, v, atol=2e-5, rtol=1e-5)
    assert int(got.iterations) < 10_000


@pytest.mark.parametrize("name", list(PRESETS))
def test_value_iteration__on_presets_matches_brute_force_and_discounted_bfs_distance(name):
    params = make_params(name)
    got = value_iteration(params, 0.9)
    cells = np.asarray(params.cells)
    q, v = ref.value_iteration(cells, 0.9)
    np.testing.assert_allclose(got.q, q, atol=1e-6)
    # With only a goal reward, V*(s) = discount ** (d(s) - 1) on cells d(s) >= 1 moves from the goal.
    dist = ref.distances_to_goal(cells, tuple(np.asarray(params.goal)))
    np.testing.assert_allclose(got.v, np.where(dist > 0, 0.9 ** (dist - 1.0), 0.0), rtol=1e-5)


def test_value_iteration__known_values_on_the_tutorial_and_paper_maps():
    start = (0, 0)
    v = value_iteration(make_params("tutorial-4x4"), 0.9).v
    np.testing.assert_allclose(v[start], 0.729, rtol=1e-6)
    v = value_iteration(make_params("paper-5x5"), 0.9).v
    np.testing.assert_allclose(v[start], 0.9**5, rtol=1e-6)
    np.testing.assert_allclose(v[start], 0.59049, rtol=1e-6)


def test_value_iteration__q_satisfies_bellman_with_the_envs_own_step():
    """Q*(s, a) = r + discount * (1 - terminated) * V*(s'), with r, s', terminated from ``env.step``."""
    env = GridWorld("offset")
    params = make_params("maze-10x10", reward_step=-0.05, reward_bump=-0.2)
    vi = value_iteration(params, 0.9)
    cells = np.asarray(params.cells)
    rows, cols = np.nonzero(cells == C.EMPTY)
    n = rows.size
    pos = jnp.asarray(np.stack([rows, cols], -1), jnp.int32)
    _, state = env.reset(jax.random.key(0), params)

    def one(p, a):
        s = state.replace(pos=p)
        _, _, reward, terminated, _, info = env.step(jax.random.key(0), s, a, params)
        return reward, terminated, info["final_pos"]

    acts = jnp.arange(4, dtype=jnp.int32)
    reward, terminated, nxt = jax.jit(jax.vmap(jax.vmap(one, (None, 0)), (0, None)))(pos, acts)
    v = np.asarray(vi.v)
    nxt = np.asarray(nxt)
    target = np.asarray(reward) + 0.9 * (1 - np.asarray(terminated)) * v[nxt[..., 0], nxt[..., 1]]
    np.testing.assert_allclose(np.asarray(vi.q)[rows, cols], target, atol=1e-5)
    assert n > 50
    # V* and Q* are 0 where the agent never acts.
    assert (np.asarray(vi.v)[cells != C.EMPTY] == 0).all() and (np.asarray(vi.q)[cells != C.EMPTY] == 0).all()


# --------------------------------------------------------------------------- greedy rollouts and evaluation


@pytest.mark.parametrize("name", list(PRESETS))
def test_greedy_rollout__over_q_star_reaches_the_goal_in_the_bfs_length(name):
    params = make_params(name)
    vi = value_iteration(params, 0.9)
    walk = rollout(vi.q, params)
    bfs_len = int(path_of(params).length)
    assert bool(walk.reached_goal) and not bool(walk.hit_hazard)
    assert int(walk.length) == bfs_len
    assert float(walk.ret) == 1.0
    cells = np.asarray(params.cells)
    check_path(cells, walk.path, bfs_len, tuple(np.asarray(params.start)), tuple(np.asarray(params.goal)))
    assert walk.path.shape == (cells.size + 1, 2)


@pytest.mark.parametrize("name", list(PRESETS))
def test_evaluate_policy__q_star_succeeds_optimally_from_everywhere(name):
    params = make_params(name)
    ev = evaluate(value_iteration(params, 0.9).q, params)
    assert bool(ev.success) and bool(ev.optimal) and not bool(ev.hit_hazard)
    assert float(ev.length_ratio) == 1.0
    assert float(ev.success_all) == 1.0 and float(ev.optimal_all) == 1.0 and float(ev.hazard_all) == 0.0
    assert int(ev.length) == int(path_of(params).length)


def test_evaluate_policy__always_up_fails():
    params = make_params("paper-5x5")
    always_up = jnp.zeros((5, 5), jnp.int32)
    ev = evaluate(always_up, params)
    assert not bool(ev.success) and not bool(ev.optimal) and not bool(ev.hit_hazard)
    assert np.isinf(float(ev.length_ratio))
    assert int(ev.length) == 25  # walked (bumping) until the H*W default limit
    # From the cells below a hazard or the goal, walking up ends there; elsewhere it bumps forever.
    assert 0.0 < float(ev.success_all) < 1.0 and float(ev.hazard_all) > 0.0 and float(ev.optimal_all) < 1.0


def test_greedy_rollout__accepts_q_tables_action_tables_and_functions_alike():
    params = make_params("tutorial-4x4")
    q = value_iteration(params, 0.9).q
    table = jnp.argmax(q, axis=-1).astype(jnp.int32)
    by_q, by_table = rollout(q, params), rollout(table, params)
    by_fn = jax.jit(lambda p: planning.greedy_rollout(lambda pos: table[pos[0], pos[1]], p))(params)
    for walk in (by_table, by_fn):
        np.testing.assert_array_equal(walk.path, by_q.path)
        assert int(walk.length) == int(by_q.length) == 4


def test_greedy_rollout__stops_at_a_hazard_and_respects_max_steps():
    params = make_params("tutorial-4x4", reward_step=-0.1)
    right_then_down = jnp.array([[3, 3, 1, 0]] + [[0] * 4] * 3, jnp.int32)  # (0,0)->(0,1)->(0,2)->(1,2)=X
    walk = rollout(right_then_down, params)
    assert bool(walk.hit_hazard) and not bool(walk.reached_goal) and int(walk.length) == 3
    np.testing.assert_allclose(float(walk.ret), -1.3, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(walk.path)[3:], np.broadcast_to([1, 2], (14, 2)))
    always_left = jnp.full((4, 4), 2, jnp.int32)
    walk = rollout(always_left, params, max_steps=7)
    assert int(walk.length) == 7 and walk.path.shape == (8, 2) and not bool(walk.reached_goal)


optimal_walks = jax.jit(planning.optimal_walks)


def walked_optimally(table, params):
    """Per cell, by one greedy rollout each: reached the goal in its BFS number of moves (H, W)."""
    h, w = params.cells.shape
    dist = np.asarray(bfs(params))
    out = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            walk = rollout(table, params, jnp.array([r, c], jnp.int32))
            out[r, c] = dist[r, c] > 0 and bool(walk.reached_goal) and int(walk.length) == dist[r, c]
    return out


@settings(max_examples=60, deadline=None)
@given(layout=layouts(), data=st.data())
def test_optimal_walks__agree_with_a_rollout_from_every_cell(layout, data):
    cells, start, goal = layout
    params = make_env_params(cells, start, goal)
    h, w = cells.shape
    # Q*'s greedy table with some cells' moves replaced: walks through them stop being optimal.
    table = np.asarray(jnp.argmax(value_iteration(params, 0.9).q, axis=-1)).astype(np.int32)
    changed = data.draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w))
    moves = data.draw(st.lists(st.integers(0, 3), min_size=h * w, max_size=h * w))
    table = np.where(np.reshape(changed, (h, w)), np.reshape(moves, (h, w)), table).astype(np.int32)
    got = np.asarray(optimal_walks(jnp.asarray(table), params))
    np.testing.assert_array_equal(got, walked_optimally(jnp.asarray(table), params))
    # evaluate_policy's rate is the same test over its eligible cells.
    eligible = (cells == ref.EMPTY) & (np.asarray(bfs(params)) > 0)
    rate = float(evaluate(jnp.asarray(table), params).optimal_all)
    assert rate == pytest.approx(got[eligible].sum() / max(eligible.sum(), 1))


greedy_walks = jax.jit(planning.greedy_walks)


@settings(max_examples=60, deadline=None)
@given(layout=layouts(), data=st.data())
def test_greedy_walks__agree_with_a_rollout_from_every_cell(layout, data):
    """Every cell's walk by pointer doubling ends where, and after as many moves as, a greedy
    rollout from that cell does: walls, hazards and the goal as starts included, loops capped
    at H*W moves."""
    cells, start, goal = layout
    params = make_env_params(cells, start, goal)
    h, w = cells.shape
    moves = data.draw(st.lists(st.integers(0, 3), min_size=h * w, max_size=h * w))
    table = jnp.asarray(np.reshape(moves, (h, w)), jnp.int32)
    got = greedy_walks(table, params)
    for r in range(h):
        for c in range(w):
            walk = rollout(table, params, jnp.array([r, c], jnp.int32))
            want = (bool(walk.reached_goal), bool(walk.hit_hazard), int(walk.length))
            assert (bool(got.reached_goal[r, c]), bool(got.hit_hazard[r, c]), int(got.length[r, c])) == want, (r, c)


def test_optimal_walks__by_hand_on_the_tutorial_map():
    params = make_params("tutorial-4x4")  # goal (2, 2), a hazard at (1, 2)
    q = value_iteration(params, 0.9).q
    assert np.asarray(optimal_walks(q, params)).sum() == int((np.asarray(bfs(params)) > 0).sum())
    table = np.asarray(jnp.argmax(q, axis=-1)).astype(np.int32)
    table[3, 2] = 3  # (3, 2), next to the goal from below, steps right: it and every walk through it fail
    walked = np.asarray(optimal_walks(jnp.asarray(table), params))
    assert not walked[3, 2] and walked[2, 3] and not walked[2, 2]  # the goal itself is not counted
    np.testing.assert_array_equal(walked, walked_optimally(jnp.asarray(table), params))
    # A Q table's ties go to the lowest action, as in greedy_rollout: all-zero Q walks up.
    up = np.asarray(optimal_walks(jnp.zeros((4, 4), jnp.int32), params))
    np.testing.assert_array_equal(np.asarray(optimal_walks(jnp.zeros((4, 4, 4)), params)), up)


# --------------------------------------------------------------------------- batches of maps


def test_oracles__vmap_over_a_batch_of_random_maps():
    keys = jax.random.split(jax.random.key(11), 8)
    batch = jax.jit(jax.vmap(lambda k: random_params(k, (5, 5), 0.3, 0.1)))(keys)
    dist = jax.jit(jax.vmap(planning.bfs_distances))(batch)
    vi = jax.jit(jax.vmap(planning.value_iteration, in_axes=(0, None)))(batch, 0.9)
    ev = jax.jit(jax.vmap(planning.evaluate_policy))(vi.q, batch)
    assert bool(ev.success.all()) and bool(ev.optimal.all())
    for i in range(8):
        cells, goal = np.asarray(batch.cells[i]), tuple(np.asarray(batch.goal[i]))
        np.testing.assert_array_equal(dist[i], ref.distances_to_goal(cells, goal))
        np.testing.assert_allclose(vi.v[i], ref.value_iteration(cells, 0.9)[1], atol=1e-6)


# --------------------------------------------------------------------------- the one rollout


def test_random_rollout__is_the_rollout_of_uniform_actions_from_the_given_keys():
    params = make_params("paper-5x5")
    key = jax.random.key(3)
    walk = planning.random_rollout(key, params, max_steps=40)
    actions = [int(jax.random.randint(k, (), 0, 4)) for k in jax.random.split(key, 40)]
    table_walk = planning.rollout(lambda pos, a: a, params, max_steps=40, noise=jnp.asarray(actions, jnp.int32))
    for a, b in zip(walk, table_walk, strict=True):
        np.testing.assert_array_equal(a, b)
    # The walk follows the env's own rule step by step, until it ends.
    pos = tuple(params.start.tolist())
    for t, a in enumerate(actions[: int(walk.length)]):
        pos = ref.transition(np.asarray(params.cells), pos, a)[0]
        assert tuple(np.asarray(walk.path[t + 1]).tolist()) == pos
    assert bool(walk.reached_goal) or bool(walk.hit_hazard) or int(walk.length) == 40
