"""How much memory a run's carry takes, estimated before anything compiles, and the check that
refuses a run the machine cannot hold.

The estimate per seed: the replay buffer (``buffer_size`` transitions of two observations, an
action, a reward and a flag; with PQN one rollout of ``num_envs * rollout_steps`` transitions and
their targets), the network's parameters times the copies the carry holds (online, target, the
optimizer's moments, the kept best), a sampled batch with its activations, and the tables the
rows are scored against (V*, Q*, BFS distances: of the map, or of each validation map on random
maps). It leaves out XLA's own temporaries, so it is close to a floor: a run refused by it could
not run, a run it passes may still be tight.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from jaxplan.config import Config

F32 = 4  # bytes
# Copies of the parameters in the carry besides the online ones, by optimizer: the target network
# plus the optimizer's moments (adam two, rmsprop one, sgd none).
PARAM_COPIES = {"adam": 3, "rmsprop": 2, "sgd": 1}
# Bytes per map cell held for scoring (the fixed map's, or each validation map's on random maps):
# the cells, their BFS distances and V* (int8 + int32 + float32), and Q* (four float32 values).
MAP_CELL_BYTES = 1 + 4 + 4 + 4 * F32


@functools.lru_cache(maxsize=64)
def param_count(config: Config) -> int:
    """Parameters of ``config``'s network (shapes only: nothing is allocated)."""
    from jaxplan.training.parts import parts

    p = parts(config)
    shapes = jax.eval_shape(p.network.init, jax.random.key(0), jnp.zeros(p.obs_shape))
    return sum(math.prod(x.shape) for x in jax.tree.leaves(shapes))


def bytes_per_seed(config: Config) -> dict[str, int]:
    """The estimate's parts for one seed, in bytes: ``replay`` (PQN: ``rollout``), ``params`` (every copy),
    ``batch`` and ``maps`` (the map's V*/Q* tables; on random maps the validation maps')."""
    from jaxplan.training.parts import parts

    obs = math.prod(parts(config).obs_shape)
    # obs, next_obs (float32), action, reward, terminated; done for n-step returns, a priority
    transition = 2 * obs * F32 + 4 + 4 + 1 + int(config.n_step > 1) + F32 * int(config.prioritized)
    copies = PARAM_COPIES[config.optimizer] - int(config.pqn)  # PQN has no target network
    params = param_count(config) * F32 * (1 + copies + int(config.keep_best))
    widths = sum(config.hidden) + obs
    rows = config.rollout_size // config.minibatches if config.pqn else config.batch_size
    batch = rows * (transition + 2 * widths * F32)  # the gathered batch, activations
    h, w = config.map_shape
    maps = (config.num_eval_maps if config.random_maps else 1) * h * w * MAP_CELL_BYTES
    if config.pqn:  # no buffer: one rollout and its Q(lambda) targets
        return {"rollout": config.rollout_size * (transition + F32), "params": params, "batch": batch, "maps": maps}
    return {"replay": config.buffer_size * transition, "params": params, "batch": batch, "maps": maps}


def machine_bytes(devices: Sequence) -> int:
    """Memory the devices hold together: the host's RAM for CPU devices (they share it), else the
    sum of each accelerator's limit (``memory_stats``); 0 when unknown."""
    if not devices or devices[0].platform == "cpu":
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            return 0
    total = 0
    for d in devices:
        stats = d.memory_stats() or {}
        total += int(stats.get("bytes_limit", 0))
    return total


def _size(n: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def memory_problems(config: Config, seeds: int, devices: Sequence, available: int | None = None) -> list[str]:
    """A 'memory: ...; rule; fix' problem when ``seeds`` runs of ``config`` cannot fit in the
    devices' memory (``available`` bytes, default ``machine_bytes(devices)``); else ``[]``."""
    available = machine_bytes(devices) if available is None else available
    parts = bytes_per_seed(config)
    per_seed = sum(parts.values())
    need = per_seed * seeds
    if not available or need <= available:
        return []
    fits = available // per_seed
    detail = ", ".join(f"{k} {_size(v)}" for k, v in parts.items() if v)
    if fits >= 1:
        fix = f"at most {fits} seed{'s' if fits > 1 else ''} (--seeds {fits})"
    elif "rollout" in parts and parts["rollout"] >= parts["params"]:
        fix = f"num_envs={max(1, config.num_envs * available // (2 * per_seed * seeds))} or lower"
    elif parts.get("replay", 0) >= parts["params"]:
        slots = max(1, config.buffer_size * available // (2 * per_seed * seeds))
        fix = f"buffer_size={slots} or lower"
    else:
        fix = f"narrower layers than hidden={','.join(map(str, config.hidden))}"
    return [
        f"memory: about {_size(need)} for {seeds} seeds ({_size(per_seed)} per seed: {detail}), more than"
        f" the {_size(available)} of this machine; rule: a run's carry fits in memory; fix: {fix}"
    ]
