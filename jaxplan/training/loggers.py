"""What the driver reports between compiled chunks, and where it can go.

A logger is any callable ``logger(chunk: Chunk)``, with an optional ``close()``; the driver
calls it on the host after every chunk (never from inside the compiled program). Three come
with jaxplan: ``CSVLogger`` (every metrics row of every seed), ``TensorBoardLogger`` (event
files, CleanRL-style tags) and ``ProgressLogger`` (rows done, env steps/s and ETA on a
stream); ``folder_loggers(folder)`` is the one way to build the TensorBoard + CSV pair of a log
folder. ``ProgressDisplay`` is the one progress display (the run's, and an experiment's over
its cells), ``clock`` its one duration format. Another backend is a few lines::

    def wandb_logger(chunk):
        for name, value in aggregate_scalars(chunk).items():
            wandb.log({name: value[-1]}, step=int(chunk.metrics.env_steps[0, -1]))
"""

from __future__ import annotations

import io
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from jaxplan.training.files import atomic_write
from jaxplan.training.state import Metrics

# TensorBoard tags (CleanRL's names where it has one) -> the ``Metrics`` field logged under it.
SCALARS = {
    "losses/td_loss": "loss",
    "losses/q_values": "q_visited",
    "charts/episodic_return": "episode_return",
    "charts/episodic_length": "episode_length",
    "charts/epsilon": "epsilon",
    "charts/episode_success_rate": "success_rate",
    "charts/greedy_success": "greedy_success",
    "charts/greedy_optimal": "greedy_optimal",
    "charts/greedy_length": "greedy_length",
    "charts/bias_vs_vstar": "bias_mean",
    "charts/bias_vs_vstar_start": "bias_start",
}
SPS_TAG = "charts/SPS"  # env steps per second over all seeds, per chunk (compile included on the first)


class Chunk(NamedTuple):
    """What every logger gets after a compiled chunk of metrics rows."""

    config: Any  # the run's Config
    metrics: Metrics  # this chunk's rows: numpy, (seeds, rows) per field
    row_start: int  # index of the chunk's first row in the whole run
    num_rows: int  # rows of the whole run
    resumed_from: int  # rows restored from a checkpoint when the run started (0 for a fresh run)
    checkpoint: Path | None = None  # the checkpoint written after this chunk
    seconds: float = 0.0  # wall time of the chunk (its compile included on the first)
    elapsed: float = 0.0  # wall time since the driver started
    history: Metrics | None = None  # every row so far, (seeds, row_start + rows)

    @property
    def seeds(self) -> int:
        """Number of runs."""
        return int(self.metrics.loss.shape[0])

    @property
    def rows_done(self) -> int:
        """Rows finished after this chunk."""
        return self.row_start + int(self.metrics.loss.shape[1])

    def select(self, lanes: slice) -> Chunk:
        """The same chunk for the seeds ``lanes`` only (e.g. one cell of a batched sweep call)."""
        history = None if self.history is None else Metrics(*(x[lanes] for x in self.history))
        return self._replace(metrics=Metrics(*(x[lanes] for x in self.metrics)), history=history)

    @property
    def steps_per_s(self) -> float:
        """Env steps per second of this chunk, all seeds together."""
        steps = self.seeds * self.metrics.loss.shape[1] * self.config.log_every
        return steps / self.seconds if self.seconds > 0 else math.nan


class Logger(Protocol):
    """``logger(chunk)`` after every chunk; ``close()`` (optional) when the run ends."""

    def __call__(self, chunk: Chunk) -> None: ...


def _finite_mean(x: np.ndarray) -> np.ndarray:
    """Mean over seeds (axis 0) of the finite values; nan where there are none."""
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x)
    with np.errstate(invalid="ignore"):
        return np.where(ok.any(0), np.where(ok, x, 0.0).sum(0) / np.maximum(ok.sum(0), 1), np.nan)


def aggregate_scalars(chunk: Chunk) -> dict[str, np.ndarray]:
    """Tag -> (rows,) mean over seeds of the chunk's rows (finite values only)."""
    return {tag: _finite_mean(getattr(chunk.metrics, field)) for tag, field in SCALARS.items()}


class CSVLogger:
    """``metrics.csv``: one line per (seed, row) with every ``Metrics`` field, rewritten
    atomically after every chunk from all the rows so far (so it always matches the last
    checkpoint, resumed runs included)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __call__(self, chunk: Chunk) -> None:
        m = chunk.history if chunk.history is not None else chunk.metrics
        fields = Metrics._fields
        columns = [np.asarray(getattr(m, f)) for f in fields]
        seeds, rows = columns[0].shape
        buf = io.StringIO()
        buf.write(",".join(("seed", "row", *fields)) + "\n")
        for i in range(seeds):
            for r in range(rows):
                values = (_csv(c[i, r]) for c in columns)
                buf.write(f"{i},{r}," + ",".join(values) + "\n")
        atomic_write(self.path, buf.getvalue())


def _csv(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (np.floating, float)):
        return "" if math.isnan(value) else repr(float(value))
    return str(value)


class TensorBoardLogger:
    """TensorBoard event files (``tensorboardX``): ``LOGDIR/mean`` holds the mean over seeds of
    every tag in ``SCALARS`` plus ``charts/SPS``; ``LOGDIR/seed_000`` ... hold each seed's own
    values (the first ``per_seed`` seeds; ``None`` for all). The step is env steps. A resumed
    run purges events past its checkpoint, so the curves stay single-valued."""

    def __init__(self, logdir: str | Path, per_seed: int | None = 16):
        try:
            import tensorboardX  # noqa: F401
        except ImportError as e:  # pragma: no cover - it is a dependency
            raise ImportError("TensorBoard logging needs tensorboardX: pip install tensorboardX") from e
        self.logdir = Path(logdir)
        self.per_seed = per_seed
        self.writers: dict[str, Any] = {}

    def _writer(self, name: str, purge_step: int | None):
        if name not in self.writers:
            from tensorboardX import SummaryWriter

            self.writers[name] = SummaryWriter(str(self.logdir / name), purge_step=purge_step, flush_secs=10)
        return self.writers[name]

    def __call__(self, chunk: Chunk) -> None:
        m = chunk.metrics
        steps = np.asarray(m.env_steps)[0].astype(int)
        purge = None
        if chunk.resumed_from and chunk.row_start == chunk.resumed_from:
            purge = int(steps[0])  # events at or after the first resumed row's step are dropped
        wall = time.time()
        mean = self._writer("mean", purge)
        for tag, values in aggregate_scalars(chunk).items():
            for step, v in zip(steps, values, strict=True):
                if math.isfinite(v):
                    mean.add_scalar(tag, float(v), int(step), walltime=wall)
        if math.isfinite(chunk.steps_per_s):
            mean.add_scalar(SPS_TAG, chunk.steps_per_s, int(steps[-1]), walltime=wall)
        n = chunk.seeds if self.per_seed is None else min(chunk.seeds, self.per_seed)
        for i in range(n):
            w = self._writer(f"seed_{i:03d}", purge)
            for tag, field in SCALARS.items():
                for step, v in zip(steps, np.asarray(getattr(m, field))[i], strict=True):
                    if math.isfinite(float(v)):
                        w.add_scalar(tag, float(v), int(step), walltime=wall)
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
        self.writers.clear()


def clock(seconds: float) -> str:
    """``m:ss`` or ``h:mm:ss`` ("?" when not finite): the one duration format of progress lines."""
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


# --------------------------------------------------------------------------- the one logger factory

METRICS_CSV = "metrics.csv"  # the CSV file ``folder_loggers`` writes beside the event files


class LaneLogger:
    """A logger that sees only ``lanes`` (a slice of the seed axis) of every chunk: one cell of
    a batched call, e.g. ``LaneLogger(CSVLogger(path), slice(8, 16))``."""

    def __init__(self, logger: Logger, lanes: slice):
        self.logger, self.lanes = logger, lanes

    def __call__(self, chunk: Chunk) -> None:
        self.logger(chunk.select(self.lanes))

    def close(self) -> None:
        getattr(self.logger, "close", lambda: None)()


def folder_loggers(folder: str | Path, lanes: slice | None = None, per_seed: int | None = 16) -> list[Logger]:
    """The loggers of one run's log folder: TensorBoard event files under ``folder``
    (``TensorBoardLogger(folder, per_seed)``) and ``folder/metrics.csv`` (``CSVLogger``). With
    ``lanes``, both see only those seeds of every chunk (``LaneLogger``). Returns the list."""
    folder = Path(folder)
    loggers: list[Logger] = [TensorBoardLogger(folder, per_seed), CSVLogger(folder / METRICS_CSV)]
    return loggers if lanes is None else [LaneLogger(x, lanes) for x in loggers]


# --------------------------------------------------------------------------- the one progress display


def eta(elapsed: float, done: float, total: float) -> float:
    """Seconds left if the rest (``total - done``, in any unit of work) goes at the pace so far
    (``done`` in ``elapsed`` seconds); ``inf`` while nothing is done (``clock`` prints "?")."""
    return elapsed / done * (total - done) if done > 0 else math.inf


def times(elapsed: float, left: float) -> str:
    """``"m:ss ETA m:ss"``: the time so far and the time left, both by ``clock``."""
    return f"{clock(elapsed)} ETA {clock(left)}"


def chunk_note(chunk: Chunk) -> str:
    """``"row R/N, X env steps/s"``: where a chunk leaves its run and how fast the chunk ran."""
    return f"row {chunk.rows_done}/{chunk.num_rows}, {chunk.steps_per_s:,.0f} env steps/s"


class ProgressDisplay:
    """The one progress display of jaxplan: lines ``NAME: part | part | ...`` on ``stream``
    (default stderr), durations by ``clock``. On a terminal (``tty``; detected from the stream
    when None) ``show`` redraws one line; otherwise it prints a line only when asked
    (``final``). ``enabled=False`` prints nothing. ``ProgressLogger`` (a driver's run) and
    ``experiments.runner.Progress`` (an experiment's cells) are its two uses."""

    def __init__(self, name: str, stream=None, enabled: bool = True, tty: bool | None = None):
        self.name = name
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.t0 = time.perf_counter()

    def elapsed(self) -> float:
        """Seconds since the display was made."""
        return time.perf_counter() - self.t0

    def join(self, *parts: str) -> str:
        """``"NAME: a | b | ..."`` of the non-empty ``parts``."""
        return f"{self.name}: " + " | ".join(p for p in parts if p)

    def show(self, line: str, final: bool = False) -> None:
        """Redraw ``line`` on a terminal (cut at its width); elsewhere print it if ``final``."""
        if not self.enabled:
            return
        if self.tty:
            width = shutil.get_terminal_size((100, 20)).columns
            self.stream.write("\r" + line[: width - 1].ljust(width - 1))
        elif final:
            self.stream.write(line + "\n")
        self.stream.flush()

    def say(self, text: str, stamp: bool = False) -> None:
        """``"NAME: text"`` on a line of its own (``stamp``: ``"NAME: m:ss | text"``, the time so
        far first); one write, so lines from several threads do not interleave."""
        if self.enabled:
            line = self.join(clock(self.elapsed()), text) if stamp else self.join(text)
            self.stream.write(("\n" if self.tty else "") + line + "\n")
            self.stream.flush()

    def close(self) -> None:
        """End a redrawn line."""
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


class ProgressLogger:
    """A driver logger: one ``ProgressDisplay`` line per chunk on ``stream``, ``"LABEL: row R/N,
    X env steps/s | elapsed ETA left | loss L, greedy optimal O"`` (the run's own clock, its
    compile included), and a line when the run resumed from a checkpoint."""

    def __init__(self, label: str = "train", stream=None):
        self.label = label
        self.display = ProgressDisplay(label, stream, tty=False)

    @property
    def stream(self):
        """Where the lines go."""
        return self.display.stream

    def __call__(self, chunk: Chunk) -> None:
        if chunk.resumed_from and chunk.row_start == chunk.resumed_from:
            self.display.say(f"resumed from row {chunk.resumed_from}")
        left = eta(chunk.elapsed, chunk.rows_done - chunk.resumed_from, chunk.num_rows - chunk.resumed_from)
        loss = _finite_mean(chunk.metrics.loss[:, -1:])[0]
        optimal = _finite_mean(np.asarray(chunk.metrics.greedy_optimal[:, -1:], np.float64))[0]
        scores = f"loss {loss:.4g}, greedy optimal {optimal:.2f}"
        self.display.show(self.display.join(chunk_note(chunk), times(chunk.elapsed, left), scores), final=True)
