"""The max-propagation value network (``networks.ValuePropagationNetwork``, MVProp): its
propagation worked by hand and against BFS on random maps, its bounds, its readout (the plan's
value of each move's cell by hand), and the planning networks' interface (one plan read out at
every cell, one plan per transition, every size)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flat_draw, jitted
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxplan.agents import networks
from jaxplan.agents.networks import ValuePropagationNetwork, make_network, max_propagation
from jaxplan.config import Config
from jaxplan.env import constants as C
from jaxplan.env.bfs import UNREACHABLE, bfs_distances_host

KEY = jax.random.key(0)
GAMMA = 0.9


def test_propagation_by_hand_on_a_corridor():
    # One row of 5 cells, the goal at the right end (propagation 0 there), 0.9 elsewhere:
    # v = (0.05, 0, 0, 0, 1) -> after k steps the k cells left of the goal hold 0.9 ** d.
    goal = jnp.zeros((1, 1, 5)).at[0, 0, 4].set(1.0)
    prop = jnp.full((1, 1, 5), GAMMA).at[0, 0, 4].set(0.0)
    np.testing.assert_allclose(max_propagation(goal, prop, 2).ravel(), [0, 0, 0.81, 0.9, 1], rtol=1e-6)
    np.testing.assert_allclose(max_propagation(goal, prop, 4).ravel(), GAMMA ** np.arange(4, -1, -1), rtol=1e-6)
    # A wall (propagation 0) in the middle: nothing passes it, however many steps run.
    walled = prop.at[0, 0, 2].set(0.0)
    np.testing.assert_allclose(max_propagation(goal, walled, 10).ravel(), [0, 0, 0, 0.9, 1], rtol=1e-6)
    # A goal reward on a free cell mixes in: v = (1 - p) goal + p max(neighbours).
    half = goal.at[0, 0, 0].set(0.5)
    np.testing.assert_allclose(max_propagation(half, prop, 1).ravel()[:2], [0.5, 0.45], rtol=1e-6)
    # d v[0] / d p[0] at 4 steps: v0 = p0 p1 p2 p3 (the goal's own 1) -> p1 p2 p3 = 0.729
    g = jax.grad(lambda p: max_propagation(goal, p, 4)[0, 0, 0])(prop)
    np.testing.assert_allclose(g.ravel(), [0.729, 0.729, 0.729, 0.729, 0], rtol=1e-5)


def _random_cells(rng, shape):
    cells = rng.choice([C.EMPTY, C.WALL, C.HAZARD], size=shape, p=[0.7, 0.2, 0.1]).astype(np.int8)
    goal = tuple(int(x) for x in rng.integers(0, shape))
    cells[goal] = C.GOAL
    return cells, goal


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 9), w=st.integers(1, 9))
def test_propagation_is_gamma_to_the_bfs_distance(seed, h, w):
    # With the goal's indicator, propagation gamma on free cells and 0 on walls, hazards and the
    # goal, enough steps give gamma ** d at every cell BFS reaches at distance d, 0 where it does not.
    cells, goal_cell = _random_cells(np.random.default_rng(seed), (h, w))
    dist = bfs_distances_host(cells, goal_cell)
    goal = (cells == C.GOAL).astype(np.float32)[None]
    prop = np.where(cells == C.EMPTY, GAMMA, 0.0).astype(np.float32)[None]
    v = np.asarray(max_propagation(jnp.asarray(goal), jnp.asarray(prop), h * w))[0]
    want = np.where(dist == UNREACHABLE, 0.0, GAMMA ** np.maximum(dist, 0))
    want = np.where(cells == C.EMPTY, want, goal[0])  # walls and hazards keep their own (zero) goal value
    np.testing.assert_allclose(v, want, rtol=1e-5, atol=1e-7)
    # Fewer steps than the distance: the far cells are not reached yet.
    k = max(1, int(dist.max()) - 1)
    short = np.asarray(max_propagation(jnp.asarray(goal), jnp.asarray(prop), k))[0]
    np.testing.assert_allclose(short, np.where(dist <= k, want, 0.0), rtol=1e-5, atol=1e-7)


def test_propagation_stays_in_the_unit_interval_and_never_decreases():
    k1, k2 = jax.random.split(KEY)
    goal = jax.random.uniform(k1, (3, 7, 6))
    prop = jax.random.uniform(k2, (3, 7, 6))
    values = [max_propagation(goal, prop, k) for k in (1, 5, 20, 60)]
    for a, b in zip(values, values[1:], strict=False):
        assert bool(jnp.all(b >= a - 1e-7))
    assert bool(jnp.all(values[-1] >= goal - 1e-7)) and bool(jnp.all(values[-1] <= 1.0))
    np.testing.assert_allclose(max_propagation(goal, prop, 80), values[-1], atol=1e-6)  # converged


def _grid_obs(key, n, shape):
    layout = flat_draw(jax.random.bernoulli, key, (n, *shape, 3), 0.3).astype(jnp.float32)
    agent = jax.nn.one_hot(jax.random.randint(jax.random.key(9), (n,), 0, shape[0] * shape[1]), shape[0] * shape[1])
    return jnp.concatenate([layout, agent.reshape(n, *shape, 1)], axis=-1)


def _plan_maps(params, obs):
    """(layout, goal map, propagation map) of obs (N, H, W, 4), from the parameters by hand."""
    p = params["params"]

    def dense(name, x):
        return x @ p[name]["kernel"] + p[name]["bias"]

    layout = jnp.concatenate([obs[..., :3], jnp.ones_like(obs[..., :1])], -1)
    hidden = jax.nn.relu(dense("map_hidden", networks.neighbourhoods(layout)))
    cell = obs[..., :3] @ p["cell"]["kernel"]  # (wall, hazard, goal) -> (goal, propagation) logits
    goal = jax.nn.sigmoid(dense("goal", hidden) + cell[..., :1])
    prop = jax.nn.sigmoid(dense("propagation", hidden) + cell[..., 1:])
    return layout, goal, prop


@pytest.mark.parametrize("plan_readout", [False, True])
def test_network_reads_the_propagated_value_at_the_agents_neighbourhood(plan_readout):
    # The head's inputs: the 3x3 neighbourhoods of the layout, of v, of v over its max there, of
    # the goal map and of the propagation map, at the agent's cell (72 features); with the plan
    # readout Q also gains plan_scale * v of the cell each action leads to (by hand below).
    net = ValuePropagationNetwork(hidden=(8,), iterations=6, cell_prior=0.0, goal_prior=0.0, plan_readout=plan_readout)
    init, apply = jitted(net)
    obs = _grid_obs(KEY, 3, (5, 6))
    params = init(jax.random.key(1), obs[0])
    q = apply(params, obs)
    p = params["params"]
    layout, goal, prop = _plan_maps(params, obs)
    v = max_propagation(goal[..., 0], prop[..., 0], 6)[..., None]
    around = networks.neighbourhoods(v)
    relative = around / jnp.max(around, -1, keepdims=True)
    parts = [networks.neighbourhoods(layout), around, relative, networks.neighbourhoods(goal)]
    parts.append(networks.neighbourhoods(prop))
    x = jnp.sum(jnp.concatenate(parts, -1) * obs[..., 3:4], axis=(1, 2))  # (3, 72)
    assert x.shape == (3, 72) and p["Dense_0"]["kernel"].shape == (72, 8)
    want = jax.nn.relu(x @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]) @ p["q"]["kernel"] + p["q"]["bias"]
    if plan_readout:
        np.testing.assert_allclose(float(p["plan_scale"]), 1.0)
        want = want + p["plan_scale"] * _values_after_each_move(np.asarray(v[..., 0]), np.asarray(obs))
    else:
        assert "plan_scale" not in p
    np.testing.assert_allclose(q, want, rtol=1e-5, atol=1e-6)
    # Initial logits: propagation 2.2 (0.9), goal -8 (3e-4), the cell's own path at its prior (0 here).
    np.testing.assert_allclose(float(p["propagation"]["bias"][0]), 2.2)
    np.testing.assert_allclose(float(p["goal"]["bias"][0]), -8.0)
    np.testing.assert_array_equal(p["cell"]["kernel"], np.zeros((3, 2)))


def _values_after_each_move(v, obs):
    """(N, 4): v (N, H, W) at the cell each action (up, down, left, right) takes obs's agent to,
    by a loop over the moves: the neighbour, or the agent's own cell at a wall or the border."""
    out = np.zeros((len(v), 4), np.float32)
    for n in range(len(v)):
        r, c = np.argwhere(obs[n, ..., 3] > 0)[0]
        for a, (dr, dc) in enumerate(C.MOVES):
            rr, cc = r + dr, c + dc
            blocked = not (0 <= rr < v.shape[1] and 0 <= cc < v.shape[2]) or obs[n, rr, cc, 0] > 0
            out[n, a] = v[n, r, c] if blocked else v[n, rr, cc]
    return out


def test_next_values_by_hand():
    # A 2x3 map, a wall at (0, 1): from (0, 0) up and left hit the border and right the wall (stay,
    # 0.1), down goes to (1, 0); from (1, 1) up is the wall (stay, 0.5).
    v = jnp.array([[[0.1, 0.9, 0.3], [0.4, 0.5, 0.6]]])
    passable = jnp.array([[[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]]])
    got = np.asarray(networks.next_values(v, passable))[0]  # (2, 3, 4): up, down, left, right
    np.testing.assert_allclose(got[0, 0], [0.1, 0.4, 0.1, 0.1])
    np.testing.assert_allclose(got[1, 1], [0.5, 0.5, 0.4, 0.6])
    np.testing.assert_allclose(got[0, 2], [0.3, 0.6, 0.3, 0.3])
    # Against the loop on random maps (agent at every cell).
    obs = np.asarray(_grid_obs(jax.random.key(3), 6, (4, 5)))
    vals = np.asarray(jax.random.uniform(jax.random.key(4), (6, 4, 5)))
    every = np.asarray(networks.next_values(jnp.asarray(vals), jnp.asarray(1.0 - obs[..., 0])))
    for n in range(6):
        r, c = np.argwhere(obs[n, ..., 3] > 0)[0]
        np.testing.assert_allclose(every[n, r, c], _values_after_each_move(vals[n : n + 1], obs[n : n + 1])[0])


@pytest.mark.parametrize("seed", range(4))
def test_the_plan_term_ranks_moves_by_the_plan_far_from_the_goal(seed):
    # With the head's output layer at zero, Q is plan_scale * v(s') alone. On a corridor 40 moves
    # long (walls above it and hazards below at random, so each cell's goal logit differs) the
    # prior's initial plan points every cell at the goal, where the values differ by ~0.9 ** 40 *
    # 0.1 ~ 1e-3 at the far end. With the goal map's old off-goal level (logit -3, prior 6) its
    # cell-to-cell noise (through (1 - p) * goal) exceeds that: seeds 1 and 3 then turn away.
    n = 41
    rng = np.random.default_rng(0)
    obs = np.zeros((n - 1, 3, n, 4), np.float32)
    obs[:, 1, n - 1, 2] = 1.0  # the goal at the corridor's right end
    obs[:, 0, :, 0], obs[:, 2, :, 1] = rng.random((2, n)) < 0.5
    obs[np.arange(n - 1), 1, np.arange(n - 1), 3] = 1.0  # the agent at each other corridor cell
    init, apply = jitted(ValuePropagationNetwork(hidden=(8,)))
    params = init(jax.random.key(seed), jnp.asarray(obs[0]))
    params["params"]["q"] = jax.tree.map(jnp.zeros_like, params["params"]["q"])
    q = np.asarray(apply(params, jnp.asarray(obs)))
    assert (q.argmax(-1) == C.RIGHT).all()
    assert np.all(np.diff(q[:, C.RIGHT]) > 0)  # the value grows toward the goal at every distance


def test_relative_values_point_the_way_at_every_distance():
    # On a corridor planned exactly (propagation gamma, the goal at the right end), the relative
    # values at each cell read 1 toward the goal and gamma ** 2 away from it, however far it is,
    # where the values themselves fall as gamma ** d.
    n = 12
    goal = jnp.zeros((1, 1, n)).at[0, 0, n - 1].set(1.0)
    prop = jnp.full((1, 1, n), GAMMA).at[0, 0, n - 1].set(0.0)
    v = max_propagation(goal, prop, n)[..., None]  # (1, 1, n, 1)
    around = networks.neighbourhoods(v)[0, 0]  # (n, 9): offsets row-major, 3 = left, 5 = right
    relative = around / around.max(-1, keepdims=True)
    np.testing.assert_allclose(relative[1 : n - 1, 5], 1.0, rtol=1e-6)
    np.testing.assert_allclose(relative[1 : n - 1, 3], GAMMA**2, rtol=1e-5)
    np.testing.assert_allclose(around[1 : n - 1, 5], GAMMA ** np.arange(n - 3, -1, -1), rtol=1e-5)


def test_cell_prior_starts_the_plan_near_bfs():
    # With the prior, the initial goal map is high on the goal only and the propagation low on
    # walls and hazards, whatever the other weights drew: the plan starts close to BFS's.
    cells, _ = _random_cells(np.random.default_rng(4), (7, 7))
    obs = np.zeros((1, 7, 7, 4), np.float32)
    obs[0, ..., 0], obs[0, ..., 1], obs[0, ..., 2] = cells == C.WALL, cells == C.HAZARD, cells == C.GOAL
    for seed in range(4):
        params = ValuePropagationNetwork(hidden=(8,)).init(jax.random.key(seed), jnp.asarray(obs[0]))
        np.testing.assert_array_equal(params["params"]["cell"]["kernel"], [[0, -6], [0, -6], [14, 0]])
        _, goal, prop = (np.asarray(a)[0, ..., 0] for a in _plan_maps(params, jnp.asarray(obs)))
        free, blocked = cells == C.EMPTY, (cells == C.WALL) | (cells == C.HAZARD)
        # The goal map off the goal is the floor of every value ((1 - p) * goal): far under 0.9 ** 40.
        assert goal[cells == C.GOAL].min() > 0.99 and goal[cells != C.GOAL].max() < 3e-3
        assert prop[free].min() > 0.7 and prop[blocked].max() < 0.1


@pytest.mark.parametrize("dueling", [False, True])
def test_one_plan_read_out_at_every_cell_equals_one_call_per_cell(dueling):
    h, w = 5, 6
    net = ValuePropagationNetwork(hidden=(8,), dueling=dueling)
    init, apply = jitted(net)
    maps = _grid_obs(KEY, 2, (h, w))
    params = init(jax.random.key(5), maps[0])
    every = jitted(net.clone(every_cell=True))[1](params, maps)
    assert every.shape == (2, h, w, 4)
    agent = jnp.eye(h * w).reshape(h * w, h, w, 1)
    for m in range(2):
        per_cell = apply(params, jnp.concatenate([jnp.broadcast_to(maps[m, ..., :3], (h * w, h, w, 3)), agent], -1))
        np.testing.assert_allclose(every[m], per_cell.reshape(h, w, 4), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dueling", [False, True])
def test_q_pair_is_two_calls_and_parameters_fit_every_size(dueling):
    net = make_network("mvprop", (8,), dueling, "default", obs_rank=3)
    assert isinstance(net, ValuePropagationNetwork)
    small, large = _grid_obs(KEY, 4, (5, 5)), _grid_obs(jax.random.key(2), 4, (9, 7))
    params = jax.jit(net.init)(jax.random.key(3), small[:1])
    shapes = jax.eval_shape(net.init, jax.random.key(3), large[:1])  # the same parameters at another size
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, shapes)
    other = jnp.concatenate([large[..., :3], jnp.roll(large[..., 3:], 1, axis=1)], -1)
    pair = jax.jit(lambda p: networks.q_pair(net, p, large, other))(params)
    two = jax.jit(lambda p: (net.apply(p, large), net.apply(p, other)))(params)
    for got, want in zip(pair, two, strict=True):
        np.testing.assert_array_equal(got, want)
    grads = jax.jit(jax.grad(lambda p: jnp.sum(net.apply(p, large) ** 2)))(params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    if dueling:
        assert "value_hidden_0" in params["params"]


def test_config_takes_mvprop_on_grid_observations_only():
    assert Config(map="random-5x5", network="mvprop", obs_mode="grid", hidden=(16,)).network == "mvprop"
    with pytest.raises(ValueError, match="network: 'mvprop' needs obs_mode='grid'"):
        Config(map="random-5x5", network="mvprop", obs_mode="onehot")
