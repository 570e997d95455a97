"""The networks that plan over the whole grid: the value iteration network (Tamar et al., 2016)
and the max-propagation value network (MVProp, Nardelli et al., 2019). Each computes one plan
per map and reads it out at the agent's cell (or at every cell); no parameter depends on the
map's size."""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxplan.agents.heads import NUM_ACTIONS, flat_normal, initializers, q_heads
from jaxplan.agents.value_iteration import value_iteration

VALUE_FLOOR = 1e-6  # value propagation network: the smallest divisor of the relative values (v is 0 far from a goal)
# The same with ``scale_free``: values fall to ~0.9 ** 120 ~ 3e-6 on 64x64 maps, and the gradient
# of a division holds the divisor's square (float32: 1e-38 and up, so no lower than ~1e-19). So
# the readout is scale-free for paths of up to ~390 moves at propagation 0.9 (0.9 ** 390 ~ 1e-18).
SCALE_FREE_FLOOR = 1e-18
VIN_CHANNELS = 8  # value iteration network: Q channels per cell (max-pooled into V)
# Set (to anything but 0) for the value iteration network's plain reference steps: a switch for
# a debugger and the bench (``reference_value_iteration``), read when a config's network is first
# made (``training.parts.parts``), so set it before the process trains.
VIN_REFERENCE_ENV = "JAXPLAN_VIN_REFERENCE"


def neighbourhoods(x: chex.Array) -> chex.Array:
    """(N, H, W, C) -> (N, H, W, 9C): each cell's 3x3 neighbourhood (row-major, zero outside).

    A 3x3 SAME convolution is ``Dense(neighbourhoods(x))``: a matmul whose gradient is a pad and
    slices, which XLA:CPU runs far faster inside a scan than a convolution's gradient.
    """
    h, w = x.shape[1:3]
    p = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return jnp.concatenate([p[:, i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=-1)


def vin_iterations(shape: tuple[int, int]) -> int:
    """Value-iteration steps for an (H, W) map: ``H + W + 4`` (the value has to reach the agent
    from the goal; on 8x8 maps with 20% walls 99.9% of BFS paths are shorter than 20)."""
    return shape[0] + shape[1] + 4


def reference_value_iteration(from_r: chex.Array, weights: chex.Array, iterations: int) -> chex.Array:
    """``value_iteration.value_iteration`` written plainly: ``iterations - 1`` unrolled steps of
    ``q = from_r + neighbourhoods(max_c q) @ weights`` in (N, H, W, C) layout (from ``q = from_r``).
    The same values up to float rounding, 2-3x slower on XLA:CPU; ``JAXPLAN_VIN_REFERENCE=1``
    makes ``make_network`` use it (for a debugger, and the bench's on/off row)."""
    q = from_r  # v = 0 at the first step
    for _ in range(iterations - 1):
        q = from_r + neighbourhoods(jnp.max(q, axis=-1, keepdims=True)) @ weights
    return q


def _map_layout(obs: chex.Array) -> chex.Array:
    """obs (..., H, W, 4) ``"grid"`` -> (N, H, W, 4): (wall, hazard, goal, inside-the-map) per
    cell, the leading axes flattened (the planning networks' input; the agent channel unread)."""
    x = obs.reshape((-1, *obs.shape[-3:]))
    return jnp.concatenate([x[..., :3], jnp.ones((*x.shape[:-1], 1), x.dtype)], axis=-1)


def _read_out(features: chex.Array, obs: chex.Array, other: chex.Array | None, every_cell: bool, heads):
    """A planning network's output from its per-cell ``features`` (N, H, W, F) and ``heads`` (a
    list of inputs (..., F) -> their Q (..., 4), one set of layers): Q at every cell (..., H, W,
    4) for ``every_cell``, else Q (..., 4) at obs's agent (its one-hot channel 3), or with
    ``other`` the pair ``(Q(obs), Q(other))`` from the same plan."""
    batch_shape, (h, w) = obs.shape[:-3], obs.shape[-3:-1]
    if every_cell:  # the plan ignores the agent: one plan, read out at every cell
        return heads([features.reshape((*batch_shape, h, w, features.shape[-1]))])[0]

    def at_agent(agent_obs):  # the features at the agent's cell: (..., F)
        agent = agent_obs.reshape((*features.shape[:-1], agent_obs.shape[-1]))[..., 3:4]
        return jnp.sum(features * agent, axis=(1, 2)).reshape((*batch_shape, -1))

    if other is None:
        return heads([at_agent(obs)])[0]
    chex.assert_equal_shape([obs, other])
    q, q_other = heads([at_agent(obs), at_agent(other)])
    return q, q_other


class ValueIterationNetwork(nn.Module):
    """obs (..., H, W, 4) ``"grid"`` channels (wall, hazard, goal, agent) -> Q (..., 4).

    A value iteration network (Tamar et al., 2016): a reward map ``r`` (H, W, 1) from each cell's
    3x3 neighbourhood of (wall, hazard, goal, inside-the-map); ``iterations`` steps of
    ``q_c = Dense_c(neighbourhoods(r)) + gamma_c * sum_k w_kc v(neighbour k)`` (H, W,
    ``VIN_CHANNELS``; ``w_.c`` a softmax over the 9 neighbours, ``gamma_c`` in (0, 1): a
    contraction), ``v = max_c q``, one set of weights for every step; then the agent's cell is
    read out: its ``q`` and its neighbourhood of ``[r, v]``, through ``hidden`` dense layers, to
    the Q head (dueling: the value stream through ``hidden`` layers of its own, see
    ``separate_value``). Translation-equivariant up to the readout, so what it learns on one map is the
    same rule on every map (and the same parameters serve every map size).

    The plan does not depend on where the agent is, so ``every_cell=True`` (the same parameters)
    maps obs (..., H, W, 4) to Q (..., H, W, 4) for the agent at every cell from one plan: what
    ``H * W`` calls with the agent moved would give, up to float rounding.
    """

    hidden: Sequence[int] = (64,)
    dueling: bool = False
    iterations: int | None = None  # None: ``vin_iterations`` of the map
    channels: int = VIN_CHANNELS
    init_scheme: str = "default"
    num_actions: int = NUM_ACTIONS
    reference: bool = False  # the plain unrolled Bellman steps (``reference_value_iteration``)
    every_cell: bool = False  # Q (..., H, W, 4) with the agent at each cell (the agent channel unread)
    # Dueling only: the value stream gets hidden layers of its own (see ``q_heads``); with one
    # shared trunk the dueling VIN planned far worse (docs/decisions.md, the planning network's recipe).
    separate_value: bool = True

    @nn.compact
    def __call__(self, obs: chex.Array, other: chex.Array | None = None):
        """Q (..., 4) at obs; with ``other`` (obs of the same shape on the same maps, the agent
        elsewhere), the pair ``(Q(obs), Q(other))`` from one plan (other's map channels unread)."""
        kernel_init, bias_init = initializers(self.init_scheme)
        h, w = obs.shape[-3:-1]
        layout = _map_layout(obs)  # (N, H, W, 4)
        r = nn.relu(
            nn.Dense(16, kernel_init=kernel_init, bias_init=bias_init, name="reward_hidden")(neighbourhoods(layout))
        )
        r = nn.Dense(1, kernel_init=kernel_init, bias_init=bias_init, name="reward")(r)  # (N, H, W, 1)
        # The transition, q_c = from_r_c + gamma_c * sum_k softmax_k(logits[:, c]) * v(offset k):
        # per channel a discounted average of the neighbours' values (gamma_c = sigmoid in (0, 1)),
        # so each step is a contraction and V stays bounded however many steps run (an
        # unconstrained kernel amplifies V on some initialisations and those seeds never learn).
        # The reward half is the same at every step, so it is applied once.
        from_r = nn.Dense(self.channels, kernel_init=kernel_init, bias_init=bias_init, name="transition_reward")(
            neighbourhoods(r)
        )  # (N, H, W, channels)
        logits = self.param("transition_logits", flat_normal(1.0), (9, self.channels))
        discount = nn.sigmoid(self.param("transition_discount", nn.initializers.constant(2.0), (self.channels,)))
        weights = discount * nn.softmax(logits, axis=0)  # (9, channels), each column sums to gamma_c

        steps = self.iterations or vin_iterations((h, w))
        if self.reference:
            q = reference_value_iteration(from_r, weights, steps)
        else:
            q = value_iteration(from_r, weights, steps)
        v = jnp.max(q, axis=-1, keepdims=True)
        features = jnp.concatenate([q, neighbourhoods(jnp.concatenate([r, v], axis=-1))], axis=-1)

        def heads(inputs):  # the Q head on each of ``inputs`` (..., F), one set of layers
            return q_heads(inputs, self.hidden, self.dueling, self.num_actions, self.init_scheme, self.separate_value)

        return _read_out(features, obs, other, self.every_cell, heads)


def max_propagation(
    goal: chex.Array, propagation: chex.Array, iterations: int, fixed_point: bool = False
) -> chex.Array:
    """goal, propagation (N, H, W), both in [0, 1] -> v (N, H, W) in [0, 1]: from ``v = goal``,
    ``iterations`` steps of ``v <- max(v, max_k goal + propagation * (v_k - goal))`` over the four
    neighbours ``k`` (up, down, left, right; zero outside the map) of every cell. With
    ``fixed_point`` the steps run in a ``lax.while_loop`` that stops once a step changes nothing
    (still at most ``iterations``): the same ``v``, bitwise, forward only (no reverse-mode gradient).

    Each step is a convex combination and a max, so ``v`` stays in [0, 1] and never decreases
    however many steps run; with ``propagation = gamma`` on free cells, 0 on walls and hazards
    and ``goal`` the goal's indicator, ``v = gamma ** d`` at BFS distance ``d`` from the goal
    (exact for ``d <= iterations``): the max follows shortest paths, not averages over them."""
    base = (1.0 - propagation) * goal

    def step(v, _):
        p = jnp.pad(v, ((0, 0), (1, 1), (1, 1)))
        best = jnp.maximum(jnp.maximum(p[:, :-2, 1:-1], p[:, 2:, 1:-1]), jnp.maximum(p[:, 1:-1, :-2], p[:, 1:-1, 2:]))
        return jnp.maximum(v, base + propagation * best), None

    if not fixed_point:
        v, _ = jax.lax.scan(step, goal, None, length=iterations)
        return v

    def again(carry):  # the last step changed v, and fewer than ``iterations`` ran
        _, changed, i = carry
        return changed & (i < iterations)

    def sweep(carry):
        v, _, i = carry
        new, _ = step(v, None)
        return new, jnp.any(new != v), i + 1

    v, _, _ = jax.lax.while_loop(again, sweep, (goal, jnp.array(True), jnp.array(0, jnp.int32)))
    return v


def next_values(v: chex.Array, passable: chex.Array) -> chex.Array:
    """v, passable (N, H, W) -> (N, H, W, 4): for each cell and action (up, down, left, right),
    ``v`` at the cell the action leads to: the neighbour where it is passable (``passable`` 1
    inside the map off walls, 0 elsewhere), the cell itself where a wall or the border blocks the
    move (the env leaves the agent in place)."""
    pv = jnp.pad(v, ((0, 0), (1, 1), (1, 1)))
    pp = jnp.pad(passable, ((0, 0), (1, 1), (1, 1)))
    moves = [(slice(None, -2), slice(1, -1)), (slice(2, None), slice(1, -1))]  # up, down
    moves += [(slice(1, -1), slice(None, -2)), (slice(1, -1), slice(2, None))]  # left, right
    out = [jnp.where(pp[:, r, c] > 0, pv[:, r, c], v) for r, c in moves]
    return jnp.stack(out, axis=-1)


class ValuePropagationNetwork(nn.Module):
    """obs (..., H, W, 4) ``"grid"`` channels (wall, hazard, goal, agent) -> Q (..., 4).

    A max-propagation value network (MVProp, Nardelli et al., 2019, "Value Propagation
    Networks", made for agents trained by reward): from each cell's 3x3 neighbourhood of (wall,
    hazard, goal, inside-the-map), plus a direct path from the cell's own channels (see
    ``cell_prior``), a goal map and a propagation map, each a sigmoid in [0, 1]; ``iterations``
    steps of ``max_propagation`` (one set of weights, every map size); then the agent's cell is
    read out: its 3x3 neighbourhood of (layout, v, v over its max there, goal, propagation), 72
    features, through ``hidden`` dense layers to the Q head (dueling: the value stream through
    layers of its own), plus ``plan_scale * v(s')`` per action (``plan_readout``, s' the cell the
    action leads to). Where the value iteration network averages its neighbours (a softmax),
    this takes their max, so a value decays by the learned propagation per move along the
    shortest path only.

    Why the parts (random 8x8 maps, DQN, 4 seeds, 500k env steps, 1,000 held-out maps; success,
    on paths of 14+ moves, then on 16x16 / 24x24 maps never trained on): the relative values (the
    best neighbour reads 1 at any distance) 99.1 -> 99.7%, 82.3 -> 92.7%, 80.8 -> 86.9 / 59.3%;
    the goal map's off-goal floor lowered (``goal_logit``, ``goal_prior``) 99.6%, 90.3%, 88.9 /
    65.0%; with ``plan_readout`` too 100.0% (every seed), 100%, 97.4 / 84.8%.
    For maps larger than trained on: ``scale_free``, ``goal_gate``, ``wall_gate`` and
    ``fixed_point`` (config ``plan_*``; measured in docs/results/2026-12-25-any-size.md). The
    plan ``v`` (N, H, W) is sown as ``intermediates`` ``plan``.
    Interface as ``ValueIterationNetwork`` (``every_cell``, ``other``).
    """

    hidden: Sequence[int] = (64,)
    dueling: bool = False
    iterations: int | None = None  # None: ``vin_iterations`` of the map
    init_scheme: str = "default"
    num_actions: int = NUM_ACTIONS
    every_cell: bool = False  # Q (..., H, W, 4) with the agent at each cell (the agent channel unread)
    separate_value: bool = True
    # Initial logits before the cell's own path: propagation sigmoid(2.2) = 0.90 (the recipe's
    # discount), so values carry across the map; goal map sigmoid(-8) = 3e-4 off the goal. Each
    # cell's value is at least (1 - propagation) * goal, so the goal map off the goal is a floor
    # under which a plan cannot reach: 0.1 * 0.05 = 0.005 ~ 0.9 ** 50 at sigmoid(-3) = 0.05 (before;
    # its cell-to-cell noise stopped walks ~30 moves out), 0.1 * 3e-4 ~ 0.9 ** 100 at 3e-4
    # (``goal_gate`` removes the floor).
    propagation_logit: float = 2.2
    goal_logit: float = -8.0
    # A direct (linear) path from each cell's own (wall, hazard, goal) to the two logits, its
    # kernel initialised to -cell_prior from walls and hazards to the propagation and +goal_prior
    # from the goal to the goal map (so the goal's logit starts at -8 + 14 = 6: 0.998): the plan
    # starts close to BFS's and training refines it (without it, some seeds' propagation collapsed
    # and never recovered: docs/decisions.md, the planning network's recipe).
    cell_prior: float = 6.0
    goal_prior: float = 14.0
    # Q(s, a) = head(features) + plan_scale * v(s'), s' the cell action a leads to (``next_values``):
    # the form of Q = r + gamma * V(s') with V read from the plan, the head fitting the rest (the
    # rewards of hazards, bumps and the goal, all local). Far from the goal the actions' values
    # differ by ~v * (1 - gamma ** 2), under the head's own error; the plan's term keeps that
    # difference exact (measured against other readouts: docs/decisions.md). In dueling the term
    # is added to V + (A - mean A) as it is, a third stream of fixed form.
    plan_readout: bool = True
    # Scale-free readout: the head reads only features that do not shrink with the distance to
    # the goal (the layout, v over its neighbourhood's max m, the goal and propagation maps, not
    # v itself) and its output is scaled by m: Q = m * head + plan_scale * v(s'). Then Q / m, and
    # so the greedy action, is the same function of the cell's surroundings at any distance.
    scale_free: bool = False
    # The goal map gated by the goal channel (0 off the goal): no floor under the plan, which
    # otherwise stops values where gamma ** d falls under (1 - propagation) * goal off the goal.
    goal_gate: bool = False
    # The propagation map gated by the wall and hazard channels (0 on both: no path crosses a wall
    # or goes on past a hazard). A learned propagation leaks values through walls (8x8 maps have
    # short detours), and on large maps a leak beats a long detour.
    wall_gate: bool = False
    # With ``every_cell`` (scoring: no gradient), propagate to the fixed point, at most H * W
    # steps (a while loop), instead of ``iterations``: paths longer than H + W + 4 moves planned.
    fixed_point: bool = False

    @nn.compact
    def __call__(self, obs: chex.Array, other: chex.Array | None = None):
        """Q (..., 4) at obs; with ``other`` (obs of the same shape on the same maps, the agent
        elsewhere), the pair ``(Q(obs), Q(other))`` from one plan (other's map channels unread)."""
        kernel_init, bias_init = initializers(self.init_scheme)
        h, w = obs.shape[-3:-1]
        layout = _map_layout(obs)  # (N, H, W, 4)
        hidden = nn.relu(
            nn.Dense(16, kernel_init=kernel_init, bias_init=bias_init, name="map_hidden")(neighbourhoods(layout))
        )
        prior, goal_prior = self.cell_prior, self.goal_prior
        cell_kernel = jnp.array([[0.0, -prior], [0.0, -prior], [goal_prior, 0.0]])  # (wall, hazard, goal) -> logits
        cell = nn.Dense(2, use_bias=False, kernel_init=lambda *_: cell_kernel, name="cell")(layout[..., :3])
        goal_logit = nn.Dense(
            1, kernel_init=kernel_init, bias_init=nn.initializers.constant(self.goal_logit), name="goal"
        )(hidden)
        propagation_logit = nn.Dense(
            1, kernel_init=kernel_init, bias_init=nn.initializers.constant(self.propagation_logit), name="propagation"
        )(hidden)
        goal = nn.sigmoid(goal_logit + cell[..., :1])  # (N, H, W, 1)
        if self.goal_gate:
            goal = goal * layout[..., 2:3]
        propagation = nn.sigmoid(propagation_logit + cell[..., 1:])
        if self.wall_gate:
            propagation = propagation * (1.0 - layout[..., 0:1]) * (1.0 - layout[..., 1:2])
        steps = self.iterations or vin_iterations((h, w))
        if self.fixed_point and self.every_cell:
            v = max_propagation(goal[..., 0], propagation[..., 0], h * w, fixed_point=True)[..., None]
        else:
            v = max_propagation(goal[..., 0], propagation[..., 0], steps)[..., None]
        self.sow("intermediates", "plan", v[..., 0])  # (N, H, W): read with mutable=["intermediates"]
        around = neighbourhoods(v)  # (N, H, W, 9)
        top = jnp.max(around, axis=-1, keepdims=True)  # m: (N, H, W, 1)
        relative = around / jnp.maximum(top, SCALE_FREE_FLOOR if self.scale_free else VALUE_FLOOR)
        parts = [neighbourhoods(layout), relative, neighbourhoods(goal), neighbourhoods(propagation)]
        if not self.scale_free:
            parts.insert(1, around)
        own_features = sum(x.shape[-1] for x in parts)  # the head's inputs: 72, or 63 scale-free
        if self.plan_readout:  # then v(s') per action, 4 more columns (not the head's input)
            parts.append(next_values(v[..., 0], layout[..., 3] * (1.0 - layout[..., 0])))
        if self.scale_free:  # then m, the last column (not the head's input)
            parts.append(top)
        features = jnp.concatenate(parts, axis=-1)  # (N, H, W, own_features [+ 4] [+ 1])
        plan_scale = self.param("plan_scale", nn.initializers.constant(1.0), ()) if self.plan_readout else None

        def heads(inputs):  # the Q head on each of ``inputs`` (..., features), one set of layers
            own = [x[..., :own_features] for x in inputs]
            qs = q_heads(own, self.hidden, self.dueling, self.num_actions, self.init_scheme, self.separate_value)
            if self.scale_free:
                qs = [x[..., -1:] * q for x, q in zip(inputs, qs, strict=True)]
            if plan_scale is None:
                return qs
            nxt = slice(own_features, own_features + self.num_actions)
            return [q + plan_scale * x[..., nxt] for x, q in zip(inputs, qs, strict=True)]

        return _read_out(features, obs, other, self.every_cell, heads)


# The networks that plan over the whole grid: the plan ignores the agent (one plan per map,
# ``every_cell``) and no parameter depends on the map size.
PLANNERS = (ValueIterationNetwork, ValuePropagationNetwork)  # config names: ``PLANNING_NETWORKS``
