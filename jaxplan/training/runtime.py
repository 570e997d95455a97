"""Process-level JAX settings for the entry points (scripts, CLI, ``make`` targets), never
applied on import or by the library: CPU devices (one per core by default) and the persistent
compilation cache (on by default, ``~/.cache/jaxplan/xla``); and the accounting of compiles.

``jaxplan.train`` and the driver use the devices JAX has (every local device, or ``devices=``);
a library caller who wants the CPU split calls ``use_cpu_devices()`` before any JAX work."""

from __future__ import annotations

import os
import warnings

ENV_VAR = "JAXPLAN_CPU_DEVICES"


def default_device_count() -> int:
    """The CPU devices the entry points (CLI, ``make`` targets, experiment scripts) start:
    ``$JAXPLAN_CPU_DEVICES``, else one per core (``os.cpu_count()``). On the 2-core machine this
    was measured on, the ``paper`` preset at 256 seeds ran fastest on 2 devices (1.9x one device;
    4 devices ran 0.88x the speed of 2; ``make bench``), and the 64x64 MLPs at 64 seeds 1.7-2.0x."""
    value = os.environ.get(ENV_VAR)
    if value:
        try:
            n = int(value)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"{ENV_VAR}: {value!r}; rule: a positive integer (CPU devices); fix: unset it or set 1")
        return n
    return os.cpu_count() or 1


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
        n = default_device_count()
    if n <= 1:
        return 1
    if xla_bridge.backends_are_initialized():
        warnings.warn(f"use_cpu_devices({n}): JAX has already started; keeping its devices", stacklevel=2)
        return jax.local_device_count()
    jax.config.update("jax_num_cpu_devices", n)
    return n


CACHE_ENV_VAR = "JAXPLAN_CACHE_DIR"
EXPORTED_SUBDIR = "exported"  # the traced programs' folder inside the cache folder


def default_cache_dir() -> str:
    """``$JAXPLAN_CACHE_DIR``, else JAX's own ``$JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/jaxplan/xla``."""
    home = os.path.join(os.path.expanduser("~"), ".cache", "jaxplan", "xla")
    return os.environ.get(CACHE_ENV_VAR) or os.environ.get("JAX_COMPILATION_CACHE_DIR") or home


def use_compilation_cache(cache_dir: str | None = None, min_compile_s: float = 0.0) -> str:
    """Keep compiled programs in JAX's persistent cache at ``cache_dir`` (default
    ``default_cache_dir()``), every program by default (``min_compile_s`` 0: the ``paper``
    preset's trainer loads in well under a second where it compiles in several), and the
    driver's traced programs in ``<cache_dir>/exported`` (``exported.use_store``: a later
    process skips tracing too)."""
    import jax

    from jaxplan.training import exported

    cache_dir = cache_dir or default_cache_dir()
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    exported.use_store(os.path.join(cache_dir, EXPORTED_SUBDIR))
    return cache_dir


def setup_jax(workers: int | None = None, cache_dir: str | None = None, cache: bool = True) -> list:
    """The entry points' process settings, before JAX's first computation: the persistent
    compilation cache (unless ``cache`` is off) and ``workers`` CPU devices (default
    ``default_device_count()``). Once JAX runs (a caller that already computed, a test process),
    what is there is kept: neither is applied. Returns the devices to use."""
    import jax
    from jax._src import xla_bridge

    workers = default_device_count() if workers is None else workers
    if not xla_bridge.backends_are_initialized():
        if cache:
            use_compilation_cache(cache_dir)
        use_cpu_devices(workers)
    return jax.devices()[:workers]
