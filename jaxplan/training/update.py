"""One gradient update of the fused loop: the batch's per-example errors (DQN or Double DQN
targets, one-step or n-step, TD errors or C51's cross-entropies), the loss, uniform or
prioritized sampling, the optimizer's step and the target update; and the noisy layers' noise
per forward pass (``noisy_params``). Pure functions of ``(config, state)``, as in ``loop``."""

from __future__ import annotations

import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax

from jaxplan.agents.categorical import categorical_mean, categorical_q_td, support
from jaxplan.agents.heads import noisy_sample
from jaxplan.agents.losses import td_error, td_loss
from jaxplan.agents.networks import NOISE_RNG, q_pair
from jaxplan.agents.replay import (
    NStepBatch,
    Replay,
    Transition,
    importance_weights,
    n_step_gather,
    prioritized_slots,
    replay_gather,
    sample_slots,
    update_priorities,
)
from jaxplan.config import Config, HyperParams
from jaxplan.training.parts import parts
from jaxplan.training.state import TrainState

# The noisy layers' draws: one fold_in stream each for acting (by env step), the online net's
# and the target net's forward passes of an update (by learn step).
ACT_NOISE, ONLINE_NOISE, TARGET_NOISE = 0, 1, 2


def noise_rngs(config: Config, key: chex.PRNGKey, stream: int, count: chex.Array) -> dict[str, Any]:
    """``apply``'s keyword arguments for the noisy layers' draw ``count`` of ``stream``
    (``ACT_NOISE``, ...) from ``key``: none without noisy layers (then the layers use their means).
    The RNG-stream form, a draw per layer and per call; the trainer draws with ``noisy_params``."""
    if not config.noisy:
        return {}
    return {"rngs": {NOISE_RNG: _draw_key(key, stream, count)}}


def noisy_params(config: Config, params, key: chex.PRNGKey, stream: int, count: chex.Array):
    """``params`` with the noisy layers' draw ``count`` of ``stream`` (``ACT_NOISE``, ...) from
    ``key`` in their kernels and biases (``heads.noisy_sample``), for ``apply`` without an RNG
    stream: one draw for every layer and every call with these params. ``params`` themselves
    without noisy layers."""
    if not config.noisy:
        return params
    return noisy_sample(params, _draw_key(key, stream, count))


def _draw_key(key: chex.PRNGKey, stream: int, count: chex.Array) -> chex.PRNGKey:
    """The key of the noisy layers' draw ``count`` of ``stream``, the same in both forms."""
    return jax.random.fold_in(jax.random.fold_in(key, stream), count)


def td_errors(
    config: Config,
    params,
    target_params,
    batch: Transition | NStepBatch,
    hparams: HyperParams,
    key: chex.PRNGKey | None = None,
    count: chex.Array | None = None,
) -> chex.Array:
    """The per-example errors (B,) of a batch (B leading) under the DQN or Double DQN target:
    TD errors, or with the C51 head (``distributional``) each example's cross-entropy against
    its projected target distribution. One-step transitions (discount ``gamma * (1 -
    terminated)``) or n-step ones (``n_step_gather``: the return and its bootstrap discount).
    With noisy layers, ``key`` and ``count`` (the learn step) pick the online and the target
    net's noise. Each ``next_obs`` must be on its ``obs``'s map, as every env transition is
    (``final_observation`` comes before the auto-reset): a planning network plans that map once
    for both."""
    network = parts(config).network
    if config.distributional:
        network = network.clone(logits=True)
    if key is not None:
        params = noisy_params(config, params, key, ONLINE_NOISE, count)
        target_params = noisy_params(config, target_params, key, TARGET_NOISE, count)
    # (B, 4) each (C51: (B, 4, N) logits), next_obs on obs's maps
    q_tm1, q_t_online = q_pair(network, params, batch.obs, batch.next_obs)
    q_t_online = jax.lax.stop_gradient(q_t_online)
    q_t_target = network.apply(target_params, batch.next_obs)
    if isinstance(batch, NStepBatch):
        discount_t = batch.discount
    else:
        discount_t = hparams.discount * (1.0 - batch.terminated.astype(jnp.float32))
    # The barrier keeps XLA from folding a constant ``double`` (``make_train``'s defaults closed
    # over): with the select folded away, XLA:CPU fused the ``paper`` trainer into a program
    # 1.6-1.9x slower (measured at 256 seeds); the values are the same either way.
    double = jax.lax.optimization_barrier(hparams.double)
    if config.distributional:
        z = support(config.num_atoms, config.v_min, config.v_max)
        # The selector's means of the one net it reads (B, 4): the same values as both nets' means
        # selected, at half the softmaxes over atoms.
        selector = categorical_mean(jnp.where(double, q_t_online, q_t_target), z)
        return jax.vmap(categorical_q_td, in_axes=(0, 0, 0, 0, 0, 0, None))(
            q_tm1, batch.action, batch.reward, discount_t, q_t_target, selector, z
        )
    td = jax.vmap(td_error, in_axes=(0, 0, 0, 0, 0, 0, None))(
        q_tm1, batch.action, batch.reward, discount_t, q_t_target, q_t_online, double
    )
    return td


def batch_loss(config: Config, errors: chex.Array, weights: chex.Array | None = None) -> chex.Array:
    """The mean loss of per-example ``errors`` (B,) (``td_errors``), each weighted by ``weights``
    (B,) when given: L2 or Huber of TD errors, the cross-entropies themselves with C51."""
    if config.distributional:
        return jnp.mean(errors if weights is None else weights * errors)
    return td_loss(errors, config.loss, weights)


def loss(
    config: Config,
    params,
    target_params,
    batch: Transition | NStepBatch,
    hparams: HyperParams,
    weights: chex.Array | None = None,
    key: chex.PRNGKey | None = None,
    count: chex.Array | None = None,
) -> chex.Array:
    """Mean loss of a batch (``td_errors``, then ``batch_loss``), each example weighted by
    ``weights`` (B,) when given (prioritized replay's importance weights); ``key`` and ``count``
    pick the noisy layers' noise."""
    return batch_loss(config, td_errors(config, params, target_params, batch, hparams, key, count), weights)


def learn(
    config: Config, state: TrainState, slots: chex.Array | None = None, slot_uniforms: chex.Array | None = None
) -> tuple[TrainState, chex.Array]:
    """One gradient update on the batch at replay ``slots`` (batch_size,), each an
    ``n_step``-step transition when ``n_step > 1``, then the (periodic, maybe soft) target
    update. Without ``slots``, a uniform batch is drawn with a key split from ``state.key``.
    """
    hp = state.hparams
    if config.prioritized:
        return _learn_prioritized(config, state, slot_uniforms)
    if slots is None:
        new_key, key = jax.random.split(state.key)
        state = state.replace(key=new_key)
        slots = sample_slots(key, state.buffer.size, (config.batch_size,))
    batch = gather(config, state.buffer, slots, hp)
    value, grads = jax.value_and_grad(functools.partial(loss, config))(
        state.params, state.target_params, batch, hp, None, state.key, state.learn_steps
    )
    return apply_update(config, state, grads), value


def gather(config: Config, buffer: Replay, slots: chex.Array, hp: HyperParams) -> Transition | NStepBatch:
    """The batch at replay ``slots`` (B,): one-step transitions, or ``n_step``-step ones."""
    if config.n_step > 1:
        return n_step_gather(buffer, slots, config.n_step, hp.discount)
    return replay_gather(buffer, slots)


def _learn_prioritized(config: Config, state: TrainState, u: chex.Array | None) -> tuple[TrainState, chex.Array]:
    """``learn`` with prioritized replay: the batch drawn by priority from the uniforms ``u``
    (B,) (drawn from ``state.key`` when None), the loss weighted by the importance weights
    (their exponent annealed from ``priority_beta`` to 1 over the run's updates), the sampled
    slots' priorities set from their TD errors."""
    hp, buffer = state.hparams, state.buffer
    if u is None:
        new_key, key = jax.random.split(state.key)
        state = state.replace(key=new_key)
        u = jax.random.uniform(key, (config.batch_size,))
    slots = prioritized_slots(buffer, u)
    beta = optax.linear_schedule(config.priority_beta, 1.0, total_updates(config))(state.learn_steps)
    weights = importance_weights(buffer, slots, beta)
    batch = gather(config, buffer, slots, hp)

    def weighted(params):
        td = td_errors(config, params, state.target_params, batch, hp, state.key, state.learn_steps)
        return batch_loss(config, td, weights), td

    (value, td), grads = jax.value_and_grad(weighted, has_aux=True)(state.params)
    state = state.replace(buffer=update_priorities(buffer, slots, td, config.priority_alpha))
    return apply_update(config, state, grads), value


def optimizer_step(config: Config, state: TrainState, grads) -> TrainState:
    """The optimizer's step on ``grads`` (the learning rate traced, maybe decayed): new online
    parameters and optimizer state, one more learn step; the target net untouched."""
    hp = state.hparams
    direction, opt_state = parts(config).tx.update(grads, state.opt_state, state.params)
    lr = hp.lr if config.lr_decay_to == 1.0 else hp.lr * lr_scale(config, state.learn_steps)
    params = optax.apply_updates(state.params, jax.tree.map(lambda d: -lr * d, direction))
    return state.replace(params=params, opt_state=opt_state, learn_steps=state.learn_steps + 1)


def apply_update(config: Config, state: TrainState, grads) -> TrainState:
    """The optimizer's step on ``grads`` (``optimizer_step``), then the (periodic, maybe soft)
    target update."""
    hp = state.hparams
    state = optimizer_step(config, state, grads)
    params, learn_steps = state.params, state.learn_steps
    # Every target_period learn steps, move the target toward the online net by tau (optax's
    # Polyak step; tau = 1 is a hard copy). An explicit select rather than
    # optax.periodic_update's lax.cond, whose predicate differs per vmapped seed.
    due = learn_steps % hp.target_period == 0
    blended = optax.incremental_update(params, state.target_params, hp.tau)
    target_params = jax.tree.map(lambda new, old: jnp.where(due, new, old), blended, state.target_params)
    return state.replace(target_params=target_params)


def lr_scale(config: Config, learn_steps: chex.Array) -> chex.Array:
    """The learning rate's factor at update ``learn_steps`` (0-based): a cosine from 1 to
    ``config.lr_decay_to`` over the run's updates (``optax.cosine_decay_schedule``), () float32."""
    return optax.cosine_decay_schedule(1.0, decay_steps=total_updates(config), alpha=config.lr_decay_to)(learn_steps)


def total_updates(config: Config) -> int:
    """Gradient updates of a full run."""
    return config.num_rows * config.updates_per_row
