"""Where the suite's time goes: XLA compiles and tracing per test, from ``jax.monitoring``.

On when ``$JAXPLAN_COMPILE_PROBE`` names a file prefix (``conftest.py`` registers it then), e.g.
``JAXPLAN_COMPILE_PROBE=/tmp/probe/run make test``. Each test process appends to
``PREFIX.<worker>.tests.tsv`` one line per test (node id, wall seconds, XLA compile seconds,
compiles, compiles of at least ``BIG_S``, trace and lowering seconds) and to
``PREFIX.<worker>.programs.tsv`` one line per compile of at least ``BIG_S`` (node id, the
program's name, seconds). Compiles in child processes (the CLI, bench and comparison tests) are
not seen. ``python tests/compile_probe.py PREFIX`` sums the files per test file and per program.
"""

from __future__ import annotations

import collections
import glob
import os
import sys
import time
from pathlib import Path

import pytest

PROBE_ENV = "JAXPLAN_COMPILE_PROBE"
BIG_S = 0.5  # seconds: a compile at least this long is listed by name


class Probe:
    """A pytest plugin: one ``jax.monitoring`` listener, a line per test and per large compile."""

    def __init__(self, prefix: str):
        import jax

        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        self.tests = open(f"{prefix}.{worker}.tests.tsv", "a")  # noqa: SIM115 -- open for the session
        self.programs = open(f"{prefix}.{worker}.programs.tsv", "a")  # noqa: SIM115
        self.totals: collections.Counter = collections.Counter()
        self.current = ""
        jax.monitoring.register_event_duration_secs_listener(self._on_duration)

    def _on_duration(self, event: str, duration: float, **kw) -> None:
        if event.endswith("backend_compile_duration"):
            self.totals["compile_s"] += duration
            self.totals["compiles"] += 1
            if duration >= BIG_S:
                self.totals["big"] += 1
                self.programs.write(f"{self.current}\t{kw.get('fun_name', '?')}\t{duration:.2f}\n")
        elif event.endswith(("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration")):
            self.totals["trace_s"] += duration

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.current = item.nodeid
        before, t0 = dict(self.totals), time.perf_counter()
        yield
        d = {k: self.totals[k] - before.get(k, 0) for k in ("compile_s", "compiles", "big", "trace_s")}
        wall = time.perf_counter() - t0
        self.tests.write(
            f"{item.nodeid}\t{wall:.2f}\t{d['compile_s']:.2f}\t{d['compiles']}\t{d['big']}\t{d['trace_s']:.2f}\n"
        )
        self.tests.flush()
        self.programs.flush()


def summarize(prefix: str) -> str:
    """Per test file and per program name, the sums of every worker's files under ``prefix``."""
    files: collections.defaultdict = collections.defaultdict(lambda: [0.0, 0.0, 0, 0.0])
    total = [0.0, 0.0, 0, 0, 0.0]
    for path in glob.glob(f"{prefix}.*.tests.tsv"):
        for line in Path(path).read_text().splitlines():
            node, wall, comp, n, big, trace = line.split("\t")
            f = files[node.split("::")[0]]
            f[0] += float(wall)
            f[1] += float(comp)
            f[2] += int(n)
            f[3] += float(trace)
            for i, v in enumerate((float(wall), float(comp), int(n), int(big), float(trace))):
                total[i] += v
    progs: collections.defaultdict = collections.defaultdict(lambda: [0.0, 0])
    for path in glob.glob(f"{prefix}.*.programs.tsv"):
        for line in Path(path).read_text().splitlines():
            _, name, seconds = line.split("\t")
            progs[name][0] += float(seconds)
            progs[name][1] += 1
    out = [
        f"tests' wall {total[0]:.0f} s, XLA compiles {total[1]:.0f} s ({total[2]} compiles, {total[3]} of"
        f" >= {BIG_S} s), tracing and lowering {total[4]:.0f} s",
        "",
        "wall_s compile_s compiles trace_s file",
    ]
    out += [
        f"{w:6.1f} {c:9.1f} {n:8d} {t:7.1f} {k}" for k, (w, c, n, t) in sorted(files.items(), key=lambda x: -x[1][0])
    ]
    out += ["", "compile_s count program (compiles >= BIG_S)"]
    out += [f"{s:9.1f} {n:5d} {k}" for k, (s, n) in sorted(progs.items(), key=lambda x: -x[1][0])[:25]]
    return "\n".join(out)


if __name__ == "__main__":
    print(summarize(sys.argv[1]))
