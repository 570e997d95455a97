"""Imitation of shortest paths: a planning network trained by supervised learning on the
BFS-optimal actions of random maps (the protocol of value iteration networks, Tamar et al., 2016,
and gated path planning networks, Lee et al., 2018), the baseline the agents trained by reward
are held against.

Each update draws ``maps_per_update`` fresh maps from the config's training generator (split
``"train"``, as the reward-trained agents see), plans each once and reads Q out at every cell
(``every_cell``), and minimises at each free cell with a path to the goal the cross-entropy of
``softmax(Q)`` against the set of optimal moves (``-log sum_{a optimal} softmax(Q)_a``: any
shortest path is right). One ``lax.scan`` over updates, vmapped over seeds; the parameters have
the reward-trained network's structure, so ``evaluation.score_seeds_on_maps`` scores them.
The config gives the network (its plan options too), the optimizer and ``lr``, held constant
(``lr_decay_to`` is for the reward-trained agents' updates).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import optax

from jaxplan.config import PLANNING_NETWORKS, Config
from jaxplan.env import constants as C
from jaxplan.env import observe
from jaxplan.env.bfs import bfs_distances
from jaxplan.env.random_maps import MapDistribution
from jaxplan.env.types import EnvParams
from jaxplan.training.parts import parts

MAPS_PER_UPDATE = 32  # maps per gradient update (each map's every free cell is a target)


@dataclasses.dataclass(frozen=True)
class ImitationResult:
    """params: the network's parameters, leading seed axis (S,); loss (S, updates) float32: each
    update's mean cross-entropy; accuracy (S, updates) float32: the share of target cells whose
    greedy action is optimal."""

    params: object
    loss: chex.Array
    accuracy: chex.Array


def optimal_actions(maps: EnvParams) -> tuple[chex.Array, chex.Array]:
    """(optimal (H, W, 4) bool, targets (H, W) bool) of one map: the moves (up, down, left,
    right) into a cell one BFS step nearer the goal, and the cells that have one (free cells
    with a path to the goal, the goal itself excluded)."""
    dist = bfs_distances(maps)
    h, w = dist.shape
    padded = jnp.pad(dist, 1, constant_values=-1)
    nearer = []
    for dr, dc in C.MOVES:
        after = padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        nearer.append((after >= 0) & (after == dist - 1))
    optimal = jnp.stack(nearer, axis=-1)
    return optimal, (dist > 0) & optimal.any(-1)


def imitation_loss(q: chex.Array, optimal: chex.Array, targets: chex.Array) -> tuple[chex.Array, chex.Array]:
    """(loss, accuracy) over the target cells of a batch: q (..., H, W, 4), optimal (..., H, W,
    4), targets (..., H, W); loss the mean of ``-log sum_{a optimal} softmax(q)_a``."""
    logp = jax.nn.log_softmax(q, axis=-1)
    nll = -jax.nn.logsumexp(jnp.where(optimal, logp, -jnp.inf), axis=-1)
    n = jnp.maximum(targets.sum(), 1)
    greedy = jnp.take_along_axis(optimal, jnp.argmax(q, axis=-1)[..., None], axis=-1)[..., 0]
    return jnp.sum(jnp.where(targets, nll, 0.0)) / n, jnp.sum(targets & greedy) / n


def _trainable(config: Config):
    """The config's network reading Q out at every cell, planning in its fixed number of steps
    (the gradient goes through them; ``fixed_point`` scoring is a while loop)."""
    network = parts(config).network
    fixed = {"fixed_point": False} if hasattr(network, "fixed_point") else {}
    return network.clone(every_cell=True, **fixed)


def check(config: Config, updates: int, maps_per_update: int) -> None:
    """A ``ValueError`` naming the field, value, rule and fix unless the settings can imitate."""
    if config.network not in PLANNING_NETWORKS or not config.random_maps:
        raise ValueError(
            f"network: {config.network!r} on map {config.map!r}; rule: imitation trains a planning network"
            f" ({', '.join(PLANNING_NETWORKS)}) on random maps; fix: network=mvprop, map=random-8x8"
        )
    for name, value in (("updates", updates), ("maps_per_update", maps_per_update)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: {value!r}; rule: a positive integer; fix: {name}=1000")


def train_imitation(
    config: Config,
    dist: MapDistribution,
    updates: int,
    seeds: int,
    seed: int = 0,
    maps_per_update: int = MAPS_PER_UPDATE,
) -> ImitationResult:
    """``seeds`` networks of ``config`` (its network, optimizer and learning rate), each trained
    for ``updates`` updates on fresh maps of ``dist`` from the config's training generator."""
    check(config, updates, maps_per_update)
    p = parts(config)
    network, env = _trainable(config), p.source.env
    tx = optax.chain(p.tx, optax.scale(-config.lr))  # the config's direction (clip, Adam) and rate

    def maps_of(key):
        maps = jax.vmap(env.sample_layout, in_axes=(0, None))(jax.random.split(key, maps_per_update), dist)
        obs = jax.vmap(lambda m: observe(config.obs_mode, m.start, m))(maps)
        optimal, targets = jax.vmap(optimal_actions)(maps)
        return obs, optimal, targets

    def one_seed(key):
        k_init, k_maps = jax.random.split(key)
        obs0, _, _ = maps_of(k_maps)
        params = network.init(k_init, obs0[:1])
        opt_state = tx.init(params)

        def update(carry, key):
            params, opt_state = carry
            obs, optimal, targets = maps_of(key)

            def loss_fn(params):
                return imitation_loss(network.apply(params, obs), optimal, targets)

            (loss, accuracy), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
            step, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, step), opt_state), (loss, accuracy)

        (params, _), (loss, accuracy) = jax.lax.scan(update, (params, opt_state), jax.random.split(k_maps, updates))
        return params, loss, accuracy

    keys = jax.random.split(jax.random.key(seed), seeds)
    params, loss, accuracy = jax.jit(jax.vmap(one_seed))(keys)
    return ImitationResult(params, loss, accuracy)
