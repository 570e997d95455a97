"""``make sweep``: multi-seed grids of algorithms x maps x config presets x hyperparameters.

Usage::

    python experiments/sweep.py [--spec FILE] [--algorithms A,B] [--maps M,N] [--presets P,Q]
        [--seeds 64] [--seed 0] [--grid KEY=V1,V2 ...] [--set KEY=V ...] [--steps N]
        [--out results/sweep] [--logdir DIR] [--dry-run] [--report-only] [--max-cells N] ...
    make sweep ARGS="--algorithms dqn,double --maps paper-5x5,seeded-8x8 --seeds 32"

A *cell* is one (algorithm, map, preset, hyperparameter combination), trained for ``--seeds``
seeds; cells whose configs share ``Config.static_key`` run in one compiled program, their
seeds, hyperparameters and maps stacked on one leading axis, and seed ``i`` of every cell uses
key ``seed_keys(seed, seeds)[i]`` whatever the batching. Every cell is written atomically to
``cells/<hash>.json`` as soon as it is trained, and a rerun trains only the missing ones; then
``runs.csv``, ``aggregate.csv`` / ``.md``, ``by_shape.md``, two figures and ``sweep.json``.
The axes, the batching, every output's columns and the spec file (TOML or JSON) are described
in the docs (``docs/experiments.md``, "Sweep options and outputs"); the flags in ``--help``.

Bad input (an unknown algorithm, map, preset or key, bad ``--grid`` syntax, a value a cell's
config rejects) is one line on stderr and exit status 2, before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.config import ALGORITHMS, ALIASES, Config, prefill_steps
from jaxplan.env import make_params, observation_shape, random_params
from jaxplan.env.maps import GridMap
from jaxplan.errors import one_line
from jaxplan.experiments.runner import CellStore, Progress, identity_hash, provenance, run_main
from jaxplan.experiments.sweep_spec import MapSpec, SweepError, SweepSpec, parse_args, parse_map
from jaxplan.presets import PRESETS, fit_total_steps, preset
from jaxplan.report import sweep as tables
from jaxplan.report.format import clock, first_optimal_steps, label_value, seconds
from jaxplan.report.sweep import CURVE_FIELDS, EVAL_FIELDS, FINAL_FIELDS
from jaxplan.training.driver import train
from jaxplan.training.evaluation import evaluate_seeds
from jaxplan.training.exported import stored_program
from jaxplan.training.files import atomic_write
from jaxplan.training.lanes import seed_keys
from jaxplan.training.loggers import folder_loggers
from jaxplan.training.outcome import NEVER, SolvedStop, diverged_rows, divergence_report
from jaxplan.training.runtime import setup_jax
from jaxplan.training.state import Metrics
from jaxplan.training.xla import compile_events

SCHEMA = 1  # version of the cell-file format (part of every cell hash)
# =========================================================================== maps and cells


_fmt = label_value  # how an axis value prints in labels and cell identities (part of every cell hash)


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
    stop: SolvedStop | None = None  # the sweep's stop rule (``--stop-when-solved``), shared by its cells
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
        from jaxplan import __version__

        identity = {
            "schema": SCHEMA,
            "jaxplan": __version__,
            "config": self.config.to_dict(),
            "map": self.map.identity(self.map_seed),
            "seeds": self.seeds,
            "seed": self.seed,
        }
        if self.stop is not None:  # absent without a stop rule: the hashes of 0.2.0's cells hold
            identity["stop"] = {"rows": self.stop.rows, "every_cell": self.stop.every_cell}
        return identity

    def static_key(self) -> tuple:
        return self.config.static_key(self.map.shape)


def _cell_config(algorithm: str, map_spec: MapSpec, preset_name: str, combo: dict, spec: SweepSpec):
    if algorithm not in ALGORITHMS and algorithm not in ALIASES:
        raise SweepError(f"algorithm: {algorithm!r} is unknown; rule: one of {', '.join(ALGORITHMS)}")
    if preset_name not in PRESETS:
        raise SweepError(f"preset: {preset_name!r} is unknown; rule: one of {', '.join(PRESETS)}")
    map_field = map_spec.label if map_spec.kind == "preset" else map_spec.ascii
    base = preset(algorithm, preset_name, map=map_field).to_dict()
    base.update(spec.overrides)
    base.update(combo)
    if spec.steps is not None:
        start, every = prefill_steps(base.get("pqn", False), base["learning_starts"]), base["log_every"]
        base["total_steps"] = fit_total_steps(spec.steps, start, every)
    return Config(**base)


def plan(spec: SweepSpec) -> list[Cell]:
    """Every cell of the sweep, validated (``SweepError`` on the first bad one); nothing compiled."""
    maps = [parse_map(m) for m in spec.maps]
    algorithms = [ALIASES.get(a, a) for a in spec.algorithms]
    if len(set(algorithms)) != len(algorithms):
        raise SweepError("--algorithms: an algorithm is listed twice (under an alias)")
    keys = list(spec.grid)
    combos = [dict(zip(keys, values, strict=True)) for values in itertools.product(*(spec.grid[k] for k in keys))]
    map_seed = spec.seed if spec.map_seed is None else spec.map_seed
    stop = SolvedStop(spec.stop_when_solved, spec.stop_every_cell) if spec.stop_when_solved else None
    cells = []
    for algorithm, map_spec, preset_name, combo in itertools.product(algorithms, maps, spec.presets, combos):
        label = " ".join([algorithm, map_spec.label, preset_name, *(f"{k}={_fmt(v)}" for k, v in combo.items())])
        try:
            config = _cell_config(algorithm, map_spec, preset_name, combo, spec)
        except SweepError:
            raise
        except (ValueError, TypeError) as e:
            raise SweepError(f"cell {label}: {one_line(e)}") from None
        axes = (algorithm, map_spec, preset_name, tuple(combo.items()))
        cell = Cell(len(cells), *axes, config, spec.seeds, spec.seed, map_seed, stop)
        cell.hash = identity_hash(cell.identity())
        twin = next((c for c in cells if c.hash == cell.hash), None)
        if twin is not None:
            raise SweepError(f"cells {twin.label!r} and {cell.label!r} are the same run; fix: list it once")
        cells.append(cell)
    return cells


# =========================================================================== cell files


def cell_store(out: Path) -> CellStore:
    """``OUT/cells``: one ``<hash>.json`` per finished cell."""
    return CellStore(out / "cells", indent=1)


def cell_path(out: Path, cell: Cell) -> Path:
    return out / "cells" / f"{cell.hash}.json"


def load_cell(out: Path, cell: Cell) -> dict | None:
    """The cell's result file if it is complete and belongs to this cell, else None."""

    def valid(data):
        return data.get("schema") == SCHEMA and isinstance(data.get("rows"), list) and len(data["rows"]) == cell.seeds

    return cell_store(out).load(f"{cell.hash}.json", cell.hash, valid)


def _cell_written(cell: Cell) -> None:
    """Called after each cell file is written (a hook for tests of interruption)."""


# =========================================================================== running


def _random_maps(map_spec: MapSpec, max_steps: int, map_seed: int, n: int):
    """``n`` random reachable maps (batched ``EnvParams``), one per seed."""
    shape = map_spec.shape

    def build():
        def generate(keys, walls, hazards, max_steps):
            return jax.vmap(lambda k: random_params(k, shape, walls, hazards, max_steps=max_steps))(keys)

        return jax.jit(generate)

    keys = jax.random.split(jax.random.fold_in(jax.random.key(map_seed), 1), n)
    return stored_program(("sweep_maps", shape), build)(keys, map_spec.walls, map_spec.hazards, max_steps)


def _env_params(cell: Cell, cache: dict):
    """The cell's batched ``EnvParams`` (seeds leading)."""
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


def _f32(x) -> float:
    """A float32 value as the shortest Python float that round-trips it (tidy CSV/JSON)."""
    return float(str(np.float32(x)))


def _cell_loggers(cells: list[Cell], logdir: str | None) -> list:
    """``folder_loggers`` per cell (a folder named by its label), each fed its own lanes of the call."""
    if logdir is None:
        return []
    out = []
    for j, cell in enumerate(cells):
        folder = Path(logdir) / re.sub(r"[^A-Za-z0-9._=-]+", "_", cell.label)
        out += folder_loggers(folder, lanes=slice(j * cell.seeds, (j + 1) * cell.seeds))
    return out


def _run_call(cells: list[Cell], lanes_cells: int, spec: SweepSpec, maps_cache: dict, progress: Progress) -> list[dict]:
    """Train ``cells`` (padded to ``lanes_cells`` cells) in one driver call: a result per cell."""
    n = spec.seeds
    padded = cells + [cells[0]] * (lanes_cells - len(cells))
    keys = jnp.concatenate([seed_keys(spec.seed, n)] * len(padded))

    def stack(trees):
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)

    hparams = stack([jax.tree.map(lambda x: jnp.broadcast_to(x, (n,)), c.config.hyperparams()) for c in padded])
    env_params = stack([_env_params(c, maps_cache) for c in padded])
    config = cells[0].config
    chunk_rows = -(-config.num_rows // min(spec.chunks, config.num_rows)) if spec.chunks > 1 else None
    loggers = [*([progress.logger()] if chunk_rows else []), *_cell_loggers(cells, spec.logdir)]
    with compile_events() as events:
        t0 = time.perf_counter()
        result = jax.block_until_ready(
            train(
                config,
                int(keys.shape[0]),
                keys=keys,
                hparams=hparams,
                env_params=env_params,
                chunk_rows=chunk_rows,
                loggers=loggers,
                stop=cells[0].stop,
            )
        )
        call_s = time.perf_counter() - t0
    compile_s = sum(e["seconds"] for e in events if e["kind"] == "compile")
    wall = max(call_s - compile_s, 0.0)
    evaluation, metrics = jax.device_get((result.evaluation, result.metrics))
    last = None
    if config.keep_best:  # what keeping the best row changed: the last row's policy, evaluated the same way
        plain = config.replace(keep_best=False)
        last = jax.device_get(evaluate_seeds(plain, result.state.replace(best=None))[0])
        kept_steps = np.asarray(jax.device_get(result.state.best.env_steps))
    env_cells, env_start, env_goal = jax.device_get((env_params.cells, env_params.start, env_params.goal))
    results = []
    for j, cell in enumerate(cells):
        sl = slice(j * n, (j + 1) * n)
        ev = {f: np.asarray(getattr(evaluation, f))[sl] for f in EVAL_FIELDS}
        met = {f: np.asarray(getattr(metrics, f))[sl] for f in metrics._fields}
        cell_metrics = Metrics(**met)
        diverged = diverged_rows(cell_metrics)
        rows = []
        first = first_optimal_steps(met["greedy_optimal"], met["env_steps"])  # inf if never: None in the cell file
        for i in range(n):
            rows.append(
                {
                    "seed": i,
                    "success": bool(ev["success"][i]),
                    "optimal": bool(ev["optimal"][i]),
                    "length": int(ev["length"][i]),
                    **{f: _f32(ev[f][i]) for f in ("length_ratio", "success_all", "optimal_all", "hazard_all")},
                    **{f: _f32(met[f][i, -1]) for f in FINAL_FIELDS},
                    "steps_to_optimal": int(first[i]) if np.isfinite(first[i]) else None,
                    "diverged_row": None if diverged[i] == NEVER else int(diverged[i]),
                }
            )
            if last is not None:
                rows[-1].update(
                    kept_env_steps=int(kept_steps[j * n + i]),
                    last_optimal=bool(np.asarray(last.optimal)[j * n + i]),
                    last_optimal_all=_f32(np.asarray(last.optimal_all)[j * n + i]),
                )
        curves = {"env_steps": met["env_steps"][0].tolist()}
        for f in CURVE_FIELDS:
            x = met[f].astype(np.float64)
            curves[f] = {"mean": [_f32(v) for v in x.mean(0)], "std": [_f32(v) for v in x.std(0)]}
        data = {
            "schema": SCHEMA,
            "label": cell.label,
            "axes": cell.axes(),
            "identity": cell.identity(),
            "rows": rows,
            "divergence": divergence_report(cell.config, cell_metrics),  # None when no seed diverged
            "curves": curves,
            "steps_run": int(met["env_steps"][0, -1]),  # the budget, or fewer where the stop rule ended the call
            "timing": {
                "wall_s": wall / len(cells),
                "compile_s": compile_s,
                "call_wall_s": wall,
                "cells_in_call": len(cells),
                "lanes": len(padded) * n,
            },
        }
        if cell.map.kind == "random":
            data["maps"] = [
                GridMap(env_cells[k], tuple(map(int, env_start[k])), tuple(map(int, env_goal[k]))).to_ascii()
                for k in range(j * n, (j + 1) * n)
            ]
        results.append(data)
    return results


# =========================================================================== outputs


def write_outputs(spec: SweepSpec, cells: list[Cell], results: dict[str, dict], out: Path, stale: int) -> list[Path]:
    """runs.csv (+parquet), aggregate.csv/.md and plots (``jaxplan.report.sweep``) and sweep.json."""
    paths = tables.write_tables(out, cells, results, ["algorithm", "map", "preset", *spec.grid], spec.seeds, spec.plots)
    manifest = {
        "spec": spec.to_dict(),
        "complete": all(c.hash in results for c in cells),
        "cells": [
            dict(hash=c.hash, label=c.label, axes=c.axes(), done=c.hash in results, config=c.config.to_dict())
            for c in cells
        ],
        "stale_cell_files": stale,
        "provenance": provenance(),
    }
    atomic_write(out / "sweep.json", json.dumps(manifest, indent=1, default=list))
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
    stale = cell_store(out).stale({f"{c.hash}.json" for c in cells})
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
        store = cell_store(out)
        progress = Progress("sweep", [1.0] * len(missing), stream, enabled=spec.progress)
        maps_cache: dict = {}
        try:
            for group in groups.values():
                k = _cells_per_call(spec, group[0], len(group))
                for start in range(0, len(group), k):
                    batch = group[start : start + k]
                    more = f" +{len(batch) - 1} more" if len(batch) > 1 else ""
                    progress.start(batch[0].label + more, len(batch), "compiling + training", len(batch))
                    notes = []
                    for cell, data in zip(batch, _run_call(batch, k, spec, maps_cache, progress), strict=True):
                        store.save(f"{cell.hash}.json", cell.hash, data)
                        results[cell.hash] = data
                        trained.append(cell.hash)
                        optimal = sum(r["optimal"] for r in data["rows"]) / len(data["rows"])
                        notes.append(f"optimal {optimal:.2f}")
                        if data["divergence"]:
                            progress.say(f"{cell.label}: {data['divergence']}")
                        _cell_written(cell)
                    call_s, compile_s = data["timing"]["call_wall_s"], data["timing"]["compile_s"]
                    progress.finish(f"{', '.join(notes)} ({seconds(call_s)} + compile {seconds(compile_s)})")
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
        f" in {clock(wall)}{tail}; results in {out}"
    )
    return SweepReport(len(cells), trained, skipped, remaining, stale, n_compiles, outputs, wall)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: 0 on success, 2 on bad input (one line on stderr), 130 if interrupted."""

    def start(spec: SweepSpec) -> int:
        if not spec.dry_run:  # before JAX starts: one CPU device per core, compiles kept on disk
            setup_jax(spec.workers, spec.cache_dir, spec.cache)
        return run(spec) and 0

    return run_main(
        "jaxplan sweep",
        lambda: parse_args(argv),
        start,
        "finished cells are saved: rerun the same command to resume",
    )
