"""The training configuration: one frozen, hashable, self-validating dataclass, and presets.

Fields fall in two groups:

- static (fix shapes or the program): ``algorithm``'s dueling part, ``network``, ``hidden``,
  ``init``, ``loss``, ``optimizer``, ``obs_mode``, the map's shape (and the smallest size of
  random maps of mixed sizes), ``buffer_size``, ``batch_size``, ``learning_starts``,
  ``train_freq``, ``total_steps``, ``log_every``, ``max_grad_norm``, ``exploring_starts``,
  ``keep_best``, ``lr_decay_to``;
- traced (``HyperParams``, may vary across a vmap with one compile): ``lr``, ``discount``,
  ``eps_start``, ``eps_end``, ``eps_decay_steps``, ``tau``, ``target_period`` and the
  double-target flag (so ``dqn``/``double`` share one compile, ``dueling``/``double_dueling``
  another).
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import chex
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxplan.budget import fit_total_steps as fit_total_steps  # re-exported: the config API
from jaxplan.budget import map_budget
from jaxplan.env import check_settings
from jaxplan.env.gridworld import settings_problems
from jaxplan.env.maps import format_problems, read_map_spec
from jaxplan.env.random_maps import density_problems, distribution_problems, random_map_min_shape, random_map_shape

__all__ = [
    "ALGORITHMS",
    "ALIASES",
    "DQN_ALGORITHMS",
    "INITS",
    "LOSSES",
    "MAX_COUNT",
    "NETWORKS",
    "OPTIMIZERS",
    "PLANNING_NETWORKS",
    "PRESETS",
    "Config",
    "HyperParams",
    "build",
    "check_field",
    "coerce",
    "field_names",
    "fit_total_steps",
    "parse_sets",
    "preset",
    "read_table",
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


# The largest count a run may have (env steps, buffer slots, widths, ...): the compiled program
# counts in int32.
MAX_COUNT = 2**31 - 1


@struct.dataclass
class HyperParams:
    """Traced hyperparameters (each a scalar array; batch them to vmap over settings)."""

    lr: chex.Array  # () float32, learning rate
    discount: chex.Array  # () float32, gamma in [0, 1]
    eps_start: chex.Array  # () float32, epsilon at env step 0
    eps_end: chex.Array  # () float32, epsilon after ``eps_decay_steps`` env steps
    eps_decay_steps: chex.Array  # () float32, env steps of the linear decay
    tau: chex.Array  # () float32, target update fraction (1 = hard copy)
    target_period: chex.Array  # () int32, learn steps between target updates
    double: chex.Array  # () bool, Double DQN target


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
        p: list[str] = []

        def choice(field, options):
            value = getattr(self, field)
            if value not in options:
                p.append(f"{field}: {value!r} is unknown; rule: one of {', '.join(options)}")

        choice("algorithm", ALGORITHMS + tuple(ALIASES))
        choice("network", NETWORKS)
        choice("loss", LOSSES)
        choice("optimizer", OPTIMIZERS)
        choice("init", INITS)

        def positive_int(field):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_COUNT:
                fix = f"{field}={_DEFAULTS[field]}"
                p.append(f"{field}: {value!r}; rule: a positive integer up to {MAX_COUNT} (int32); fix: e.g. {fix}")
                return False
            return True

        ints_ok = all(
            [
                positive_int(f)
                for f in (
                    "buffer_size",
                    "batch_size",
                    "learning_starts",
                    "train_freq",
                    "target_period",
                    "total_steps",
                    "log_every",
                    "eps_decay_steps",
                )
            ]
        )

        def real(field):
            value = getattr(self, field)
            return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)

        if not real("lr") or self.lr <= 0:
            p.append(f"lr: {self.lr!r}; rule: a finite learning rate > 0; fix: e.g. lr=1e-3")
        if not real("lr_decay_to") or not 0.0 <= self.lr_decay_to <= 1.0:
            p.append(
                f"lr_decay_to: {self.lr_decay_to!r}; rule: the final fraction of lr, in [0, 1] (1 keeps it"
                " constant); fix: e.g. lr_decay_to=0.1"
            )
        if not real("discount") or not 0.0 <= self.discount <= 1.0:
            p.append(f"discount: {self.discount!r}; rule: 0 <= discount <= 1; fix: e.g. discount=0.9")
        for field in ("eps_start", "eps_end"):
            if not real(field) or not 0.0 <= getattr(self, field) <= 1.0:
                p.append(f"{field}: {getattr(self, field)!r}; rule: an epsilon in [0, 1]; fix: e.g. {field}=0.1")
        if real("eps_start") and real("eps_end") and self.eps_end > self.eps_start:
            p.append(
                f"eps_end: {self.eps_end!r} > eps_start {self.eps_start!r}; rule: the epsilon schedule"
                f" must not rise; fix: eps_end={self.eps_start}"
            )
        if not real("tau") or not 0.0 < self.tau <= 1.0:
            p.append(f"tau: {self.tau!r}; rule: 0 < tau <= 1 (1 is a hard copy); fix: e.g. tau=1.0")
        if not real("max_grad_norm") or self.max_grad_norm < 0:
            p.append(
                f"max_grad_norm: {self.max_grad_norm!r}; rule: a finite norm >= 0 (0 disables clipping);"
                " fix: e.g. max_grad_norm=10"
            )
        if not isinstance(self.hidden, tuple) or not all(
            isinstance(h, int) and not isinstance(h, bool) and 0 < h <= MAX_COUNT for h in self.hidden
        ):
            p.append(
                f"hidden: {self.hidden!r}; rule: a tuple of positive integer widths up to {MAX_COUNT};"
                " fix: e.g. hidden=64,64"
            )
        if ints_ok:
            if self.batch_size > self.buffer_size:
                p.append(
                    f"batch_size: {self.batch_size} > buffer_size {self.buffer_size}; rule: a batch fits in"
                    f" the buffer; fix: batch_size={self.buffer_size} (or a larger buffer_size)"
                )
            if self.learning_starts < self.batch_size:
                p.append(
                    f"learning_starts: {self.learning_starts} < batch_size {self.batch_size}; rule: the buffer"
                    " holds a batch before the first update; fix: "
                    + (  # a prefill of one batch must leave room for a metrics row in int32
                        f"learning_starts={self.batch_size}"
                        if self.batch_size + self.log_every <= MAX_COUNT
                        else f"batch_size={_DEFAULTS['batch_size']}"
                    )
                )
            if self.log_every % self.train_freq:
                whole = -(-self.log_every // self.train_freq) * self.train_freq
                divisor = math.gcd(self.log_every, self.train_freq)
                fix = f"log_every={whole}" if whole <= MAX_COUNT // 2 else f"train_freq={divisor}"
                p.append(
                    f"log_every: {self.log_every} is not a multiple of train_freq {self.train_freq};"
                    f" rule: a metrics row covers whole update cycles; fix: {fix}"
                )
            learn = self.total_steps - self.learning_starts
            if self.learning_starts + self.log_every > MAX_COUNT:  # no total_steps can hold both
                over = "log_every" if self.log_every > MAX_COUNT // 2 else "learning_starts"
                p.append(
                    f"{over}: learning_starts {self.learning_starts} + log_every {self.log_every} > {MAX_COUNT};"
                    f" rule: the prefill and one metrics row fit int32; fix: {over}={_DEFAULTS[over]}"
                )
            elif learn < self.log_every or learn % self.log_every:
                rows = max(1, round(learn / self.log_every))
                rows = min(rows, (MAX_COUNT - self.learning_starts) // self.log_every)  # fits int32
                p.append(
                    f"total_steps: {self.total_steps} - learning_starts {self.learning_starts} = {learn};"
                    f" rule: a positive multiple of log_every ({self.log_every});"
                    f" fix: total_steps={self.learning_starts + rows * self.log_every}"
                )
        if self.algorithm == "tabular" and (self.network != "table" or self.obs_mode != "onehot"):
            p.append(
                f"network: tabular Q-learning needs network='table' and obs_mode='onehot' (got {self.network!r},"
                f" {self.obs_mode!r}); fix: use preset('tabular')"
            )
        if self.network == "table" and self.algorithm != "tabular":
            p.append(f"network: 'table' is only for algorithm='tabular' (got {self.algorithm!r})")
        if self.network in ("cnn", *PLANNING_NETWORKS) and self.obs_mode != "grid":
            p.append(f"network: {self.network!r} needs obs_mode='grid' (got {self.obs_mode!r})")
        if not isinstance(self.exploring_starts, bool):
            p.append(f"exploring_starts: {self.exploring_starts!r}; rule: true or false")
        elif self.exploring_starts and self.random_maps:
            p.append("exploring_starts: true on random maps; rule: fixed maps only (their starts vary already)")
        if not isinstance(self.keep_best, bool):
            p.append(f"keep_best: {self.keep_best!r}; rule: true or false")
        positive_int("num_eval_maps")  # used on random maps only; a value no run could use is refused anywhere
        if self.random_maps:
            p.extend(distribution_problems(self.map, self.wall_density, self.hazard_density))
            p.extend(settings_problems(self.max_steps, self.obs_mode))
        else:
            p.extend(density_problems(self.wall_density, self.hazard_density))  # unused here, still checked
            _, env_problems = check_settings(self.map, self.max_steps, self.obs_mode)
            p.extend(env_problems)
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
    def num_rows(self) -> int:
        """Metrics rows of a full run."""
        return (self.total_steps - self.learning_starts) // self.log_every

    @property
    def updates_per_row(self) -> int:
        """Gradient updates per metrics row."""
        return self.log_every // self.train_freq

    def hyperparams(self) -> HyperParams:
        """The traced hyperparameters of this config."""
        f32 = jnp.float32
        return HyperParams(
            lr=jnp.asarray(self.lr, f32),
            discount=jnp.asarray(self.discount, f32),
            eps_start=jnp.asarray(self.eps_start, f32),
            eps_end=jnp.asarray(self.eps_end, f32),
            eps_decay_steps=jnp.asarray(self.eps_decay_steps, f32),
            tau=jnp.asarray(self.tau, f32),
            target_period=jnp.asarray(self.target_period, jnp.int32),
            double=jnp.asarray(self.double),
        )

    TRACED = ("lr", "discount", "eps_start", "eps_end", "eps_decay_steps", "tau", "target_period")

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


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Config)}  # the suggested fixes' values


def field_names() -> tuple[str, ...]:
    """Names of the config's fields."""
    return tuple(f.name for f in dataclasses.fields(Config))


# --------------------------------------------------------------------------- presets

# Table I of the paper with the tutorial's run loop (see REFERENCE.md): gamma 0.9, greedy
# probability 0.9 (epsilon 0.1, fixed), memory 500, hard target copy every 200 learn steps,
# batch 32, learn after 200 env steps then every 5, RMSProp lr 0.001, one 10-unit hidden
# layer with the tutorial's N(0, 0.3) init, mean squared TD error, the 2 offset features.
_PAPER = dict(
    obs_mode="offset",
    network="mlp",
    hidden=(10,),
    init="tutorial",
    loss="mse",
    optimizer="rmsprop",
    lr=1e-3,
    discount=0.9,
    eps_start=0.1,
    eps_end=0.1,
    eps_decay_steps=1,
    buffer_size=500,
    batch_size=32,
    learning_starts=200,
    train_freq=5,
    target_period=200,
    tau=1.0,
    max_grad_norm=0.0,
    total_steps=20_200,
    log_every=200,
)

# What learns reliably here: Adam at 3e-4, Huber, 64x64, epsilon annealed from 1.0, one-hot cells,
# exploring starts and keep_best on fixed maps. The measurements behind each: docs/decisions.md,
# "The default preset's learning settings".
_DEFAULT = dict(
    obs_mode="onehot",
    network="mlp",
    hidden=(64, 64),
    init="default",
    loss="huber",
    optimizer="adam",
    lr=3e-4,
    discount=0.9,
    eps_start=1.0,
    eps_end=0.05,
    eps_decay_steps=10_000,
    buffer_size=10_000,
    batch_size=64,
    learning_starts=1_000,
    train_freq=4,
    target_period=100,
    tau=1.0,
    max_grad_norm=10.0,
    total_steps=25_000,
    log_every=1_000,
    exploring_starts=True,
    keep_best=True,
)

# Classic tabular Q-learning on one-hot cells, in the same loop: a one-slot buffer holding the
# latest transition, one update per env step, SGD on 0.5 * td**2 (Q[s, a] += lr * td), target
# refreshed every update. The tutorial's Q table: lr 0.01, gamma 0.9, greedy 0.9.
_TABULAR = dict(
    obs_mode="onehot",
    network="table",
    hidden=(),
    loss="huber",
    optimizer="sgd",
    lr=0.1,
    discount=0.9,
    eps_start=1.0,
    eps_end=0.05,
    eps_decay_steps=10_000,
    buffer_size=1,
    batch_size=1,
    learning_starts=1,
    train_freq=1,
    target_period=1,
    tau=1.0,
    max_grad_norm=0.0,
    total_steps=25_001,
    log_every=1_000,
)

PRESETS = {"paper": _PAPER, "default": _DEFAULT}


def preset(algorithm: str = "double_dueling", name: str = "default", **overrides: Any) -> Config:
    """The ``name`` preset (``"paper"`` or ``"default"``) for ``algorithm``, with overrides.

    ``"default"`` takes its budget from the map (``map_budget``: total steps, epsilon schedule,
    discount, time limit, row length); fields given in ``overrides`` still win, and with a
    ``total_steps`` of the user's only the discount and the time limit come from the map.
    ``algorithm="tabular"`` gives the tabular Q-learning baseline (its own settings; under
    ``"paper"`` it uses the paper's discount and epsilon).
    """
    if name not in PRESETS:
        raise ValueError(f"preset: {name!r} is unknown; rule: one of {', '.join(PRESETS)}")
    algorithm = ALIASES.get(algorithm, algorithm)
    base: dict[str, Any]
    if algorithm == "tabular":
        base = dict(_TABULAR)
        if name == "paper":
            base.update(eps_start=0.1, eps_end=0.1, eps_decay_steps=1, total_steps=20_001, log_every=200)
    else:
        base = dict(PRESETS[name])
    if isinstance(overrides.get("map"), str) and random_map_shape(overrides["map"]) is not None:
        base["exploring_starts"] = False  # random maps start anywhere already
        base["keep_best"] = False  # a sample of validation maps ranks rows only roughly (see _DEFAULT)
    if name == "default":
        budget = map_budget(overrides.get("map", Config.map), overrides.get("learning_starts", base["learning_starts"]))
        if "total_steps" in overrides:  # the user's budget: only the map's discount and time limit follow the map
            budget = {k: v for k, v in budget.items() if k in ("discount", "max_steps")}
        base.update(budget)
    unknown = sorted(set(overrides) - set(field_names()))
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown config key; rule: one of {', '.join(field_names())}")
    base.update(overrides)
    return Config(algorithm=algorithm, **base)


# --------------------------------------------------------------------------- fields from text and files


def check_field(name: str) -> None:
    """A ``ValueError`` naming ``name`` (and the closest field) unless it is a config field."""
    names = field_names()
    if name not in names:
        close = difflib.get_close_matches(name, names, n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ValueError(f"{name}: unknown config key{hint} (keys: {', '.join(names)})")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def coerce(name: str, value: Any) -> Any:
    """``value`` as the type of config field ``name``: a string from a command line (``1e4``,
    ``10_000``, ``3e-4``, ``true``, ``64,64``, ``64x64``, ``[64, 64]``, ``none``) or a number, bool,
    list or string from a JSON / TOML file. A ``ValueError`` names the field, the value, the rule
    and an example otherwise (field values are validated later, by ``Config``)."""
    check_field(name)
    default = next(f.default for f in dataclasses.fields(Config) if f.name == name)
    text = value.strip().replace("_", "") if isinstance(value, str) else None  # 10_000 reads as 10000
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if text is not None and text.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return text.lower() in ("1", "true", "yes", "on")
        raise ValueError(f"{name}: {value!r} is not a boolean; rule: true or false")
    if isinstance(default, int):
        number = value
        if text is not None:
            with contextlib.suppress(ValueError):
                number = float(text)
            with contextlib.suppress(ValueError):
                number = int(text)
        if _is_int(number):
            return number
        if isinstance(number, float) and math.isfinite(number) and number.is_integer():
            return int(number)
        example = int(number) if isinstance(number, float) and math.isfinite(number) else 1000
        raise ValueError(f"{name}: {value!r} is not an integer; e.g. {name}={example}")
    if isinstance(default, float):
        if _is_int(value) or isinstance(value, float):
            return float(value)
        if text is not None:
            with contextlib.suppress(ValueError):
                return float(text)
        raise ValueError(f"{name}: {value!r} is not a number; e.g. {name}=3e-4")
    if isinstance(default, tuple):
        if _is_int(value):
            return (value,)
        if isinstance(value, (list, tuple)) and all(_is_int(v) for v in value):
            return tuple(value)
        if text is not None:
            inner = text.strip("()[] ")
            if inner.lower() in ("", "none"):
                return ()
            with contextlib.suppress(ValueError):
                return tuple(int(part) for part in re.split(r"[x,\s]+", inner) if part)
        raise ValueError(f"{name}: {value!r} is not a list of integers; e.g. {name}=64,64")
    if isinstance(value, str):
        return value
    raise ValueError(f"{name}: {value!r} is not a string; e.g. {name}={default}")


def read_table(path: str | os.PathLike, what: str) -> dict:
    """The object in a ``.json`` or ``.toml`` file; a one-line ``ValueError`` starting with
    ``what:`` when it cannot be read, does not parse or is not an object."""
    path = Path(path)
    kind = {".json": "JSON", ".toml": "TOML"}.get(path.suffix.lower())
    if kind is None:
        raise ValueError(f"{what}: {path.name!r}; rule: a .toml or .json file")
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{what}: cannot read {str(path)!r} ({e.strerror or e})") from None
    try:
        if kind == "TOML":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                raise ValueError(f"{what}: TOML needs Python 3.11+ (tomllib); fix: use a JSON file") from None
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except ValueError as e:
        if str(e).startswith(f"{what}:"):
            raise
        raise ValueError(f"{what}: {str(path)!r} is not valid {kind} ({e})".replace("\n", " ")) from None
    if not isinstance(data, dict):
        raise ValueError(f"{what}: {str(path)!r} must hold a table/object at the top level")
    return data


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``['lr=3e-4', 'hidden=64,64']`` -> typed overrides (``coerce``); a ``ValueError`` otherwise."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise ValueError(f"--set: {item!r} is not key=value; e.g. --set lr=3e-4")
        out[key] = coerce(key, text)
    return out


def build(
    algorithm: str | None = None,
    preset_name: str | None = None,
    map_name: str | None = None,
    config_file: str | os.PathLike | None = None,
    sets: list[str] | None = None,
) -> Config:
    """A ``Config`` from what a user gives: the preset (default ``default``) for the algorithm
    (default the file's, else ``double_dueling``), then the fields of ``config_file`` (JSON or
    TOML, or a run's ``config.json``), then ``map_name``, then the ``KEY=VALUE`` items of ``sets``.
    A map that names a file (``env.maps.read_map_spec``) is that file's ASCII text; in a config
    file, relative to the file's folder."""
    data = read_table(config_file, "config") if config_file else {}
    if isinstance(data.get("config"), dict):  # a run's config.json
        data = data["config"]
    fields = {key: coerce(key, value) for key, value in data.items()}
    if "map" in fields:  # a map file named in a config file: relative to that file's folder
        fields["map"] = read_map_spec(fields["map"], base=Path(config_file).parent)  # type: ignore[arg-type]
    file_algorithm = fields.pop("algorithm", None)
    if map_name is not None:
        fields["map"] = read_map_spec(map_name)
    sets_fields = parse_sets(sets or [])
    if "map" in sets_fields:
        sets_fields["map"] = read_map_spec(sets_fields["map"])
    fields.update(sets_fields)
    algorithm = fields.pop("algorithm", None) or algorithm or file_algorithm or "double_dueling"
    return preset(algorithm, preset_name or "default", **fields)
