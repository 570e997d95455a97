"""The sweep's settings: flags and spec files (TOML or JSON) as a validated ``SweepSpec``, and
the maps axis (``parse_map``). The options are described in ``jaxplan.experiments.sweep``."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import warnings
from pathlib import Path
from typing import Any

from jaxplan.config import ALGORITHMS, ALIASES, Config, field_names
from jaxplan.config_io import coerce, read_table
from jaxplan.env import suite
from jaxplan.env.map_names import SEEDED_FORM, parse_seeded, parse_suite
from jaxplan.env.maps import PRESETS as MAP_PRESETS
from jaxplan.env.maps import check_map
from jaxplan.errors import UsageError, one_line
from jaxplan.experiments.args import add_device_flags, names

DEFAULT_ALGORITHMS = ALGORITHMS
DEFAULT_MAPS = ("paper-5x5", "tutorial-4x4", "maze-10x10", "rooms-16x16", "seeded-8x8")
DEFAULT_PRESETS = ("paper", "default")
DEFAULT_SEEDS = 64
DEFAULT_OUT = "results/sweep"
DEFAULT_MAX_LANES = 1024
DEFAULT_MEMORY_MB = 2048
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
    "logdir",
    "stop_when_solved",
    "stop_every_cell",
)
_AXIS_KEYS = {"algorithm": "--algorithms", "map": "--maps"}
_SUITE_RE = re.compile(r"^suite(?:-(\d+)x(\d+))?$")


class SweepError(UsageError):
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
    stop_when_solved: int = 0  # K > 0: a call ends once every seed in it is solved (``SolvedStop(K)``)
    stop_every_cell: bool = False  # and optimal from every free cell at that row
    plots: bool = True
    logdir: str | None = None
    dry_run: bool = False
    report_only: bool = False
    progress: bool = True
    workers: int | None = None  # CPU devices (None: ``runtime.default_device_count()``)
    cache: bool = True  # the persistent compilation cache
    cache_dir: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The settings that define the sweep (JSON-friendly)."""
        d = dataclasses.asdict(self)
        d["grid"] = {k: [_jsonable(v) for v in vs] for k, vs in self.grid.items()}
        d["set"] = {k: _jsonable(v) for k, v in d.pop("overrides").items()}
        for k in ("algorithms", "maps", "presets"):
            d[k] = list(d[k])
        for k in ("dry_run", "report_only", "progress", "workers", "cache", "cache_dir"):  # how, not what
            d.pop(k)
        return d


def _jsonable(v):
    return list(v) if isinstance(v, tuple) else v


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


def _is_tuple_field(key: str) -> bool:
    return key in field_names() and isinstance(getattr(Config(), key), tuple)


def _coerce(key: str, value):
    """``value`` (a flag's text or a spec file's value) as the type of Config field ``key``."""
    if key in _AXIS_KEYS:
        raise SweepError(f"{key}: is a sweep axis, not a setting; fix: use {_AXIS_KEYS[key]}")
    if key == "preset":
        raise SweepError("preset: is a sweep axis, not a setting; fix: use --presets")
    try:
        return coerce(key, value)
    except ValueError as e:
        raise SweepError(one_line(e)) from None


def _parse_assignments(items: list[str], flag: str, many: bool) -> dict[str, list]:
    """``KEY=V`` (``--set``) or ``KEY=V1,V2`` (``--grid``) items as {key: [texts]}."""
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
        out[key] = values if many else [rest.strip()]
    return out


def load_spec_file(path: str | os.PathLike) -> dict[str, Any]:
    """A TOML (``.toml``) or JSON spec file as a dict (keys checked, values not yet)."""
    if not Path(path).is_file():
        raise SweepError(f"--spec: {str(path)!r} is not a file")
    try:
        data = read_table(path, "--spec")
    except ValueError as e:
        raise SweepError(str(e)) from None
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"--spec: {path}: unknown key {unknown[0]!r}; rule: one of {', '.join(SPEC_KEYS)}")
    for key in ("grid", "set"):
        if key in data and not isinstance(data[key], dict):
            raise SweepError(f"--spec: {path}: {key} must be a table/object of field = value(s)")
    return data


def _bool_setting(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise SweepError(f"{name}: {value!r}; rule: true or false")
    return value


def _int_setting(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SweepError(f"{name}: {value!r}; rule: an integer >= {minimum}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The sweep's command line (every default is None: unset flags fall back to the spec file)."""
    p = argparse.ArgumentParser(
        prog="jaxplan sweep",
        description="Multi-seed sweep: algorithms x maps x presets x hyperparameters, resumable.",
        epilog="Example: --algorithms dqn,double --maps paper-5x5,seeded-8x8 --grid lr=1e-3,3e-4 --seeds 32",
    )
    p.add_argument("--spec", help="a TOML or JSON spec file; flags override its settings")
    p.add_argument("--algorithms", nargs="+", help=f"comma/space separated (default {','.join(DEFAULT_ALGORITHMS)})")
    p.add_argument(
        "--maps",
        nargs="+",
        help=f"presets, map files, suite[-HxW] or seeded-HxW (a random map per seed; default {','.join(DEFAULT_MAPS)})",
    )
    p.add_argument("--presets", nargs="+", help="config presets (default paper,default)")
    p.add_argument("--seeds", type=int, help=f"seeds per cell (default {DEFAULT_SEEDS})")
    p.add_argument("--seed", type=int, help="base seed of the training keys (default 0)")
    p.add_argument("--map-seed", type=int, dest="map_seed", help="base seed of random maps (default: --seed)")
    p.add_argument("--grid", nargs="+", action="append", metavar="KEY=V1,V2", help="hyperparameter axes")
    p.add_argument("--set", nargs="+", action="append", metavar="KEY=V", dest="set", help="overrides for every cell")
    p.add_argument("--steps", type=int, help="about this many env steps per run (rounded per preset)")
    p.add_argument("--out", help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--logdir", help="TensorBoard event files and metrics.csv per cell, in DIR/<cell label>")
    p.add_argument("--cells-per-call", type=int, dest="cells_per_call", help="cells batched per call (0: auto)")
    p.add_argument("--max-lanes", type=int, dest="max_lanes", help=f"max seeds per call (default {DEFAULT_MAX_LANES})")
    p.add_argument("--memory-mb", type=float, dest="memory_mb", help="replay-buffer budget per call, MiB")
    p.add_argument("--chunks", type=int, help="pieces per call, for progress within long calls (default 1)")
    p.add_argument("--max-cells", type=int, dest="max_cells", help="train at most this many cells, then stop")
    p.add_argument(
        "--stop-when-solved",
        type=int,
        dest="stop_when_solved",
        metavar="K",
        help="end a call once every seed in it has walked the BFS-optimal path from the start for K rows running",
    )
    p.add_argument(
        "--stop-every-cell",
        action="store_true",
        dest="stop_every_cell",
        default=None,
        help="with --stop-when-solved: also optimal from every free cell at that row",
    )
    p.add_argument("--no-plots", action="store_false", dest="plots", default=None, help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_false", dest="progress", default=True, help="no progress output")
    p.add_argument("--dry-run", action="store_true", dest="dry_run", help="print the plan and exit")
    p.add_argument("--report-only", action="store_true", dest="report_only", help="rebuild outputs, train nothing")
    add_device_flags(p)
    return p


def parse_args(argv: list[str] | None = None) -> SweepSpec:
    """Flags (plus an optional spec file) as a validated ``SweepSpec`` (``SweepError`` if bad)."""
    args = build_parser().parse_args(argv)
    data = load_spec_file(args.spec) if args.spec else {}
    spec = SweepSpec()

    def pick(name):
        flag = getattr(args, name, None)
        return flag if flag is not None else data.get(name)

    for name, flag in (("algorithms", "--algorithms"), ("maps", "--maps"), ("presets", "--presets")):
        value = pick(name)
        if value is not None:
            setattr(spec, name, names(value, flag, aliases=ALIASES if name == "algorithms" else None))
    spec.maps = expand_maps(spec.maps)
    for name, minimum in (("seeds", 1), ("seed", 0), ("map_seed", 0), ("steps", 1), ("cells_per_call", 0)):
        value = pick(name)
        if value is not None:
            setattr(spec, name, _int_setting("--" + name.replace("_", "-"), value, minimum))
    for name, minimum in (("max_lanes", 1), ("chunks", 1), ("max_cells", 0), ("stop_when_solved", 0)):
        value = pick(name)
        if value is not None:
            setattr(spec, name, _int_setting("--" + name.replace("_", "-"), value, minimum))
    memory = pick("memory_mb")
    if memory is not None:
        if isinstance(memory, bool) or not isinstance(memory, (int, float)) or not memory > 0:
            raise SweepError(f"--memory-mb: {memory!r}; rule: a positive number of MiB")
        spec.memory_mb = float(memory)
    for name in ("out", "logdir"):
        value = pick(name)
        if value is not None:
            if not isinstance(value, str) or not value:
                raise SweepError(f"--{name}: {value!r}; rule: a folder path")
            setattr(spec, name, value)
    every_cell = pick("stop_every_cell")
    if every_cell is not None:
        if _bool_setting("stop_every_cell", every_cell) and not spec.stop_when_solved:
            raise SweepError(
                "--stop-every-cell: needs --stop-when-solved K; fix: e.g. --stop-when-solved 10 --stop-every-cell"
            )
        spec.stop_every_cell = every_cell
    plots = pick("plots")
    if plots is not None:
        spec.plots = _bool_setting("plots", plots)
    spec.progress, spec.dry_run, spec.report_only = args.progress, args.dry_run, args.report_only
    spec.workers, spec.cache, spec.cache_dir = args.workers, not args.no_cache, args.cache_dir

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
        coerced = [_coerce(key, v) for v in values]
        if len(set(coerced)) != len(coerced):
            raise SweepError(f"--grid: {key} lists a value twice")
        spec.grid[key] = coerced
    for key, value in raw_set.items():
        several = isinstance(value, list) or (isinstance(value, str) and len(_split_top(value)) > 1)
        if several and key in field_names() and not _is_tuple_field(key):
            raise SweepError(f"--set: {key} has several values; fix: use --grid {key}=... for an axis")
        if key in spec.grid:
            raise SweepError(f"--set: {key} is also a --grid axis; fix: keep one")
        if key == "total_steps" and spec.steps is not None:
            raise SweepError("--set: total_steps and --steps both given; fix: keep one")
        spec.overrides[key] = _coerce(key, value)
    if spec.steps is not None and "total_steps" in spec.grid:
        raise SweepError("--grid: total_steps and --steps both given; fix: keep one")
    return spec


# =========================================================================== maps


@dataclasses.dataclass(frozen=True)
class MapSpec:
    """One entry of the maps axis."""

    label: str  # as given (``paper-5x5``, ``seeded-8x8``, a file path)
    kind: str  # preset | file | random (one fixed random map per seed: ``seeded-HxW``)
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


def expand_maps(maps: tuple[str, ...]) -> tuple[str, ...]:
    """``suite`` as every map of the map suite (``jaxplan.env.suite``), ``suite-HxW`` as its maps
    of that size (``suite-HxW-0`` ...); other names as they are."""
    out: list[str] = []
    for name in maps:
        m = _SUITE_RE.match(name)
        if m is None:
            out.append(name)
            continue
        if m.group(1) is not None and (m.group(1) != m.group(2) or int(m.group(1)) not in suite.SIZES):
            sizes = ", ".join(f"suite-{n}x{n}" for n in suite.SIZES)
            raise SweepError(f"map: {name!r}; rule: suite or one of {sizes}")
        sizes_wanted = suite.SIZES if m.group(1) is None else (int(m.group(1)),)
        out.extend(suite.named_maps(sizes_wanted))
    if len(set(out)) != len(out):
        raise SweepError("--maps: a map is listed twice (once inside a suite group)")
    return tuple(out)


def parse_map(name: str) -> MapSpec:
    """A maps-axis entry as a ``MapSpec`` (``SweepError`` if unknown or invalid)."""
    if name.startswith("suite-"):
        layout = _suite_layout(name)
        grid_map, _ = check_map(layout)
        return MapSpec(name, "file", grid_map.to_ascii(), grid_map.shape)
    if re.fullmatch(r"random-\d+x\d+(:.*)?", name):  # the seeded maps' name up to 0.2.0
        warnings.warn(
            f"map: {name!r}: a sweep's one fixed random map per seed is named seeded-HxW since 0.2.0"
            f" (random-HxW means a fresh map every episode elsewhere, and will here in 0.3.0);"
            f" fix: {'seeded' + name[len('random') :]}",
            FutureWarning,
            stacklevel=2,
        )
        name, label = "seeded" + name[len("random") :], name
    else:
        label = name
    try:
        seeded = parse_seeded(name)
    except ValueError as e:
        raise SweepError(str(e).replace(repr(name), repr(label))) from None
    if seeded is not None:
        h, w = seeded.shape
        return MapSpec(label, "random", open_grid(h, w), (h, w), seeded.walls, seeded.hazards)
    if name.startswith("random"):
        raise SweepError(f"map: {name!r}; rule: {SEEDED_FORM}")
    if name in MAP_PRESETS:
        grid_map, _ = check_map(name)
        return MapSpec(name, "preset", grid_map.to_ascii(), grid_map.shape)
    if os.path.isfile(name):
        grid_map, problems = check_map(Path(name).read_text())
        if problems:
            raise SweepError(f"map: {name}: " + "; ".join(problems))
        return MapSpec(name, "file", grid_map.to_ascii(), grid_map.shape)
    raise SweepError(
        f"map: {name!r} is unknown; rule: one of {', '.join(MAP_PRESETS)}, seeded-HxW or a map file; fix: e.g."
        " seeded-8x8"
    )


def _suite_layout(name: str) -> str:
    """The ASCII layout of suite map ``suite-HxW-i``."""
    parsed = parse_suite(name)
    size = parsed[0] if parsed else None
    if parsed is None or size not in suite.SIZES:
        raise SweepError(f"map: {name!r} is unknown; rule: suite-NxN-i with N in {suite.SIZES}, e.g. suite-8x8-0")
    maps = suite.named_maps((size,))
    if name not in maps:
        raise SweepError(f"map: {name!r} is unknown; rule: suite-{size}x{size}-0 .. -{len(maps) - 1}")
    return maps[name]
