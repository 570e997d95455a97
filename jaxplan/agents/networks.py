"""Q-networks: an MLP for vector observations, a small CNN for ``"grid"`` images, a Q table,
each with an optional dueling head ``Q = V + (A - mean_a A)`` (Wang et al., 2016)."""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax.numpy as jnp

NUM_ACTIONS = 4


def _initializers(init: str):
    """(kernel_init, bias_init): ``"tutorial"`` is N(0, 0.3) weights and 0.1 biases."""
    if init == "tutorial":
        return nn.initializers.normal(0.3), nn.initializers.constant(0.1)
    return nn.initializers.lecun_normal(), nn.initializers.zeros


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
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=kernel_init, bias_init=bias_init)(x))
        if not self.dueling:
            return nn.Dense(self.num_actions, kernel_init=kernel_init, bias_init=bias_init, name="q")(x)
        value = nn.Dense(1, kernel_init=kernel_init, bias_init=bias_init, name="value")(x)
        advantage = nn.Dense(self.num_actions, kernel_init=kernel_init, bias_init=bias_init, name="advantage")(x)
        return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)


class QTable(nn.Module):
    """A Q table read by a one-hot observation: obs (..., S) -> obs @ table (..., 4), zeros at init."""

    num_actions: int = NUM_ACTIONS

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        table = self.param("table", nn.initializers.zeros, (obs.shape[-1], self.num_actions))
        return obs @ table


def make_network(network: str, hidden: Sequence[int], dueling: bool, init: str, obs_rank: int = 1) -> nn.Module:
    """The module for a config's ``network`` field (``"mlp"``, ``"cnn"`` or ``"table"``)."""
    if network == "table":
        return QTable()
    return QNetwork(hidden=tuple(hidden), dueling=dueling, conv=network == "cnn", init_scheme=init, obs_rank=obs_rank)
