"""Greedy evaluation of trained agents, every seed at once, on the host: a batched state on its
own map (or validation maps) or on another map of the same shape (``evaluate_seeds``), a
``TrainResult`` (``evaluate_result``), every seed's network scored on a batch of maps (held-out
sets: ``score_seeds_on_maps``) or on its own maps (``score_seeds_on_own_maps``), plus a
random-policy baseline. The traced one-seed functions they compile are ``loop.evaluate_state``
and ``loop.evaluate_params_on_maps``.

Every program here is compiled once per config (``programs.program``) and reused.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan import moved, planning
from jaxplan.config import Config
from jaxplan.env.types import EnvParams
from jaxplan.training import loop
from jaxplan.training.driver import loop_program
from jaxplan.training.exported import stored_program
from jaxplan.training.lanes import pad_lanes, padded_lanes, resolve_devices, trim_lanes
from jaxplan.training.state import TrainResult, TrainState

EVAL_CHUNK = 200  # maps scored per compiled call (a network forward on every cell of each map)


def evaluate_seeds(config: Config, state: TrainState, env_params: EnvParams | None = None, devices=None):
    """Greedy evaluation of every seed of a batched ``state`` (leading seed axis S), compiled
    through the driver: ``(Evaluation (S,), q_table (S, H, W, 4))``, as ``loop.evaluate_state``
    gives it per seed (on random-map configs: means over the validation maps, Q (S, M, H, W, 4)).
    ``env_params`` (one map, or one per seed) evaluates on another map of the same shape instead."""
    devices = resolve_devices(1 if devices is None else devices)
    seeds = int(np.shape(state.env_steps)[0])
    if env_params is None:
        args: tuple = (state,)
        fn = loop_program(config, "evaluate", devices)
    else:
        shape = tuple(env_params.cells.shape[-2:])
        if shape != tuple(config.map_shape):
            raise ValueError(
                f"map: shape {shape} differs from the model's {tuple(config.map_shape)}; rule: evaluate on a map"
                " of the same shape"
            )
        if env_params.cells.ndim == 2:
            env_params = jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds, *jnp.shape(x))), env_params)
        args = (loop.policy_params(state), env_params)  # keep_best: the best row's network
        fn = loop_program(config, "evaluate_on", devices)
    return trim_lanes(fn(*pad_lanes(args, padded_lanes(seeds, devices))), seeds, devices)


def evaluate_result(config: Config, result: TrainResult) -> planning.Evaluation:
    """Greedy evaluation of every seed's final network in ``result`` (leading seed axis S):
    ``Evaluation`` with (S,) fields (``evaluate_seeds`` of its state)."""
    return evaluate_seeds(config, result.state)[0]


def _scores(config: Config, params, maps: EnvParams):
    ev, _ = loop.evaluate_params_on_maps(config, params, maps)
    return ev.success, ev.hit_hazard, ev.length


def _outcomes(success, hazard, length) -> dict[str, np.ndarray]:
    return {
        "success": np.asarray(success, bool),
        "hazard": np.asarray(hazard, bool),
        "length": np.asarray(length, np.int32),
    }


def score_seeds_on_maps(config: Config, params, maps: EnvParams, gallery: Sequence[int] = ()) -> dict[str, Any]:
    """Greedy walks of every seed's network (``params`` with a leading seed axis S) on every map
    of a batch (``maps``: M leading, shared by every seed), on the host.

    Returns numpy arrays (S, M): ``success``, ``hazard``, ``length`` (moves, H*W when the walk
    never ends); and ``paths``: per seed, per ``gallery`` map, the greedy path ((L+1, 2) lists).
    Maps are scored ``EVAL_CHUNK`` at a time (one compiled program), which bounds memory.
    """
    m = int(maps.cells.shape[0])
    chunk = min(EVAL_CHUNK, m)

    def build():
        return jax.jit(jax.vmap(lambda p, sub: _scores(config, p, sub), (0, None)))

    score_fn = stored_program(("scores_on_maps", config.static_key(), chunk), build)
    padded = -(-m // chunk) * chunk
    if padded != m:  # repeat the last map; its results are dropped
        maps = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], padded - m, axis=0)]), maps)
    parts = []
    for i in range(0, padded, chunk):
        sub = jax.tree.map(lambda x, i=i: x[i : i + chunk], maps)
        parts.append(jax.device_get(score_fn(params, sub)))
    out: dict[str, Any] = _outcomes(*(np.concatenate([p[k] for p in parts], axis=1)[:, :m] for k in range(3)))
    out["paths"] = [[] for _ in range(out["success"].shape[0])]
    if gallery:

        def walks(p, sub):
            q = jax.vmap(lambda mm: loop.q_values(config, p, mm))(sub)
            w = jax.vmap(planning.greedy_rollout)(q, sub)
            return w.path, w.length

        def walk_build():
            return jax.jit(jax.vmap(walks, in_axes=(0, None)))

        idx = np.asarray(list(gallery), np.int32)
        walk_fn = stored_program(("walks_on_maps", config.static_key()), walk_build)
        path, plen = jax.device_get(walk_fn(params, jax.tree.map(lambda x: x[idx], maps)))
        out["paths"] = [[path[s, g, : int(plen[s, g]) + 1].tolist() for g in range(len(idx))] for s in range(len(path))]
    return out


def score_seeds_on_own_maps(config: Config, params, maps: EnvParams) -> dict[str, np.ndarray]:
    """Greedy walks of seed s's network on seed s's own maps (``params`` and ``maps``: S leading,
    M maps per seed): numpy arrays (S, M) ``success``, ``hazard``, ``length``, as in
    ``score_seeds_on_maps``."""
    fn = stored_program(
        ("scores_own_maps", config.static_key()), lambda: jax.jit(jax.vmap(lambda p, m: _scores(config, p, m)))
    )
    return _outcomes(*jax.device_get(fn(params, maps)))


def random_walks(maps: EnvParams, walks: int, max_steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A uniform random policy from each map's start (``planning.random_rollout``): (walks, M)
    ``success``, ``hazard``, ``length`` (moves until the goal or a hazard, ``max_steps`` if neither)."""

    def build():
        def walk(k, m):
            w = planning.random_rollout(k, m, max_steps=max_steps)
            return w.reached_goal, w.hit_hazard, w.length

        return jax.jit(jax.vmap(jax.vmap(walk, in_axes=(0, 0)), in_axes=(0, None)))

    keys = jax.random.split(jax.random.key(seed), (walks, maps.cells.shape[0]))
    return _outcomes(*jax.device_get(stored_program(("random_walks", int(max_steps)), build)(keys, maps)))


def __getattr__(name: str) -> Any:
    """The names renamed in 0.2.0 (``evaluate``, ``evaluate_on_maps``, ``evaluate_own_maps``),
    with a ``DeprecationWarning``."""
    return moved.moved_name(__name__, name)
