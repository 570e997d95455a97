"""Q-networks: an MLP for vector observations, a small CNN for ``"grid"`` images, the planning
networks (``jaxplan.agents.planners``), a Q table, each with an optional dueling head
``Q = V + (A - mean_a A)`` (Wang et al., 2016); ``make_network`` picks one for a config."""

from __future__ import annotations

import os
from collections.abc import Sequence

import chex
import flax.linen as nn

from jaxplan.agents.heads import (
    NUM_ACTIONS,
    PLAIN_DUELING_ENV,
    SMALL_KERNEL_ENTRIES,
    UNROLL_MAX,
    initializers,
    q_head,
    small_kernels,
)
from jaxplan.agents.planners import (
    PLANNERS,
    VIN_CHANNELS,
    VIN_REFERENCE_ENV,
    ValueIterationNetwork,
    ValuePropagationNetwork,
    max_propagation,
    neighbourhoods,
    next_values,
    reference_value_iteration,
    vin_iterations,
)

__all__ = [
    "NUM_ACTIONS",
    "PLAIN_DUELING_ENV",
    "PLANNERS",
    "SMALL_KERNEL_ENTRIES",
    "UNROLL_MAX",
    "VIN_CHANNELS",
    "VIN_REFERENCE_ENV",
    "QNetwork",
    "QTable",
    "ValueIterationNetwork",
    "ValuePropagationNetwork",
    "make_network",
    "max_propagation",
    "neighbourhoods",
    "next_values",
    "q_pair",
    "reference_value_iteration",
    "small_kernels",
    "vin_iterations",
]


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
        kernel_init, bias_init = initializers(self.init_scheme)
        batch_shape = obs.shape[: obs.ndim - self.obs_rank]
        x = obs
        if self.conv:
            x = x.reshape((-1, *obs.shape[-3:]))
            for features in (16, 32):
                x = nn.relu(nn.Conv(features, (3, 3), padding="SAME", kernel_init=kernel_init, bias_init=bias_init)(x))
        x = x.reshape((*batch_shape, -1))
        return q_head(x, self.hidden, self.dueling, self.num_actions, self.init_scheme)


def q_pair(network: nn.Module, params, obs: chex.Array, other: chex.Array) -> tuple[chex.Array, chex.Array]:
    """``(Q(obs), Q(other))``, each (..., 4), for ``other`` on the same maps as ``obs`` (a
    transition's next observation): one plan for both where the network plans (the value
    iteration network's plan ignores the agent), else two calls."""
    if isinstance(network, PLANNERS) and not network.every_cell:
        return network.apply(params, obs, other)
    return network.apply(params, obs), network.apply(params, other)


class QTable(nn.Module):
    """A Q table read by a one-hot observation: obs (..., S) -> obs @ table (..., 4), zeros at init."""

    num_actions: int = NUM_ACTIONS

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        table = self.param("table", nn.initializers.zeros, (obs.shape[-1], self.num_actions))
        return obs @ table


def make_network(network: str, hidden: Sequence[int], dueling: bool, init: str, obs_rank: int = 1) -> nn.Module:
    """The module for a config's ``network`` field (``"mlp"``, ``"cnn"``, ``"vin"``, ``"mvprop"`` or ``"table"``)."""
    if network == "table":
        return QTable()
    if network == "mvprop":
        return ValuePropagationNetwork(hidden=tuple(hidden), dueling=dueling, init_scheme=init)
    if network == "vin":
        reference = os.environ.get(VIN_REFERENCE_ENV, "") not in ("", "0")
        return ValueIterationNetwork(hidden=tuple(hidden), dueling=dueling, init_scheme=init, reference=reference)
    return QNetwork(hidden=tuple(hidden), dueling=dueling, conv=network == "cnn", init_scheme=init, obs_rank=obs_rank)
