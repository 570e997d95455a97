"""The objects a config's program is built from, made once per config: its network, its
optimizer's update direction, its map source and its observation shape."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import optax

from jaxplan.agents.networks import make_network
from jaxplan.config import PLAN_OPTIONS, Config
from jaxplan.env import observation_shape
from jaxplan.training.sources import MapSource, map_source


class Parts(NamedTuple):
    """The objects a config's program is built from (made once per config)."""

    network: Any  # a flax module: obs (..., *obs_shape) -> Q (..., NUM_ACTIONS)
    tx: optax.GradientTransformation  # the update direction (the traced lr multiplies it)
    source: MapSource  # where the maps come from
    obs_shape: tuple[int, ...]


def optimizer(config: Config) -> optax.GradientTransformation:
    """The update direction; the (traced) learning rate multiplies it in ``learn``."""
    direction = {
        "adam": optax.scale_by_adam(),
        "rmsprop": optax.scale_by_rms(decay=0.9, eps=1e-8),
        "sgd": optax.identity(),
    }[config.optimizer]
    if config.max_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), direction)
    return direction


@functools.lru_cache(maxsize=64)
def parts(config: Config) -> Parts:
    """The network, optimizer and map source of ``config`` (cached: configs are frozen)."""
    obs_shape = observation_shape(config.obs_mode, config.map_shape)
    network = make_network(
        config.network,
        config.hidden,
        config.dueling,
        config.init,
        len(obs_shape),
        num_atoms=config.num_atoms if config.distributional else 1,
        v_min=config.v_min,
        v_max=config.v_max,
        noisy_sigma=config.noisy_sigma if config.noisy else 0.0,
        layer_norm=config.layer_norm,
        plan={module: getattr(config, field) for field, module in PLAN_OPTIONS.items()},
    )
    return Parts(network, optimizer(config), map_source(config), obs_shape)
