"""The training configuration: one frozen, hashable, self-validating dataclass.

Fields fall in two groups:

- traced: the fields of ``HyperParams`` (``lr``, ``discount``, ``eps_start``, ``eps_end``,
  ``eps_decay_steps``, ``tau``, ``target_period``) and the double-target flag, which may vary
  across a vmap with one compile (so ``dqn``/``double`` share one compile,
  ``dueling``/``double_dueling`` another); ``Config.TRACED`` is read off ``HyperParams``;
- static: every other field fixes shapes or the program (``static_key``), except the map's
  contents, the time limit and the map densities, which the program takes as inputs.

Validation is a table of per-field rules (``RULES``) plus the checks that read several fields;
every problem is one "field: value; rule; fix" line, and each fix is itself accepted. Presets
live in ``jaxplan.presets``, text and file parsing in ``jaxplan.config_io``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxplan.config_checks import (
    MAX_COUNT,
    is_count,
    pqn_problems,
    pqn_schedule_problems,
    schedule_problems,
)
from jaxplan.env import check_settings
from jaxplan.env.gridworld import settings_problems, value_range
from jaxplan.env.maps import format_problems
from jaxplan.env.random_maps import density_problems, distribution_problems, random_map_min_shape, random_map_shape

__all__ = [
    "ALGORITHMS",
    "ALIASES",
    "DQN_ALGORITHMS",
    "INITS",
    "LOSSES",
    "MAX_ATOMS",
    "MAX_COUNT",
    "MAX_N_STEP",
    "NETWORKS",
    "OPTIMIZERS",
    "PLANNING_NETWORKS",
    "Config",
    "HyperParams",
    "field_names",
]

DQN_ALGORITHMS = ("dqn", "double", "dueling", "double_dueling")  # the paper's four learners
ALGORITHMS = (*DQN_ALGORITHMS, "tabular")
ALIASES = {"improved": "double_dueling", "ddqn": "double", "q_table": "tabular"}
NETWORKS = ("mlp", "cnn", "vin", "mvprop", "table")
# Networks that plan over the whole grid: one plan per map read out at every cell, and no
# parameter that depends on the map size (so one agent is scored on every size).
PLANNING_NETWORKS = ("vin", "mvprop")
LOSSES = ("mse", "huber")
OPTIMIZERS = ("adam", "rmsprop", "sgd")
INITS = ("default", "tutorial")

MAX_N_STEP = 1000  # the longest n-step return (each update gathers batch_size x n_step steps)
MAX_ATOMS = 1001  # the C51 head's most atoms (each update projects batch_size x num_atoms^2 weights)
# Networks with the C51 head and noisy layers (the planning networks' readouts have neither yet).
HEAD_NETWORKS = ("mlp", "cnn")
# The value propagation network's options (config field -> its module field), network mvprop only.
PLAN_OPTIONS = {
    "plan_scale_free": "scale_free",
    "plan_goal_gate": "goal_gate",
    "plan_wall_gate": "wall_gate",
    "plan_fixed_point": "fixed_point",
}


@struct.dataclass
class HyperParams:
    """Traced hyperparameters (each a scalar array; batch them to vmap over settings). Each field
    but ``double`` is the ``Config`` field of that name."""

    lr: chex.Array  # () float32, learning rate
    discount: chex.Array  # () float32, gamma in [0, 1]
    eps_start: chex.Array  # () float32, epsilon at env step 0
    eps_end: chex.Array  # () float32, epsilon after ``eps_decay_steps`` env steps
    eps_decay_steps: chex.Array  # () float32, env steps of the linear decay
    tau: chex.Array  # () float32, target update fraction (1 = hard copy)
    target_period: chex.Array  # () int32, learn steps between target updates
    double: chex.Array  # () bool, Double DQN target (from ``Config.algorithm``)


INT32_HYPERPARAMS = ("target_period",)  # the others are float32 (and ``double`` bool)


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything that defines a training run. Validated on construction (one ``ValueError``)."""

    algorithm: str = "double_dueling"  # dqn | double | dueling | double_dueling (improved) | tabular
    # preset name, ASCII map, "random-HxW" (a fresh random map per episode) or "random-hxw-HxW"
    # (each map h..H by w..W cells at a random place in an HxW frame of walls)
    map: str = "paper-5x5"
    obs_mode: str = "offset"  # offset | onehot | grid
    max_steps: int = 100  # env time limit (steps); truncates, never terminates
    network: str = "mlp"  # mlp | cnn | vin | mvprop | table
    hidden: tuple[int, ...] = (64, 64)  # dense widths (after the torso for cnn / vin / mvprop)
    init: str = "default"  # default (lecun) | tutorial (N(0, 0.3) weights, 0.1 biases)
    loss: str = "huber"  # mse | huber
    optimizer: str = "adam"  # adam | rmsprop | sgd
    lr: float = 1e-3
    discount: float = 0.9
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 10_000  # env steps
    buffer_size: int = 10_000  # transitions
    batch_size: int = 64
    learning_starts: int = 1_000  # env steps before the first update (prefill)
    train_freq: int = 4  # env steps per gradient update
    target_period: int = 100  # learn steps between target updates
    tau: float = 1.0  # 1 = hard copy every target_period learn steps; < 1 = soft (Polyak)
    max_grad_norm: float = 10.0  # global-norm clip; 0 disables
    total_steps: int = 25_000  # env steps in all, prefill included
    log_every: int = 1_000  # env steps per metrics row
    wall_density: float = 0.2  # random maps only: probability that a cell is a wall
    hazard_density: float = 0.1  # random maps only: probability that a cell is a hazard
    num_eval_maps: int = 64  # random maps only: held-out validation maps scored every row
    exploring_starts: bool = False  # fixed maps: training episodes after the first start at a uniform free cell
    keep_best: bool = False  # the policy kept is the best metrics row's (loop.row_score), not the last
    lr_decay_to: float = 1.0  # lr falls by a cosine to lr * lr_decay_to over the run's updates; 1 = constant
    n_step: int = 1  # env steps per TD target (n-step returns; 1 = the one-step target)
    prioritized: bool = False  # proportional prioritized replay (Schaul et al., 2016)
    priority_alpha: float = 0.6  # prioritized replay: sampling probability ~ priority ** alpha
    priority_beta: float = 0.4  # prioritized replay: importance-weight exponent, annealed to 1 over the updates
    distributional: bool = False  # C51: a categorical return distribution per action (Bellemare et al., 2017)
    num_atoms: int = 51  # C51: atoms of the support
    v_min: float = -1.0  # C51: the support's lowest return (it must cover the rewards' discounted range)
    v_max: float = 1.0  # C51: the support's highest return
    noisy: bool = False  # factorised Gaussian noisy layers in the head (Fortunato et al., 2018)
    noisy_sigma: float = 0.5  # noisy layers: sigma0 (the noise scale at init is sigma0 / sqrt(fan in))
    # PQN (Gallici et al., 2025): no replay buffer, no target network; Q(lambda) returns over
    # rollouts of num_envs envs, then epochs x minibatches gradient updates on each rollout.
    pqn: bool = False
    num_envs: int = 1  # envs per seed, stepped together (PQN only; the replay learners step one)
    rollout_steps: int = 10  # PQN: env steps of each env per rollout
    epochs: int = 4  # PQN: passes over each rollout
    minibatches: int = 4  # PQN: gradient updates per pass, each on an equal share of the rollout
    q_lambda: float = 0.65  # PQN: lambda of the Q(lambda) returns (0: one-step targets)
    layer_norm: bool = False  # LayerNorm before each hidden layer's ReLU (PQN's network; mlp and cnn)
    # The value propagation network's (mvprop's) plan and readout, for maps larger than trained on
    # (agents.planners.ValuePropagationNetwork has each one's why; its plan_readout and cell_prior
    # are module fields, always on):
    plan_scale_free: bool = False  # the Q head reads v relative to its neighbourhood's max m, scaled by m
    plan_goal_gate: bool = False  # the goal map is 0 off the goal (no floor under the plan's values)
    plan_wall_gate: bool = False  # the propagation is 0 on walls and hazards (no value leaks through them)
    plan_fixed_point: bool = False  # scoring propagates to the fixed point (at most H*W steps), not H+W+4

    # Config fields that are traced (``HyperParams``' fields less ``double``).
    TRACED = tuple(f.name for f in dataclasses.fields(HyperParams) if f.name != "double")

    def __post_init__(self):
        for f in dataclasses.fields(self):  # numpy scalars become Python numbers (equal, hashable)
            value = getattr(self, f.name)
            if isinstance(value, np.generic):
                object.__setattr__(self, f.name, value.item())
        object.__setattr__(self, "algorithm", ALIASES.get(self.algorithm, self.algorithm))
        object.__setattr__(
            self, "hidden", tuple(self.hidden) if isinstance(self.hidden, (list, tuple)) else self.hidden
        )
        problems = self.problems()
        if problems:
            raise ValueError(format_problems(problems))

    # ----------------------------------------------------------------- validation

    def problems(self) -> list[str]:
        """Every rule this config breaks, as 'field: value; rule; fix' messages."""
        p = [rule.message(self) for rule in RULES if not rule.holds(self)]
        failed = {rule.field for rule in RULES if not rule.holds(self)}
        if not failed & set(COUNT_FIELDS) - {"num_eval_maps"}:  # the schedule's counts, each valid
            p.extend(pqn_schedule_problems(self) if self.pqn is True else schedule_problems(self))
        p.extend(_combination_problems(self))
        p.extend(pqn_problems(self))
        return p

    # ----------------------------------------------------------------- derived

    @property
    def random_maps(self) -> bool:
        """Whether every episode draws a fresh random map (``map="random-HxW"`` or ``"random-hxw-HxW"``)."""
        return random_map_shape(self.map) is not None

    @property
    def map_shape(self) -> tuple[int, int]:
        """(H, W) of the map(s): for random maps of mixed sizes, the frame they lie in."""
        from jaxplan.env import get_map

        return random_map_shape(self.map) or get_map(self.map).shape

    @property
    def map_min_shape(self) -> tuple[int, int]:
        """The smallest window (h, w) of ``map="random-hxw-HxW"``; ``map_shape`` for any other map."""
        return random_map_min_shape(self.map) or self.map_shape

    @property
    def double(self) -> bool:
        """Whether the Double DQN target is used."""
        return self.algorithm in ("double", "double_dueling")

    @property
    def dueling(self) -> bool:
        """Whether the network has a dueling head."""
        return self.algorithm in ("dueling", "double_dueling")

    @property
    def prefill(self) -> int:
        """Env steps before the first metrics row (``prefill_steps``)."""
        return prefill_steps(self.pqn, self.learning_starts)

    @property
    def num_rows(self) -> int:
        """Metrics rows of a full run."""
        return (self.total_steps - self.prefill) // self.log_every

    @property
    def rollout_size(self) -> int:
        """PQN: transitions of one rollout (``num_envs * rollout_steps``, env steps of the seed)."""
        return self.num_envs * self.rollout_steps

    @property
    def updates_per_row(self) -> int:
        """Gradient updates per metrics row."""
        if self.pqn:
            return self.log_every // self.rollout_size * self.epochs * self.minibatches
        return self.log_every // self.train_freq

    def hyperparams(self) -> HyperParams:
        """The traced hyperparameters of this config."""
        values = {name: jnp.asarray(getattr(self, name), _hyperparam_dtype(name)) for name in self.TRACED}
        return HyperParams(**values, double=jnp.asarray(self.double))

    def static_key(self, map_shape: tuple[int, int] | None = None) -> tuple:
        """What fixes the compiled program: configs with equal keys share one compile.

        The traced fields, the map's contents (not its shape), the time limit and the map
        densities are left out; the double flag is traced, so only dueling or not counts.
        ``map_shape`` overrides the shape of ``map`` (for maps passed as batched params). Random
        maps of mixed sizes (``"random-hxw-HxW"``) add their ``map_min_shape``: their generator
        differs from that of ``"random-HxW"`` in the same frame.
        """
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name in (*self.TRACED, "map", "max_steps", "wall_density", "hazard_density"):
            fields.pop(name)
        fields["algorithm"] = "dueling" if self.dueling else ("tabular" if self.algorithm == "tabular" else "plain")
        shape = self.map_shape if map_shape is None else tuple(map_shape)
        key = (tuple(sorted(fields.items())), shape, self.random_maps)
        if self.random_maps and self.map_min_shape != self.map_shape:  # mixed sizes: another generator
            return (*key, ("min_shape", self.map_min_shape))
        return key

    def replace(self, **changes: Any) -> Config:
        """A copy with some fields changed (validated again)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown config key; rule: one of {', '.join(field_names())}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python fields (JSON-friendly)."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def prefill_steps(pqn: bool, learning_starts: int) -> int:
    """Env steps before the first metrics row: ``learning_starts``, or 0 with PQN (no buffer to
    fill). Also for a config's fields as a dict (a run's spec, a preset being built)."""
    return 0 if pqn else int(learning_starts)


def field_names() -> tuple[str, ...]:
    """Names of the config's fields."""
    return tuple(f.name for f in dataclasses.fields(Config))


DEFAULTS = {f.name: f.default for f in dataclasses.fields(Config)}  # the suggested fixes' values


def _hyperparam_dtype(name: str):
    return jnp.int32 if name in INT32_HYPERPARAMS else jnp.float32


# --------------------------------------------------------------------------- the rule table


def _real(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _within(low: float, high: float, low_open: bool = False) -> Callable[[Any], bool]:
    return lambda v: _real(v) and (low < v if low_open else low <= v) and v <= high


class Rule(NamedTuple):
    """One field's rule: ``ok(value)`` must hold; otherwise 'field: value; rule: ...; fix: ...'."""

    field: str
    ok: Callable[[Any], bool]
    rule: str
    fix: str | None = None  # "field=value" that is accepted; None: no single value to suggest
    what: str = ""  # said of a value that breaks the rule, after it (" is unknown")

    def holds(self, config: Config) -> bool:
        return self.ok(getattr(config, self.field))

    def message(self, config: Config) -> str:
        value = getattr(config, self.field)
        fix = f"; fix: e.g. {self.fix}" if self.fix else ""
        return f"{self.field}: {value!r}{self.what}; rule: {self.rule}{fix}"


# Counts the program holds in int32: positive, at most MAX_COUNT.
COUNT_FIELDS = (
    "buffer_size",
    "batch_size",
    "learning_starts",
    "train_freq",
    "target_period",
    "total_steps",
    "log_every",
    "eps_decay_steps",
    "num_eval_maps",
    "num_envs",
    "rollout_steps",
    "epochs",
    "minibatches",
)


def _choice(field: str, options: tuple[str, ...], names: tuple[str, ...] = ()) -> Rule:
    """``field`` is one of ``options`` (``names`` lists aliases too)."""
    listed = ", ".join(options + names)
    return Rule(field, lambda v: v in options, f"one of {listed}", f"{field}={options[0]}", " is unknown")


RULES: tuple[Rule, ...] = (
    _choice("algorithm", ALGORITHMS, tuple(ALIASES)),
    _choice("network", NETWORKS),
    _choice("loss", LOSSES),
    _choice("optimizer", OPTIMIZERS),
    _choice("init", INITS),
    *(Rule(f, is_count, f"a positive integer up to {MAX_COUNT} (int32)", f"{f}={DEFAULTS[f]}") for f in COUNT_FIELDS),
    Rule("lr", lambda v: _real(v) and v > 0, "a finite learning rate > 0", "lr=1e-3"),
    Rule(
        "lr_decay_to", _within(0.0, 1.0), "the final fraction of lr, in [0, 1] (1 keeps it constant)", "lr_decay_to=0.1"
    ),
    Rule("discount", _within(0.0, 1.0), "0 <= discount <= 1", "discount=0.9"),
    Rule("eps_start", _within(0.0, 1.0), "an epsilon in [0, 1]", "eps_start=0.1"),
    Rule("eps_end", _within(0.0, 1.0), "an epsilon in [0, 1]", "eps_end=0.1"),
    Rule("tau", _within(0.0, 1.0, low_open=True), "0 < tau <= 1 (1 is a hard copy)", "tau=1.0"),
    Rule(
        "max_grad_norm", lambda v: _real(v) and v >= 0, "a finite norm >= 0 (0 disables clipping)", "max_grad_norm=10"
    ),
    Rule(
        "hidden",
        lambda v: isinstance(v, tuple) and all(is_count(h) for h in v),
        f"a tuple of positive integer widths up to {MAX_COUNT}",
        "hidden=64,64",
    ),
    Rule("n_step", lambda v: is_count(v) and v <= MAX_N_STEP, f"an integer in [1, {MAX_N_STEP}]", "n_step=1"),
    Rule("prioritized", lambda v: isinstance(v, bool), "true or false", "prioritized=false"),
    Rule("priority_alpha", _within(0.0, 1.0), "0 <= priority_alpha <= 1 (0 samples uniformly)", "priority_alpha=0.6"),
    Rule("priority_beta", _within(0.0, 1.0), "0 <= priority_beta <= 1 (annealed to 1)", "priority_beta=0.4"),
    Rule("distributional", lambda v: isinstance(v, bool), "true or false", "distributional=false"),
    Rule(
        "num_atoms",
        lambda v: is_count(v) and 2 <= v <= MAX_ATOMS,
        f"an integer in [2, {MAX_ATOMS}] (51 in C51)",
        "num_atoms=51",
    ),
    Rule("v_min", _real, "a finite return", "v_min=-1.0"),
    Rule("v_max", _real, "a finite return", "v_max=1.0"),
    Rule("noisy", lambda v: isinstance(v, bool), "true or false", "noisy=false"),
    Rule("noisy_sigma", lambda v: _real(v) and v > 0, "a finite sigma0 > 0 (0.5 in the paper)", "noisy_sigma=0.5"),
    Rule("pqn", lambda v: isinstance(v, bool), "true or false", "pqn=false"),
    Rule("q_lambda", _within(0.0, 1.0), "0 <= q_lambda <= 1", "q_lambda=0.65"),
    Rule("layer_norm", lambda v: isinstance(v, bool), "true or false", "layer_norm=false"),
    *(Rule(f, lambda v: isinstance(v, bool), "true or false", f"{f}=false") for f in PLAN_OPTIONS),
    Rule("exploring_starts", lambda v: isinstance(v, bool), "true or false", "exploring_starts=false"),
    Rule("keep_best", lambda v: isinstance(v, bool), "true or false", "keep_best=false"),
)


def _combination_problems(c: Config) -> list[str]:
    """Fields that must fit together: the epsilon schedule, algorithm and network, network and
    observation, the map with its settings."""
    p = []
    if _real(c.eps_start) and _real(c.eps_end) and c.eps_end > c.eps_start:
        p.append(
            f"eps_end: {c.eps_end!r} > eps_start {c.eps_start!r}; rule: the epsilon schedule"
            f" must not rise; fix: eps_end={c.eps_start}"
        )
    if c.algorithm == "tabular" and (c.network != "table" or c.obs_mode != "onehot"):
        p.append(
            f"network: tabular Q-learning needs network='table' and obs_mode='onehot' (got {c.network!r},"
            f" {c.obs_mode!r}); fix: use preset('tabular')"
        )
    if c.network == "table" and c.algorithm != "tabular":
        p.append(f"network: 'table' is only for algorithm='tabular' (got {c.algorithm!r})")
    if c.network in ("cnn", *PLANNING_NETWORKS) and c.obs_mode != "grid":
        p.append(f"network: {c.network!r} needs obs_mode='grid' (got {c.obs_mode!r})")
    p.extend(_head_problems(c))
    if isinstance(c.exploring_starts, bool) and c.exploring_starts and c.random_maps:
        p.append("exploring_starts: true on random maps; rule: fixed maps only (their starts vary already)")
    if c.random_maps:
        p.extend(distribution_problems(c.map, c.wall_density, c.hazard_density))
        p.extend(settings_problems(c.max_steps, c.obs_mode))
    else:
        p.extend(density_problems(c.wall_density, c.hazard_density))  # unused here, still checked
        _, env_problems = check_settings(c.map, c.max_steps, c.obs_mode)
        p.extend(env_problems)
    return p


def _head_problems(c: Config) -> list[str]:
    """The C51 head's support against the rewards' discounted range, and the heads' networks."""
    p = []
    for on, name in ((c.distributional, "distributional"), (c.noisy, "noisy"), (c.layer_norm, "layer_norm")):
        if on is True and c.network not in HEAD_NETWORKS:
            p.append(
                f"{name}: true with network {c.network!r}; rule: the C51 head, noisy layers and LayerNorm are for"
                f" network {' or '.join(HEAD_NETWORKS)}; fix: network=mlp (or {name}=false)"
            )
    for name in PLAN_OPTIONS:
        if getattr(c, name) is True and c.network != "mvprop":
            p.append(
                f"{name}: true with network {c.network!r}; rule: an option of the value propagation network;"
                f" fix: {name}=false (or network=mvprop)"
            )
    if c.distributional is not True or not (_real(c.v_min) and _real(c.v_max) and _real(c.discount)):
        return p
    if c.v_min >= c.v_max:
        p.append(f"v_max: {c.v_max!r} <= v_min {c.v_min!r}; rule: v_min < v_max; fix: v_max={max(1.0, c.v_min + 1):g}")
        return p
    lo, hi = value_range(c.discount)  # the paper's rewards, which training uses
    for name, value, bound, short in (("v_min", c.v_min, lo, c.v_min > lo), ("v_max", c.v_max, hi, c.v_max < hi)):
        if short:
            side = "lowest" if name == "v_min" else "highest"
            rule = f"{name} {'<=' if name == 'v_min' else '>='} {bound:g}"
            p.append(
                f"{name}: {value!r} does not reach the {side} discounted return {bound:g} (discount"
                f" {c.discount!r}, the paper's rewards); rule: the C51 support covers the returns, {rule};"
                f" fix: {name}={bound:g}"
            )
    return p


def __getattr__(name):  # names that moved out of this module since 0.1.0 (jaxplan.moved)
    from jaxplan import moved

    return moved.moved_name(__name__, name)
