"""Process-level JAX settings for the entry points (scripts, CLI), never applied on import."""

from __future__ import annotations

import os
import warnings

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
