"""The value propagation network's options for maps larger than trained on (config ``plan_*``):
the goal gate (no floor under the plan), the wall gate (no value through walls), the scale-free
readout (the same rule at every distance from the goal) and the fixed point (paths longer than
H + W + 4 moves planned), each against what the network does without it, on corridors and a
serpentine maze worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.planners import ValuePropagationNetwork, max_propagation, vin_iterations
from jaxplan.config import Config
from jaxplan.env import constants as C
from jaxplan.env.bfs import UNREACHABLE, bfs_distances_host

CORRIDOR = 120  # cells: 0.9 ** 120 ~ 3e-6, under the off-goal floor (1 - 0.9) * sigmoid(-8) ~ 3e-5


def _corridor(n: int = CORRIDOR) -> jnp.ndarray:
    """obs (1, 1, n, 4): one row of free cells, the goal at the right end (the agent unread)."""
    obs = np.zeros((1, 1, n, 4), np.float32)
    obs[0, 0, -1, 2] = 1.0
    obs[0, 0, 0, 3] = 1.0
    return jnp.asarray(obs)


def _plan_and_q(net: ValuePropagationNetwork, obs, seed: int = 0):
    """(v (H, W), Q at every cell (H, W, 4)) of the first map of obs, at the network's init."""
    every = net.clone(every_cell=True)
    params = every.init(jax.random.key(seed), obs)
    q, state = every.apply(params, obs, mutable=["intermediates"])
    return np.asarray(state["intermediates"]["plan"][0])[0], np.asarray(q)[0]


def test_the_goal_gate_removes_the_floor_under_the_plan():
    # Interior corridor cells share one 3x3 neighbourhood, so one propagation: with the gate v
    # falls by that factor per move all the way; without it v stops at the off-goal floor.
    gated, _ = _plan_and_q(ValuePropagationNetwork(hidden=(8,), goal_gate=True), _corridor())
    ratio = gated[0, 2:-2] / gated[0, 3:-1]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-4)
    assert 0.8 < ratio[0] < 0.95 and gated[0, 0] < 1e-5
    plain, _ = _plan_and_q(ValuePropagationNetwork(hidden=(8,)), _corridor())
    floor = plain[0, 0]  # far away: the floor
    assert floor > 5 * gated[0, 0] and np.abs(plain - gated).max() <= floor  # otherwise the same plan


def _direction(q: np.ndarray) -> np.ndarray:
    return q / np.abs(q).max(-1, keepdims=True)


@pytest.mark.parametrize("dueling", [False, True])
def test_the_scale_free_readout_is_the_same_rule_at_every_distance(dueling):
    # Q at interior corridor cells, each over its largest |Q|: one vector from 3 to 116 moves out
    # (the greedy action too), with a random head; without the option the head reads v itself,
    # which falls with the distance, and the vectors drift.
    kw = dict(hidden=(8,), dueling=dueling, goal_gate=True)
    _, q = _plan_and_q(ValuePropagationNetwork(scale_free=True, **kw), _corridor(), seed=3)
    d = _direction(q[0, 2:-3])
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=2e-4)
    _, q_plain = _plan_and_q(ValuePropagationNetwork(**kw), _corridor(), seed=3)
    drift = np.abs(_direction(q_plain[0, 2:-3]) - _direction(q_plain[0, -4:-3])).max()
    assert drift > 1e-2


def _serpentine(h: int = 7, w: int = 9) -> np.ndarray:
    """cells (h, w): walls on every odd row but one gap, alternating ends; the goal top left."""
    cells = np.full((h, w), C.EMPTY, np.int8)
    for i, r in enumerate(range(1, h, 2)):
        cells[r, :] = C.WALL
        cells[r, w - 1 if i % 2 == 0 else 0] = C.EMPTY
    cells[0, 0] = C.GOAL
    return cells


def _grid(cells: np.ndarray) -> jnp.ndarray:
    obs = np.zeros((1, *cells.shape, 4), np.float32)
    obs[0, ..., 0] = cells == C.WALL
    obs[0, ..., 1] = cells == C.HAZARD
    obs[0, ..., 2] = cells == C.GOAL
    return jnp.asarray(obs)


def test_the_fixed_point_plans_paths_longer_than_h_plus_w_plus_4():
    cells = _serpentine()
    dist = bfs_distances_host(cells, (0, 0))
    free = dist != UNREACHABLE
    assert dist.max() > vin_iterations(cells.shape)  # 44 moves > 20 steps
    kw = dict(hidden=(8,), goal_gate=True, wall_gate=True, scale_free=True)
    short, _ = _plan_and_q(ValuePropagationNetwork(**kw), _grid(cells))
    assert (short[dist > vin_iterations(cells.shape)] == 0).all()  # never reached
    full, _ = _plan_and_q(ValuePropagationNetwork(fixed_point=True, **kw), _grid(cells))
    assert (full[free] > 0).all()
    # The fixed point is the plan of enough plain steps, bitwise, and the same where both reach.
    net = ValuePropagationNetwork(iterations=cells.size, **kw)
    np.testing.assert_array_equal(full, _plan_and_q(net, _grid(cells))[0])
    reached = dist <= vin_iterations(cells.shape) - 1
    np.testing.assert_array_equal(full[reached & free], short[reached & free])
    assert _uphill_moves(cells, full) == dist.max()  # the shortest path from the far end


def _uphill_moves(cells: np.ndarray, v: np.ndarray) -> int | None:
    """Moves of the walk uphill on ``v`` (walls refused) from the cell farthest from the goal
    to the goal; None if it does not arrive within H * W moves."""
    dist = bfs_distances_host(cells, tuple(np.argwhere(cells == C.GOAL)[0]))
    pos, moves = tuple(int(x) for x in np.argwhere(dist == dist.max())[0]), 0
    while cells[pos] != C.GOAL and moves < cells.size:
        options = [(pos[0] + dr, pos[1] + dc) for dr, dc in C.MOVES]
        h, w = cells.shape
        options = [p for p in options if 0 <= p[0] < h and 0 <= p[1] < w and cells[p] != C.WALL]
        pos, moves = max(options, key=lambda p: v[p]), moves + 1
    return moves if cells[pos] == C.GOAL else None


def test_the_wall_gate_stops_values_leaking_through_walls():
    # With a weak prior from walls to the propagation (sigmoid(2.2 - 2) = 0.55 on walls, where
    # trained networks reach 0.1-0.25), values leak through the serpentine's wall rows, beat its
    # 8-move detours and stop the uphill walk; gated, walls hold 0 and the walk is the shortest.
    cells = _serpentine()
    kw = dict(hidden=(8,), goal_gate=True, scale_free=True, fixed_point=True, cell_prior=2.0)
    leaky, _ = _plan_and_q(ValuePropagationNetwork(**kw), _grid(cells))
    assert (leaky[cells == C.WALL] > 0.01).all() and _uphill_moves(cells, leaky) is None
    gated, _ = _plan_and_q(ValuePropagationNetwork(wall_gate=True, **kw), _grid(cells))
    assert (gated[cells == C.WALL] == 0).all()
    assert _uphill_moves(cells, gated) == bfs_distances_host(cells, (0, 0)).max()


def test_the_fixed_point_is_for_scoring_only_training_steps_the_scan():
    # Without every_cell (acting, the loss) the option changes nothing, and gradients flow.
    obs = _grid(_serpentine())
    obs = obs.at[0, 6, 8, 3].set(1.0)
    net = ValuePropagationNetwork(hidden=(8,), fixed_point=True, goal_gate=True, wall_gate=True, scale_free=True)
    params = net.init(jax.random.key(0), obs)
    plain = net.clone(fixed_point=False)
    np.testing.assert_array_equal(net.apply(params, obs), plain.apply(params, obs))
    grads = jax.grad(lambda p: net.apply(p, obs).sum())(params)
    assert all(bool(jnp.isfinite(g).all()) for g in jax.tree.leaves(grads))


def test_max_propagation_fixed_point_matches_enough_steps():
    k1, k2 = jax.random.split(jax.random.key(5))
    goal = (jax.random.uniform(k1, (3, 10, 10)) < 0.02).astype(jnp.float32)
    prop = jnp.where(jax.random.uniform(k2, (3, 10, 10)) < 0.25, 0.0, 0.9)
    want = max_propagation(goal, prop, 100)
    np.testing.assert_array_equal(max_propagation(goal, prop, 100, fixed_point=True), want)
    # Capped: at most ``iterations`` steps, as the scan.
    np.testing.assert_array_equal(max_propagation(goal, prop, 3, fixed_point=True), max_propagation(goal, prop, 3))


@pytest.mark.parametrize("field", ["plan_scale_free", "plan_goal_gate", "plan_wall_gate", "plan_fixed_point"])
def test_plan_options_are_for_the_value_propagation_network_only(field):
    refused = rf"{field}: true with network 'mlp'.*fix: {field}=false \(or network=mvprop\)"
    with pytest.raises(ValueError, match=refused):
        Config(**{field: True})
    with pytest.raises(ValueError, match=rf"{field}: 1; rule: true or false"):
        Config(network="mvprop", obs_mode="grid", map="random-8x8", **{field: 1})
    Config(network="mvprop", obs_mode="grid", map="random-8x8", **{field: True})
