"""``make sweep``: multi-seed grids of algorithms x maps x config presets x hyperparameters.

Usage::

    python experiments/sweep.py [--spec FILE] [--algorithms A,B] [--maps M,N] [--presets P,Q]
        [--seeds 64] [--seed 0] [--grid KEY=V1,V2 ...] [--set KEY=V ...] [--steps N]
        [--out results/sweep] [--dry-run] [--report-only] [--max-cells N] ...
    make sweep ARGS="--algorithms dqn,double --maps paper-5x5,random-8x8 --seeds 32"

A *cell* is one (algorithm, map, preset, hyperparameter combination); every cell is trained
for ``--seeds`` seeds. The axes:

- ``--algorithms`` (default ``dqn,double,dueling,double_dueling,tabular``);
- ``--maps`` (default ``paper-5x5,tutorial-4x4,maze-10x10,rooms-16x16,random-8x8``): preset
  names, a path to an ASCII map file, or ``random-HxW`` (optionally
  ``random-HxW:walls=0.2:hazards=0.1``, the defaults of ``random_params``): one *different*
  random reachable map per seed, made with ``jax.vmap(random_params)`` from keys split off
  ``--map-seed`` (default ``--seed``) and passed as batched ``env_params``; a seed keeps its
  map for the whole run (unlike ``Config(map="random-HxW")``, which draws a fresh map every
  episode). Seed ``i`` of every cell on a random map gets the same map, so algorithms are
  compared on the same maps. The config's ``map`` field (used only for shapes and validation)
  is an open ``H x W`` grid built here by ``open_grid``: ``S`` top-left, ``G`` bottom-right,
  every other cell empty;
- ``--presets`` (default ``paper,default``): ``jaxplan.agents.config.preset`` names;
- ``--grid KEY=V1,V2 ...``: extra axes over any ``Config`` field; every combination is a cell.
  Traced fields (``Config.TRACED`` and ``max_steps``) share one compiled program; other fields
  make one program per value;
- ``--set KEY=V ...``: overrides applied to every cell; ``--steps N`` sets ``total_steps`` per
  cell to about ``N`` env steps, rounded so that ``total_steps - learning_starts`` is a positive
  multiple of ``log_every`` (presets differ in ``learning_starts``, so one ``--set
  total_steps=`` rarely suits them all).

Compiles and batching: cells whose configs share ``Config.static_key`` (for example ``dqn`` and
``double``, every ``--grid`` value of a traced field, and maps of the same shape) run in the
same compiled program, ``jax.jit(jax.vmap(make_train(config)))``, with seeds, hyperparameters
and maps stacked on one leading axis: up to ``--cells-per-call`` cells per call (default: as many
as fit ``--max-lanes`` seeds and the ``--memory-mb`` replay-buffer budget). The last call of a
group is padded with copies of its first cell (results dropped), so every group compiles once.
Seed ``i`` of every cell uses key ``jaxplan.trainer.seed_keys(seed, seeds)[i]``, whatever the
batching, so a cell's results do not depend on which cells it shared a call with (this is why
the sweep builds its own programs from ``make_train`` rather than calling the
``jaxplan.trainer.train`` driver, which derives keys for the whole batch). ``--chunks C`` runs
each call as ``init``, ``C`` pieces of the rows scan and ``evaluate`` (three programs), so the
progress bar moves within long calls.

Output in ``--out`` (default ``results/sweep``):

- ``cells/<hash>.json``: one file per cell, written atomically (temporary file, fsync,
  ``os.replace``) as soon as the cell is trained. The hash covers the cell's full config, its
  map (the preset's layout, or the random-map shape, densities and map seed), the seed count,
  the base seed and the file schema, so changing any setting makes new cells instead of mixing
  old results in. A rerun skips cells whose file is complete and trains only the missing
  ones; files of other settings are left alone and reported as stale, never aggregated.
- ``runs.csv`` (and ``runs.parquet`` when ``pyarrow`` happens to be installed): one row per
  (cell, seed): the cell's axes, ``seed``, the final greedy evaluation (``success``,
  ``optimal``, ``length``, ``length_ratio``, ``success_all``, ``optimal_all``,
  ``hazard_all``), the last metrics row's ``bias_mean``, ``bias_start`` and ``loss``,
  ``steps_to_optimal`` (env steps at the first metrics row whose greedy path was optimal;
  empty if never), ``wall_s`` (the cell's share of its call's run time) and ``compile_s``
  (the compile time charged to that call, 0 when the program was reused).
- ``aggregate.csv`` and ``aggregate.md``: per cell, the mean and a 95% percentile-bootstrap
  interval over seeds of each metric (``length_ratio`` and ``steps_to_optimal`` over the seeds
  where they are defined: successful ones, and ones that reached an optimal path).
- ``final_rates.png`` (success and optimal-path rates per algorithm per map, with the
  intervals as error bars) and ``curves.png`` (the greedy optimal-path rate over training).
- ``sweep.json``: the resolved spec, every cell's hash and status, versions, device, commit.

A spec file (``--spec sweep.toml`` or ``.json``) takes the same settings; flags given on the
command line override it. Example ``sweep.toml``::

    algorithms = ["dqn", "double_dueling"]
    maps = ["paper-5x5", "random-8x8:walls=0.25:hazards=0.05"]
    presets = ["paper"]
    seeds = 32
    seed = 0
    steps = 10_200              # env steps per run, prefill included (rounded per preset)
    out = "results/my-sweep"

    [grid]                      # hyperparameter axes: every combination is a cell
    lr = [1e-3, 3e-4]
    discount = [0.9, 0.99]

    [set]                       # overrides applied to every cell
    max_steps = 50

The JSON form is the same object: ``{"algorithms": ["dqn"], "grid": {"lr": [1e-3, 3e-4]}}``.

Bad input (an unknown algorithm, map, preset or key, bad ``--grid`` syntax, a value a cell's
config rejects) is one line on stderr and exit status 2, before anything is compiled.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

try:  # Python 3.11+; on 3.10 TOML spec files are refused with a clear message
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - depends on the interpreter
    tomllib = None

from jaxplan.files import write_text_atomic

SCHEMA = 1  # version of the cell-file format (part of every cell hash)
DEFAULT_ALGORITHMS = ("dqn", "double", "dueling", "double_dueling", "tabular")
DEFAULT_MAPS = ("paper-5x5", "tutorial-4x4", "maze-10x10", "rooms-16x16", "random-8x8")
DEFAULT_PRESETS = ("paper", "default")
DEFAULT_SEEDS = 64
DEFAULT_OUT = "results/sweep"
DEFAULT_MAX_LANES = 1024
DEFAULT_MEMORY_MB = 2048
BOOTSTRAP_SAMPLES = 2000

# Per-seed columns of runs.csv after the axes and ``seed``, and the aggregated ones.
EVAL_FIELDS = ("success", "optimal", "length", "length_ratio", "success_all", "optimal_all", "hazard_all")
FINAL_FIELDS = ("bias_mean", "bias_start", "loss")
RUN_FIELDS = (*EVAL_FIELDS, *FINAL_FIELDS, "steps_to_optimal", "wall_s", "compile_s")
AGG_FIELDS = (
    "success",
    "optimal",
    "length_ratio",
    "success_all",
    "optimal_all",
    "hazard_all",
    "bias_mean",
    "bias_start",
    "loss",
    "steps_to_optimal",
)
MD_FIELDS = ("success", "optimal", "length_ratio", "optimal_all", "bias_start", "bias_mean", "loss", "steps_to_optimal")
CURVE_FIELDS = ("greedy_success", "greedy_optimal", "loss", "bias_mean", "bias_start")

SPEC_KEYS = (
    "algorithms",
    "maps",
    "presets",
    "seeds",
    "seed",
    "map_seed",
    "grid",
    "set",
    "steps",
    "out",
    "cells_per_call",
    "max_lanes",
    "memory_mb",
    "chunks",
    "max_cells",
    "plots",
)
_AXIS_KEYS = {"algorithm": "--algorithms", "map": "--maps"}
_RANDOM_RE = re.compile(r"^random-(\d+)x(\d+)((?::[a-z_]+=[^:]*)*)$")


class SweepError(ValueError):
    """Bad sweep input: reported as one line and exit status 2."""


# =========================================================================== spec


@dataclasses.dataclass
class SweepSpec:
    """A resolved sweep: the axes, the shared settings and how to run them."""

    algorithms: tuple[str, ...] = DEFAULT_ALGORITHMS
    maps: tuple[str, ...] = DEFAULT_MAPS
    presets: tuple[str, ...] = DEFAULT_PRESETS
    seeds: int = DEFAULT_SEEDS
    seed: int = 0
    map_seed: int | None = None  # None: the same as ``seed``
    grid: dict[str, list] = dataclasses.field(default_factory=dict)  # field -> values (coerced)
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)  # ``set``: field -> value
    steps: int | None = None
    out: str = DEFAULT_OUT
    cells_per_call: int = 0  # 0: automatic
    max_lanes: int = DEFAULT_MAX_LANES
    memory_mb: float = DEFAULT_MEMORY_MB
    chunks: int = 1
    max_cells: int | None = None
    plots: bool = True
    dry_run: bool = False
    report_only: bool = False
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        """The settings that define the sweep (JSON-friendly)."""
        d = dataclasses.asdict(self)
        d["grid"] = {k: [_jsonable(v) for v in vs] for k, vs in self.grid.items()}
        d["set"] = {k: _jsonable(v) for k, v in d.pop("overrides").items()}
        for k in ("algorithms", "maps", "presets"):
            d[k] = list(d[k])
        for k in ("dry_run", "report_only", "progress"):
            d.pop(k)
        return d


def _jsonable(v):
    return list(v) if isinstance(v, tuple) else v


def _config_fields() -> dict[str, Any]:
    from jaxplan.agents.config import Config

    return {f.name: f.default for f in dataclasses.fields(Config)}


def _split_top(text: str) -> list[str]:
    """Split on commas that are not inside brackets."""
    parts, depth, cur = [], 0, []
    for ch in text:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _parse_scalar(text: str):
    """A flag value as a Python value: bool, int, float, a JSON list, or the string."""
    s = text.strip()
    if s.lower() in ("true", "false"):
        return s.lower() == "true"
    for cast in (int, float):
        try:
            return cast(s.replace("_", ""))
        except ValueError:
            pass
    if s.startswith(("[", "(")):
        try:
            return json.loads("[" + s[1:-1] + "]") if s.startswith("(") else json.loads(s)
        except json.JSONDecodeError:
            pass
    return s


def _coerce(key: str, value, fields: dict[str, Any]):
    """``value`` as the type of Config field ``key``, or a one-line ``SweepError``."""
    if key in _AXIS_KEYS:
        raise SweepError(f"{key}: is a sweep axis, not a setting; fix: use {_AXIS_KEYS[key]}")
    if key == "preset":
        raise SweepError("preset: is a sweep axis, not a setting; fix: use --presets")
    if key not in fields:
        raise SweepError(f"{key}: unknown config key; rule: one of {', '.join(fields)}")
    default = fields[key]
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            return int(value)
        raise SweepError(f"{key}: {value!r}; rule: an integer")
    elif isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise SweepError(f"{key}: {value!r}; rule: a number")
    elif isinstance(default, tuple):
        if isinstance(value, int) and not isinstance(value, bool):
            return (value,)
        if isinstance(value, str):
            s = value.strip().strip("()[]")
            if not s or s.lower() == "none":
                return ()
            try:
                return tuple(int(x) for x in re.split(r"[x,\-\s]+", s) if x)
            except ValueError:
                raise SweepError(f"{key}: {value!r}; rule: integer widths, e.g. 64x64 or [64,64]") from None
        if isinstance(value, (list, tuple)) and all(isinstance(x, int) and not isinstance(x, bool) for x in value):
            return tuple(value)
        raise SweepError(f"{key}: {value!r}; rule: integer widths, e.g. 64x64 or [64,64]")
    elif isinstance(default, str):
        if isinstance(value, str):
            return value
        raise SweepError(f"{key}: {value!r}; rule: a string")
    raise SweepError(f"{key}: {value!r}; rule: a value of type {type(default).__name__}")


def _parse_assignments(items: list[str], flag: str, many: bool) -> dict[str, list]:
    """``KEY=V`` (``--set``) or ``KEY=V1,V2`` (``--grid``) items as {key: [raw values]}."""
    out: dict[str, list] = {}
    for item in items:
        key, sep, rest = item.partition("=")
        key = key.strip()
        if not sep or not key or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key) or not rest.strip():
            example = "lr=1e-3,3e-4" if many else "total_steps=10200"
            raise SweepError(f"{flag}: {item!r} is not KEY=VALUE{'[,VALUE...]' if many else ''}; fix: e.g. {example}")
        if key in out:
            raise SweepError(f"{flag}: {key} is given twice; fix: list its values once")
        values = _split_top(rest)
        if any(not v for v in values):
            raise SweepError(f"{flag}: {item!r} has an empty value; fix: remove the stray comma")
        if many:
            out[key] = [_parse_scalar(v) for v in values]
        else:
            out[key] = [_parse_scalar(rest)] if len(values) == 1 else [[_parse_scalar(v) for v in values]]
    return out


def _names(values, flag: str) -> tuple[str, ...]:
    """A list axis from flags (``a,b`` or ``a b``) or a spec file (a list or a string)."""
    if isinstance(values, str):
        values = [values]
    if not isinstance(values, (list, tuple)):
        raise SweepError(f"{flag}: {values!r}; rule: a list of names")
    names: list[str] = []
    for v in values:
        if not isinstance(v, str):
            raise SweepError(f"{flag}: {v!r}; rule: names are strings")
        names.extend(p.strip() for p in v.split(",") if p.strip())
    if not names:
        raise SweepError(f"{flag}: empty; rule: at least one name")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise SweepError(f"{flag}: {dupes[0]!r} is listed twice")
    return tuple(names)


def load_spec_file(path: str | os.PathLike) -> dict[str, Any]:
    """A TOML (``.toml``) or JSON spec file as a dict (keys checked, values not yet)."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"--spec: {str(path)!r} is not a file")
    text = path.read_text()
    if path.suffix.lower() == ".toml":
        if tomllib is None:
            raise SweepError("--spec: TOML needs Python 3.11+ (tomllib); fix: use a JSON spec on this Python")
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise SweepError(f"--spec: {path}: bad TOML: {e}".replace("\n", " ")) from None
    elif path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise SweepError(f"--spec: {path}: bad JSON: {e}") from None
    else:
        raise SweepError(f"--spec: {path.name!r}; rule: a .toml or .json file")
    if not isinstance(data, dict):
        raise SweepError(f"--spec: {path}: the top level must be a table/object of settings")
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"--spec: {path}: unknown key {unknown[0]!r}; rule: one of {', '.join(SPEC_KEYS)}")
    for key in ("grid", "set"):
        if key in data and not isinstance(data[key], dict):
            raise SweepError(f"--spec: {path}: {key} must be a table/object of field = value(s)")
    return data


def _int_setting(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SweepError(f"{name}: {value!r}; rule: an integer >= {minimum}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The sweep's command line (every default is None: unset flags fall back to the spec file)."""
    p = argparse.ArgumentParser(
        prog="jaxplan sweep",
        description="Multi-seed sweep: algorithms x maps x presets x hyperparameters, resumable.",
        epilog="Example: --algorithms dqn,double --maps paper-5x5,random-8x8 --grid lr=1e-3,3e-4 --seeds 32",
    )
    p.add_argument("--spec", help="a TOML or JSON spec file; flags override its settings")
    p.add_argument("--algorithms", nargs="+", help=f"comma/space separated (default {','.join(DEFAULT_ALGORITHMS)})")
    p.add_argument("--maps", nargs="+", help=f"presets, map files or random-HxW (default {','.join(DEFAULT_MAPS)})")
    p.add_argument("--presets", nargs="+", help="config presets (default paper,default)")
    p.add_argument("--seeds", type=int, help=f"seeds per cell (default {DEFAULT_SEEDS})")
    p.add_argument("--seed", type=int, help="base seed of the training keys (default 0)")
    p.add_argument("--map-seed", type=int, dest="map_seed", help="base seed of random maps (default: --seed)")
    p.add_argument("--grid", nargs="+", action="append", metavar="KEY=V1,V2", help="hyperparameter axes")
    p.add_argument("--set", nargs="+", action="append", metavar="KEY=V", dest="set", help="overrides for every cell")
    p.add_argument("--steps", type=int, help="about this many env steps per run (rounded per preset)")
    p.add_argument("--out", help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--cells-per-call", type=int, dest="cells_per_call", help="cells batched per call (0: auto)")
    p.add_argument("--max-lanes", type=int, dest="max_lanes", help=f"max seeds per call (default {DEFAULT_MAX_LANES})")
    p.add_argument("--memory-mb", type=float, dest="memory_mb", help="replay-buffer budget per call, MiB")
    p.add_argument("--chunks", type=int, help="pieces per call, for progress within long calls (default 1)")
    p.add_argument("--max-cells", type=int, dest="max_cells", help="train at most this many cells, then stop")
    p.add_argument("--no-plots", action="store_false", dest="plots", default=None, help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_false", dest="progress", default=True, help="no progress output")
    p.add_argument("--dry-run", action="store_true", dest="dry_run", help="print the plan and exit")
    p.add_argument("--report-only", action="store_true", dest="report_only", help="rebuild outputs, train nothing")
    return p


def parse_args(argv: list[str] | None = None) -> SweepSpec:
    """Flags (plus an optional spec file) as a validated ``SweepSpec`` (``SweepError`` if bad)."""
    args = build_parser().parse_args(argv)
    data = load_spec_file(args.spec) if args.spec else {}
    fields = _config_fields()
    spec = SweepSpec()

    def pick(name):
        flag = getattr(args, name, None)
        return flag if flag is not None else data.get(name)

    for name, flag in (("algorithms", "--algorithms"), ("maps", "--maps"), ("presets", "--presets")):
        value = pick(name)
        if value is not None:
            setattr(spec, name, _names(value, flag))
    for name, minimum in (("seeds", 1), ("seed", 0), ("map_seed", 0), ("steps", 1), ("cells_per_call", 0)):
        value = pick(name)
        if value is not None:
            setattr(spec, name, _int_setting("--" + name.replace("_", "-"), value, minimum))
    for name, minimum in (("max_lanes", 1), ("chunks", 1), ("max_cells", 0)):
        value = pick(name)
        if value is not None:
            setattr(spec, name, _int_setting("--" + name.replace("_", "-"), value, minimum))
    memory = pick("memory_mb")
    if memory is not None:
        if isinstance(memory, bool) or not isinstance(memory, (int, float)) or not memory > 0:
            raise SweepError(f"--memory-mb: {memory!r}; rule: a positive number of MiB")
        spec.memory_mb = float(memory)
    out = pick("out")
    if out is not None:
        if not isinstance(out, str) or not out:
            raise SweepError(f"--out: {out!r}; rule: a folder path")
        spec.out = out
    plots = pick("plots")
    if plots is not None:
        if not isinstance(plots, bool):
            raise SweepError(f"plots: {plots!r}; rule: true or false")
        spec.plots = plots
    spec.progress, spec.dry_run, spec.report_only = args.progress, args.dry_run, args.report_only

    # grid: spec-file values first, flags replace keys they name
    raw_grid: dict[str, list] = {}
    for key, values in data.get("grid", {}).items():
        raw_grid[key] = list(values) if isinstance(values, (list, tuple)) else [values]
        if key == "hidden" and raw_grid[key] and all(isinstance(v, int) for v in raw_grid[key]):
            raw_grid[key] = [raw_grid[key]]  # hidden = [64, 64] means one value, not two
    for group in args.grid or []:
        raw_grid.update(_parse_assignments(group, "--grid", many=True))
    raw_set: dict[str, Any] = dict(data.get("set", {}))
    for group in args.set or []:
        raw_set.update({k: v[0] for k, v in _parse_assignments(group, "--set", many=False).items()})
    for key, values in raw_grid.items():
        if not values:
            raise SweepError(f"--grid: {key} has no values")
        coerced = [_coerce(key, v, fields) for v in values]
        if len(set(coerced)) != len(coerced):
            raise SweepError(f"--grid: {key} lists a value twice")
        spec.grid[key] = coerced
    for key, value in raw_set.items():
        if isinstance(value, list) and key in fields and not isinstance(fields[key], tuple):
            raise SweepError(f"--set: {key} has several values; fix: use --grid {key}=... for an axis")
        if key in spec.grid:
            raise SweepError(f"--set: {key} is also a --grid axis; fix: keep one")
        if key == "total_steps" and spec.steps is not None:
            raise SweepError("--set: total_steps and --steps both given; fix: keep one")
        spec.overrides[key] = _coerce(key, value, fields)
    if spec.steps is not None and "total_steps" in spec.grid:
        raise SweepError("--grid: total_steps and --steps both given; fix: keep one")
    return spec


# =========================================================================== maps and cells


@dataclasses.dataclass(frozen=True)
class MapSpec:
    """One entry of the maps axis."""

    label: str  # as given (``paper-5x5``, ``random-8x8``, a file path)
    kind: str  # preset | file | random
    ascii: str  # the layout (preset/file) or the open placeholder grid (random)
    shape: tuple[int, int]
    walls: float = 0.0  # random maps only
    hazards: float = 0.0

    def identity(self, map_seed: int) -> dict[str, Any]:
        """What fixes this map's content (part of the cell hash)."""
        if self.kind == "random":
            shape = list(self.shape)
            return {
                "kind": "random",
                "shape": shape,
                "walls": self.walls,
                "hazards": self.hazards,
                "map_seed": map_seed,
            }
        return {"kind": "layout", "ascii": self.ascii}  # a preset and a file with one layout are one map


def open_grid(h: int, w: int) -> str:
    """An ``h x w`` ASCII map with ``S`` top-left, ``G`` bottom-right, every other cell empty."""
    rows = [["."] * w for _ in range(h)]
    rows[0][0] = "S"
    rows[h - 1][w - 1] = "G"
    return "\n".join("".join(r) for r in rows)


def parse_map(name: str) -> MapSpec:
    """A maps-axis entry as a ``MapSpec`` (``SweepError`` if unknown or invalid)."""
    from jaxplan.env import constants as C
    from jaxplan.env.maps import PRESETS, check_map

    m = _RANDOM_RE.match(name)
    if m:
        h, w = int(m.group(1)), int(m.group(2))
        if not (C.MIN_SIZE <= h <= C.MAX_SIZE and C.MIN_SIZE <= w <= C.MAX_SIZE) or h * w < 2:
            raise SweepError(f"map: {name!r}; rule: {C.MIN_SIZE} <= H, W <= {C.MAX_SIZE} with at least 2 cells")
        opts = {"walls": 0.2, "hazards": 0.1}
        for part in filter(None, m.group(3).split(":")):
            key, _, value = part.partition("=")
            if key not in opts:
                raise SweepError(f"map: {name!r}: unknown option {key!r}; rule: walls=P and/or hazards=P")
            try:
                opts[key] = float(value)
            except ValueError:
                raise SweepError(f"map: {name!r}: {key}={value!r} is not a number") from None
        walls, hazards = opts["walls"], opts["hazards"]
        if not (walls >= 0.0 and hazards >= 0.0 and walls + hazards < 1.0):
            raise SweepError(f"map: {name!r}; rule: walls >= 0, hazards >= 0, walls + hazards < 1")
        return MapSpec(name, "random", open_grid(h, w), (h, w), walls, hazards)
    if name.startswith("random"):
        raise SweepError(f"map: {name!r}; rule: random-HxW[:walls=P][:hazards=P], e.g. random-8x8")
    if name in PRESETS:
        grid_map, _ = check_map(name)
        return MapSpec(name, "preset", grid_map.to_ascii(), grid_map.shape)
    if os.path.isfile(name):
        grid_map, problems = check_map(Path(name).read_text())
        if problems:
            raise SweepError(f"map: {name}: " + "; ".join(problems))
        return MapSpec(name, "file", grid_map.to_ascii(), grid_map.shape)
    raise SweepError(
        f"map: {name!r} is unknown; rule: one of {', '.join(PRESETS)}, random-HxW or a map file; fix: e.g. random-8x8"
    )


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple):
        return "x".join(str(x) for x in v) or "()"
    return str(v)


@dataclasses.dataclass
class Cell:
    """One (algorithm, map, preset, grid combination), trained for ``seeds`` seeds."""

    index: int
    algorithm: str
    map: MapSpec
    preset: str
    combo: tuple[tuple[str, Any], ...]
    config: Any  # jaxplan Config
    seeds: int
    seed: int
    map_seed: int
    hash: str = ""

    @property
    def label(self) -> str:
        return " ".join([self.algorithm, self.map.label, self.preset, *(f"{k}={_fmt(v)}" for k, v in self.combo)])

    def axes(self) -> dict[str, Any]:
        """The cell's coordinates (CSV columns)."""
        return {
            "algorithm": self.algorithm,
            "map": self.map.label,
            "preset": self.preset,
            **{k: _fmt(v) for k, v in self.combo},
        }

    def identity(self) -> dict[str, Any]:
        """Everything that determines the cell's results (hashed into its file name)."""
        import jaxplan

        return {
            "schema": SCHEMA,
            "jaxplan": jaxplan.__version__,
            "config": self.config.to_dict(),
            "map": self.map.identity(self.map_seed),
            "seeds": self.seeds,
            "seed": self.seed,
        }

    def static_key(self) -> tuple:
        return self.config.static_key(self.map.shape)


def _one_line(message: str) -> str:
    return re.sub(r"\s*\n\s*(- )?", "; ", str(message)).strip("; ")


def _cell_config(algorithm: str, map_spec: MapSpec, preset_name: str, combo: dict, spec: SweepSpec):
    from jaxplan.agents.config import ALGORITHMS, ALIASES, PRESETS, Config, preset

    if algorithm not in ALGORITHMS and algorithm not in ALIASES:
        raise SweepError(f"algorithm: {algorithm!r} is unknown; rule: one of {', '.join(ALGORITHMS)}")
    if preset_name not in PRESETS:
        raise SweepError(f"preset: {preset_name!r} is unknown; rule: one of {', '.join(PRESETS)}")
    map_field = map_spec.label if map_spec.kind == "preset" else map_spec.ascii
    base = preset(algorithm, preset_name, map=map_field).to_dict()
    base.update(spec.overrides)
    base.update(combo)
    if spec.steps is not None:
        start, every = base["learning_starts"], base["log_every"]
        base["total_steps"] = start + max(1, round((spec.steps - start) / every)) * every
    return Config(**base)


def plan(spec: SweepSpec) -> list[Cell]:
    """Every cell of the sweep, validated (``SweepError`` on the first bad one); nothing compiled."""
    from jaxplan.agents.config import ALIASES

    maps = [parse_map(m) for m in spec.maps]
    algorithms = [ALIASES.get(a, a) for a in spec.algorithms]
    if len(set(algorithms)) != len(algorithms):
        raise SweepError("--algorithms: an algorithm is listed twice (under an alias)")
    keys = list(spec.grid)
    combos = [dict(zip(keys, values, strict=True)) for values in itertools.product(*(spec.grid[k] for k in keys))]
    map_seed = spec.seed if spec.map_seed is None else spec.map_seed
    cells = []
    for algorithm, map_spec, preset_name, combo in itertools.product(algorithms, maps, spec.presets, combos):
        label = " ".join([algorithm, map_spec.label, preset_name, *(f"{k}={_fmt(v)}" for k, v in combo.items())])
        try:
            config = _cell_config(algorithm, map_spec, preset_name, combo, spec)
        except SweepError:
            raise
        except (ValueError, TypeError) as e:
            raise SweepError(f"cell {label}: {_one_line(e)}") from None
        axes = (algorithm, map_spec, preset_name, tuple(combo.items()))
        cell = Cell(len(cells), *axes, config, spec.seeds, spec.seed, map_seed)
        blob = json.dumps(cell.identity(), sort_keys=True, default=_jsonable).encode()
        cell.hash = hashlib.sha256(blob).hexdigest()[:20]
        twin = next((c for c in cells if c.hash == cell.hash), None)
        if twin is not None:
            raise SweepError(f"cells {twin.label!r} and {cell.label!r} are the same run; fix: list it once")
        cells.append(cell)
    return cells


# =========================================================================== cell files


def cell_path(out: Path, cell: Cell) -> Path:
    return out / "cells" / f"{cell.hash}.json"


def load_cell(out: Path, cell: Cell) -> dict | None:
    """The cell's result file if it is complete and belongs to this cell, else None."""
    path = cell_path(out, cell)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = (
        isinstance(data, dict)
        and data.get("complete") is True
        and data.get("schema") == SCHEMA
        and data.get("hash") == cell.hash
        and isinstance(data.get("rows"), list)
        and len(data["rows"]) == cell.seeds
    )
    return data if ok else None


def _write_cell(out: Path, cell: Cell, data: dict) -> None:
    write_text_atomic(cell_path(out, cell), json.dumps(data, indent=1, default=_jsonable))


def _cell_written(cell: Cell) -> None:
    """Called after each cell file is written (a hook for tests of interruption)."""


# =========================================================================== running


_PROGRAMS: dict[tuple, Any] = {}  # (static key, lanes, chunk lengths) -> compiled programs
_MAP_GENERATORS: dict[tuple, Any] = {}


def _random_maps(map_spec: MapSpec, max_steps: int, map_seed: int, n: int):
    """``n`` random reachable maps (batched ``EnvParams``), one per seed."""
    import jax

    from jaxplan.env.generator import random_params

    shape = map_spec.shape
    if shape not in _MAP_GENERATORS:

        def generate(keys, walls, hazards, max_steps):
            return jax.vmap(lambda k: random_params(k, shape, walls, hazards, max_steps=max_steps))(keys)

        _MAP_GENERATORS[shape] = jax.jit(generate)
    keys = jax.random.split(jax.random.fold_in(jax.random.key(map_seed), 1), n)
    return _MAP_GENERATORS[shape](keys, map_spec.walls, map_spec.hazards, max_steps)


def _env_params(cell: Cell, cache: dict):
    """The cell's batched ``EnvParams`` (seeds leading)."""
    import jax
    import jax.numpy as jnp

    from jaxplan.env import make_params

    key = (cell.map, cell.config.max_steps, cell.map_seed, cell.seeds)
    if key not in cache:
        if cell.map.kind == "random":
            cache[key] = _random_maps(cell.map, cell.config.max_steps, cell.map_seed, cell.seeds)
        else:
            one = make_params(cell.map.ascii, cell.config.max_steps)
            cache[key] = jax.tree.map(lambda x: jnp.broadcast_to(x, (cell.seeds, *x.shape)), one)
    return cache[key]


def _lane_bytes(config, shape) -> int:
    """A rough per-seed memory estimate: the replay buffer dominates."""
    from jaxplan.env import observation_shape

    obs = math.prod(observation_shape(config.obs_mode, shape))
    return config.buffer_size * (2 * obs * 4 + 9) + config.num_rows * 18 * 4 + 4096


def _cells_per_call(spec: SweepSpec, cell: Cell, missing: int) -> int:
    if spec.cells_per_call > 0:
        k = spec.cells_per_call
    else:
        by_lanes = spec.max_lanes // spec.seeds
        by_memory = int(spec.memory_mb * 2**20 // (spec.seeds * _lane_bytes(cell.config, cell.map.shape)))
        k = max(1, min(by_lanes, by_memory))
    return max(1, min(k, missing))


def _chunk_lengths(num_rows: int, chunks: int) -> tuple[int, ...]:
    chunks = min(chunks, num_rows)
    size = -(-num_rows // chunks)
    lengths = [size] * (num_rows // size)
    if num_rows % size:
        lengths.append(num_rows % size)
    return tuple(lengths)


def _programs(config, shape, args, chunk_lengths: tuple[int, ...]):
    """The compiled programs for a call: (programs, compile seconds, 0 if cached)."""
    import jax

    from jaxplan.trainer import Trainer

    lanes = int(args[1].lr.shape[0])
    key = (config.static_key(shape), lanes, chunk_lengths)
    if key in _PROGRAMS:
        return _PROGRAMS[key], 0.0
    t0 = time.perf_counter()
    trainer = Trainer(config)
    if len(chunk_lengths) == 1:
        progs = {"train": jax.jit(jax.vmap(trainer.train)).lower(*args).compile()}
    else:
        init = jax.jit(jax.vmap(trainer.init)).lower(*args).compile()
        state = jax.eval_shape(jax.vmap(trainer.init), *args)
        progs = {"init": init}
        for length in sorted(set(chunk_lengths)):
            progs[length] = jax.jit(jax.vmap(lambda s, n=length: trainer.run(s, n))).lower(state).compile()
        progs["evaluate"] = jax.jit(jax.vmap(trainer.evaluate)).lower(state).compile()
    _PROGRAMS[key] = progs
    return progs, time.perf_counter() - t0


def _f32(x) -> float:
    """A float32 value as the shortest Python float that round-trips it (tidy CSV/JSON)."""
    import numpy as np

    return float(str(np.float32(x)))


def _run_call(
    cells: list[Cell], lanes_cells: int, spec: SweepSpec, maps_cache: dict, on_chunk, on_note=lambda text: None
) -> list[dict]:
    """Train ``cells`` (padded to ``lanes_cells`` cells) in one compiled call: a result per cell."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxplan.trainer import seed_keys

    n = spec.seeds
    padded = cells + [cells[0]] * (lanes_cells - len(cells))
    keys = jnp.concatenate([seed_keys(spec.seed, n)] * len(padded))

    def stack(trees):
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)

    hparams = stack([jax.tree.map(lambda x: jnp.broadcast_to(x, (n,)), c.config.hyperparams()) for c in padded])
    env_params = stack([_env_params(c, maps_cache) for c in padded])
    args = (keys, hparams, env_params)
    config = cells[0].config
    chunks = _chunk_lengths(config.num_rows, spec.chunks)
    if len(chunks) == 1 and jax.local_device_count() > 1:
        # Several devices: the batch driver shards the lanes across them (same keys, same cells).
        from jaxplan.trainer import train

        on_note("compiling + training (sharded)")
        t0 = time.perf_counter()
        on_chunk(0, 1)
        result = jax.block_until_ready(
            train(config, seeds=int(keys.shape[0]), keys=keys, hparams=hparams, env_params=env_params)
        )
        on_chunk(1, 1)
        on_note("")
        progs, compile_s = {"sharded": None}, 0.0
        evaluation, metrics = result.evaluation, result.metrics
    else:
        on_note("compiling")
        progs, compile_s = _programs(config, cells[0].map.shape, args, chunks)
        on_note("")
        t0 = time.perf_counter()
    if "sharded" in progs:
        pass
    elif "train" in progs:
        on_chunk(0, 1)
        result = jax.block_until_ready(progs["train"](*args))
        evaluation, metrics = result.evaluation, result.metrics
        on_chunk(1, 1)
    else:
        state = progs["init"](*args)
        parts = []
        on_chunk(0, len(chunks))
        for i, length in enumerate(chunks):
            state, m = progs[length](state)
            parts.append(jax.device_get(m))
            on_chunk(i + 1, len(chunks))
        evaluation, _ = progs["evaluate"](state)
        metrics = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)
    evaluation, metrics = jax.device_get((evaluation, metrics))
    wall = time.perf_counter() - t0
    env_cells = jax.device_get(env_params.cells)
    env_start = jax.device_get(env_params.start)
    env_goal = jax.device_get(env_params.goal)
    results = []
    for j, cell in enumerate(cells):
        sl = slice(j * n, (j + 1) * n)
        ev = {f: np.asarray(getattr(evaluation, f))[sl] for f in EVAL_FIELDS}
        met = {f: np.asarray(getattr(metrics, f))[sl] for f in metrics._fields}
        rows = []
        for i in range(n):
            hit = np.flatnonzero(met["greedy_optimal"][i])
            rows.append(
                {
                    "seed": i,
                    "success": bool(ev["success"][i]),
                    "optimal": bool(ev["optimal"][i]),
                    "length": int(ev["length"][i]),
                    **{f: _f32(ev[f][i]) for f in ("length_ratio", "success_all", "optimal_all", "hazard_all")},
                    **{f: _f32(met[f][i, -1]) for f in FINAL_FIELDS},
                    "steps_to_optimal": int(met["env_steps"][i, hit[0]]) if hit.size else None,
                }
            )
        curves = {"env_steps": met["env_steps"][0].tolist()}
        for f in CURVE_FIELDS:
            x = met[f].astype(np.float64)
            curves[f] = {"mean": [_f32(v) for v in x.mean(0)], "std": [_f32(v) for v in x.std(0)]}
        data = {
            "schema": SCHEMA,
            "hash": cell.hash,
            "complete": True,
            "label": cell.label,
            "axes": cell.axes(),
            "identity": cell.identity(),
            "rows": rows,
            "curves": curves,
            "timing": {
                "wall_s": wall / len(cells),
                "compile_s": compile_s,
                "call_wall_s": wall,
                "cells_in_call": len(cells),
                "lanes": len(padded) * n,
            },
            "written": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        if cell.map.kind == "random":
            from jaxplan.env.maps import GridMap

            data["maps"] = [
                GridMap(
                    env_cells[k], tuple(int(v) for v in env_start[k]), tuple(int(v) for v in env_goal[k])
                ).to_ascii()
                for k in range(j * n, (j + 1) * n)
            ]
        results.append(data)
    return results


# =========================================================================== progress


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """A progress bar over cells (and chunks of the call in flight) with ETA, on stderr.

    On a terminal it redraws one line; otherwise it prints one line per finished cell.
    """

    def __init__(self, total: int, stream=None, enabled: bool = True, tty: bool | None = None):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.total = total
        self.done = 0
        self.t0 = time.perf_counter()
        self.call_cells: list[Cell] = []
        self.chunk = (0, 1)
        self._last_draw = 0.0
        self._compile_shown = False
        self.note = ""

    def _units(self) -> float:
        i, n = self.chunk
        return self.done + len(self.call_cells) * (i / max(n, 1))

    def eta(self) -> float:
        units = self._units()
        elapsed = time.perf_counter() - self.t0
        return elapsed / units * (self.total - units) if units > 0 else math.inf

    def start_call(self, cells: list[Cell]) -> None:
        self.call_cells, self.chunk, self.note = cells, (0, 1), ""
        self._compile_shown = False
        self._draw(force=True)

    def on_note(self, text: str) -> None:
        self.note = text
        self._draw(force=True)

    def on_chunk(self, i: int, n: int) -> None:
        self.chunk = (i, n)
        self._draw(force=True)

    def cell_done(self, cell: Cell, data: dict) -> None:
        self.done += 1
        self.call_cells = [c for c in self.call_cells if c is not cell]
        if not self.enabled:
            return
        if self.tty:
            self._draw(force=True)
            return
        rows, timing = data["rows"], data["timing"]
        optimal = sum(r["optimal"] for r in rows) / len(rows)
        elapsed = time.perf_counter() - self.t0
        compiled = ""
        if timing["compile_s"] > 0 and not self._compile_shown:
            compiled, self._compile_shown = f" + compile {timing['compile_s']:.1f}s", True
        print(
            f"sweep: cell {self.done}/{self.total} {cell.label}: optimal {optimal:.2f}"
            f" ({timing['wall_s']:.1f}s{compiled}) | elapsed {_clock(elapsed)}, ETA {_clock(self.eta())}",
            file=self.stream,
            flush=True,
        )

    def _draw(self, force: bool = False) -> None:
        if not (self.enabled and self.tty):
            return
        now = time.perf_counter()
        if not force and now - self._last_draw < 0.1:
            return
        self._last_draw = now
        width = shutil.get_terminal_size((100, 20)).columns
        frac = self._units() / max(self.total, 1)
        bar_w = 24
        filled = int(round(frac * bar_w))
        i, n = self.chunk
        chunk = f" chunk {i}/{n}" if n > 1 else ""
        if self.note:
            chunk += f" ({self.note})"
        current = ""
        if self.call_cells:
            more = len(self.call_cells) - 1
            current = f" | {self.call_cells[0].label}" + (f" +{more} more" if more else "")
        line = (
            f"sweep [{'#' * filled}{'.' * (bar_w - filled)}] {self.done}/{self.total} cells{chunk}"
            f" {_clock(now - self.t0)} ETA {_clock(self.eta())}{current}"
        )
        self.stream.write("\r" + line[: width - 1].ljust(width - 1))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# =========================================================================== aggregate


def bootstrap_ci(values, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0, level: float = 0.95):
    """(mean, lo, hi): the mean of the finite ``values`` and its percentile-bootstrap interval.

    Uses ``jaxplan.stats.bootstrap_ci`` when that module is present, else the same resampling
    here; no values give NaNs, constant values a zero-width interval.
    """
    import numpy as np

    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    try:
        from jaxplan.stats import bootstrap_ci as library_ci
    except ImportError:
        library_ci = None
    if library_ci is not None:
        ci = library_ci(x, "mean", n_boot=samples, level=level, seed=seed)
        return float(ci.value), float(ci.lo), float(ci.hi)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if np.all(x == x[0]):
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(samples, x.size))].mean(axis=1)
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return mean, float(lo), float(hi)


def _metric_values(rows: list[dict], field: str) -> list[float]:
    out = []
    for r in rows:
        v = r.get(field)
        if v is None:
            continue
        out.append(float(v))
    return out


def aggregate(cells: list[Cell], results: dict[str, dict]) -> list[dict]:
    """One row per cell with results: axes, n, wall time, mean/lo/hi per metric."""
    table = []
    for cell in cells:
        data = results.get(cell.hash)
        if data is None:
            continue
        row: dict[str, Any] = {**cell.axes(), "cell": cell.hash, "n": len(data["rows"])}
        for field in AGG_FIELDS:
            values = _metric_values(data["rows"], field)
            finite = [v for v in values if math.isfinite(v)]
            row[f"{field}_mean"], row[f"{field}_lo"], row[f"{field}_hi"] = bootstrap_ci(finite)
            if field in ("length_ratio", "steps_to_optimal"):
                row[f"{field}_n"] = len(finite)
        row["wall_s"] = data["timing"]["wall_s"]
        row["compile_s"] = data["timing"]["compile_s"]
        table.append(row)
    return table


def _num(v: float, field: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if field == "steps_to_optimal":
        return f"{v:.0f}"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def markdown_table(table: list[dict], axis_names: list[str]) -> str:
    head = [*axis_names, "n", *MD_FIELDS, "wall_s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in table:
        cells = [str(row[a]) for a in axis_names] + [str(row["n"])]
        for f in MD_FIELDS:
            m, lo, hi = row[f"{f}_mean"], row[f"{f}_lo"], row[f"{f}_hi"]
            text = f"{_num(m, f)} [{_num(lo, f)}, {_num(hi, f)}]" if not math.isnan(m) else "–"
            if f in ("length_ratio", "steps_to_optimal") and row[f"{f}_n"] < row["n"]:
                text += f" (n={row[f'{f}_n']})"
            cells.append(text)
        cells.append(f"{row['wall_s']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    return v


def _write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _csv_value(r.get(k)) for k in columns})
    write_text_atomic(path, buf.getvalue())


def run_rows(cells: list[Cell], results: dict[str, dict]) -> list[dict]:
    """One row per (cell, seed): axes, seed, final metrics, timing."""
    rows = []
    for cell in cells:
        data = results.get(cell.hash)
        if data is None:
            continue
        for r in data["rows"]:
            rows.append(
                {
                    **cell.axes(),
                    **r,
                    "wall_s": data["timing"]["wall_s"],
                    "compile_s": data["timing"]["compile_s"],
                    "cell": cell.hash,
                }
            )
    return rows


def _variant(row_or_cell_axes: dict, axis_names: list[str]) -> str:
    extra = [a for a in axis_names if a not in ("algorithm", "map")]
    return " ".join(f"{row_or_cell_axes[a]}" if a == "preset" else f"{a}={row_or_cell_axes[a]}" for a in extra)


def write_plots(out: Path, cells: list[Cell], results: dict[str, dict], table: list[dict], axis_names):
    """final_rates.png and curves.png (matplotlib, Agg canvas, no pyplot state)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    maps = list(dict.fromkeys(r["map"] for r in table))
    algorithms = list(dict.fromkeys(r["algorithm"] for r in table))
    variants = list(dict.fromkeys(_variant(r, axis_names) for r in table))
    if not maps:
        return []
    paths = []

    fig = Figure(figsize=(max(4.5, 3.6 * len(maps)), 6.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(maps), squeeze=False, sharey=True)
    width = 0.8 / max(len(variants), 1)
    for col, m in enumerate(maps):
        for row, metric in enumerate(("success", "optimal")):
            ax = axes[row][col]
            for k, var in enumerate(variants):
                xs, ys, err = [], [], [[], []]
                for a_i, alg in enumerate(algorithms):
                    hit = [
                        r for r in table if r["map"] == m and r["algorithm"] == alg and _variant(r, axis_names) == var
                    ]
                    if not hit:
                        continue
                    r = hit[0]
                    mean, lo, hi = r[f"{metric}_mean"], r[f"{metric}_lo"], r[f"{metric}_hi"]
                    xs.append(a_i - 0.4 + width * (k + 0.5))
                    ys.append(mean)
                    err[0].append(max(mean - lo, 0.0))
                    err[1].append(max(hi - mean, 0.0))
                if xs:
                    bars = ax.bar(xs, ys, width=width * 0.95, label=var or None)
                    color = bars.patches[0].get_facecolor()
                    ax.errorbar(xs, ys, yerr=np.array(err), fmt="o", ms=3, capsize=2, color="k", mec=color)
            ax.set_ylim(0, 1.05)
            ax.set_xticks(range(len(algorithms)))
            ax.set_xticklabels(algorithms, rotation=30, ha="right", fontsize=8)
            ax.grid(axis="y", alpha=0.3)
            if row == 0:
                ax.set_title(m, fontsize=10)
            if col == 0:
                ax.set_ylabel(f"{metric} rate (95% CI)")
    if len(variants) > 1 or variants[0]:
        axes[0][0].legend(fontsize=7)
    fig.suptitle("Final greedy policy: success and optimal-path rate over seeds")
    paths.append(out / "final_rates.png")
    fig.savefig(paths[-1], dpi=110)

    fig = Figure(figsize=(max(4.5, 3.6 * len(maps)), 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(maps), squeeze=False, sharey=True)[0]
    styles = ("-", "--", ":", "-.")
    for col, m in enumerate(maps):
        ax = axes[col]
        for cell in cells:
            data = results.get(cell.hash)
            if data is None or cell.map.label != m:
                continue
            c = data["curves"]
            var = _variant(cell.axes(), axis_names)
            ax.plot(
                c["env_steps"],
                c["greedy_optimal"]["mean"],
                label=f"{cell.algorithm} {var}".strip(),
                lw=1.2,
                color=f"C{algorithms.index(cell.algorithm) % 10}",
                ls=styles[variants.index(var) % len(styles)],
            )
        ax.set_title(m, fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("greedy optimal-path rate")
    axes[0].legend(fontsize=6)
    paths.append(out / "curves.png")
    fig.savefig(paths[-1], dpi=110)
    return paths


def _versions() -> dict[str, str]:
    import platform

    import jax

    import jaxplan

    info = {"python": platform.python_version(), "jax": jax.__version__, "jaxplan": jaxplan.__version__}
    try:
        info["device"] = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind} x{jax.device_count()}"
    except RuntimeError:  # pragma: no cover
        info["device"] = "unknown"
    try:
        import subprocess

        here = Path(__file__).resolve().parent
        info["commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # pragma: no cover
        pass
    return info


def write_outputs(spec: SweepSpec, cells: list[Cell], results: dict[str, dict], out: Path, stale: int) -> list[Path]:
    """runs.csv (+parquet), aggregate.csv/.md, plots and sweep.json from the cells' results."""
    axis_names = ["algorithm", "map", "preset", *spec.grid]
    rows = run_rows(cells, results)
    _write_csv(out / "runs.csv", rows, [*axis_names, "seed", *RUN_FIELDS, "cell"])
    paths = [out / "runs.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.Table.from_pylist(rows), out / "runs.parquet")
        paths.append(out / "runs.parquet")
    except ImportError:
        pass
    table = aggregate(cells, results)
    agg_cols = [*axis_names, "n"]
    for f in AGG_FIELDS:
        agg_cols += [f"{f}_mean", f"{f}_lo", f"{f}_hi"] + (
            [f"{f}_n"] if f in ("length_ratio", "steps_to_optimal") else []
        )
    agg_cols += ["wall_s", "compile_s", "cell"]
    _write_csv(out / "aggregate.csv", table, agg_cols)
    done = sum(c.hash in results for c in cells)
    header = (
        f"# Sweep: {done}/{len(cells)} cells x {spec.seeds} seeds\n\n"
        "Mean over seeds [95% bootstrap interval]. `length_ratio` is over successful seeds and"
        " `steps_to_optimal` over seeds that reached an optimal greedy path (n shown when fewer).\n\n"
    )
    write_text_atomic(out / "aggregate.md", header + markdown_table(table, axis_names))
    paths += [out / "aggregate.csv", out / "aggregate.md"]
    if spec.plots and table:
        paths += write_plots(out, cells, results, table, axis_names)
    manifest = {
        "spec": spec.to_dict(),
        "complete": done == len(cells),
        "cells": [
            {
                "hash": c.hash,
                "label": c.label,
                "axes": c.axes(),
                "done": c.hash in results,
                "config": c.config.to_dict(),
            }
            for c in cells
        ],
        "stale_cell_files": stale,
        "versions": _versions(),
    }
    write_text_atomic(out / "sweep.json", json.dumps(manifest, indent=1, default=_jsonable))
    return [*paths, out / "sweep.json"]


# =========================================================================== driver


@dataclasses.dataclass
class SweepReport:
    """What a sweep run did."""

    cells: int  # cells in the sweep
    trained: list[str]  # hashes trained by this run
    skipped: int  # cells already complete before this run
    remaining: int  # cells still missing after this run
    stale: int  # cell files in cells/ that belong to other settings (ignored)
    compiles: int  # static programs in the sweep
    outputs: list[Path]
    wall_s: float


def _groups(cells: list[Cell]) -> dict[tuple, list[Cell]]:
    groups: dict[tuple, list[Cell]] = {}
    for c in cells:
        groups.setdefault(c.static_key(), []).append(c)
    return groups


def run(spec: SweepSpec, stream=None) -> SweepReport:
    """Plan, skip complete cells, train the missing ones group by group, write every output."""
    stream = sys.stderr if stream is None else stream
    t0 = time.perf_counter()
    cells = plan(spec)
    out = Path(spec.out)
    results = {c.hash: d for c in cells if (d := load_cell(out, c)) is not None}
    known = {c.hash for c in cells}
    cell_dir = out / "cells"
    stale = sum(1 for p in cell_dir.glob("*.json") if p.stem not in known) if cell_dir.is_dir() else 0
    missing = [c for c in cells if c.hash not in results]
    skipped = len(results)
    if spec.max_cells is not None:
        missing = missing[: spec.max_cells]
    groups = _groups(missing)
    n_compiles = len(_groups(cells))

    def say(msg):
        if spec.progress or spec.dry_run:
            print(msg, file=stream, flush=True)

    say(
        f"sweep: {len(cells)} cells x {spec.seeds} seeds ({skipped} complete, {len(missing)} to train now) in"
        f" {n_compiles} static program(s); out={out}"
        + (f"; {stale} stale cell file(s) of other settings ignored" if stale else "")
    )
    if spec.dry_run:
        for c in cells:
            status = "done" if c.hash in results else "todo"
            print(f"  [{status}] {c.hash} {c.label} (total_steps={c.config.total_steps})", file=stream)
        return SweepReport(len(cells), [], skipped, len(cells) - skipped, stale, n_compiles, [], 0.0)
    trained: list[str] = []
    if not spec.report_only and missing:
        out.mkdir(parents=True, exist_ok=True)
        progress = Progress(len(missing), stream, enabled=spec.progress)
        maps_cache: dict = {}
        try:
            for group in groups.values():
                k = _cells_per_call(spec, group[0], len(group))
                for start in range(0, len(group), k):
                    batch = group[start : start + k]
                    progress.start_call(batch)
                    for cell, data in zip(
                        batch, _run_call(batch, k, spec, maps_cache, progress.on_chunk, progress.on_note), strict=True
                    ):
                        _write_cell(out, cell, data)
                        results[cell.hash] = data
                        trained.append(cell.hash)
                        progress.cell_done(cell, data)
                        _cell_written(cell)
        finally:
            progress.close()
    outputs = []
    if results:
        out.mkdir(parents=True, exist_ok=True)
        outputs = write_outputs(spec, cells, results, out, stale)
    remaining = sum(c.hash not in results for c in cells)
    wall = time.perf_counter() - t0
    tail = f"; {remaining} cell(s) remain: rerun to continue" if remaining else ""
    say(
        f"sweep: {len(trained)} trained, {skipped} already complete, {len(cells) - remaining}/{len(cells)} done"
        f" in {wall:.1f}s{tail}; results in {out}"
    )
    return SweepReport(len(cells), trained, skipped, remaining, stale, n_compiles, outputs, wall)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: 0 on success, 2 on bad input (one line on stderr), 130 if interrupted."""
    try:
        spec = parse_args(argv)
        report = run(spec)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2)
        return e.code if isinstance(e.code, int) else 2
    except SweepError as e:
        print(f"jaxplan sweep: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        message = "interrupted; finished cells are saved: rerun the same command to resume"
        print(f"\njaxplan sweep: {message}", file=sys.stderr)
        return 130
    del report
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
