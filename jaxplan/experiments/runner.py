"""What every experiment shares: command-line helpers, JAX set-up, provenance, resumable cell
files, progress with ETA (between cells and inside the runs) and compile accounting.

An experiment (``compare``, ``sweep``, ``generalize``, ``bench``) keeps only its settings, its
cells and the assembly of its results; it trains through ``jaxplan.training.driver.train`` and
writes through ``jaxplan.training.files``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

from jaxplan.errors import UsageError, one_line
from jaxplan.report.format import clock
from jaxplan.training.files import atomic_write
from jaxplan.training.loggers import Chunk
from jaxplan.training.runtime import default_device_count

EXTRA_VERSIONS = ("chex", "matplotlib", "tensorboardX")  # beyond checkpoint.versions(): what drew the results

# --------------------------------------------------------------------------- command line


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer (``_`` allowed) of at least ``lo``."""

    def parse(text: str) -> int:
        try:
            value = int(text.replace("_", ""))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value} is below the minimum {lo}")
        return value

    parse.__name__ = f"integer >= {lo}"
    return parse


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{value} is not a probability in [0, 1)")
    return value


def names(values, flag: str, allowed=None, aliases=None) -> tuple[str, ...]:
    """A list of names from a flag (``a,b`` or ``a b``) or a spec file (a list or a string), with
    ``aliases`` resolved; a ``UsageError`` for an empty list, a name twice or one not ``allowed``."""
    values = [values] if isinstance(values, str) else values
    if not isinstance(values, (list, tuple)) or not all(isinstance(v, str) for v in values):
        raise UsageError(f"{flag}: {values!r}; rule: a list of names")
    out = [(aliases or {}).get(p.strip(), p.strip()) for v in values for p in v.split(",") if p.strip()]
    if not out:
        raise UsageError(f"{flag}: empty; rule: at least one name")
    for name in out:
        if allowed is not None and name not in allowed:
            raise UsageError(f"{flag}: {name!r} is unknown; rule: a comma list among {', '.join(allowed)}")
        if out.count(name) > 1:
            raise UsageError(f"{flag}: {name!r} is listed twice")
    return tuple(out)


def add_device_flags(p: argparse.ArgumentParser, workers: int | None = None) -> None:
    """``--workers`` (default ``runtime.default_device_count()``: one CPU device per core),
    ``--cache-dir`` and ``--no-cache`` (the persistent compilation cache is on by default)."""
    workers = default_device_count() if workers is None else workers
    p.add_argument(
        "--workers", type=int_at_least(1), default=workers, help=f"CPU devices to use (default {workers}: one per core)"
    )
    p.add_argument("--cache-dir", default=None, help="JAX persistent compilation cache (default ~/.cache/jaxplan/xla)")
    p.add_argument("--no-cache", action="store_true", help="no persistent compilation cache (a cold run)")


def add_jax_flags(p: argparse.ArgumentParser, workers: int | None = None) -> None:
    """``add_device_flags`` and ``--logdir``, shared by the experiments."""
    add_device_flags(p, workers)
    p.add_argument("--logdir", default=None, help="also write TensorBoard event files and metrics.csv per run here")


def run_main(prog: str, parse: Callable[[], Any], run: Callable[[Any], int], interrupted: str = "") -> int:
    """``run(parse())`` with the experiments' exit codes: 0 done, 2 bad input (one line on
    stderr, nothing written), 130 interrupted (``interrupted`` says how to resume)."""
    try:
        settings = parse()
    except SystemExit as e:  # argparse: --help (0) or a usage error (2, already printed)
        return e.code if isinstance(e.code, int) else 2
    except (UsageError, ValueError) as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    try:
        return run(settings)
    except UsageError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted{'; ' + interrupted if interrupted else ''}", file=sys.stderr)
        return 130


# --------------------------------------------------------------------------- provenance


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def provenance(devices: list | None = None) -> dict:
    """Versions, device, host and git commit of this run, for its results file."""
    import jax

    from jaxplan.training.checkpoint import versions as core_versions

    versions: dict[str, Any] = dict(core_versions())
    for pkg in EXTRA_VERSIONS:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "versions": versions,
        "device": str(jax.devices()[0]),
        "devices": [str(d) for d in jax.devices()],
        "devices_used": [str(d) for d in (devices or jax.devices())],
        "platform": jax.default_backend(),
        "host": {"machine": platform.machine(), "system": platform.system(), "cpu_count": os.cpu_count()},
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
    }


# --------------------------------------------------------------------------- cell files


def identity_hash(identity: dict, length: int = 20) -> str:
    """A short sha256 of a cell's identity (everything its results depend on)."""
    blob = json.dumps(identity, sort_keys=True, default=lambda v: list(v) if isinstance(v, tuple) else str(v))
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


class CellStore:
    """One JSON file per finished cell in ``folder``, written atomically when the cell is done,
    so an interrupted experiment reruns only what is missing. A file counts only when it is
    complete, carries the cell's hash (so changed settings make new cells instead of mixing old
    results in) and passes ``valid``; others in the folder are stale and never read."""

    def __init__(self, folder: str | os.PathLike, indent: int | None = None):
        self.folder = Path(folder)
        self.indent = indent

    def load(self, name: str, hash_: str, valid: Callable[[dict], bool] = lambda data: True) -> dict | None:
        """The results of the cell in file ``name``, or None."""
        try:
            data = json.loads((self.folder / name).read_text())
        except (OSError, ValueError):
            return None
        ok = isinstance(data, dict) and data.get("complete") is True and data.get("hash") == hash_
        return data if ok and valid(data) else None

    def save(self, name: str, hash_: str, data: dict) -> None:
        """Write a finished cell (marked complete, with its hash)."""
        doc = {**data, "hash": hash_, "complete": True, "written": time.strftime("%Y-%m-%dT%H:%M:%S")}
        separators = None if self.indent is not None else (",", ":")
        text = json.dumps(doc, indent=self.indent, separators=separators, default=lambda v: list(v))
        atomic_write(self.folder / name, text)

    def stale(self, names: set[str]) -> int:
        """Cell files in the folder that belong to other settings."""
        return sum(1 for p in self.folder.glob("*.json") if p.name not in names) if self.folder.is_dir() else 0


# --------------------------------------------------------------------------- progress


class Progress:
    """Progress over an experiment's cells, weighted by each cell's estimated cost, and inside
    the run of the current cell (``logger()`` is a driver logger: rows done, env steps/s).

    On a terminal one line is redrawn; otherwise one line per finished cell and per chunk.
    """

    def __init__(self, name: str, costs: list[float], stream=None, enabled: bool = True, tty: bool | None = None):
        self.name = name
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.total = sum(costs) or 1.0
        self.cells = len(costs)
        self.done = 0
        self.done_cost = 0.0
        self.current: tuple[str, float] | None = None  # (label, cost) of the cell in flight
        self.fraction = 0.0  # of the cell in flight
        self.count = 1  # cells in flight
        self.note = ""
        self.t0 = time.perf_counter()

    def eta(self) -> float:
        """Seconds left, from the cost done so far."""
        done = self.done_cost + (self.current[1] * self.fraction if self.current else 0.0)
        elapsed = time.perf_counter() - self.t0
        return elapsed / done * (self.total - done) if done > 0 else math.inf

    def line(self) -> str:
        """``name: [####....] k/n cells | elapsed ETA | note | label`` (the note first: it is what moves)."""
        done = self.done_cost + (self.current[1] * self.fraction if self.current else 0.0)
        filled = int(round(24 * done / self.total))
        head = f"{self.name}: [{'#' * filled}{'.' * (24 - filled)}] {self.done}/{self.cells} cells"
        head += f" | {clock(time.perf_counter() - self.t0)} ETA {clock(self.eta())}"
        label = self.current[0] if self.current else ""
        return head + "".join(f" | {part}" for part in (self.note, label) if part)

    def _show(self, final: bool = False) -> None:
        if not self.enabled:
            return
        if self.tty:
            width = shutil.get_terminal_size((100, 20)).columns
            self.stream.write("\r" + self.line()[: width - 1].ljust(width - 1))
        elif final:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def say(self, text: str) -> None:
        """A message line of its own."""
        if self.enabled:
            self.stream.write(("\n" if self.tty else "") + f"{self.name}: {text}\n")
            self.stream.flush()

    def start(self, label: str, cost: float = 1.0, note: str = "", cells: int = 1) -> None:
        """A unit of work starts: ``cells`` cells of ``cost`` in all (``note``: e.g. "compiling")."""
        self.current, self.fraction, self.note, self.count = (label, cost), 0.0, note, cells
        self._show()

    def logger(self) -> Callable[[Chunk], None]:
        """A driver logger that moves the bar inside the current cell's run."""

        def log(chunk: Chunk) -> None:
            self.fraction = chunk.rows_done / max(chunk.num_rows, 1)
            self.note = f"row {chunk.rows_done}/{chunk.num_rows}, {chunk.steps_per_s:,.0f} env steps/s"
            self._show(final=True)

        return log

    def finish(self, note: str = "") -> None:
        """The current unit is done: ``note`` says how it went."""
        if self.current is not None:
            self.done_cost += self.current[1]
        self.done += self.count
        self.fraction, self.note = 0.0, note
        self._show(final=True)
        self.current = None

    def close(self) -> None:
        """End the redrawn line."""
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
