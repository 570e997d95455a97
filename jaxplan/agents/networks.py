"""Q-networks: an MLP for vector observations, a small CNN and a value iteration network for
``"grid"`` images, a Q table, each with an optional dueling head ``Q = V + (A - mean_a A)``
(Wang et al., 2016)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxplan.agents.value_iteration import value_iteration

NUM_ACTIONS = 4
VALUE_FLOOR = 1e-6  # value propagation network: the smallest divisor of the relative values (v is 0 far from a goal)
READOUT_FEATURES = 72  # value propagation network: the Q head's inputs per cell (see its docstring)
VIN_CHANNELS = 8  # value iteration network: Q channels per cell (max-pooled into V)
# Set (to anything but 0) for the value iteration network's plain reference steps: a switch for
# a debugger and the bench (``reference_value_iteration``), read when a config's network is first
# made (``training.loop.parts``), so set it before the process trains.
VIN_REFERENCE_ENV = "JAXPLAN_VIN_REFERENCE"
# Set (to anything but 0) for the dueling head's reference: ``jnp.mean`` and autodiff in place of
# ``_dueling_combine``'s adds; read when a network is traced, so set it before the process trains.
PLAIN_DUELING_ENV = "JAXPLAN_PLAIN_DUELING"
# Dense kernels of at most SMALL_KERNEL_ENTRIES entries (in x out) take ``_small_matmul``. Under
# ``vmap`` XLA:CPU runs a dot as one small matmul call per seed and hands reductions to YNNPACK,
# both slow at these sizes, so ``_small_matmul`` runs each contraction of at most UNROLL_MAX
# terms as that many multiply-adds: no dot, no reduce. Longer contractions stay a matmul (forward,
# ``dx``) or a broadcast product summed over the batch (``dW``), except a one-column kernel's
# ``dW``, which takes a dot (an (N, I, 1) reduce is slow there). Measured: docs/performance.md.
SMALL_KERNEL_ENTRIES = 256
UNROLL_MAX = 32


def _matmul(a: chex.Array, b: chex.Array) -> chex.Array:
    """a (..., K) @ b (K, O): for K <= UNROLL_MAX the K multiply-adds ``sum_k a[..., k, None] * b[k]``."""
    if b.shape[0] > UNROLL_MAX:
        return a @ b
    out = a[..., 0, None] * b[0]
    for k in range(1, b.shape[0]):
        out = out + a[..., k, None] * b[k]
    return out


@jax.custom_vjp
def _small_matmul(x: chex.Array, kernel: chex.Array) -> chex.Array:
    """x (..., I) @ kernel (I, O) for a small kernel, with ``dx = g @ kernel.T`` and ``dW = x.T @ g``
    (over the flattened batch) each unrolled where short enough (see ``UNROLL_MAX``)."""
    return _matmul(x, kernel)


def _small_matmul_fwd(x, kernel):
    return _matmul(x, kernel), (x, kernel)


def _small_matmul_bwd(res, g):
    x, kernel = res
    x_rows, g_rows = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])  # (N, I), (N, O)
    if x_rows.shape[0] <= UNROLL_MAX:
        d_kernel = _matmul(x_rows.T, g_rows)
    elif g_rows.shape[-1] == 1:  # one output column: a dot (see UNROLL_MAX)
        d_kernel = jax.lax.dot_general(x_rows, g_rows, (((0,), (0,)), ((), ())))  # (I, 1)
    else:
        d_kernel = jnp.sum(x_rows[:, :, None] * g_rows[:, None, :], axis=0)  # (I, O)
    return _matmul(g, kernel.T), d_kernel


_small_matmul.defvjp(_small_matmul_fwd, _small_matmul_bwd)


def _dense_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``lax.dot_general`` for ``nn.Dense``, except that kernels of at most
    ``SMALL_KERNEL_ENTRIES`` entries take ``_small_matmul`` (the same values and gradients, up to
    float rounding)."""
    plain = dimension_numbers == (((lhs.ndim - 1,), (0,)), ((), ()))
    if rhs.ndim == 2 and rhs.size <= SMALL_KERNEL_ENTRIES and plain:
        return _small_matmul(lhs, rhs)
    return jax.lax.dot_general(
        lhs, rhs, dimension_numbers, precision=precision, preferred_element_type=preferred_element_type
    )


def _dense(features: int, kernel_init, bias_init, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, kernel_init=kernel_init, bias_init=bias_init, dot_general=_dense_dot_general, name=name)


def small_kernels(params) -> bool:
    """Whether every weight of ``params`` (a pytree of arrays or ``jax.ShapeDtypeStruct``) is a
    vector or a matrix of at most ``SMALL_KERNEL_ENTRIES`` entries: a network of small layers
    only, like the ``paper`` preset's MLP (every dense layer taking ``_small_matmul``) or a Q table
    of at most 64 cells. False for the ``default`` 64x64 MLP, convolutions and the value
    iteration network."""
    shapes = [tuple(x.shape) for x in jax.tree.leaves(params)]
    return all(len(s) <= 1 or (len(s) == 2 and math.prod(s) <= SMALL_KERNEL_ENTRIES) for s in shapes)


LECUN_TRUNCATION = 2.0  # lecun_normal: a normal truncated at +-2 standard deviations
LECUN_STD_CORRECTION = 0.87962566103423978  # std of N(0, 1) truncated to [-2, 2]


def _flat_normal(stddev: float):
    """``nn.initializers.normal(stddev)``, drawn flat and reshaped (the same values)."""

    def init(key, shape, dtype=jnp.float32):
        return (jax.random.normal(key, (math.prod(shape),), dtype) * stddev).reshape(shape)

    return init


def _flat_lecun_normal(key, shape, dtype=jnp.float32):
    """``nn.initializers.lecun_normal()`` (fan in = all axes but the last), drawn flat and
    reshaped (the same values)."""
    stddev = jnp.sqrt(jnp.array(1.0 / math.prod(shape[:-1]), dtype)) / jnp.array(LECUN_STD_CORRECTION, dtype)
    flat = jax.random.truncated_normal(key, -LECUN_TRUNCATION, LECUN_TRUNCATION, (math.prod(shape),), dtype)
    return (flat * stddev).reshape(shape)


def _initializers(init: str):
    """(kernel_init, bias_init): ``"tutorial"`` is N(0, 0.3) weights and 0.1 biases, ``"default"``
    lecun normal weights and zero biases.

    Values equal flax's initializers; the draws are flat because under ``vmap`` a draw of a
    (seeds, in, out) block compiles to a threefry kernel that LLVM takes ~0.3 s over, against
    a few ms for (seeds, in * out) (measured on the ``paper`` preset at 256 seeds).
    """
    if init == "tutorial":
        return _flat_normal(0.3), nn.initializers.constant(0.1)
    return _flat_lecun_normal, nn.initializers.zeros


def _sum_last(x: chex.Array) -> chex.Array:
    """``x.sum(-1, keepdims=True)`` as adds, no reduce: halves added pairwise while the length
    is even (4 actions: ``(x0 + x2) + (x1 + x3)``), then what is left in order."""
    while x.shape[-1] > 1 and x.shape[-1] % 2 == 0:
        half = x.shape[-1] // 2
        x = x[..., :half] + x[..., half:]
    total = x[..., :1]
    for k in range(1, x.shape[-1]):
        total = total + x[..., k : k + 1]
    return total


@jax.custom_vjp
def _dueling_combine(value: chex.Array, advantage: chex.Array) -> chex.Array:
    """``value + advantage - mean_a advantage``: value (..., 1), advantage (..., A) -> Q (..., A),
    with the mean and the backward pass's sums over the A actions as adds (``_sum_last``). With
    ``jnp.mean`` and autodiff, XLA:CPU runs three reductions over the 4 actions per call (the
    mean, its transpose, the value's broadcast transposed), which under ``vmap`` it hands to
    YNNPACK: the ``paper`` preset's Dueling trainer ran 7x slower than plain DQN's at 256 seeds
    (34.4 s against 4.9 s, ``make bench``'s ``paper-5x5/paper-dueling`` rows)."""
    return value + advantage - _sum_last(advantage) / advantage.shape[-1]


def _dueling_combine_fwd(value, advantage):
    return _dueling_combine(value, advantage), None


def _dueling_combine_bwd(_, g):
    total = _sum_last(g)  # (..., 1): dQ/dV summed over the actions
    return total, g - total / g.shape[-1]


_dueling_combine.defvjp(_dueling_combine_fwd, _dueling_combine_bwd)


def _dueling(value: chex.Array, advantage: chex.Array) -> chex.Array:
    """The dueling head's ``Q = V + (A - mean_a A)``: ``_dueling_combine`` for a short action axis,
    or ``jnp.mean`` and autodiff (the reference) with ``$JAXPLAN_PLAIN_DUELING`` set (to anything
    but 0) or more than ``UNROLL_MAX`` actions. The two agree up to float rounding."""
    plain = os.environ.get(PLAIN_DUELING_ENV, "") not in ("", "0")
    if plain or advantage.shape[-1] > UNROLL_MAX:
        return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)
    return _dueling_combine(value, advantage)


def _q_heads(
    inputs: Sequence[chex.Array],
    hidden: Sequence[int],
    dueling: bool,
    num_actions: int,
    init: str,
    separate_value: bool = False,
):
    """features (..., F) -> Q (..., num_actions) for each of ``inputs``, through one set of layers:
    ReLU ``hidden`` dense layers, then a plain Q layer ("q") or the dueling head ("value",
    "advantage"). With ``separate_value`` the dueling value stream has ReLU ``hidden`` layers of
    its own ("value_hidden_0", ...) in place of sharing the advantage's (Wang et al. 2016's two
    streams). Called from a module's compact ``__call__``, so the layers are that module's
    submodules (Dense_0, ..., q)."""
    kernel_init, bias_init = _initializers(init)
    layers = [_dense(width, kernel_init, bias_init) for width in hidden]
    value_layers = layers
    if dueling:
        if separate_value:
            value_layers = [
                _dense(width, kernel_init, bias_init, name=f"value_hidden_{i}") for i, width in enumerate(hidden)
            ]
        value = _dense(1, kernel_init, bias_init, name="value")
        advantage = _dense(num_actions, kernel_init, bias_init, name="advantage")
    else:
        q = _dense(num_actions, kernel_init, bias_init, name="q")

    def stream(x, stream_layers):
        for layer in stream_layers:
            x = nn.relu(layer(x))
        return x

    def head(x):
        h = stream(x, layers)
        if not dueling:
            return q(h)
        a = advantage(h)
        h_value = stream(x, value_layers) if separate_value else h
        return _dueling(value(h_value), a)

    return [head(x) for x in inputs]


def _q_head(
    x: chex.Array, hidden: Sequence[int], dueling: bool, num_actions: int, init: str, separate_value: bool = False
) -> chex.Array:
    """features (..., F) -> Q (..., num_actions): ``_q_heads`` of one input."""
    return _q_heads([x], hidden, dueling, num_actions, init, separate_value)[0]


class QNetwork(nn.Module):
    """obs (..., *obs_shape) -> Q (..., 4), ``obs_rank = len(obs_shape)``.

    ``conv`` adds a CNN torso (two 3x3 SAME convolutions, 16 and 32 channels) for (H, W, C)
    inputs; otherwise the observation is flattened into the MLP.
    """

    hidden: Sequence[int] = (64, 64)
    dueling: bool = False
    conv: bool = False
    init_scheme: str = "default"  # "default" (lecun) or "tutorial"
    obs_rank: int = 1
    num_actions: int = NUM_ACTIONS

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        kernel_init, bias_init = _initializers(self.init_scheme)
        batch_shape = obs.shape[: obs.ndim - self.obs_rank]
        x = obs
        if self.conv:
            x = x.reshape((-1, *obs.shape[-3:]))
            for features in (16, 32):
                x = nn.relu(nn.Conv(features, (3, 3), padding="SAME", kernel_init=kernel_init, bias_init=bias_init)(x))
        x = x.reshape((*batch_shape, -1))
        return _q_head(x, self.hidden, self.dueling, self.num_actions, self.init_scheme)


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
    # Dueling only: the value stream gets hidden layers of its own (see ``_q_heads``); with one
    # shared trunk the dueling VIN planned far worse (docs/decisions.md, the planning network's recipe).
    separate_value: bool = True

    @nn.compact
    def __call__(self, obs: chex.Array, other: chex.Array | None = None):
        """Q (..., 4) at obs; with ``other`` (obs of the same shape on the same maps, the agent
        elsewhere), the pair ``(Q(obs), Q(other))`` from one plan (other's map channels unread)."""
        kernel_init, bias_init = _initializers(self.init_scheme)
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
        logits = self.param("transition_logits", _flat_normal(1.0), (9, self.channels))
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
            return _q_heads(inputs, self.hidden, self.dueling, self.num_actions, self.init_scheme, self.separate_value)

        return _read_out(features, obs, other, self.every_cell, heads)


def max_propagation(goal: chex.Array, propagation: chex.Array, iterations: int) -> chex.Array:
    """goal, propagation (N, H, W), both in [0, 1] -> v (N, H, W) in [0, 1]: from ``v = goal``,
    ``iterations`` steps of ``v <- max(v, max_k goal + propagation * (v_k - goal))`` over the four
    neighbours ``k`` (up, down, left, right; zero outside the map) of every cell.

    Each step is a convex combination and a max, so ``v`` stays in [0, 1] and never decreases
    however many steps run; with ``propagation = gamma`` on free cells, 0 on walls and hazards
    and ``goal`` the goal's indicator, ``v = gamma ** d`` at BFS distance ``d`` from the goal
    (exact for ``d <= iterations``): the max follows shortest paths, not averages over them."""
    base = (1.0 - propagation) * goal

    def step(v, _):
        p = jnp.pad(v, ((0, 0), (1, 1), (1, 1)))
        best = jnp.maximum(jnp.maximum(p[:, :-2, 1:-1], p[:, 2:, 1:-1]), jnp.maximum(p[:, 1:-1, :-2], p[:, 1:-1, 2:]))
        return jnp.maximum(v, base + propagation * best), None

    v, _ = jax.lax.scan(step, goal, None, length=iterations)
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
    # under which a plan cannot reach: at sigmoid(-3) = 0.05 (before) it stopped values ~30 moves
    # from the goal (0.9 ** 30 ~ 0.005 ~ 0.1 * 0.05), at 3e-4 ~80.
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

    @nn.compact
    def __call__(self, obs: chex.Array, other: chex.Array | None = None):
        """Q (..., 4) at obs; with ``other`` (obs of the same shape on the same maps, the agent
        elsewhere), the pair ``(Q(obs), Q(other))`` from one plan (other's map channels unread)."""
        kernel_init, bias_init = _initializers(self.init_scheme)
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
        propagation = nn.sigmoid(propagation_logit + cell[..., 1:])
        steps = self.iterations or vin_iterations((h, w))
        v = max_propagation(goal[..., 0], propagation[..., 0], steps)[..., None]
        around = neighbourhoods(v)  # (N, H, W, 9)
        relative = around / jnp.maximum(jnp.max(around, axis=-1, keepdims=True), VALUE_FLOOR)
        parts = [neighbourhoods(layout), around, relative, neighbourhoods(goal), neighbourhoods(propagation)]
        if self.plan_readout:  # then v(s') per action, 4 more columns (not the head's input)
            parts.append(next_values(v[..., 0], layout[..., 3] * (1.0 - layout[..., 0])))
        features = jnp.concatenate(parts, axis=-1)  # (N, H, W, 72 or 76)
        plan_scale = self.param("plan_scale", nn.initializers.constant(1.0), ()) if self.plan_readout else None

        def heads(inputs):  # the Q head on each of ``inputs`` (..., 72 or 76), one set of layers
            own = [x[..., :READOUT_FEATURES] for x in inputs]
            qs = _q_heads(own, self.hidden, self.dueling, self.num_actions, self.init_scheme, self.separate_value)
            if plan_scale is None:
                return qs
            return [q + plan_scale * x[..., READOUT_FEATURES:] for x, q in zip(inputs, qs, strict=True)]

        return _read_out(features, obs, other, self.every_cell, heads)


# The networks that plan over the whole grid: the plan ignores the agent (one plan per map,
# ``every_cell``) and no parameter depends on the map size.
PLANNERS = (ValueIterationNetwork, ValuePropagationNetwork)  # config names: ``PLANNING_NETWORKS``


def q_pair(network: nn.Module, params, obs: chex.Array, other: chex.Array) -> tuple[chex.Array, chex.Array]:
    """``(Q(obs), Q(other))``, each (..., 4), for ``other`` on the same maps as ``obs`` (a
    transition's next observation): one plan for both where the network plans (the value
    iteration network's plan ignores the agent), else two calls."""
    if isinstance(network, PLANNERS) and not network.every_cell:
        return network.apply(params, obs, other)
    return network.apply(params, obs), network.apply(params, other)


class QTable(nn.Module):
    """A Q table read by a one-hot observation: obs (..., S) -> obs @ table (..., 4), zeros at init."""

    num_actions: int = NUM_ACTIONS

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        table = self.param("table", nn.initializers.zeros, (obs.shape[-1], self.num_actions))
        return obs @ table


def make_network(network: str, hidden: Sequence[int], dueling: bool, init: str, obs_rank: int = 1) -> nn.Module:
    """The module for a config's ``network`` field (``"mlp"``, ``"cnn"``, ``"vin"``, ``"mvprop"`` or ``"table"``)."""
    if network == "table":
        return QTable()
    if network == "mvprop":
        return ValuePropagationNetwork(hidden=tuple(hidden), dueling=dueling, init_scheme=init)
    if network == "vin":
        reference = os.environ.get(VIN_REFERENCE_ENV, "") not in ("", "0")
        return ValueIterationNetwork(hidden=tuple(hidden), dueling=dueling, init_scheme=init, reference=reference)
    return QNetwork(hidden=tuple(hidden), dueling=dueling, conv=network == "cnn", init_scheme=init, obs_rank=obs_rank)
