"""The XLA options jaxplan compiles its programs with, and the compiles of a block of code.

- ``compiler_options(config)``: ``jax.jit``'s ``compiler_options`` for a config's programs
  (XLA:CPU's elemental emitters for networks of small weight matrices, LLVM's -O1 on top for a
  fixed map without a dueling head), ``None`` for XLA's defaults. ``cpu_options`` applies the
  backend, the probe for options this XLA does not know and the ``JAXPLAN_XLA_DEFAULTS`` switch.
- ``compile_events()``: the XLA compiles and persistent-cache hits inside a ``with`` block, read
  from ``jax.monitoring`` (the experiments report them per cell).

The options change how long a compile and a run take, never what a program computes but for
the last bit of ``bias_mean`` (``tests/test_programs.py``). Measured: docs/performance.md,
"Compiler options".
"""

from __future__ import annotations

import contextlib
import functools
import threading
from collections.abc import Iterator

import jax
import jax.numpy as jnp

from jaxplan.agents.heads import switch_on
from jaxplan.agents.networks import small_kernels
from jaxplan.config import Config
from jaxplan.training.parts import parts

# XLA:CPU's MLIR fusion emitters off (``jax.jit``'s ``compiler_options``): for programs whose
# network has only small weight matrices (``networks.small_kernels``) the older elemental emitters
# compile faster, with bitwise the same outputs but for ``bias_mean``'s last bit
# (``tests/test_programs.py``); larger networks ran slower with them. ``JAXPLAN_XLA_DEFAULTS=1``
# compiles every program with XLA's defaults (a switch for a debugger and the bench), read when a
# program is made. Measured: docs/performance.md, "Compiler options".
ELEMENTAL_EMITTERS = {"xla_cpu_use_fusion_emitters": False}
# LLVM's -O1 in place of XLA:CPU's default -O2 (``xla_backend_optimization_level``), added to the
# elemental emitters for small networks on a fixed map without a dueling head
# (``compiler_options``): a faster compile for a somewhat slower run, with bitwise the same
# outputs; a dueling head ran much slower and a random-map program rounded differently at -O1.
# ``JAXPLAN_XLA_DEFAULTS=1`` turns this off with the rest. Measured: docs/performance.md.
QUICK_LLVM = {"xla_backend_optimization_level": 1}
XLA_DEFAULTS_ENV = "JAXPLAN_XLA_DEFAULTS"

# --------------------------------------------------------------------------- compiler options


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
    if not options or switch_on(XLA_DEFAULTS_ENV):
        return None
    if jax.default_backend() != "cpu" or not _supported(tuple(sorted(options.items()))):
        return None
    return dict(options)


@functools.lru_cache(maxsize=64)
def small_network(config: Config) -> bool:
    """Whether ``config``'s network (``parts.parts(config).network``) has only small weight
    matrices (``networks.small_kernels``): read from its parameters' shapes (``jax.eval_shape``,
    nothing compiles). Cached: configs are frozen."""
    p = parts(config)
    return small_kernels(jax.eval_shape(p.network.init, jax.random.key(0), jnp.zeros(p.obs_shape)))


def compiler_options(config: Config) -> dict | None:
    """``jax.jit``'s ``compiler_options`` for ``config``'s programs: for a network of small weight
    matrices only (``small_network``) XLA:CPU's elemental emitters, and LLVM's -O1 on a fixed map
    without a dueling head (faster compiles, the same outputs; ``ELEMENTAL_EMITTERS`` and
    ``QUICK_LLVM``), else ``None`` (XLA's defaults). Pass them to your own ``jax.jit`` of
    ``loop.make_train(config)`` to compile it as the driver does."""
    if not small_network(config):
        return None
    quick = {} if config.dueling or config.random_maps else QUICK_LLVM
    return cpu_options(ELEMENTAL_EMITTERS | quick)


# --------------------------------------------------------------------------- compile accounting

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
    (``kind: "cache_hit"``) of this thread inside the block, from ``jax.monitoring``. A lookup
    that hits the cache is a ``compile`` event too (JAX times the lookup as the compile)."""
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
