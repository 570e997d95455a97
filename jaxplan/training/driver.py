"""The one training driver: ``jaxplan.train``, ``jaxplan train``, sweeps, the paper comparison,
generalization, the multi-process runner and the bench all train through ``train`` here.

``train(config, seeds)`` broadcasts single hyperparameters and env params to every seed, pads
the seed axis to a multiple of the devices and shards it over them (``jaxplan.training.lanes``:
``jax.shard_map`` on a ``seeds`` mesh axis; padded runs are copies of the first and are
dropped), then takes one of two paths:

- ``train_one_shot``: one compiled program for the whole run (``loop.train_one`` vmapped), when
  nothing needs to happen between rows; or
- ``train_chunked``: ``init``, then ``run`` in chunks of ``chunk_rows`` metrics rows, then
  ``evaluate_state`` (three programs, plus one for a shorter last chunk), with a checkpoint in the
  ``RunFolder`` (when there is one) and every logger after each chunk.

A resumed run equals an uninterrupted one bitwise (the same programs). Chunked and one-shot
runs are the same scan bodies. For the paper preset (its small layers unrolled into
multiply-adds) they agree bitwise (measured, pinned in ``tests/test_pinned.py``); for wider
networks (the default 64x64 MLP, the value iteration network) XLA fuses the whole-run program
differently from the separate ones and the floats differ in their last bits, while runs of
separate programs agree with each other whatever the chunk size (measured in
``tests/test_outcome.py``: row by row, in chunks of 4, resumed).

With a stop rule (``outcome.SolvedStop``) the rows run one at a time and the run ends at the
first row where every seed is solved; the rule only reads the rows, it never changes them.

Compiled programs live in the one bounded cache (``programs.program``), keyed by the config's
static key, the program's kind and the devices: configs that differ only in traced fields share them.
Each is an ``exported.ExportedProgram``: with the store on (the entry points' default) its traced
form is kept on disk, so a later process skips tracing; the outputs are bitwise the same.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan import planning
from jaxplan.config import Config, HyperParams
from jaxplan.env.gridworld import REWARD_FIELDS, value_range
from jaxplan.errors import UsageError
from jaxplan.training import checkpoint as ckpt
from jaxplan.training import loop, outcome
from jaxplan.training.exported import stored_program

# The lane helpers lived here until 0.2.0: ``driver.resolve_devices`` etc. still resolve.
from jaxplan.training.lanes import (  # noqa: F401
    LaneInputs,
    batch_inputs,
    pad_lanes,
    padded_lanes,
    resolve_devices,
    run_devices,
    seed_keys,
    shard_seeds,
    trim_lanes,
)
from jaxplan.training.loggers import Chunk, CSVLogger, Logger
from jaxplan.training.memory import memory_problems
from jaxplan.training.outcome import SolvedStop
from jaxplan.training.state import Metrics, TrainResult, TrainState
from jaxplan.training.xla import compiler_options

DEFAULT_CHUNKS = 8  # chunks of a checkpointed or logged run when ``chunk_rows`` is not given


def loop_program(config: Config, what: str, devices: Sequence, rows: int = 0) -> Callable:
    """The vmapped (and sharded) ``train`` / ``init`` / ``run(rows)`` / ``evaluate`` / ``evaluate_on``
    program of ``config``: ``what`` names it (``"evaluate"`` is ``loop.evaluate_state``;
    ``"evaluate_on"`` takes every seed's policy parameters and one map per seed)."""

    options = compiler_options(config)

    def build():
        if what == "train":
            return shard_seeds(jax.vmap(loop.make_train(config)), devices, 3)
        if what == "init":
            return shard_seeds(jax.vmap(functools.partial(loop.init, config)), devices, 3)
        if what == "run":

            def run_rows(state):  # named: compile events say which program this is
                return loop.run(config, state, rows)

            return shard_seeds(jax.vmap(run_rows), devices, 1)
        if what == "evaluate":
            return shard_seeds(jax.vmap(functools.partial(loop.evaluate_state, config)), devices, 1)

        def evaluate_on(params, env_params):  # the greedy policy of (params, one fixed map) per seed
            q_all = loop.q_values(config, params, env_params)
            return planning.evaluate_policy(q_all, env_params), q_all

        return shard_seeds(jax.vmap(evaluate_on), devices, 2)

    key = (config.static_key(), what, rows, tuple(d.id for d in devices), repr(options))
    return stored_program(key, build, devices, options)


def check_support(config: Config, hparams, env_params) -> None:
    """With the C51 head (``distributional``), a ``ValueError`` unless its support
    ``[v_min, v_max]`` covers every lane's discounted returns: the rewards of ``env_params``
    (``EnvParams`` or a ``MapDistribution``, batched or not) at the discounts of ``hparams``.
    ``Config`` checks the paper's rewards at its own discount; this checks what a run is given."""
    if not config.distributional:
        return
    rewards = {f: np.asarray(getattr(env_params, f)).ravel() for f in REWARD_FIELDS}
    lows, highs = [], []
    for discount in np.unique(np.asarray(hparams.discount)):
        for values in zip(*rewards.values(), strict=True):
            lo, hi = value_range(float(discount), **dict(zip(REWARD_FIELDS, map(float, values), strict=True)))
            lows.append(lo)
            highs.append(hi)
    lo, hi = min(lows), max(highs)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(
            "discount: 1 with a reward on every step (reward_step or reward_bump not 0); rule: the C51"
            " support needs bounded returns; fix: discount=0.99"
        )
    if config.v_min > lo or config.v_max < hi:
        raise ValueError(
            f"v_min, v_max: [{config.v_min:g}, {config.v_max:g}] does not cover the discounted returns"
            f" [{lo:g}, {hi:g}] of this run's rewards and discounts; rule: the C51 support covers the"
            f" returns; fix: v_min={min(config.v_min, lo):g} v_max={max(config.v_max, hi):g}"
        )


def check_fits(config: Config, seeds: int, devices: int | Sequence | None = None) -> None:
    """A ``UsageError`` when ``seeds`` runs of ``config`` (padded to whole lanes of ``devices``, as
    ``resolve_devices`` reads it) cannot fit in the devices' memory (``memory.memory_problems``)."""
    devices = run_devices(seeds, devices)
    problems = memory_problems(config, padded_lanes(seeds, devices), devices)
    if problems:
        raise UsageError(problems[0])


def default_chunk_rows(num_rows: int, chunks: int = DEFAULT_CHUNKS) -> int:
    """About ``chunks`` chunks; a divisor of ``num_rows`` when one is close (one compile)."""
    target = max(1, math.ceil(num_rows / chunks))
    for d in range(target, 2 * target + 1):
        if num_rows % d == 0:
            return d
    return target


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"{name}: {value!r}; rule: a positive integer")
    return int(value)


# --------------------------------------------------------------------------- the run folder


@dataclasses.dataclass(frozen=True)
class RunFolder:
    """The folder a chunked run writes (layout: ``jaxplan.training.checkpoint``), with what every
    write into it needs: the run's identity, its keys' PRNG implementation and how many
    checkpoints to keep. Made by ``open``, which checks the folder before anything compiles."""

    path: Path
    spec: dict  # ``checkpoint.run_spec``: config, seeds, seed, custom-input digests; a resume must match it
    key_impl: str  # the PRNG implementation of the run's keys (``jax.random.key_impl``), to restore them
    keep: int = ckpt.KEEP  # checkpoints kept, the newest
    resume: bool = False  # continue from the newest checkpoint that verifies

    @classmethod
    def open(
        cls, path: str | os.PathLike, spec: dict, keys: Any, *, keep: int = ckpt.KEEP, resume: bool = False
    ) -> RunFolder:
        """Prepare ``path`` for the run ``spec`` (``checkpoint.prepare_out_dir``: refuses a resume
        of a folder without checkpoints or of another run, and a fresh run into a used folder);
        ``keys``: the run's (seeds,) typed keys."""
        ckpt.prepare_out_dir(path, spec, resume)
        return cls(Path(path), spec, str(jax.random.key_impl(keys)), keep, resume)

    def restore(self, template: TrainState) -> tuple[TrainState, Metrics, int] | None:
        """``(state, metrics, rows_done)`` of the newest checkpoint that verifies, restored into
        ``template`` (a ``jax.eval_shape`` state of the run's seeds); ``None`` when none verifies
        (``checkpoint.restore_run`` warns when there were some)."""
        return ckpt.restore_run(self.path, self.spec, template)

    def write_info(self) -> None:
        """``config.json``: what the run is."""
        ckpt.write_run_info(self.path, self.spec, self.key_impl)

    def metrics_logger(self) -> CSVLogger:
        """The logger of ``metrics.csv``: every metrics row of every seed."""
        return CSVLogger(self.path / ckpt.METRICS_FILE)

    def save_checkpoint(self, state: TrainState, history: Metrics, rows_done: int) -> Path:
        """A checkpoint after ``rows_done`` rows (``state``: batched, host arrays of the run's
        seeds; ``history``: every row so far); the newest ``keep`` stay. Its payload's path."""
        return ckpt.save_checkpoint(self.path, state, history, rows_done, self.spec, self.key_impl, self.keep)

    def save_model(self, state: TrainState, metrics: Metrics) -> Path:
        """The final ``model.msgpack`` and ``config.json`` (``state``: host arrays)."""
        return ckpt.save_model(self.path, state, metrics, self.spec, self.key_impl)


# --------------------------------------------------------------------------- the two paths


def _concat_metrics(parts: list[Metrics]) -> Metrics:
    return Metrics(*(np.concatenate(fields, axis=1) for fields in zip(*parts, strict=True)))


def _host_rows(metrics: Metrics, seeds: int) -> Metrics:
    """A compiled chunk's rows on the host, the run's seeds only: (seeds, rows) per field."""
    return Metrics(*(np.asarray(x)[:seeds] for x in metrics))


def _on_devices(inputs: LaneInputs, seeds: int, devices: Sequence) -> LaneInputs:
    """``inputs`` (``seeds`` lanes) padded to whole lanes per device, and where the program runs."""
    padded = pad_lanes(inputs, padded_lanes(seeds, devices))
    if len(devices) == 1 and devices[0] != jax.local_devices()[0]:  # the program runs where its inputs are
        padded = jax.device_put(padded, devices[0])
    return padded


def _solved(config: Config, devices: Sequence, stop: SolvedStop, state, history: Metrics, seeds: int) -> bool:
    """Whether ``stop`` holds at the last row of ``history`` (``state`` is the carry after it)."""
    if not (outcome.streaks(outcome.solved_flags(history))[:, -1] >= stop.rows).all():
        return False
    if not stop.every_cell:
        return True
    evaluation, _ = loop_program(config, "evaluate", devices)(state)
    return bool((np.asarray(evaluation.optimal_all)[:seeds] >= 1.0).all())


def _next_rows(
    config: Config, devices: Sequence, seeds: int, state, rows: int, stop: SolvedStop | None, before: list[Metrics]
) -> tuple[Any, Metrics, bool]:
    """Up to ``rows`` more metrics rows from the (padded) carry ``state``: ``(state, rows on the
    host, stopped)``. Without a stop rule, one compiled chunk of ``rows``; with one, row by row
    up to the first row where ``stop`` holds (``before``: the rows of the run before these)."""
    if stop is None:
        state, chunk = loop_program(config, "run", devices, rows)(state)
        return state, _host_rows(chunk, seeds), False
    pieces: list[Metrics] = []
    stopped = False
    while len(pieces) < rows and not stopped:
        state, one = loop_program(config, "run", devices, 1)(state)
        pieces.append(_host_rows(one, seeds))
        stopped = _solved(config, devices, stop, state, _concat_metrics([*before, *pieces]), seeds)
    return state, _concat_metrics(pieces), stopped


def train_one_shot(config: Config, inputs: LaneInputs, devices: Sequence) -> TrainResult:
    """The whole run as one compiled program (``loop.train_one`` vmapped and sharded): no chunks,
    no checkpoint, no logger. ``inputs``: one lane per seed (``(seeds, ...)`` per leaf)."""
    seeds = int(jnp.shape(inputs.keys)[0])
    return trim_lanes(loop_program(config, "train", devices)(*_on_devices(inputs, seeds, devices)), seeds, devices)


def train_chunked(
    config: Config,
    inputs: LaneInputs,
    devices: Sequence,
    *,
    chunk_rows: int,
    folder: RunFolder | None = None,
    loggers: Sequence[Logger] = (),
    stop: SolvedStop | None = None,
) -> TrainResult:
    """``init`` (or the ``folder``'s newest checkpoint, when it resumes), then ``chunk_rows``
    metrics rows at a time until ``config.num_rows`` or ``stop`` (row by row then), then the
    final evaluation. After each chunk: a checkpoint in ``folder`` and a ``Chunk`` to every
    logger (``metrics.csv`` first, with a folder); at the end the folder's model. ``inputs``:
    one lane per seed (``(seeds, ...)`` per leaf)."""
    seeds = int(jnp.shape(inputs.keys)[0])
    state, parts, rows_done = None, [], 0
    if folder is not None and folder.resume:
        template = jax.eval_shape(jax.vmap(functools.partial(loop.init, config)), *inputs)
        found = folder.restore(template)
        if found is not None:
            state, metrics, rows_done = found
            state = jax.device_put(state, devices[0]) if len(devices) == 1 else state
            state = pad_lanes(state, padded_lanes(seeds, devices))
            parts.append(metrics)
    if state is None:
        state = loop_program(config, "init", devices)(*_on_devices(inputs, seeds, devices))
    if folder is not None:
        folder.write_info()
        loggers = [folder.metrics_logger(), *loggers]
    resumed_from, t0 = rows_done, time.perf_counter()
    stopped = stop is not None and bool(parts) and _solved(config, devices, stop, state, parts[0], seeds)
    try:
        while rows_done < config.num_rows and not stopped:
            t_chunk = time.perf_counter()
            rows = min(chunk_rows, config.num_rows - rows_done)
            state, chunk, stopped = _next_rows(config, devices, seeds, state, rows, stop, parts)
            parts.append(chunk)
            history = _concat_metrics(parts)
            rows = int(chunk.loss.shape[1])
            path = None
            if folder is not None:
                path = folder.save_checkpoint(ckpt.host_state(state, seeds), history, rows_done + rows)
            now = time.perf_counter()
            info = Chunk(
                config=config,
                metrics=chunk,
                row_start=rows_done,
                num_rows=config.num_rows,
                resumed_from=resumed_from,
                checkpoint=path,
                seconds=now - t_chunk,
                elapsed=now - t0,
                history=history,
            )
            rows_done += rows
            for logger in loggers:
                logger(info)
    finally:
        for logger in loggers:
            close = getattr(logger, "close", None)
            if close is not None:
                close()
    evaluation, q_table = loop_program(config, "evaluate", devices)(state)
    state, evaluation, q_table = trim_lanes((state, evaluation, q_table), seeds, devices)
    metrics = _concat_metrics(parts)
    if folder is not None:
        folder.save_model(ckpt.host_state(state), metrics)
    return TrainResult(state=state, metrics=jax.tree.map(jnp.asarray, metrics), evaluation=evaluation, q_table=q_table)


# --------------------------------------------------------------------------- the entry


def train(
    config: Config,
    seeds: int = 1,
    seed: int = 0,
    hparams: HyperParams | None = None,
    env_params: Any = None,
    devices: int | Sequence | None = None,
    keys: Any = None,
    *,
    chunk_rows: int | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    keep: int = ckpt.KEEP,
    loggers: Sequence[Logger] = (),
    stop: SolvedStop | None = None,
) -> TrainResult:
    """Train ``seeds`` independent runs of ``config``; a ``TrainResult`` with a leading seed axis.

    Checks every argument (and that the run fits in memory) and prepares the run folder before
    anything compiles, then runs ``train_one_shot`` when nothing happens between rows (no
    ``chunk_rows``, ``out_dir``, ``loggers`` or ``stop``), else ``train_chunked``.

    Args:
      config: the run (static fields fix the program; traced ones may vary per seed).
      seeds: number of runs; run ``i`` uses key ``seed_keys(seed, seeds)[i]`` unless ``keys``
        (``seeds`` typed keys) are given, so a subset of runs can be reproduced (or shared out
        between hosts) exactly.
      seed: the base seed of ``seed_keys``.
      hparams: ``HyperParams``, single (broadcast to every seed) or batched with a leading axis
        of size ``seeds``, leaf by leaf (default: the config's).
      env_params: the same for the maps: a ``MapDistribution`` on random-map configs, else
        ``EnvParams`` of maps of the config's shape (default: the config's map).
      devices: ``None`` for every local device (at most one per seed), a count, or a list of
        devices. Results agree across device counts in their integers; floats may differ in
        their last bits (XLA vectorizes another batch size differently), so a run reproduces
        bitwise on the same device count.
      chunk_rows: metrics rows per compiled chunk (default: one program, or about
        ``DEFAULT_CHUNKS`` chunks when there are checkpoints or loggers).
      out_dir: a run folder: a checkpoint after every chunk (the newest ``keep`` kept), the
        final model (``model.msgpack``), ``config.json`` and ``metrics.csv``.
      resume: continue from the newest checkpoint in ``out_dir`` that verifies (bitwise
        identical to an uninterrupted run; when every checkpoint is damaged, start afresh with
        a warning). A folder without checkpoints, or of a run that differs, is refused
        (``CheckpointError``). Without it, an ``out_dir`` that holds a run is refused.
      loggers: called with a ``Chunk`` after every chunk (``jaxplan.training.loggers``).
      stop: end the run at the first metrics row where every seed is solved
        (``outcome.SolvedStop``); ``total_steps`` stays the cap. Rows then run one compiled
        row at a time (checkpoints and loggers still every ``chunk_rows``), and the result has
        the rows up to the stop, bitwise those of an unstopped run of one-row chunks.
        ``outcome.solved_rows`` says when each seed got there.
    """
    seeds = _positive_int("seeds", seeds)
    devices = run_devices(seeds, devices)
    hp, ep = batch_inputs(config, seeds, hparams, env_params)
    keys = seed_keys(seed, seeds) if keys is None else keys
    if jnp.shape(keys) != (seeds,):
        raise ValueError(f"keys: shape {jnp.shape(keys)}; rule: one typed key per seed, shape ({seeds},)")
    if chunk_rows is not None:
        chunk_rows = min(_positive_int("chunk_rows", chunk_rows), config.num_rows)
    if stop is not None and not isinstance(stop, SolvedStop):
        raise ValueError(f"stop: {stop!r}; rule: a jaxplan.training.outcome.SolvedStop or None")
    check_fits(config, seeds, devices)  # before any folder is made or anything compiles
    check_support(config, hp, ep)
    if resume and out_dir is None:
        raise ValueError("resume: True without out_dir; rule: resume continues a run folder; fix: pass out_dir")
    inputs = LaneInputs(keys=keys, hparams=hp, env_params=ep)
    if chunk_rows is None and out_dir is None and not loggers and stop is None:  # nothing between rows
        return train_one_shot(config, inputs, devices)
    spec = ckpt.run_spec(config, seeds, seed, hparams, env_params)
    folder = None if out_dir is None else RunFolder.open(out_dir, spec, keys, keep=keep, resume=resume)
    return train_chunked(
        config,
        inputs,
        devices,
        chunk_rows=chunk_rows or default_chunk_rows(config.num_rows),
        folder=folder,
        loggers=loggers,
        stop=stop,
    )
