"""Q-networks: an MLP for vector observations, a small CNN for ``"grid"`` images, the planning
networks (``jaxplan.agents.planners``), a Q table, each with an optional dueling head
``Q = V + (A - mean_a A)`` (Wang et al., 2016); ``make_network`` picks one for a config."""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn

from jaxplan.agents.categorical import categorical_mean, support
from jaxplan.agents.heads import (
    NOISE_RNG,
    NUM_ACTIONS,
    PLAIN_DUELING_ENV,
    SMALL_KERNEL_ENTRIES,
    UNROLL_MAX,
    NoisyDense,
    initializers,
    q_head,
    small_kernels,
    switch_on,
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
    "NOISE_RNG",
    "NUM_ACTIONS",
    "PLAIN_DUELING_ENV",
    "PLANNERS",
    "SMALL_KERNEL_ENTRIES",
    "UNROLL_MAX",
    "VIN_CHANNELS",
    "VIN_REFERENCE_ENV",
    "NoisyDense",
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
    inputs; otherwise the observation is flattened into the MLP. With ``num_atoms`` > 1 the head
    is C51's over ``num_atoms`` atoms from ``v_min`` to ``v_max``: Q is each action's expected
    return, or with ``logits`` the logits themselves, (..., 4, num_atoms). With ``noisy_sigma``
    > 0 the head's dense layers are noisy (``NoisyDense``; noise only where the ``"noise"`` RNG
    is given to ``apply``). ``layer_norm`` normalises each hidden layer before its ReLU.
    """

    hidden: Sequence[int] = (64, 64)
    dueling: bool = False
    conv: bool = False
    init_scheme: str = "default"  # "default" (lecun) or "tutorial"
    obs_rank: int = 1
    num_actions: int = NUM_ACTIONS
    num_atoms: int = 1
    v_min: float = -1.0
    v_max: float = 1.0
    noisy_sigma: float = 0.0
    layer_norm: bool = False
    logits: bool = False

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
        out = q_head(
            x,
            self.hidden,
            self.dueling,
            self.num_actions,
            self.init_scheme,
            num_atoms=self.num_atoms,
            noisy_sigma=self.noisy_sigma,
            layer_norm=self.layer_norm,
        )
        if self.num_atoms <= 1 or self.logits:
            return out
        return categorical_mean(out, support(self.num_atoms, self.v_min, self.v_max))


def q_pair(
    network: nn.Module, params, obs: chex.Array, other: chex.Array, **apply_kwargs
) -> tuple[chex.Array, chex.Array]:
    """``(Q(obs), Q(other))``, each (..., 4), for ``other`` on the same maps as ``obs`` (a
    transition's next observation): one plan for both where the network plans (the value
    iteration network's plan ignores the agent), else two calls (given the same ``rngs``, both
    see the same noise)."""
    if isinstance(network, PLANNERS) and not network.every_cell:
        return network.apply(params, obs, other, **apply_kwargs)
    return network.apply(params, obs, **apply_kwargs), network.apply(params, other, **apply_kwargs)


class QTable(nn.Module):
    """A Q table read by a one-hot observation: obs (..., S) -> obs @ table (..., 4), zeros at init."""

    num_actions: int = NUM_ACTIONS

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        table = self.param("table", nn.initializers.zeros, (obs.shape[-1], self.num_actions))
        return obs @ table


def make_network(
    network: str,
    hidden: Sequence[int],
    dueling: bool,
    init: str,
    obs_rank: int = 1,
    num_atoms: int = 1,
    v_min: float = -1.0,
    v_max: float = 1.0,
    noisy_sigma: float = 0.0,
    layer_norm: bool = False,
    plan: dict[str, bool] | None = None,
) -> nn.Module:
    """The module for a config's ``network`` field (``"mlp"``, ``"cnn"``, ``"vin"``, ``"mvprop"`` or
    ``"table"``); the C51 head (``num_atoms`` > 1), noisy layers (``noisy_sigma`` > 0) and
    LayerNorm are for the MLP and CNN only; ``plan`` (``scale_free``, ``goal_gate``, ``wall_gate``,
    ``fixed_point``: ``ValuePropagationNetwork``'s fields) for the value propagation network only."""
    if any((plan or {}).values()) and network != "mvprop":
        raise ValueError(f"network: {network!r} has no plan options {sorted(plan or {})}; rule: network mvprop")
    if (num_atoms > 1 or noisy_sigma > 0 or layer_norm) and network not in ("mlp", "cnn"):
        raise ValueError(f"network: {network!r} has no C51, noisy or LayerNorm head; rule: network mlp or cnn")
    if network == "table":
        return QTable()
    if network == "mvprop":
        options = dict(plan or {})
        module = ValuePropagationNetwork(
            hidden=tuple(hidden),
            dueling=dueling,
            init_scheme=init,
            scale_free=options.pop("scale_free", False),
            goal_gate=options.pop("goal_gate", False),
            wall_gate=options.pop("wall_gate", False),
            fixed_point=options.pop("fixed_point", False),
        )
        if options:
            raise ValueError(
                f"plan: unknown options {sorted(options)}; rule: scale_free, goal_gate, wall_gate, fixed_point"
            )
        return module
    if network == "vin":
        reference = switch_on(VIN_REFERENCE_ENV)
        return ValueIterationNetwork(hidden=tuple(hidden), dueling=dueling, init_scheme=init, reference=reference)
    return QNetwork(
        hidden=tuple(hidden),
        dueling=dueling,
        conv=network == "cnn",
        init_scheme=init,
        obs_rank=obs_rank,
        num_atoms=num_atoms,
        v_min=v_min,
        v_max=v_max,
        noisy_sigma=noisy_sigma,
        layer_norm=layer_norm,
    )
