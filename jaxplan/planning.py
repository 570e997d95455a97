"""Exact planning oracles on a map: BFS shortest paths, value iteration, walks of a policy.

All functions are pure and jittable, take the map through ``EnvParams`` and share the env's
one-step rule (``jaxplan.env.dynamics``), so their semantics match the env exactly (without
the time limit). ``bfs_distances`` lives with the env (``jaxplan.env.bfs``) and is re-exported
here. Every walk (greedy, random, rendered) is one ``rollout``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from jaxplan.carry import batched_like
from jaxplan.env import constants as C
from jaxplan.env import dynamics, prng
from jaxplan.env.bfs import UNREACHABLE, bfs_distances
from jaxplan.env.types import EnvParams

__all__ = [
    "UNREACHABLE",
    "Evaluation",
    "Path",
    "Rollout",
    "ValueIteration",
    "Walks",
    "bfs_distances",
    "evaluate_policy",
    "greedy_rollout",
    "greedy_walks",
    "nonterminal_mask",
    "optimal_walks",
    "random_rollout",
    "rollout",
    "shortest_path",
    "transition_table",
    "value_iteration",
]


class Path(NamedTuple):
    """A path on the grid, padded to a fixed length."""

    positions: chex.Array  # (max_len + 1, 2) int32; entries past ``length`` repeat the last cell
    length: chex.Array  # () int32, number of moves, or UNREACHABLE if there is no path


def shortest_path(params: EnvParams, start: chex.Array | None = None) -> Path:
    """A BFS-shortest path from ``start`` (default ``params.start``) to the goal.

    Ties are broken by the action order up, down, left, right. ``positions`` has
    H*W + 1 rows.
    """
    dist = bfs_distances(params)
    h, w = params.cells.shape
    start = params.start if start is None else jnp.asarray(start, jnp.int32)
    moves = jnp.asarray(C.MOVES)

    def step(pos, _):
        here = dist[pos[0], pos[1]]
        targets = pos + moves  # (4, 2)
        inside = jnp.all((targets >= 0) & (targets < jnp.array([h, w])), axis=1)
        safe = jnp.clip(targets, 0, jnp.array([h - 1, w - 1]))
        down_hill = inside & (dist[safe[:, 0], safe[:, 1]] == here - 1) & (here > 0)
        nxt = jnp.where(jnp.any(down_hill), safe[jnp.argmax(down_hill)], pos)
        return nxt, nxt

    _, rest = jax.lax.scan(step, start, None, length=h * w)
    return Path(positions=jnp.concatenate([start[None], rest]), length=dist[start[0], start[1]])


def transition_table(params: EnvParams) -> dynamics.Outcome:
    """The one-step rule for every cell and action: each field has leading shape (H, W, 4)."""
    h, w = params.cells.shape
    rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.int32), jnp.arange(w, dtype=jnp.int32), indexing="ij")
    pos = jnp.stack([rr, cc], axis=-1)  # (H, W, 2)
    actions = jnp.arange(C.NUM_ACTIONS, dtype=jnp.int32)
    per_action = jax.vmap(lambda p, a: dynamics.outcome(params, p, a), in_axes=(None, 0))
    return jax.vmap(jax.vmap(per_action, in_axes=(0, None)), in_axes=(0, None))(pos, actions)


def nonterminal_mask(params: EnvParams) -> chex.Array:
    """(H, W) bool: cells where the agent can stand and act (empty cells)."""
    return params.cells == C.EMPTY


class ValueIteration(NamedTuple):
    """Optimal values of a map."""

    q: chex.Array  # (H, W, 4) float32, Q*[row, col, action]; 0 on walls, goal and hazards
    v: chex.Array  # (H, W) float32, V* = max_a Q*; 0 on walls, goal and hazards
    iterations: chex.Array  # () int32, sweeps until the largest change fell below ``tol``


def value_iteration(
    params: EnvParams, discount: float | chex.Array, tol: float = 1e-7, max_iters: int = 10_000
) -> ValueIteration:
    """Q* and V* by value iteration, with the env's transitions and no time limit.

    ``Q*(s, a) = r(s, a) + discount * (1 - terminated(s, a)) * V*(s')``.
    """
    table = transition_table(params)
    free = nonterminal_mask(params)
    discount = jnp.asarray(discount, jnp.float32)
    cont = discount * (1.0 - table.terminated.astype(jnp.float32))  # (H, W, 4)

    def backup(v):
        q = table.reward + cont * v[table.pos[..., 0], table.pos[..., 1]]
        return jnp.where(free[..., None], q, 0.0)

    def sweep(carry):
        v, _, i = carry
        new_v = backup(v).max(axis=-1)
        return new_v, jnp.max(jnp.abs(new_v - v)), i + 1

    h, w = params.cells.shape
    init = (jnp.zeros((h, w), jnp.float32), jnp.array(jnp.inf, jnp.float32), jnp.array(0, jnp.int32))
    v, _, iters = jax.lax.while_loop(lambda c: (c[1] > tol) & (c[2] < max_iters), sweep, init)
    q = backup(v)
    return ValueIteration(q=q, v=q.max(axis=-1) * free, iterations=iters)


class Rollout(NamedTuple):
    """A walk from one start cell."""

    reached_goal: chex.Array  # () bool
    hit_hazard: chex.Array  # () bool
    length: chex.Array  # () int32, moves until termination (``max_steps`` if none)
    path: chex.Array  # (max_steps + 1, 2) int32; positions after termination repeat the last
    ret: chex.Array  # () float32, undiscounted return


def rollout(
    act: Callable[[chex.Array, Any], chex.Array],
    params: EnvParams,
    start: chex.Array | None = None,
    max_steps: int | None = None,
    noise: Any = None,
    table: chex.Array | None = None,
) -> Rollout:
    """Walk with ``act(pos (2,), u) -> action ()`` from ``start`` (default ``params.start``)
    until termination or ``max_steps`` moves (default H*W), with the env's one-step rule.

    ``noise`` (a pytree with leading axis ``max_steps``, e.g. keys) gives each step its ``u``;
    without it ``u`` is None. ``table``, the action table ``act`` reads if any, only speeds up tracing
    under ``vmap`` (``jaxplan.carry``). The one walk behind ``greedy_rollout``,
    ``random_rollout``, the evaluation and the rendered paths.
    """
    h, w = params.cells.shape
    max_steps = h * w if max_steps is None else int(max_steps)
    start = params.start if start is None else jnp.asarray(start, jnp.int32)

    def step(carry, u):
        pos, done, goal, hazard, length, ret = carry
        out = dynamics.outcome(params, pos, act(pos, u))
        live = ~done
        pos = jnp.where(live, out.pos, pos)
        carry = (
            pos,
            done | out.terminated,
            goal | (live & out.reached_goal),
            hazard | (live & out.hit_hazard),
            length + live.astype(jnp.int32),
            ret + jnp.where(live, out.reward, 0.0),
        )
        return carry, pos

    init = (start, jnp.array(False), jnp.array(False), jnp.array(False), jnp.array(0, jnp.int32), jnp.float32(0))
    init = batched_like(init, (start, table))  # the walk varies wherever its start or table does
    (_, _, goal, hazard, length, ret), rest = jax.lax.scan(step, init, noise, length=max_steps)
    return Rollout(goal, hazard, length, jnp.concatenate([start[None], rest]), ret)


def greedy_rollout(
    policy: chex.Array | Callable[[chex.Array], chex.Array],
    params: EnvParams,
    start: chex.Array | None = None,
    max_steps: int | None = None,
) -> Rollout:
    """Walk greedily from ``start`` (default ``params.start``) until termination or ``max_steps``.

    ``policy`` is a Q table (H, W, 4) (ties go to the lowest action), an action table (H, W)
    int, or a function ``pos (2,) -> action ()``. A deterministic policy that has not
    terminated after H*W moves never will, so ``max_steps`` defaults to H*W.
    """
    if callable(policy):
        fn = policy
        table = None

        def act(pos, _):
            return fn(pos)
    else:
        table = jnp.argmax(policy, axis=-1) if policy.ndim == 3 else policy

        def act(pos, _):
            return table[pos[0], pos[1]]

    return rollout(act, params, start, max_steps, table=table)


def random_rollout(
    key: chex.PRNGKey, params: EnvParams, start: chex.Array | None = None, max_steps: int | None = None
) -> Rollout:
    """A uniformly random walk (one key per step, split from ``key``), as ``rollout``."""
    h, w = params.cells.shape
    max_steps = h * w if max_steps is None else int(max_steps)

    def act(pos, k):
        return prng.randint(k, (), 0, C.NUM_ACTIONS)

    return rollout(act, params, start, max_steps, noise=prng.split(key, max_steps))


class Evaluation(NamedTuple):
    """Greedy-policy quality on one map, from the start and from every free cell."""

    success: chex.Array  # () bool, the walk from the start reaches the goal
    hit_hazard: chex.Array  # () bool
    length: chex.Array  # () int32, moves from the start
    optimal: chex.Array  # () bool, reached the goal in the BFS-shortest number of moves
    length_ratio: chex.Array  # () float32, length / BFS length (inf when the goal is not reached)
    success_all: chex.Array  # () float32, fraction of reachable free cells whose walk succeeds
    optimal_all: chex.Array  # () float32, fraction of reachable free cells walked optimally
    hazard_all: chex.Array  # () float32, fraction of reachable free cells whose walk hits a hazard


def scored_cells(params: EnvParams, dist: chex.Array) -> chex.Array:
    """(H, W) bool: the cells whose greedy walks the every-cell rates count: empty cells with a
    path to the goal (``dist`` > 0, ``dist`` from ``bfs_distances(params)``)."""
    return nonterminal_mask(params) & (dist > 0)


def evaluate_policy(policy, params: EnvParams) -> Evaluation:
    """The greedy walks of ``policy`` (a Q table (H, W, 4), ties to the lowest action, or an
    action table (H, W) int) from the start and from every free cell, as ``greedy_rollout``
    walks them. Every walk comes from one ``greedy_walks`` (pointer doubling), not H*W
    rollouts: the same values."""
    dist = bfs_distances(params)
    walks = greedy_walks(policy, params)
    start = params.start
    bfs_len = dist[start[0], start[1]]
    success, hazard, length = (x[start[0], start[1]] for x in walks)
    eligible = scored_cells(params, dist)
    n = jnp.maximum(eligible.sum(), 1)
    optimal_each = walks.reached_goal & (walks.length == dist)
    return Evaluation(
        success=success,
        hit_hazard=hazard,
        length=length,
        optimal=success & (length == bfs_len),
        length_ratio=jnp.where(success, length / jnp.maximum(bfs_len, 1), jnp.inf),
        success_all=(walks.reached_goal & eligible).sum() / n,
        optimal_all=(optimal_each & eligible).sum() / n,
        hazard_all=(walks.hit_hazard & eligible).sum() / n,
    )


class Walks(NamedTuple):
    """Where the greedy walk from every cell ends: each field (H, W)."""

    reached_goal: chex.Array  # bool
    hit_hazard: chex.Array  # bool
    length: chex.Array  # int32, moves until termination (H*W if the walk never ends)


def greedy_walks(policy: chex.Array, params: EnvParams) -> Walks:
    """The greedy walk of ``policy`` (a Q table (H, W, 4), ties to the lowest action, or an action
    table (H, W) int) from every cell at once: ``greedy_rollout``'s ``reached_goal``,
    ``hit_hazard`` and ``length`` with its default ``max_steps`` of H*W, per start cell.

    Each cell points to the cell its move enters (a goal or hazard cell, where walks end, to
    itself) and counts one move (none at an end); ceil(log2(H*W)) pointer doublings follow every
    walk for at least H*W moves. A walk that ends does so within H*W - 1 moves (a deterministic
    walk that has not ended by then loops forever), so its count is exact, and a walk that never
    ends is capped at H*W, as the rollout reports it.
    """
    h, w = params.cells.shape
    n = h * w
    table = jnp.argmax(policy, axis=-1) if policy.ndim == 3 else policy
    entered = jnp.take_along_axis(transition_table(params).pos, table[..., None, None], axis=2)[..., 0, :]
    first = (entered[..., 0] * w + entered[..., 1]).ravel()  # (H*W,) flat index of the cell entered
    cells = params.cells.ravel()
    end = (cells == C.GOAL) | (cells == C.HAZARD)
    pointer = jnp.where(end, jnp.arange(n), first)
    moves = (~end).astype(jnp.int32)
    for _ in range(max(1, (n - 1).bit_length())):  # 2**k >= H*W
        moves = moves + moves[pointer]
        pointer = pointer[pointer]
    # A walk that starts on a goal or hazard cell makes its first move from there, as a rollout does.
    last = cells[jnp.where(end, pointer[first], pointer)]
    moves = jnp.where(end, 1 + moves[first], moves)
    shape = (h, w)
    return Walks(
        reached_goal=(last == C.GOAL).reshape(shape),
        hit_hazard=(last == C.HAZARD).reshape(shape),
        length=jnp.minimum(moves, n).reshape(shape),
    )


def optimal_walks(policy: chex.Array, params: EnvParams, dist: chex.Array | None = None) -> chex.Array:
    """(H, W) bool: the greedy walk of ``policy`` (as in ``greedy_walks``) from each cell reaches
    the goal in its BFS number of moves (``dist``, default ``bfs_distances(params)``); False where
    ``dist`` <= 0. The per-cell test behind ``evaluate_policy``'s ``optimal_all``."""
    dist = bfs_distances(params) if dist is None else dist
    walks = greedy_walks(policy, params)
    return walks.reached_goal & (walks.length == dist) & (dist > 0)
