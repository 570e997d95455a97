"""What every experiment shares: command-line helpers (from ``experiments.args``), the exit
codes, provenance, resumable cell files and progress with ETA (between cells and inside the runs,
on the one ``training.loggers.ProgressDisplay``).

An experiment (``compare``, ``sweep``, ``generalize``, ``bench``) keeps only its settings, its
cells and the assembly of its results; it trains through ``jaxplan.training.driver.train`` and
writes through ``jaxplan.training.files``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

from jaxplan.errors import UsageError, one_line
from jaxplan.experiments.args import (  # noqa: F401 (re-exported: the experiments' parser helpers)
    Parser,
    add_device_flags,
    add_jax_flags,
    int_at_least,
    integer,
    names,
    positive_int,
    probability,
)
from jaxplan.training.files import atomic_write
from jaxplan.training.loggers import Chunk, ProgressDisplay, chunk_note, eta, times

EXTRA_VERSIONS = ("chex", "matplotlib", "tensorboardX")  # beyond checkpoint.versions(): what drew the results

# --------------------------------------------------------------------------- command line
# The parser helpers live in ``experiments.args`` (light enough for ``jaxplan --help``); every
# experiment still imports them from here.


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

    def stale(self, wanted: set[str]) -> int:
        """Cell files in the folder that belong to other settings."""
        return sum(1 for p in self.folder.glob("*.json") if p.name not in wanted) if self.folder.is_dir() else 0


# --------------------------------------------------------------------------- progress


class Progress(ProgressDisplay):
    """Progress over an experiment's cells, weighted by each cell's estimated cost, and inside
    the run of the current cell (``logger()`` is a driver logger: rows done, env steps/s): the
    one ``ProgressDisplay`` (``say``, ``close`` and the stream are its).

    On a terminal one line is redrawn; otherwise one line per finished cell and per chunk.
    """

    def __init__(self, name: str, costs: list[float], stream=None, enabled: bool = True, tty: bool | None = None):
        super().__init__(name, stream, enabled, tty)
        self.total = sum(costs) or 1.0
        self.cells = len(costs)
        self.done = 0
        self.done_cost = 0.0
        self.current: tuple[str, float] | None = None  # (label, cost) of the cell in flight
        self.fraction = 0.0  # of the cell in flight
        self.count = 1  # cells in flight
        self.note = ""

    def _done(self) -> float:
        """Cost done so far, the cell in flight's fraction included."""
        return self.done_cost + (self.current[1] * self.fraction if self.current else 0.0)

    def eta(self) -> float:
        """Seconds left, from the cost done so far."""
        return eta(self.elapsed(), self._done(), self.total)

    def line(self) -> str:
        """``name: [####....] k/n cells | elapsed ETA left | note | label`` (the note first: it is what moves)."""
        filled = int(round(24 * self._done() / self.total))
        bar = f"[{'#' * filled}{'.' * (24 - filled)}] {self.done}/{self.cells} cells"
        label = self.current[0] if self.current else ""
        return self.join(bar, times(self.elapsed(), self.eta()), self.note, label)

    def _show(self, final: bool = False) -> None:
        self.show(self.line(), final)

    def start(self, label: str, cost: float = 1.0, note: str = "", cells: int = 1) -> None:
        """A unit of work starts: ``cells`` cells of ``cost`` in all (``note``: e.g. "compiling")."""
        self.current, self.fraction, self.note, self.count = (label, cost), 0.0, note, cells
        self._show()

    def logger(self) -> Callable[[Chunk], None]:
        """A driver logger that moves the bar inside the current cell's run."""

        def log(chunk: Chunk) -> None:
            self.fraction = chunk.rows_done / max(chunk.num_rows, 1)
            self.note = chunk_note(chunk)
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
