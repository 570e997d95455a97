"""The fused training loop as pure functions of ``(config, state)``.

Shape of a run (``Config`` fields in brackets)::

    init:  network, optimizer, empty buffer, env reset, V* by value iteration
    prefill scan: [learning_starts] env steps, no learning
    rows scan [num_rows]:                       -> one ``Metrics`` row each  (``row``)
        the row's randomness in one PRNG call (``row_noise``)
        updates scan [log_every / train_freq]:  (``update_cycle``)
            env steps scan [train_freq] (``act``); one gradient update and target update
            (``learn``, in ``jaxplan.training.update``)
        [keep_best] the row's network kept if it scores at least the best so far (``keep_better``)
    evaluate_state: the greedy policy handed over (``policy_params``: the last row's, or the kept one)

Every step is unconditional (no ``lax.cond`` on batched predicates), so under ``vmap`` the
program does only the work it needs. Everything that differs between one fixed map and a
fresh random map per episode is asked of the config's map source (``sources.map_source``).
``make_train(config)`` gives a pure ``train(key)``: ``jax.jit(jax.vmap(make_train(config)))(keys)``.
The driver (``jaxplan.training.driver``) jits, vmaps, shards, chunks and checkpoints these;
keys and the seed axis are ``jaxplan.training.lanes``, the XLA options ``jaxplan.training.xla``.
"""

from __future__ import annotations

import functools
from typing import Any, cast

import chex
import jax
import jax.numpy as jnp

from jaxplan import moved, planning
from jaxplan.agents.noise import uniform_index, unit_uniform
from jaxplan.agents.policy import epsilon_greedy_uniform, linear_epsilon
from jaxplan.agents.replay import (
    Replay,
    Transition,
    replay_add,
    replay_init,
)
from jaxplan.carry import batched_like
from jaxplan.config import Config, HyperParams
from jaxplan.env.types import EnvParams
from jaxplan.training import pqn

# Shared with ``pqn`` (acting, the greedy policy's scores); they keep their ``loop.*`` names.
from jaxplan.training.acting import (  # noqa: F401
    NOISE_PER_STEP,
    Q_RUNNING_DECAY,
    exploring_start,
    free_cell,
    noise_per_step,
    record_step,
)
from jaxplan.training.greedy import keep_better, policy_params, q_values, row_metrics, row_score  # noqa: F401

# Keys and batching (``lanes``) and the compiler options (``xla``) lived here until 0.2.0: their
# old paths (``loop.seed_keys``, ``loop.batch_inputs``, ``loop.compiler_options``, ...) still resolve.
from jaxplan.training.lanes import as_typed_key, batch_inputs, default_env_params, seed_keys  # noqa: F401
from jaxplan.training.parts import Parts, parts  # noqa: F401 (Parts: re-exported)
from jaxplan.training.state import Best, CycleNoise, Metrics, StepInfo, TrainResult, TrainState

# One gradient update (``update``); its pieces keep their ``loop.*`` names (``loop.learn``, ``loop.loss``, ...).
from jaxplan.training.update import (  # noqa: F401
    ACT_NOISE,
    apply_update,
    batch_loss,
    gather,
    learn,
    loss,
    lr_scale,
    noisy_params,
    td_errors,
    total_updates,
)
from jaxplan.training.xla import compiler_options  # noqa: F401

# --------------------------------------------------------------------------- pieces


def act(config: Config, state: TrainState, u: chex.Array, params=None) -> tuple[TrainState, StepInfo]:
    """One epsilon-greedy env step from the uniforms ``u`` (NOISE_PER_STEP,), stored in the buffer,
    acting with ``params`` (with noisy layers, a draw of them: ``update.noisy_params``); without
    them ``state.params``, with the noisy layers' draw of this env step."""
    p = parts(config)
    hp, env_params = state.hparams, state.env_params
    eps = linear_epsilon(state.env_steps, hp.eps_start, hp.eps_end, hp.eps_decay_steps)
    if params is None:
        params = noisy_params(config, state.params, state.key, ACT_NOISE, state.env_steps)
    q = p.network.apply(params, state.obs)
    action = epsilon_greedy_uniform(u[:NOISE_PER_STEP] if config.exploring_starts else u, q, eps)
    # Neither env draws randomness in step (a fixed map resets to its start; random maps come
    # from the pool refilled per row), so ``state.key`` is passed for the contract only.
    obs, env_state, reward, terminated, truncated, info = p.source.env.step(
        state.key, state.env_state, action, env_params
    )
    done = terminated | truncated
    if config.exploring_starts:  # the next episode starts at a uniform free cell, not the map's start
        fixed = cast(EnvParams, env_params)  # exploring starts are for fixed maps only (Config checks)
        env_state, obs = exploring_start(config, fixed, done, u[NOISE_PER_STEP], env_state, obs)
    ends = done if config.n_step > 1 else None  # n-step returns stop at episode ends
    buffer = replay_add(
        state.buffer, Transition(state.obs, action, reward, info["final_observation"], terminated, ends)
    )
    v_here = p.source.v_star_at(state, state.env_state.pos)
    q_max = jnp.max(q)
    step, ep_return, ep_length = record_step(state.ep_return, state.ep_length, reward, done, q_max, v_here, info)
    state = state.replace(
        buffer=buffer,
        env_state=env_state,
        obs=obs,
        env_steps=state.env_steps + 1,
        ep_return=ep_return,
        ep_length=ep_length,
        q_running=Q_RUNNING_DECAY * state.q_running + (1 - Q_RUNNING_DECAY) * q_max,
        v_running=Q_RUNNING_DECAY * state.v_running + (1 - Q_RUNNING_DECAY) * v_here,
    )
    return state, step


def update_cycle(config: Config, state: TrainState, noise: CycleNoise):
    """``train_freq`` env steps, then one update, with the cycle's pre-drawn ``noise``. With noisy
    layers the env steps act with one draw of them, resampled every update (as Fortunato et
    al.'s NoisyNet-DQN)."""
    params = noisy_params(config, state.params, state.key, ACT_NOISE, state.learn_steps)
    state, steps = jax.lax.scan(lambda s, u: act(config, s, u, params), state, noise.act)
    state, value = learn(config, state, noise.slots, noise.slot_uniforms)
    return state, (steps, value)


def row_noise(config: Config, key: chex.PRNGKey, buffer: Replay) -> CycleNoise:
    """The noise of a row's ``updates_per_row`` cycles, leading axis (updates_per_row,).

    Every env step adds one transition, so the buffer's size at each cycle's update is
    known in advance and the replay slots can be drawn before the row runs.
    """
    n_cycles = config.updates_per_row
    n_act = n_cycles * config.train_freq * noise_per_step(config)
    bits = jax.random.bits(key, (n_act + n_cycles * config.batch_size,))  # flat: compiles fastest
    uniforms = unit_uniform(bits[:n_act]).reshape(n_cycles, config.train_freq, noise_per_step(config))
    size = jnp.minimum(buffer.size + config.train_freq * jnp.arange(1, n_cycles + 1), buffer.capacity)
    slot_bits = bits[n_act:].reshape(n_cycles, config.batch_size)
    if config.prioritized:  # the priorities change within the row: slots are drawn at each update
        return CycleNoise(act=uniforms, slots=None, slot_uniforms=unit_uniform(slot_bits))
    slots = uniform_index(slot_bits, size[:, None])
    return CycleNoise(act=uniforms, slots=slots)


def row(config: Config, state: TrainState, _=None) -> tuple[TrainState, Metrics]:
    """``log_every`` env steps of training and one metrics row."""
    source = parts(config).source
    key, key_noise, key_pool = jax.random.split(state.key, 3)
    state = source.refill(key_pool, state.replace(key=key))
    noise = row_noise(config, key_noise, state.buffer)
    state, (steps, losses) = jax.lax.scan(functools.partial(update_cycle, config), state, noise)
    return row_metrics(config, state, steps, losses)


# --------------------------------------------------------------------------- a whole run


def init(config: Config, key: chex.PRNGKey, hparams: HyperParams | None = None, env_params=None) -> TrainState:
    """A fresh carry, after the prefill scan of ``learning_starts`` env steps (``pqn.init``
    for PQN, which has none)."""
    if config.pqn:
        return pqn.init(config, key, hparams, env_params)
    p = parts(config)
    hparams = config.hyperparams() if hparams is None else hparams
    env_params = p.source.default_params() if env_params is None else env_params
    key_net, key_reset, key_run = jax.random.split(as_typed_key(key), 3)
    obs, env_state = p.source.env.reset(key_reset, env_params)
    params = p.network.init(key_net, obs)
    v_star, eval_maps = p.source.oracle(env_params, hparams.discount)
    state = TrainState(
        params=params,
        target_params=params,
        opt_state=p.tx.init(params),
        buffer=replay_init(
            config.buffer_size, p.obs_shape, episode_ends=config.n_step > 1, prioritized=config.prioritized
        ),
        env_state=env_state,
        obs=obs,
        key=key_run,
        env_steps=jnp.zeros((), jnp.int32),
        learn_steps=jnp.zeros((), jnp.int32),
        ep_return=jnp.zeros((), jnp.float32),
        ep_length=jnp.zeros((), jnp.int32),
        q_running=jnp.zeros((), jnp.float32),
        v_running=jnp.zeros((), jnp.float32),
        hparams=hparams,
        env_params=env_params,
        v_star=v_star,
        eval_maps=eval_maps,
        best=Best(params, jnp.float32(-jnp.inf), jnp.zeros((), jnp.int32)) if config.keep_best else None,
    )
    # Under vmap, what the scans make per seed anyway, per seed from the start (one batching pass
    # per scan: ``jaxplan.carry``). What every seed shares stays shared, so the program is the
    # same: the step counters, the settings, the map, the buffer's write slot and fill, and the
    # optimizer's step count (made per seed it changed Adam's bias correction in the last bit, and
    # per-seed buffer slots added per-seed dynamic slices).
    like = jax.random.key_data(key_run)
    per_seed = (
        "params",
        "target_params",
        "env_state",
        "obs",
        "ep_return",
        "ep_length",
        "q_running",
        "v_running",
        "best",
    )
    state = state.replace(
        **{f: batched_like(getattr(state, f), like) for f in per_seed},
        buffer=state.buffer.replace(
            data=batched_like(state.buffer.data, like),
            priority=batched_like(state.buffer.priority, like),
            max_priority=batched_like(state.buffer.max_priority, like),
        ),
        opt_state=jax.tree.map(lambda x: batched_like(x, like) if x.ndim else x, state.opt_state),
    )
    key, key_act = jax.random.split(state.key)
    bits = jax.random.bits(key_act, (config.learning_starts * noise_per_step(config),))  # flat, see row_noise
    uniforms = unit_uniform(bits).reshape(config.learning_starts, noise_per_step(config))
    state, _ = jax.lax.scan(functools.partial(act, config), state.replace(key=key), uniforms)
    return state


def run(config: Config, state: TrainState, num_rows: int) -> tuple[TrainState, Metrics]:
    """Continue training for ``num_rows`` metrics rows (``num_rows * log_every`` env steps)."""
    return jax.lax.scan(functools.partial(pqn.row if config.pqn else row, config), state, None, length=num_rows)


def evaluate_state(config: Config, state: TrainState) -> tuple[planning.Evaluation, chex.Array]:
    """The greedy policy of one seed's ``state`` (unbatched; traced: vmap it for a seed axis)
    on its map: (Evaluation of scalars, Q table (H, W, 4)). The policy is
    ``policy_params(state)``: the best row's with ``keep_best``, else the last.

    On random maps: means over the validation maps (``length_ratio`` over the maps whose
    walk succeeds, nan if none), and Q of shape (M, H, W, 4).
    """
    handed_over = state.replace(params=policy_params(state))
    return parts(config).source.evaluate(functools.partial(q_values, config), handed_over)


def evaluate_params_on_maps(config: Config, params, maps: EnvParams) -> tuple[planning.Evaluation, chex.Array]:
    """Greedy policy of one network's ``params`` (unbatched; traced) on a batch of maps (M, ...):
    per-map Evaluation (M,) and Q (M, H, W, 4).

    Works for any agent whose observation can be computed on those maps (a fixed-map agent
    too: that is the baseline that cannot generalise).
    """

    def one(m):
        q_all = q_values(config, params, m)
        return planning.evaluate_policy(q_all, m), q_all

    return jax.vmap(one)(maps)


def train_one(config: Config, key: chex.PRNGKey, hparams: HyperParams | None = None, env_params=None) -> TrainResult:
    """A whole run of one seed: init (with prefill), every metrics row, and the final evaluation."""
    state = init(config, key, hparams, env_params)
    state, metrics = run(config, state, config.num_rows)
    evaluation, q_all = evaluate_state(config, state)
    return TrainResult(state=state, metrics=metrics, evaluation=evaluation, q_table=q_all)


def make_train(config: Config):
    """A pure ``train(key, hparams=None, env_params=None) -> TrainResult`` for ``config``.

    Use it as ``jax.jit(jax.vmap(make_train(config)))(keys)``; add
    ``compiler_options=xla.compiler_options(config)`` (``jaxplan.training.xla``) to compile it
    as the driver does.
    """
    return functools.partial(train_one, config)


def __getattr__(name: str) -> Any:
    """The names renamed in 0.2.0 (``evaluate``, ``evaluate_maps``), with a ``DeprecationWarning``."""
    return moved.moved_name(__name__, name)
