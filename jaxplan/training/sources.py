"""Where a run's maps come from: one fixed map, or a fresh random map every episode.

The trainer picks one map source per config (``map_source``) and asks it everything that
differs between the two cases: the env, the default env params, the exact values the
metrics are scored against, the per-row pool refill and the greedy scores. ``q_fn(params,
env_params) -> (H, W, 4)`` is the network's Q at every cell, passed in by the loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, cast

import chex
import jax
import jax.numpy as jnp

from jaxplan import planning
from jaxplan.carry import batched_like
from jaxplan.config import Config
from jaxplan.env import GridWorld, make_params
from jaxplan.env.random_maps import MapDistribution, RandomMapGridWorld, RandomMapState, make_distribution
from jaxplan.env.types import EnvParams
from jaxplan.training.state import Scores, TrainState

EVAL_MAPS_SEED = 20_240_601  # validation maps of random-map runs: the same for every seed

QFn = Callable[[object, EnvParams], chex.Array]


def greedy_scores(q_fn: QFn, params, maps: EnvParams, v_star: chex.Array) -> Scores:
    """Bias against ``v_star`` (H, W), the greedy walk from the start and the rate of optimal
    walks from every free cell (``planning.evaluate_policy``'s ``optimal_all``), on one map, from
    one ``planning.greedy_walks``."""
    q_all = q_fn(params, maps)
    free = planning.nonterminal_mask(maps)
    gap = jnp.max(q_all, axis=-1) - v_star
    start = maps.start
    walks = planning.greedy_walks(q_all, maps)  # every cell's walk at once
    dist = planning.bfs_distances(maps)
    success, length = walks.reached_goal[start[0], start[1]], walks.length[start[0], start[1]]
    eligible = planning.scored_cells(maps, dist)
    walked = walks.reached_goal & (walks.length == dist) & eligible
    return Scores(
        bias_mean=jnp.sum(jnp.where(free, gap, 0.0)) / jnp.maximum(free.sum(), 1),
        bias_start=gap[start[0], start[1]],
        q_start=jnp.max(q_all[start[0], start[1]]),
        success=success,
        optimal=success & (length == dist[start[0], start[1]]),
        length=length,
        optimal_all=walked.sum() / jnp.maximum(eligible.sum(), 1),
    )


class MapSource(Protocol):
    """What the loop asks of a map source (``FixedMap`` or ``RandomMaps``)."""

    env: Any  # a gymnax 1.x env: reset(key, params), step(key, state, action, params)

    def default_params(self) -> EnvParams | MapDistribution: ...

    def oracle(self, env_params: Any, discount: chex.Array) -> tuple[chex.Array, EnvParams | None]: ...

    def refill(self, key: chex.PRNGKey, state: TrainState) -> TrainState: ...

    def v_star_at(self, state: TrainState, pos: chex.Array) -> chex.Array: ...

    def scores(self, q_fn: QFn, state: TrainState) -> tuple[Scores, chex.Array]: ...

    def evaluate(self, q_fn: QFn, state: TrainState) -> tuple[planning.Evaluation, chex.Array]: ...


class FixedMap:
    """One map for the whole run: ``EnvParams`` in the state, V* (H, W) by value iteration."""

    def __init__(self, config: Config):
        self.config = config
        self.env = GridWorld(obs_mode=config.obs_mode)

    def default_params(self) -> EnvParams:
        """The config's map with its time limit and the paper's rewards."""
        return make_params(self.config.map, self.config.max_steps)

    def oracle(self, env_params: EnvParams, discount: chex.Array) -> tuple[chex.Array, None]:
        """``(v_star (H, W), eval_maps=None)``."""
        return planning.value_iteration(env_params, discount).v, None

    def refill(self, key: chex.PRNGKey, state: TrainState) -> TrainState:
        """Nothing to refill on a fixed map."""
        return state

    def v_star_at(self, state: TrainState, pos: chex.Array) -> chex.Array:
        """V*(s_t) at ``pos``."""
        return state.v_star[pos[0], pos[1]]

    def scores(self, q_fn: QFn, state: TrainState) -> tuple[Scores, chex.Array]:
        """The row's greedy scores and the fresh-map rate (nan: there are no fresh maps)."""
        env_params = cast(EnvParams, state.env_params)
        return greedy_scores(q_fn, state.params, env_params, state.v_star), jnp.float32(jnp.nan)

    def evaluate(self, q_fn: QFn, state: TrainState) -> tuple[planning.Evaluation, chex.Array]:
        """``(Evaluation, Q (H, W, 4))`` of the greedy policy on the map."""
        env_params = cast(EnvParams, state.env_params)
        q_all = q_fn(state.params, env_params)
        return planning.evaluate_policy(q_all, env_params), q_all


class RandomMaps:
    """A fresh random reachable map every episode, from a pool drawn once per metrics row.

    An episode lasts at least one step, so ``log_every // 4`` maps cover every row whose
    episodes average at least 4 steps (``Metrics.fresh_maps`` reports the rate reached).
    Scores are means over ``num_eval_maps`` validation maps of the test split, the same
    for every seed (``EVAL_MAPS_SEED``); V* there is unknown during training (nan).
    """

    def __init__(self, config: Config):
        self.config = config
        self.pool_size = max(1, config.log_every // 4)
        self.env = RandomMapGridWorld(
            config.map_shape, config.obs_mode, split="train", pool_size=self.pool_size, min_shape=config.map_min_shape
        )

    def default_params(self) -> MapDistribution:
        """The config's map distribution with its time limit and the paper's rewards."""
        c = self.config
        return make_distribution(c.wall_density, c.hazard_density, c.max_steps)

    def eval_maps(self, env_params: MapDistribution) -> EnvParams:
        """The validation maps scored every row, (M, ...) from the test split."""
        c = self.config
        env = RandomMapGridWorld(c.map_shape, c.obs_mode, split="test", min_shape=c.map_min_shape)
        keys = jax.random.split(jax.random.key(EVAL_MAPS_SEED), self.config.num_eval_maps)
        return jax.vmap(lambda k: env.sample_layout(k, env_params))(keys)

    def oracle(self, env_params: MapDistribution, discount: chex.Array) -> tuple[chex.Array, EnvParams]:
        """``(v_star (M, H, W), eval_maps (M, ...))`` of the validation maps."""
        maps = self.eval_maps(env_params)
        return jax.vmap(lambda m: planning.value_iteration(m, discount).v)(maps), maps

    def refill(self, key: chex.PRNGKey, state: TrainState) -> TrainState:
        """A fresh pool of training maps for the row's episodes."""
        env_state = self.env.refill(key, cast(RandomMapState, state.env_state), cast(MapDistribution, state.env_params))
        # The pool's cursor restarts at 0 for every seed; per seed as the row's scan makes it (``jaxplan.carry``).
        return state.replace(env_state=batched_like(env_state, jax.random.key_data(key)))

    def v_star_at(self, state: TrainState, pos: chex.Array) -> chex.Array:
        """Unknown during training: every episode has its own map (nan)."""
        return jnp.nan

    def scores(self, q_fn: QFn, state: TrainState) -> tuple[Scores, chex.Array]:
        """Mean greedy scores over the validation maps, and the row's fresh-map rate."""
        per_map = jax.vmap(lambda m, v: greedy_scores(q_fn, state.params, m, v))(state.eval_maps, state.v_star)
        started = cast(RandomMapState, state.env_state).pool_next
        fresh = jnp.minimum(started, self.pool_size) / jnp.maximum(started, 1)
        return Scores(*(x.astype(jnp.float32).mean() for x in per_map)), fresh

    def evaluate(self, q_fn: QFn, state: TrainState) -> tuple[planning.Evaluation, chex.Array]:
        """Means over the validation maps (``length_ratio`` over the maps whose walk succeeds,
        nan if none) and Q of shape (M, H, W, 4)."""

        def one(m):
            q_all = q_fn(state.params, m)
            return planning.evaluate_policy(q_all, m), q_all

        evaluation, q_all = jax.vmap(one)(state.eval_maps)
        mean = jax.tree.map(lambda x: jnp.mean(x.astype(jnp.float32)), evaluation)
        ok = evaluation.success
        ratio = jnp.sum(jnp.where(ok, evaluation.length_ratio, 0.0)) / jnp.maximum(ok.sum(), 1)
        return mean._replace(length_ratio=jnp.where(ok.any(), ratio, jnp.nan)), q_all


def map_source(config: Config) -> MapSource:
    """The map source of ``config``: random maps for ``map="random-HxW"`` (or ``"random-hxw-HxW"``),
    else its one map."""
    return RandomMaps(config) if config.random_maps else FixedMap(config)
