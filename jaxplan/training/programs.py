"""The one cache of compiled programs: every jitted program in jaxplan (training, evaluation,
map generation, walks) is made once per key here and kept while it is among the most recently
used ``CACHE_SIZE``; the XLA options a program is compiled with (``cpu_options``); and the
compiles and persistent-cache hits of a block of code (``compile_events``)."""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator

import jax

CACHE_SIZE = 32  # programs kept; the least recently used beyond this are dropped (and freed)

# XLA:CPU's MLIR fusion emitters off (``jax.jit``'s ``compiler_options``): for programs whose
# network has only small weight matrices (``networks.small_kernels``) the older elemental emitters
# compile faster, with bitwise the same outputs but for ``bias_mean``'s last bit
# (``tests/test_programs.py``); larger networks ran slower with them. ``JAXPLAN_XLA_DEFAULTS=1``
# compiles every program with XLA's defaults (a switch for a debugger and the bench), read when a
# program is made. Measured: docs/performance.md, "Compiler options".
ELEMENTAL_EMITTERS = {"xla_cpu_use_fusion_emitters": False}
# LLVM's -O1 in place of XLA:CPU's default -O2 (``xla_backend_optimization_level``), added to the
# elemental emitters for small networks on a fixed map without a dueling head
# (``loop.compiler_options``): a faster compile for a somewhat slower run, with bitwise the same
# outputs; a dueling head ran much slower and a random-map program rounded differently at -O1.
# ``JAXPLAN_XLA_DEFAULTS=1`` turns this off with the rest. Measured: docs/performance.md.
QUICK_LLVM = {"xla_backend_optimization_level": 1}
XLA_DEFAULTS_ENV = "JAXPLAN_XLA_DEFAULTS"

_PROGRAMS: OrderedDict[tuple, Callable] = OrderedDict()


@functools.cache
def _supported(options: tuple) -> bool:
    """Whether this jaxlib's compiler takes ``options`` (one tiny compile)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
    except Exception:  # noqa: BLE001 -- an option this XLA does not know: compile with its defaults
        return False
    return True


def cpu_options(options: dict) -> dict | None:
    """``options`` as ``jax.jit``'s ``compiler_options`` on the CPU backend where this XLA takes
    them; ``None`` (XLA's defaults) on other backends or with ``$JAXPLAN_XLA_DEFAULTS`` set."""
    if not options or os.environ.get(XLA_DEFAULTS_ENV, "") not in ("", "0"):
        return None
    if jax.default_backend() != "cpu" or not _supported(tuple(sorted(options.items()))):
        return None
    return dict(options)


def program(key: tuple, build: Callable[[], Callable]) -> Callable:
    """The program cached under ``key``, made by ``build()`` on first use (a jitted function:
    it compiles on its first call and keeps one executable per input shape)."""
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
    else:
        _PROGRAMS[key] = build()
        while len(_PROGRAMS) > CACHE_SIZE:
            _PROGRAMS.popitem(last=False)
    return _PROGRAMS[key]


def cached_keys() -> list[tuple]:
    """The keys of the programs held now, least recently used first."""
    return list(_PROGRAMS)


def clear() -> None:
    """Drop every cached program."""
    _PROGRAMS.clear()


_LOCAL = threading.local()
_LISTENING = False


def _on_duration(event: str, duration_secs: float, **kw: str | int) -> None:
    events = getattr(_LOCAL, "events", None)
    if events is not None and event.endswith("backend_compile_duration"):
        events.append({"fun": str(kw.get("fun_name", "?")), "seconds": float(duration_secs), "kind": "compile"})


def _on_event(event: str, **kw) -> None:
    events = getattr(_LOCAL, "events", None)
    if events is not None and event.endswith("compilation_cache/cache_hits"):
        events.append({"fun": "?", "seconds": 0.0, "kind": "cache_hit"})


@contextlib.contextmanager
def compile_events() -> Iterator[list[dict]]:
    """The XLA compiles (``{"fun", "seconds", "kind": "compile"}``) and persistent-cache hits
    (``kind: "cache_hit"``) of this thread inside the block, from ``jax.monitoring``."""
    global _LISTENING
    if not _LISTENING:
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _LISTENING = True
    events: list[dict] = []
    outer = getattr(_LOCAL, "events", None)
    _LOCAL.events = events
    try:
        yield events
    finally:
        _LOCAL.events = outer
        if outer is not None:
            outer.extend(events)
