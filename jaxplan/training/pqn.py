"""PQN (Gallici et al., 2025, "Simplifying Deep Temporal Difference Learning") as pure functions
of ``(config, state)``, in the shape of ``loop``: no replay buffer, no target network.

Shape of a run (``Config`` fields in brackets)::

    init:  network (LayerNorm with [layer_norm]), optimizer, [num_envs] env resets, V* by value
           iteration; no buffer, no target net, no prefill
    rows scan [num_rows]:                          -> one ``Metrics`` row each  (``row``)
        the row's randomness in one PRNG call (``row_noise``)
        rollouts scan [log_every / rollout_size]:  (``rollout_update``)
            env steps scan [rollout_steps]: every env one epsilon-greedy step (``act``)
            Q(lambda) returns of the rollout from the parameters that acted (``targets``)
            [epochs] passes of [minibatches] gradient updates on shuffled shares (``learn``)
        the metrics row (``greedy.row_metrics``)

A seed's ``env_steps`` count every env's steps, so ``total_steps``, ``log_every`` and the
epsilon schedule mean what they mean for the replay learners. The running estimates
(``q_running``, ``v_running``) decay once per step of all envs, by their means over the envs.
The carry is a ``TrainState`` whose env fields have a leading (num_envs,) axis and whose
``buffer`` and ``target_params`` are None. ``loop.init`` and ``loop.run`` hand a ``pqn`` config to ``init`` and ``row``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, cast

import chex
import jax
import jax.numpy as jnp

from jaxplan.agents.losses import action_value, lambda_returns, td_loss
from jaxplan.agents.noise import permutation, unit_uniform
from jaxplan.agents.policy import epsilon_greedy_uniform, linear_epsilon
from jaxplan.agents.replay import Transition
from jaxplan.carry import batched_like
from jaxplan.config import Config, HyperParams
from jaxplan.env.types import EnvParams
from jaxplan.training.acting import NOISE_PER_STEP, Q_RUNNING_DECAY, exploring_start, noise_per_step, record_step
from jaxplan.training.greedy import row_metrics
from jaxplan.training.lanes import as_typed_key
from jaxplan.training.parts import parts
from jaxplan.training.state import Best, Metrics, StepInfo, TrainState
from jaxplan.training.update import ACT_NOISE, ONLINE_NOISE, TARGET_NOISE, noisy_params, optimizer_step


class RolloutNoise(NamedTuple):
    """The randomness of a row's rollouts, drawn in one PRNG call; leading axis (rollouts,)."""

    act: chex.Array  # (rollout_steps, num_envs, noise_per_step) float32 uniforms, one row per env step
    order: chex.Array  # (epochs, rollout_size) int32, each pass's shuffle of the rollout's transitions


def apply_flat(config: Config, params, obs: chex.Array, stream: int, state: TrainState) -> chex.Array:
    """Q (..., 4) of observations with any leading axes (``obs`` (..., *obs_shape)), in one
    batch; ``stream`` picks the noisy layers' draw (by learn step)."""
    p = parts(config)
    lead = obs.shape[: obs.ndim - len(p.obs_shape)]
    flat = obs.reshape((-1, *p.obs_shape))
    q = p.network.apply(noisy_params(config, params, state.key, stream, state.learn_steps), flat)
    return q.reshape((*lead, q.shape[-1]))


def act(config: Config, state: TrainState, u: chex.Array) -> tuple[TrainState, tuple[Transition, StepInfo]]:
    """One epsilon-greedy step of every env from the uniforms ``u`` (num_envs, noise_per_step):
    the transitions (num_envs, ...) and what each step reports (num_envs,)."""
    p = parts(config)
    hp, env_params = state.hparams, cast(EnvParams, state.env_params)  # PQN runs on fixed maps (Config checks)
    eps = linear_epsilon(state.env_steps, hp.eps_start, hp.eps_end, hp.eps_decay_steps)
    q = p.network.apply(noisy_params(config, state.params, state.key, ACT_NOISE, state.env_steps), state.obs)
    action = jax.vmap(epsilon_greedy_uniform, in_axes=(0, 0, None))(u[:, :NOISE_PER_STEP], q, eps)
    # The fixed-map env draws no randomness in step: ``state.key`` is passed for the contract only.
    step = jax.vmap(p.source.env.step, in_axes=(None, 0, 0, None))
    obs, env_state, reward, terminated, truncated, info = step(state.key, state.env_state, action, env_params)
    done = terminated | truncated
    if config.exploring_starts:  # each env's next episode starts at a uniform free cell
        start = jax.vmap(functools.partial(exploring_start, config, env_params))
        env_state, obs = start(done, u[:, NOISE_PER_STEP], env_state, obs)
    transition = Transition(state.obs, action, reward, info["final_observation"], terminated, done)
    q_max = jnp.max(q, axis=-1)
    v_here = jax.vmap(p.source.v_star_at, in_axes=(None, 0))(state, state.env_state.pos)
    info_step, ep_return, ep_length = jax.vmap(record_step)(
        state.ep_return, state.ep_length, reward, done, q_max, v_here, info
    )
    state = state.replace(
        env_state=env_state,
        obs=obs,
        env_steps=state.env_steps + config.num_envs,
        ep_return=ep_return,
        ep_length=ep_length,
        q_running=Q_RUNNING_DECAY * state.q_running + (1 - Q_RUNNING_DECAY) * q_max.mean(),
        v_running=Q_RUNNING_DECAY * state.v_running + (1 - Q_RUNNING_DECAY) * v_here.mean(),
    )
    return state, (transition, info_step)


def targets(config: Config, state: TrainState, rollout: Transition) -> chex.Array:
    """Q(lambda) returns (rollout_steps, num_envs) of a rollout (leading axes (steps, envs)), from
    the parameters that acted (with noisy layers, their target-stream noise, not the acting
    draws): each step bootstraps from max_a Q(s', a) of its pre-reset next observation, terminal
    steps from nothing (discount 0), and an episode's end (terminated or truncated) cuts the
    lambda chain (``lambda_returns`` with lambda 0 there)."""
    v_next = jnp.max(apply_flat(config, state.params, rollout.next_obs, TARGET_NOISE, state), axis=-1)
    discount = state.hparams.discount * (1.0 - rollout.terminated.astype(jnp.float32))
    lam = config.q_lambda * (1.0 - cast(chex.Array, rollout.done).astype(jnp.float32))
    per_env = jax.vmap(lambda_returns, in_axes=1, out_axes=1)
    return jax.lax.stop_gradient(per_env(rollout.reward, discount, jax.lax.stop_gradient(v_next), lam))


def learn(
    config: Config, state: TrainState, obs: chex.Array, action: chex.Array, g: chex.Array, order: chex.Array
) -> tuple[TrainState, chex.Array]:
    """``epochs`` passes of ``minibatches`` gradient updates on a rollout's transitions, flat
    (rollout_size, ...): each pass in the shuffled ``order`` (epochs, rollout_size), each update on
    its equal share. Returns the updated state and the losses (epochs * minibatches,)."""
    batches = order.reshape(config.epochs * config.minibatches, -1)

    def one(state: TrainState, slots: chex.Array):
        def loss(params):
            q = apply_flat(config, params, obs[slots], ONLINE_NOISE, state)
            q_a = action_value(q, action[slots])
            return td_loss(g[slots] - q_a, config.loss)

        value, grads = jax.value_and_grad(loss)(state.params)
        return optimizer_step(config, state, grads), value

    return jax.lax.scan(one, state, batches)


def rollout_update(config: Config, state: TrainState, noise: RolloutNoise):
    """One rollout of ``rollout_steps`` steps of every env, its targets, then its updates."""
    rollout: Transition
    steps: StepInfo
    state, (rollout, steps) = jax.lax.scan(lambda s, u: act(config, s, u), state, noise.act)
    g = targets(config, state, rollout)
    n = config.rollout_size
    flat_obs = rollout.obs.reshape((n, *rollout.obs.shape[2:]))
    state, losses = learn(config, state, flat_obs, rollout.action.reshape(n), g.reshape(n), noise.order)
    return state, (steps, losses)


def row_noise(config: Config, key: chex.PRNGKey) -> RolloutNoise:
    """The noise of a row's rollouts, leading axis (log_every / rollout_size,): the acting
    uniforms and each pass's shuffle (a uniform permutation: ``noise.permutation``)."""
    rollouts, n = config.log_every // config.rollout_size, config.rollout_size
    n_act = rollouts * n * noise_per_step(config)
    bits = jax.random.bits(key, (n_act + rollouts * config.epochs * n,))  # flat: one PRNG call
    uniforms = unit_uniform(bits[:n_act]).reshape(rollouts, config.rollout_steps, config.num_envs, -1)
    order = permutation(bits[n_act:].reshape(rollouts, config.epochs, n))
    return RolloutNoise(act=uniforms, order=order)


def row(config: Config, state: TrainState, _=None) -> tuple[TrainState, Metrics]:
    """``log_every`` env steps of training (whole rollouts) and one metrics row."""
    key, key_noise = jax.random.split(state.key)
    state = state.replace(key=key)
    state, (steps, losses) = jax.lax.scan(
        functools.partial(rollout_update, config), state, row_noise(config, key_noise)
    )
    return row_metrics(config, state, steps, losses)


def init(config: Config, key: chex.PRNGKey, hparams: HyperParams | None = None, env_params=None) -> TrainState:
    """A fresh carry: ``num_envs`` envs reset on the map, no buffer and no target network."""
    p = parts(config)
    hparams = config.hyperparams() if hparams is None else hparams
    env_params = p.source.default_params() if env_params is None else env_params
    key_net, key_reset, key_run = jax.random.split(as_typed_key(key), 3)
    reset_keys = jax.random.split(key_reset, config.num_envs)
    obs, env_state = jax.vmap(p.source.env.reset, in_axes=(0, None))(reset_keys, env_params)
    params = p.network.init(key_net, obs[0])
    v_star, eval_maps = p.source.oracle(env_params, hparams.discount)
    envs = (config.num_envs,)
    state = TrainState(
        params=params,
        target_params=None,
        opt_state=p.tx.init(params),
        buffer=None,  # type: ignore[arg-type]  # PQN keeps no replay buffer
        env_state=env_state,
        obs=obs,
        key=key_run,
        env_steps=jnp.zeros((), jnp.int32),
        learn_steps=jnp.zeros((), jnp.int32),
        ep_return=jnp.zeros(envs, jnp.float32),
        ep_length=jnp.zeros(envs, jnp.int32),
        q_running=jnp.zeros((), jnp.float32),
        v_running=jnp.zeros((), jnp.float32),
        hparams=hparams,
        env_params=env_params,
        v_star=v_star,
        eval_maps=eval_maps,
        best=Best(params, jnp.float32(-jnp.inf), jnp.zeros((), jnp.int32)) if config.keep_best else None,
    )
    # Under vmap, per seed from the start what the scans make per seed anyway (``loop.init`` says why).
    like = jax.random.key_data(key_run)
    per_seed = ("params", "env_state", "obs", "ep_return", "ep_length", "q_running", "v_running", "best")
    state = state.replace(
        **{f: batched_like(getattr(state, f), like) for f in per_seed},
        opt_state=jax.tree.map(lambda x: batched_like(x, like) if x.ndim else x, state.opt_state),
    )
    return state
