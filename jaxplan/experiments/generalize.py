"""``make generalize``: one agent that plans on maps it has never seen.

The paper's agent observes only its offset from the goal on one fixed 5x5 map, so all it can
do is memorise that map. Here every training episode resets onto a fresh random reachable map
(``Config.map = "random-HxW"``: ``RandomMapGridWorld`` with split ``"train"``, drawn inside the
compiled loop, one scan vmapped over seeds), the agent sees the whole map (``obs_mode="grid"``)
and is scored on a fixed, seeded, held-out set of maps against the exact BFS optimum of each.

Usage::

    python experiments/generalize.py [--algorithms dqn,double,dueling,double_dueling]
        [--sizes 8x8] [--seeds 4] [--steps N] [--walls 0.2] [--hazards 0.1]
        [--test-maps 1000] [--network vin] [--hidden 64] [--out results/generalize]
        [--eval-sizes 5x5,12x12,16x16,24x24,32x32,64x64] [--plan scale_free,goal_gate,wall_gate,fixed_point]
        [--lr 1e-3] [--lr-decay-to 1] [--keep-best] [--quick] [--seed 0]
        [--workers 2] [--no-baseline] [--imitation-updates 2000]
        [--cache-dir DIR | --no-cache]

What it does, step by step, and what it writes: docs/experiments.md ("Generalization"). The
held-out maps and their scoring live in ``jaxplan.experiments.heldout``, results.json in
``generalize_results``; the figures and summary.md are drawn by ``jaxplan.report.generalize``
and ``generalize_figures``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from jaxplan.config import PLANNING_NETWORKS
from jaxplan.env.mapset import MapSet
from jaxplan.experiments import heldout
from jaxplan.experiments.generalize_results import assemble
from jaxplan.experiments.generalize_setup import (
    BASELINE_MAP,
    CHUNKS,
    FRESH_MAPS,
    FRESH_SEED,
    PROG,
    SCHEMA,
    SEEN_MAPS,
    SHAPING,
    TRAINED_KINDS,
    Settings,
    baseline_config,
    parse_args,
    size_name,
    training_config,
    training_distribution,
)
from jaxplan.experiments.runner import (
    CellStore,
    Progress,
    identity_hash,
    run_main,
)
from jaxplan.report import generalize as report
from jaxplan.report import generalize_figures as draw
from jaxplan.report.format import clock, seconds
from jaxplan.training import evaluation, imitation, loop
from jaxplan.training.driver import train
from jaxplan.training.files import atomic_path, atomic_write
from jaxplan.training.loggers import folder_loggers
from jaxplan.training.runtime import setup_jax

# =========================================================================== cells


@dataclasses.dataclass
class Cell:
    """One unit of work and its result file: a training run (``kind="random"``: one algorithm on
    one map size; ``kind="imitation"``: the DQN agent's network imitating BFS on one map size;
    ``kind="paper"``: the fixed-map agent, scored on the held-out maps of its size)."""

    kind: str  # "random" (trained by reward), "imitation" (on BFS-optimal actions) or "paper"
    algorithm: str  # "imitation" for imitation cells
    size: str  # "5x5" for random and imitation cells; "paper-5x5" for the fixed-map agent
    config: Any
    identity: dict
    hash: str = ""
    cost: float = 1.0

    @property
    def label(self) -> str:
        return f"{self.kind} {self.size} {self.algorithm}"

    @property
    def filename(self) -> str:
        return f"{self.kind}-{self.size}-{self.algorithm}-{self.hash}.json"


def plan(settings: Settings, test_sets: dict[str, MapSet]) -> list[Cell]:
    """Every cell of the run (trained on random maps, then the fixed-map baselines)."""
    cells: list[Cell] = []
    tests = {name: ts.fingerprint for name, ts in test_sets.items()}

    def add(kind, alg, size, config, extra, cost):
        identity = {
            "schema": SCHEMA,
            "kind": kind,
            "algorithm": alg,
            "size": size,
            "config": config.to_dict(),
            "seeds": settings.seeds,
            "seed": settings.seed,
            **extra,
        }
        cell = Cell(kind, alg, size, config, identity, identity_hash(identity, 12), cost)
        cells.append(cell)

    for shape in settings.sizes:
        name = size_name(shape)
        for alg in settings.algorithms:
            cfg = training_config(alg, shape, settings)
            # Rough cost (for the ETA): updates dominate, each about batch x cells of work.
            cost = settings.seeds * cfg.total_steps * shape[0] * shape[1] * (cfg.batch_size / cfg.train_freq + 1)
            add("random", alg, name, cfg, {"shaping": SHAPING, "test_set": tests[name]}, cost)
        if settings.imitation_updates:
            cfg = training_config("dqn", shape, settings)
            extra = {"updates": settings.imitation_updates, "maps_per_update": imitation.MAPS_PER_UPDATE}
            cost = settings.seeds * settings.imitation_updates * imitation.MAPS_PER_UPDATE * shape[0] * shape[1] * 4
            add("imitation", "imitation", name, cfg, {**extra, "shaping": SHAPING, "test_set": tests[name]}, cost)
    if settings.baseline:
        for alg in settings.algorithms:
            cfg = baseline_config(alg)
            name = size_name(cfg.map_shape)
            if name in tests:  # its observation exists only on maps of its own size
                add("paper", alg, BASELINE_MAP, cfg, {"test_set": tests[name]}, settings.seeds * cfg.total_steps * 25)
    return cells


def _curves(metrics) -> dict:
    fields = (
        "greedy_success",
        "greedy_optimal",
        "greedy_length",
        "success_rate",
        "hazard_rate",
        "episode_length",
        "loss",
        "epsilon",
        "fresh_maps",
    )
    out = {"env_steps": np.asarray(metrics.env_steps)[0].tolist()}
    for f in fields:
        x = np.asarray(getattr(metrics, f), np.float64)
        out[f] = [[None if not math.isfinite(v) else round(float(v), 5) for v in row] for row in x]
    return out


def _loggers(settings: Settings, progress: Progress, cell: Cell) -> list:
    """The progress bar inside the run, and TensorBoard + CSV under ``--logdir`` when given."""
    out = [progress.logger()]
    if settings.logdir:
        out += folder_loggers(Path(settings.logdir) / f"{cell.kind}-{cell.size}-{cell.algorithm}")
    return out


def _train(cell: Cell, settings: Settings, devices: int, progress: Progress, **kw):
    """Train the cell's config through the driver, in chunks (progress and logs between them)."""
    cfg = cell.config
    t0 = time.perf_counter()
    loggers = _loggers(settings, progress, cell)
    chunk_rows = max(1, cfg.num_rows // CHUNKS)
    result = train(cfg, settings.seeds, settings.seed, devices=devices, chunk_rows=chunk_rows, loggers=loggers, **kw)
    jax.block_until_ready(result.metrics.env_steps)
    return result, time.perf_counter() - t0


def run_random_cell(cell: Cell, settings: Settings, ts: MapSet, devices: int, progress: Progress) -> tuple[dict, Any]:
    """Train one algorithm on the random-map stream of one size; score it on the held-out maps
    and on maps it trained on (each seed's last pool). Returns the cell's results and its final
    network parameters (leading seed axis), kept for scoring on other sizes."""
    cfg = cell.config
    t0 = time.perf_counter()
    dist = training_distribution(cfg)
    result, train_s = _train(cell, settings, devices, progress, env_params=dist)
    params = loop.policy_params(result.state)  # with keep_best: each seed's best validation row
    ev = evaluation.score_seeds_on_maps(cfg, params, ts.params(), heldout.gallery_indices(ts.bfs))
    kept: dict[str, Any] = {}
    if cfg.keep_best:  # what the choice changed: the last row's policy on the same held-out maps
        last = evaluation.score_seeds_on_maps(cfg, result.state.params, ts.params())
        kept = {
            "kept": {
                "env_steps": np.asarray(result.state.best.env_steps).tolist(),
                "score": np.asarray(result.state.best.score).round(5).tolist(),
                "last_row": heldout.encode({**last, "paths": []}),
            }
        }
    # Maps this seed trained on: the pool of its last metrics row, the first ``pool_next`` used.
    pool = result.state.env_state.pool
    used = np.minimum(np.asarray(result.state.env_state.pool_next), pool.cells.shape[1])
    seen_n = int(min(used.min(), SEEN_MAPS))
    seen: dict[str, Any] = {"maps": seen_n}
    if seen_n > 0:
        seen_maps = jax.tree.map(lambda x: x[:, :seen_n], pool)
        seen.update(heldout.encode({**evaluation.score_seeds_on_own_maps(cfg, params, seen_maps), "paths": []}))
        flat = MapSet.from_params(jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), seen_maps))
        seen["bfs"] = flat.bfs.reshape(settings.seeds, seen_n).tolist()
        test_keys = set(ts.map_keys())
        seen["coinciding_with_test"] = sum(k in test_keys for k in flat.map_keys())
    # Fresh maps of the training distribution (the training split, never trained on): against
    # the seen maps they measure memorisation, against the held-out maps the split's shift.
    fresh_maps = heldout.draw_training_maps(cfg, dist, FRESH_MAPS, seed=FRESH_SEED)
    fresh = {
        **heldout.encode(evaluation.score_seeds_on_maps(cfg, params, fresh_maps)),
        "bfs": MapSet.from_params(fresh_maps).bfs.tolist(),
    }
    return {
        "evaluation": {ts.name: heldout.encode(ev)},
        "seen": seen,
        "fresh_train": fresh,
        "curves": _curves(result.metrics),
        **kept,
        "timing": {"train_s": round(train_s, 2), "wall_s": round(time.perf_counter() - t0, 2)},
    }, jax.device_get(params)


def run_imitation_cell(cell: Cell, settings: Settings, ts: MapSet) -> tuple[dict, Any]:
    """Train the imitation baseline of one size (``training.imitation``) and score it on the
    held-out maps; returns its results and parameters (leading seed axis), as ``run_random_cell``."""
    cfg = cell.config
    t0 = time.perf_counter()
    updates, maps = cell.identity["updates"], cell.identity["maps_per_update"]
    result = imitation.train_imitation(cfg, training_distribution(cfg), updates, settings.seeds, settings.seed, maps)
    jax.block_until_ready(result.loss)
    train_s = time.perf_counter() - t0
    ev = evaluation.score_seeds_on_maps(cfg, result.params, ts.params(), heldout.gallery_indices(ts.bfs))
    every = max(1, updates // ROWS_OF_CURVES)
    curves = {
        "updates": list(range(every, updates + 1, every)),
        "loss": np.asarray(result.loss)[:, every - 1 :: every].round(5).tolist(),
        "accuracy": np.asarray(result.accuracy)[:, every - 1 :: every].round(5).tolist(),
    }
    return {
        "evaluation": {ts.name: heldout.encode(ev)},
        "curves": curves,
        "timing": {"train_s": round(train_s, 2), "wall_s": round(time.perf_counter() - t0, 2)},
    }, jax.device_get(result.params)


ROWS_OF_CURVES = 40  # points of the imitation baseline's loss and accuracy curves


def params_file(store: CellStore, cell: Cell) -> Path:
    """Where a trained (random or imitation) cell's final parameters live (flax msgpack, written
    before its JSON file, which marks the cell complete)."""
    return store.folder / f"{Path(cell.filename).stem}.params.msgpack"


@dataclasses.dataclass(frozen=True, eq=False)
class CrossScore:
    """One trained cell's network scored on the held-out maps of another size (``on``): size
    generalization. Cached in its own file, so adding ``--eval-sizes`` later trains nothing."""

    cell: Cell
    on: str  # the test set's name, e.g. "16x16"
    hash: str

    @property
    def filename(self) -> str:
        return f"cross-{self.cell.size}-{self.cell.algorithm}-on-{self.on}-{self.hash}.json"


def cross_plan(cells: list[Cell], test_sets: dict[str, MapSet]) -> list[CrossScore]:
    """Every trained cell (random or imitation) against every test set of another size (planning
    networks only: the MLP's and CNN's dense layers take the flattened grid, so their parameters
    fit one size)."""
    out = []
    for cell in cells:
        for name, ts in test_sets.items():
            if cell.kind in TRAINED_KINDS and cell.config.network in PLANNING_NETWORKS and name != cell.size:
                identity = {"schema": SCHEMA, "kind": "cross", "cell": cell.hash, "test_set": ts.fingerprint}
                out.append(CrossScore(cell, name, identity_hash(identity, 12)))
    return out


def run_cross_scores(jobs: list[CrossScore], test_sets: dict[str, MapSet], store: CellStore, progress) -> dict:
    """Each job's results (``{"evaluation": encoded walks, "timing": ...}``) by job; the
    missing ones are scored from the cells' saved parameters (the same parameters serve every
    map size: the network plans over whatever grid it is given)."""
    out: dict[CrossScore, dict] = {}
    params: dict[str, Any] = {}  # by cell hash: each cell's file is read once
    for job in jobs:
        data = store.load(job.filename, job.hash)
        if data is None:
            t0 = time.perf_counter()
            if job.cell.hash not in params:
                params[job.cell.hash] = serialization.msgpack_restore(params_file(store, job.cell).read_bytes())
            ts = test_sets[job.on]
            ev = evaluation.score_seeds_on_maps(job.cell.config, params[job.cell.hash], ts.params())
            body = {"evaluation": heldout.encode(ev), "timing": {"wall_s": round(time.perf_counter() - t0, 2)}}
            store.save(job.filename, job.hash, {"schema": SCHEMA, "label": f"{job.cell.label} on {job.on}", **body})
            progress.say(f"{job.cell.label} on held-out {job.on}: success {ev['success'].mean():.3f}")
            data = store.load(job.filename, job.hash)
        out[job] = data
    return out


def run_paper_cell(cell: Cell, settings: Settings, test_sets: dict[str, MapSet], devices: int, progress) -> dict:
    """Train the fixed-map agent on its map; score it there and on the held-out maps of its size."""
    cfg = cell.config
    t0 = time.perf_counter()
    result, train_s = _train(cell, settings, devices, progress)
    heldout_scores = {}
    params = loop.policy_params(result.state)
    for name, ts in test_sets.items():
        if ts.shape == cfg.map_shape:
            ev = evaluation.score_seeds_on_maps(cfg, params, ts.params(), heldout.gallery_indices(ts.bfs))
            heldout_scores[name] = heldout.encode(ev)
    own = jax.device_get(result.evaluation)
    return {
        "evaluation": heldout_scores,
        "own_map": {
            "success": np.asarray(own.success, bool).tolist(),
            "optimal": np.asarray(own.optimal, bool).tolist(),
        },
        "timing": {"train_s": round(train_s, 2), "wall_s": round(time.perf_counter() - t0, 2)},
    }


# =========================================================================== the run


@dataclasses.dataclass
class Report:
    """What a run did."""

    cells: int
    trained: list[str]
    skipped: int
    stale: int
    outputs: list[Path]
    wall_s: float
    results: dict


def _devices(settings: Settings) -> int:
    """CPU devices to shard seeds over: at most ``--workers``, dividing the seeds evenly (no
    padded seeds wasting a core)."""
    devices = setup_jax(settings.workers, settings.cache_dir, settings.cache)
    n = len(devices)
    while settings.seeds % n:
        n -= 1
    return max(n, 1)


def run(settings: Settings, stream=None) -> Report:
    """Build the test sets, train or load every cell, write every output."""
    t0 = time.perf_counter()
    devices = _devices(settings)
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    test_sets: dict[str, MapSet] = {}
    for shape in (*settings.sizes, *settings.eval_sizes):
        ts = heldout.make_test_set(shape, settings.test_maps, settings.walls, settings.hazards)
        heldout.save_maps(out / "test_maps", ts, "held-out, split 'test'")
        test_sets[ts.name] = ts
    cells = plan(settings, test_sets)
    store = CellStore(out / "cells")

    def complete(cell):  # a trained cell counts once its parameters are kept too
        return cell.kind not in TRAINED_KINDS or params_file(store, cell).is_file()

    results = {c.hash: d for c in cells if (d := store.load(c.filename, c.hash)) is not None and complete(c)}
    jobs = cross_plan(cells, test_sets)
    stale = store.stale({c.filename for c in cells} | {j.filename for j in jobs})
    missing = [c for c in cells if c.hash not in results]
    progress = Progress("generalize", [c.cost for c in missing], stream, settings.progress)
    progress.say(
        f"{len(cells)} cells ({len(results)} already complete, {len(missing)} to train) x {settings.seeds} seeds,"
        f" sizes {', '.join(test_sets)}, {settings.test_maps} held-out maps each, {devices} device(s); out={out}"
        + (f"; {stale} stale cell file(s) of other settings ignored" if stale else "")
    )
    trained = []
    for cell in missing:
        progress.start(cell.label, cell.cost, "compiling + training")
        if cell.kind == "random":
            body, params = run_random_cell(cell, settings, test_sets[cell.size], devices, progress)
            atomic_write(params_file(store, cell), serialization.msgpack_serialize(params))
            note = f"held-out success {heldout.decode(body['evaluation'][cell.size])[0].mean():.3f}"
        elif cell.kind == "imitation":
            body, params = run_imitation_cell(cell, settings, test_sets[cell.size])
            atomic_write(params_file(store, cell), serialization.msgpack_serialize(params))
            note = f"held-out success {heldout.decode(body['evaluation'][cell.size])[0].mean():.3f}"
        else:
            body = run_paper_cell(cell, settings, test_sets, devices, progress)
            note = ", ".join(
                f"{k} held-out success {heldout.decode(v)[0].mean():.3f}" for k, v in body["evaluation"].items()
            )
        store.save(cell.filename, cell.hash, {"schema": SCHEMA, "label": cell.label, "identity": cell.identity, **body})
        results[cell.hash] = store.load(cell.filename, cell.hash)
        trained.append(cell.hash)
        progress.finish(f"{note} ({seconds(body['timing']['wall_s'], 0)})")
    progress.close()
    if jobs:
        progress.say(f"scoring {len(jobs)} trained (cell, other size) pairs for size generalization ...")
    cross = run_cross_scores(jobs, test_sets, store, progress)
    progress.say("scoring baselines and writing results ...")
    doc = assemble(settings, cells, results, test_sets, stale, jax.devices()[:devices], cross)
    doc["timing"] = {
        "wall_s": round(time.perf_counter() - t0, 1),
        "trained_cells": len(trained),
        "skipped_cells": len(cells) - len(missing),
        "cells": {c.label: results[c.hash]["timing"] for c in cells},
        "note": "wall_s: this invocation, from the start of run() to the end of writing (cells loaded from"
        " cells/ cost nothing); a cell's train_s includes compiling its program unless an earlier cell"
        " shared it (dqn/double, dueling/double_dueling) or the persistent cache held it",
    }
    outputs = write_outputs(out, doc, test_sets)
    doc["timing"]["wall_s"] = round(time.perf_counter() - t0, 1)
    atomic_write(out / "results.json", json.dumps(doc, indent=1, allow_nan=False) + "\n")
    progress.say(
        f"done in {clock(time.perf_counter() - t0)}: {len(trained)} trained, {len(cells) - len(missing)} already"
        f" complete; results in {out}"
    )
    return Report(len(cells), trained, len(cells) - len(missing), stale, outputs, time.perf_counter() - t0, doc)


# =========================================================================== assembling


def write_outputs(out: Path, doc: dict, test_sets: dict[str, MapSet]) -> list[Path]:
    """The figures and summary.md (each written atomically)."""
    figures = [("difficulty.png", draw.figure_difficulty), ("heldout.png", draw.figure_heldout)]
    if any(e["algorithms"] for e in doc["sizes"].values()):
        figures.insert(0, ("curves.png", draw.figure_curves))
    if len(report.scored_sizes(doc)) > 1:
        figures += [
            ("size_generalization.png", draw.figure_size_generalization),
            ("by_length.png", draw.figure_by_length),
        ]
    outputs = []
    for name, fn in [*figures, ("gallery.png", lambda path, doc: draw.figure_gallery(path, doc, test_sets))]:
        with atomic_path(out / name) as tmp:
            fn(tmp, doc)
        outputs.append(out / name)
    doc["figures"] = [p.name for p in outputs]
    atomic_write(out / "summary.md", report.summary_markdown(doc))
    return [*outputs, out / "summary.md", out / "results.json"]


# =========================================================================== entry point


def _finish(settings: Settings) -> int:
    doc = run(settings).results
    for name, e in doc["sizes"].items():
        if "best" in e:
            b = e["best"]
            print(
                f"{name}: best {b['algorithm']}: held-out success {report.pct(b['success'])},"
                f" path length {report.fmt_ci(b['length_ratio'], 3)}x BFS"
            )
    reached = doc["target"]["reached"]
    print(
        f"target ({doc['target']['size']}: >= 90% success, <= 1.1x BFS): "
        + ("not evaluated" if reached is None else ("reached" if reached else "not reached"))
    )
    print(f"wrote {settings.out}/ (summary.md, results.json, figures) in {clock(doc['timing']['wall_s'])}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: 0 on success, 2 on bad flags (one line on stderr), 130 if interrupted."""
    resume = "finished cells are saved in OUT/cells: rerun the same command"
    return run_main(PROG, lambda: parse_args(argv), _finish, resume)
