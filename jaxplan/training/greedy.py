"""What the training loops share about the greedy policy: its Q at every cell (``q_values``),
a metrics row from a row's steps and scores (``row_metrics``), the row score ``keep_best``
ranks by, the kept best row and the policy a run hands over. Pure functions, used by ``loop``
(the replay learners) and ``pqn``."""

from __future__ import annotations

import functools
from typing import cast

import chex
import jax
import jax.numpy as jnp

from jaxplan.agents.policy import linear_epsilon
from jaxplan.config import PLANNING_NETWORKS, Config
from jaxplan.env import observe
from jaxplan.env.types import EnvParams
from jaxplan.training.parts import parts
from jaxplan.training.state import Best, Metrics, Scores, StepInfo, TrainState


def q_values(config: Config, params, env_params: EnvParams) -> chex.Array:
    """Q at every cell of one map: (H, W, 4)."""
    network = parts(config).network
    if config.network in PLANNING_NETWORKS:  # one plan of the map, read out at every cell
        obs = observe(config.obs_mode, jnp.zeros((2,), jnp.int32), env_params)
        return network.clone(every_cell=True).apply(params, obs)
    h, w = env_params.cells.shape
    rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.int32), jnp.arange(w, dtype=jnp.int32), indexing="ij")
    pos = jnp.stack([rr.ravel(), cc.ravel()], axis=-1)
    obs = jax.vmap(lambda p: observe(config.obs_mode, p, env_params))(pos)
    return network.apply(params, obs).reshape(h, w, -1)


def row_metrics(config: Config, state: TrainState, steps: StepInfo, losses: chex.Array) -> tuple[TrainState, Metrics]:
    """The metrics row at the end of a row whose env steps reported ``steps`` (any leading
    axes: steps, envs) and whose updates gave ``losses``; the row's greedy scores from the map
    source, and with ``keep_best`` the row kept if it scores at least the best so far."""
    source = parts(config).source
    hp = state.hparams
    scores, fresh = source.scores(functools.partial(q_values, config), state)
    n_ep = steps.done.sum()

    def per_episode(x):
        return jnp.where(n_ep > 0, x.sum() / jnp.maximum(n_ep, 1), jnp.nan)

    metrics = Metrics(
        env_steps=state.env_steps,
        loss=losses.mean(),
        epsilon=linear_epsilon(state.env_steps, hp.eps_start, hp.eps_end, hp.eps_decay_steps),
        q_running=state.q_running,
        v_running=state.v_running,
        q_visited=steps.q_max.mean(),
        v_visited=steps.v_star.mean(),
        bias_mean=scores.bias_mean,
        bias_start=scores.bias_start,
        q_start=scores.q_start,
        episodes=n_ep.astype(jnp.int32),
        episode_return=per_episode(steps.ep_return),
        episode_length=per_episode(steps.ep_length.astype(jnp.float32)),
        success_rate=per_episode(steps.success.astype(jnp.float32)),
        hazard_rate=per_episode(steps.hazard.astype(jnp.float32)),
        greedy_success=scores.success,
        greedy_optimal=scores.optimal,
        greedy_length=scores.length,
        fresh_maps=jnp.asarray(fresh, jnp.float32),
    )
    if config.keep_best:
        state = state.replace(best=keep_better(state, scores))
    return state, metrics


def row_score(scores: Scores) -> chex.Array:
    """What ``keep_best`` ranks rows by, () float32 in [0, 3]: the greedy walk's success and
    optimality from the start (0 or 1 on a fixed map) plus the fraction of free cells walked
    optimally; on random maps each is a mean over the validation maps. On a fixed map a row
    whose walk from the start is optimal outranks one whose is not (``optimal_all`` < 1 there),
    and among those the one optimal from more free cells wins."""
    return sum(x.astype(jnp.float32) for x in (scores.success, scores.optimal, scores.optimal_all))


def keep_better(state: TrainState, scores: Scores) -> Best:
    """``state.best``, or the row just scored (``scores`` of its params ``state.params``, at
    ``state.env_steps``) when it scores at least as high: ties go to the later row, the one
    trained longer."""
    best = cast(Best, state.best)
    score = row_score(scores)
    better = score >= best.score
    return Best(
        params=jax.tree.map(lambda new, old: jnp.where(better, new, old), state.params, best.params),
        score=jnp.where(better, score, best.score),
        env_steps=jnp.where(better, state.env_steps, best.env_steps),
    )


def policy_params(state: TrainState):
    """The parameters of the policy a run hands over: the best row's with ``keep_best``, else
    the last (``state.params``, which the carry always continues from)."""
    return state.params if state.best is None else state.best.params
