"""rejax's PQN (``pip install rejax``) on jaxplan's grid world, for ``make bench``'s side-by-side
row: the same map, envs per seed, rollout, epochs, minibatches, lambda, discount, learning rate,
epsilon schedule and env steps as a jaxplan PQN config, rejax's own (64, 64) LayerNorm MLP, and
no evaluation inside its program (jaxplan's trainer scores every row; rejax's would not run on
these env params, which name the time limit ``max_steps``).

rejax's env contract is gymnax's five-tuple ``step`` with one ``done``: a timeout is terminal
there (no bootstrap), where jaxplan's truncation bootstraps, so the two learn slightly
different targets; the work per env step is the same.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxplan.config import Config
from jaxplan.env import GridWorld, make_params
from jaxplan.training import lanes

NOT_INSTALLED = "rejax is not installed; fix: pip install rejax (in the venv that runs make bench)"


class GymnaxGridWorld:
    """``GridWorld`` with gymnax's step ``(obs, state, reward, done, info)``, ``done`` =
    terminated or truncated, and gymnax's ``Discrete`` action space (rejax checks its class)."""

    def __init__(self, env: GridWorld):
        self.env = env

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        return obs, state, reward, terminated | truncated, info

    def action_space(self, params=None):
        from gymnax.environments.spaces import Discrete

        return Discrete(self.env.num_actions)

    def observation_space(self, params=None):
        return self.env.observation_space(params)

    @property
    def default_params(self):
        return self.env.default_params


def rejax_pqn_train(config: Config) -> Callable:
    """rejax's ``PQN.train`` for ``config`` (a jaxplan PQN config on a fixed map): ``train(key)``,
    to vmap over seeds. Raises ``ImportError`` (with ``NOT_INSTALLED``) without rejax."""
    try:
        import rejax
    except ImportError as err:
        raise ImportError(NOT_INSTALLED) from err
    algo = rejax.PQN.create(
        env=GymnaxGridWorld(GridWorld(obs_mode=config.obs_mode)),
        env_params=make_params(config.map, config.max_steps),
        num_envs=config.num_envs,
        num_steps=config.rollout_steps,
        num_epochs=config.epochs,
        num_minibatches=config.minibatches,
        td_lambda=config.q_lambda,
        gamma=config.discount,
        learning_rate=config.lr,
        total_timesteps=config.total_steps,
        eps_start=config.eps_start,
        eps_end=config.eps_end,
        exploration_fraction=config.eps_decay_steps / config.total_steps,
        eval_freq=config.total_steps,  # one block of every rollout
        skip_initial_evaluation=True,
    )
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))
    return algo.train


def bench_rejax(config: Config, seeds: int, median: Callable[[Callable[[int], Callable[[], object]]], float]) -> dict:
    """``make bench``'s row of rejax's PQN at ``seeds`` seeds (vmapped, one device): compile
    seconds, the ``median`` run seconds (``median(make)``, ``make(r)`` a call on keys ``r + 1``),
    env steps and gradient updates."""
    fn = jax.jit(jax.vmap(rejax_pqn_train(config)))
    t0 = time.perf_counter()
    compiled = fn.lower(lanes.seed_keys(0, seeds)).compile()
    compile_s = time.perf_counter() - t0
    run_s = median(lambda r: lambda: compiled(lanes.seed_keys(r + 1, seeds)))
    updates = seeds * (config.total_steps // config.rollout_size) * config.epochs * config.minibatches
    return dict(compile_s=compile_s, run_s=run_s, env_steps=seeds * config.total_steps, updates=updates)
