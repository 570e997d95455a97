"""The one training driver: ``jaxplan.train``, ``jaxplan train``, sweeps, the paper comparison,
generalization, the multi-process runner and the bench all train through ``train`` here.

``train(config, seeds)`` broadcasts single hyperparameters and env params to every seed, pads
the seed axis to a multiple of the devices and shards it over them (``jax.shard_map`` on a
``seeds`` mesh axis; padded runs are copies of the first and are dropped), then runs either

- one compiled program for the whole run (``loop.train_one`` vmapped), when nothing needs to
  happen between rows; or
- ``init``, then ``run`` in chunks of ``chunk_rows`` metrics rows, then ``evaluate`` (three
  programs, plus one for a shorter last chunk), with a checkpoint and every logger after each
  chunk. A resumed run equals an uninterrupted one bitwise (the same programs). Chunked and
  one-shot runs are the same scan bodies. For the paper preset (its small layers unrolled into
  multiply-adds) they agree bitwise (measured, pinned in ``tests/test_pinned.py``); for wider
  networks (the default 64x64 MLP, the value iteration network) XLA fuses the whole-run
  program differently from the separate ones and the floats differ in their last bits, while
  runs of separate programs agree with each other whatever the chunk size (measured in
  ``tests/test_outcome.py``: row by row, in chunks of 4, resumed).

With a stop rule (``outcome.SolvedStop``) the rows run one at a time and the run ends at the
first row where every seed is solved; the rule only reads the rows, it never changes them.

Compiled programs live in the one bounded cache (``programs.program``), keyed by the config's
static key, the program's kind and the devices: configs that differ only in traced fields share them.
Each is an ``exported.ExportedProgram``: with the store on (the entry points' default) its traced
form is kept on disk, so a later process skips tracing; the outputs are bitwise the same.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan import planning
from jaxplan.config import Config, HyperParams
from jaxplan.errors import UsageError
from jaxplan.training import checkpoint as ckpt
from jaxplan.training import loop, outcome
from jaxplan.training.exported import stored_program
from jaxplan.training.loggers import Chunk, CSVLogger, Logger
from jaxplan.training.memory import memory_problems
from jaxplan.training.outcome import SolvedStop
from jaxplan.training.state import Metrics, TrainResult

DEFAULT_CHUNKS = 8  # chunks of a checkpointed or logged run when ``chunk_rows`` is not given


def resolve_devices(devices: int | Sequence | None = None) -> list:
    """``None``: every local device; ``n``: the first ``n``; or a sequence of devices."""
    local = jax.local_devices()
    if devices is None:
        return local
    if isinstance(devices, bool):
        raise ValueError(f"devices: {devices!r}; rule: a device count or a list of devices")
    if isinstance(devices, int):
        if not 1 <= devices <= len(local):
            raise ValueError(f"devices: {devices}; rule: 1 <= devices <= {len(local)} (the local devices)")
        return local[:devices]
    devices = list(devices)
    if not devices:
        raise ValueError("devices: an empty list; rule: at least one device")
    return devices


def shard_seeds(batched_fn: Callable, devices: Sequence, num_args: int) -> Callable:
    """``jax.jit`` of a function whose ``num_args`` arguments and outputs all lead with the seed
    axis; with several devices that axis is sharded over them (``jax.shard_map`` on a ``seeds``
    mesh axis; the seed count must divide evenly)."""
    if len(devices) == 1:
        return jax.jit(batched_fn)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("seeds",))
    spec = PartitionSpec("seeds")
    # Seeds are independent: no collectives, so the varying-axis check adds nothing (and its
    # loop-carry typing rejects the oracle's while loops over per-seed maps).
    sharded = jax.shard_map(batched_fn, mesh=mesh, in_specs=(spec,) * num_args, out_specs=spec, check_vma=False)
    return jax.jit(sharded)


def loop_program(config: Config, what: str, devices: Sequence, rows: int = 0) -> Callable:
    """The vmapped (and sharded) ``train`` / ``init`` / ``run(rows)`` / ``evaluate`` / ``evaluate_on``."""

    options = loop.compiler_options(config)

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
            return shard_seeds(jax.vmap(functools.partial(loop.evaluate, config)), devices, 1)

        def evaluate_on(params, env_params):  # the greedy policy of (params, one fixed map) per seed
            q_all = loop.q_values(config, params, env_params)
            return planning.evaluate_policy(q_all, env_params), q_all

        return shard_seeds(jax.vmap(evaluate_on), devices, 2)

    key = (config.static_key(), what, rows, tuple(d.id for d in devices), repr(options))
    return stored_program(key, build, devices, options)


def check_fits(config: Config, seeds: int, devices: int | Sequence | None = None) -> None:
    """A ``UsageError`` when ``seeds`` runs of ``config`` (padded to whole lanes of ``devices``, as
    ``resolve_devices`` reads it) cannot fit in the devices' memory (``memory.memory_problems``)."""
    devices = resolve_devices(devices)[:seeds] if devices is None else resolve_devices(devices)
    problems = memory_problems(config, -(-seeds // len(devices)) * len(devices), devices)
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


def pad_lanes(tree, padded: int):
    """Extra lanes at the end, copies of the first (their results are dropped)."""
    if jax.tree.leaves(tree)[0].shape[0] == padded:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], padded - x.shape[0], axis=0)]), tree)


def trim_lanes(tree, seeds: int, devices: Sequence):
    """The first ``seeds`` lanes. Slicing a sharded array compiles a gather with collectives (on
    a loaded CPU host their rendezvous can time out), so the shards are first copied to one
    device (a transfer, no program)."""
    if len(devices) > 1:
        tree = jax.device_put(tree, devices[0])
    if jax.tree.leaves(tree)[0].shape[0] == seeds:
        return tree
    return jax.tree.map(lambda x: x[:seeds], tree)


def _concat_metrics(parts: list[Metrics]) -> Metrics:
    return Metrics(*(np.concatenate(fields, axis=1) for fields in zip(*parts, strict=True)))


def _solved(config: Config, devices: Sequence, stop: SolvedStop, state, history: Metrics, seeds: int) -> bool:
    """Whether ``stop`` holds at the last row of ``history`` (``state`` is the carry after it)."""
    if not (outcome.streaks(outcome.solved_flags(history))[:, -1] >= stop.rows).all():
        return False
    if not stop.every_cell:
        return True
    evaluation, _ = loop_program(config, "evaluate", devices)(state)
    return bool((np.asarray(evaluation.optimal_all)[:seeds] >= 1.0).all())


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
    devices = resolve_devices(devices)[:seeds] if devices is None else resolve_devices(devices)
    hp, ep = loop.batch_inputs(config, seeds, hparams, env_params)
    keys = loop.seed_keys(seed, seeds) if keys is None else keys
    if jnp.shape(keys) != (seeds,):
        raise ValueError(f"keys: shape {jnp.shape(keys)}; rule: one typed key per seed, shape ({seeds},)")
    if chunk_rows is not None:
        chunk_rows = min(_positive_int("chunk_rows", chunk_rows), config.num_rows)
    if stop is not None and not isinstance(stop, SolvedStop):
        raise ValueError(f"stop: {stop!r}; rule: a jaxplan.training.outcome.SolvedStop or None")
    check_fits(config, seeds, devices)  # before any folder is made or anything compiles
    out = Path(out_dir) if out_dir is not None else None
    spec = ckpt.run_spec(config, seeds, seed, hparams, env_params)
    if out is not None:
        ckpt.prepare_out_dir(out, spec, resume)
    elif resume:
        raise ValueError("resume: True without out_dir; rule: resume continues a run folder; fix: pass out_dir")

    padded = -(-seeds // len(devices)) * len(devices)
    inputs = pad_lanes((keys, hp, ep), padded)
    if len(devices) == 1 and devices[0] != jax.local_devices()[0]:  # the program runs where its inputs are
        inputs = jax.device_put(inputs, devices[0])
    if chunk_rows is None and out is None and not loggers and stop is None:  # nothing between rows: one program
        return trim_lanes(loop_program(config, "train", devices)(*inputs), seeds, devices)

    chunk_rows = chunk_rows or default_chunk_rows(config.num_rows)
    key_impl = str(jax.random.key_impl(keys))
    state, parts, rows_done = None, [], 0
    if out is not None and resume:
        template = jax.eval_shape(jax.vmap(functools.partial(loop.init, config)), keys, hp, ep)
        found = ckpt.restore_run(out, spec, template)
        if found is not None:
            state, metrics, rows_done = found
            state = pad_lanes(jax.device_put(state, devices[0]) if len(devices) == 1 else state, padded)
            parts.append(metrics)
    if state is None:
        state = loop_program(config, "init", devices)(*inputs)
    if out is not None:
        ckpt.write_run_info(out, spec, key_impl)
        loggers = [CSVLogger(out / ckpt.METRICS_FILE), *loggers]
    resumed_from, t0 = rows_done, time.perf_counter()
    stopped = stop is not None and bool(parts) and _solved(config, devices, stop, state, parts[0], seeds)
    try:
        while rows_done < config.num_rows and not stopped:
            t_chunk = time.perf_counter()
            rows = min(chunk_rows, config.num_rows - rows_done)
            if stop is None:
                state, chunk = loop_program(config, "run", devices, rows)(state)
                chunk = Metrics(*(np.asarray(x)[:seeds] for x in chunk))
            else:  # row by row, to stop at the first row where every seed is solved
                pieces: list[Metrics] = []
                while len(pieces) < rows and not stopped:
                    state, one = loop_program(config, "run", devices, 1)(state)
                    pieces.append(Metrics(*(np.asarray(x)[:seeds] for x in one)))
                    stopped = _solved(config, devices, stop, state, _concat_metrics([*parts, *pieces]), seeds)
                chunk = _concat_metrics(pieces)
                rows = len(pieces)
            parts.append(chunk)
            history = _concat_metrics(parts)
            path = None
            if out is not None:
                path = ckpt.save_checkpoint(
                    out, ckpt.host_state(state, seeds), history, rows_done + rows, spec, key_impl, keep
                )
            now = time.perf_counter()
            info = Chunk(
                config, chunk, rows_done, config.num_rows, resumed_from, path, now - t_chunk, now - t0, history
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
    if out is not None:
        ckpt.save_model(out, ckpt.host_state(state), metrics, spec, key_impl)
    return TrainResult(state, jax.tree.map(jnp.asarray, metrics), evaluation, q_table)
