"""Process-level JAX settings for the entry points (scripts, CLI), never applied on import:
CPU devices and the persistent compilation cache; and the accounting of compiles."""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Iterator

ENV_VAR = "JAXPLAN_CPU_DEVICES"


def use_cpu_devices(n: int | None = None) -> int:
    """Split the host CPU into ``n`` XLA devices so that ``jaxplan.train`` shards seeds over them.

    One XLA CPU device barely uses a second core for these small vmapped programs; one
    device per core runs the seed shards in parallel. ``n`` defaults to ``$JAXPLAN_CPU_DEVICES``
    or the number of cores; 1 leaves JAX as it is. Must run before JAX's first computation;
    afterwards it warns and changes nothing. Returns the device count requested.
    """
    import jax
    from jax._src import xla_bridge

    if n is None:
        n = int(os.environ.get(ENV_VAR, os.cpu_count() or 1))
    if n <= 1:
        return 1
    if xla_bridge.backends_are_initialized():
        warnings.warn(f"use_cpu_devices({n}): JAX has already started; keeping its devices", stacklevel=2)
        return jax.local_device_count()
    jax.config.update("jax_num_cpu_devices", n)
    return n


CACHE_ENV_VAR = "JAXPLAN_CACHE_DIR"


def default_cache_dir() -> str:
    """``$JAXPLAN_CACHE_DIR``, else ``~/.cache/jaxplan/xla``."""
    return os.environ.get(CACHE_ENV_VAR) or os.path.join(os.path.expanduser("~"), ".cache", "jaxplan", "xla")


def use_compilation_cache(cache_dir: str | None = None, min_compile_s: float = 1.0) -> str:
    """Keep compiled programs in JAX's persistent cache at ``cache_dir`` (default
    ``default_cache_dir()``), for those that took at least ``min_compile_s`` to compile."""
    import jax

    cache_dir = cache_dir or default_cache_dir()
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
    return cache_dir


def setup_jax(workers: int, cache_dir: str | None = None, cache: bool = True) -> list:
    """The persistent compilation cache (unless ``cache`` is off) and ``workers`` CPU devices,
    before JAX's first computation (if JAX already runs, what is there). Returns the devices."""
    import jax

    if cache:
        use_compilation_cache(cache_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        use_cpu_devices(workers)
    return jax.devices()[:workers]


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
    import jax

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
