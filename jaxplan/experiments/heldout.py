"""Held-out maps for the generalization experiment, and the statistics of scoring on them.

The held-out set of a size: ``n`` maps from ``jax.vmap(random_params)`` with ``split="test"``
(only (start, goal) pairs reserved by ``generator.held_out_pair``; the training split never uses
one, so no training map can equal a test map) from the fixed key ``TEST_SEED``, with the
trainer's generator settings: a ``jaxplan.env.mapset.MapSet``, saved as ``HxW.npz`` (cells,
start, goal, BFS length, how it was made) and ``HxW.txt`` (ASCII maps) so others can score on
the same maps (``load_maps``). Agents are scored with ``jaxplan.training.evaluation``; here are
the per-seed rates with bootstrap intervals, overall and by BFS length.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.env.generator import held_out_pair, random_params
from jaxplan.env.mapset import MapSet
from jaxplan.env.random_maps import RandomMapGridWorld
from jaxplan.report import format as fmt_
from jaxplan.training.exported import stored_program
from jaxplan.training.files import atomic_path, atomic_write
from jaxplan.training.sources import map_source

TEST_SEED = 60_601  # key of the held-out maps (the trainer's validation maps use EVAL_MAPS_SEED)
LEAK_CHECK_MAPS = 20_000
MAP_CHUNK = 100  # maps drawn per compiled call (``draw_in_chunks``)
# At most this many cells of training maps per leak check (20,000 maps up to 24x24, then fewer:
# 11,250 of 32x32, 2,812 of 64x64, where drawing 20,000 took ~2.5 minutes); every map drawn is
# checked, and the reserved (start, goal) pairs keep the splits apart by construction.
LEAK_CHECK_CELLS = 20_000 * 24 * 24
RANDOM_WALKS = 8  # random-policy walks per map (the "seeds" of that baseline's intervals)
GALLERY_QUANTILES = (0.3, 0.6, 0.85, 1.0)  # BFS-length quantiles of the gallery maps, per size
N_BOOT = fmt_.BOOT  # bootstrap resamples (the one count, stats.DEFAULT_BOOT)
# Difficulty buckets by BFS length from the start: [lo, hi] moves (hi None: and longer).
BUCKETS = ((1, 2), (3, 4), (5, 6), (7, 9), (10, 13), (14, None))
# The same for the size-generalization table, up to the longest paths of 64x64 maps (~120 moves).
LONG_BUCKETS = ((1, 9), (10, 19), (20, 39), (40, 59), (60, 89), (90, None))


def make_test_set(shape, n: int, walls: float, hazards: float, seed: int = TEST_SEED) -> MapSet:
    """``n`` held-out maps of ``shape``: ``jax.vmap(random_params)`` with ``split="test"`` and the
    trainer's generator settings, from ``jax.random.key(seed)``."""
    shape = tuple(shape)
    tries = RandomMapGridWorld(shape, "grid", split="train").max_tries  # the trainer's rejection sampling

    def build():
        def generate(keys, walls, hazards):
            return jax.vmap(lambda k: random_params(k, shape, walls, hazards, max_tries=tries, split="test"))(keys)

        return jax.jit(generate)

    keys = jax.random.split(jax.random.key(seed), n)
    maps = draw_in_chunks(stored_program(("test_maps", shape), build), keys, walls, hazards)
    return MapSet.from_params(maps, seed=seed, walls=walls, hazards=hazards, split="test")


def draw_training_maps(config, dist, n: int, seed: int = 1):
    """``n`` maps (batched ``EnvParams``) from the trainer's own training generator (split
    ``"train"``) for the map distribution ``dist``: what the training stream of ``config`` is made of."""
    env = map_source(config).env
    keys = jax.random.split(jax.random.key(seed), n)

    def build():
        return jax.jit(jax.vmap(env.sample_layout, in_axes=(0, None)))

    return draw_in_chunks(stored_program(("train_maps", config.map_shape, config.map_min_shape), build), keys, dist)


def draw_in_chunks(generate, keys, *args):
    """``generate(keys, *args)``, a map generator vmapped over ``keys`` (n,), called on
    ``MAP_CHUNK`` keys at a time (the last chunk padded with its last key, whose maps are
    dropped): the same maps, each drawn from its own key, and one compiled program per map shape
    and distribution whatever the count. Batched ``EnvParams`` (n, ...)."""
    n = int(keys.shape[0])
    if n < 1:
        raise ValueError(f"maps: {n} keys; rule: draw at least one map")
    impl, data = jax.random.key_impl(keys), np.asarray(jax.random.key_data(keys))
    padded = -(-n // MAP_CHUNK) * MAP_CHUNK
    data = np.concatenate([data, np.repeat(data[-1:], padded - n, axis=0)])
    parts = [
        jax.device_get(generate(jax.random.wrap_key_data(data[i : i + MAP_CHUNK], impl=impl), *args))
        for i in range(0, padded, MAP_CHUNK)
    ]
    return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate(xs)[:n]), *parts)


def validation_maps(config, dist):
    """The validation maps the trainer of ``config`` scores every row (``RandomMaps.eval_maps``),
    as one compiled program (called eagerly, its vmapped generator compiled op by op: 136
    compiles on 24x24)."""
    source = map_source(config)
    key = ("validation_maps", config.map_shape, config.map_min_shape, config.num_eval_maps)
    return stored_program(key, lambda: jax.jit(source.eval_maps))(dist)


def reserved_pairs(shape, start, goal) -> np.ndarray:
    """(M,) bool: whether each map's (start, goal) pair is reserved for the test split."""
    h, w = shape
    start, goal = np.asarray(start), np.asarray(goal)
    s = jnp.asarray(start[:, 0] * w + start[:, 1])
    g = jnp.asarray(goal[:, 0] * w + goal[:, 1])
    return np.asarray(held_out_pair(s, g, h * w))


def leak_check_maps(shape) -> int:
    """Training maps a leak check draws on ``shape`` maps: ``LEAK_CHECK_MAPS``, fewer past
    ``LEAK_CHECK_CELLS`` cells in all."""
    return min(LEAK_CHECK_MAPS, LEAK_CHECK_CELLS // (shape[0] * shape[1]))


def leak_check(config, dist, test: MapSet, n_train: int | None = None, seed: int = 1) -> dict:
    """Draw ``n_train`` training maps (default ``leak_check_maps`` of the test set's size) with the
    trainer's generator and compare with the test set; the same for the trainer's validation maps
    (scored every row; what ``keep_best`` chooses by)."""
    n_train = leak_check_maps(test.shape) if n_train is None else n_train
    train = MapSet.from_params(draw_training_maps(config, dist, n_train, seed))
    return leak_report(train, MapSet.from_params(validation_maps(config, dist)), test)


def leak_report(train: MapSet, validation: MapSet, test: MapSet) -> dict:
    """``leak_check``'s figures for maps already drawn: how many training and validation maps
    are also test maps, and the share of each set's (start, goal) pairs that are reserved."""
    test_keys = set(test.map_keys())
    train_keys = train.map_keys()
    return {
        "validation_maps": len(validation),
        "validation_coinciding": sum(k in test_keys for k in validation.map_keys()),
        "train_maps_drawn": len(train),
        "distinct_train_maps": len(set(train_keys)),
        "test_maps": len(test),
        "distinct_test_maps": len(test_keys),
        "coinciding_maps": sum(k in test_keys for k in train_keys),
        "test_pairs_reserved": float(reserved_pairs(test.shape, test.start, test.goal).mean()),
        "train_pairs_reserved": float(reserved_pairs(train.shape, train.start, train.goal).mean()),
    }


def gallery_indices(bfs: np.ndarray, quantiles=GALLERY_QUANTILES) -> list[int]:
    """Held-out maps shown in the gallery: the first map at each BFS-length quantile (distinct)."""
    out: list[int] = []
    for q in quantiles:
        target = np.quantile(bfs, q, method="lower")
        for i in np.flatnonzero(bfs == target):
            if int(i) not in out:
                out.append(int(i))
                break
    return out


def save_maps(folder: str | os.PathLike, maps: MapSet, title: str = "") -> tuple[Path, Path]:
    """``folder/HxW.npz`` and ``folder/HxW.txt``, each written atomically."""
    folder = Path(folder)
    npz = folder / f"{maps.name}.npz"
    with atomic_path(npz) as tmp:
        np.savez_compressed(tmp, cells=maps.cells, start=maps.start, goal=maps.goal, bfs=maps.bfs, **maps.info)
    head = f"; {len(maps)} {maps.name} maps ({title or json.dumps(maps.info)}); S start, G goal, # wall, X hazard"
    lines = [head + ", . empty; a blank line and a ';' line before each map"]
    for i, text in enumerate(maps.ascii()):
        lines += ["", f"; map {i}: BFS length {int(maps.bfs[i])}", text]
    atomic_write(folder / f"{maps.name}.txt", "\n".join(lines) + "\n")
    return npz, folder / f"{maps.name}.txt"


def load_maps(path: str | os.PathLike) -> MapSet:
    """A set saved by ``save_maps`` (``test_maps/HxW.npz``); ``.params()`` gives batched EnvParams
    for ``jaxplan.training.evaluation.score_seeds_on_maps``."""
    with np.load(path) as z:
        info = {k: z[k].item() for k in z.files if k not in ("cells", "start", "goal", "bfs")}
        maps = MapSet(z["cells"].astype(np.int8), z["start"].astype(np.int32), z["goal"].astype(np.int32), info)
        maps.__dict__["bfs"] = z["bfs"].astype(np.int32)  # the cached property, as saved
    return maps


# =========================================================================== statistics


def ci(values, seed: int = 0) -> dict:
    """The mean of ``values`` (one per seed) with its 95% bootstrap interval, JSON form
    (``jaxplan.report.format.bootstrap``; NaNs dropped)."""
    return fmt_.bootstrap(values, "mean", seed).to_dict()


def per_seed_rates(success, hazard, length, bfs, mask=None) -> dict[str, np.ndarray]:
    """Per seed (rows of the (S, M) arrays) over the maps in ``mask``: success, hazard and
    optimal rates and the mean path-length ratio to BFS over the maps reached (nan if none).
    ``bfs`` and ``mask`` are (M,) (the same maps for every seed) or (S, M)."""
    success, hazard, length = np.asarray(success, bool), np.asarray(hazard, bool), np.asarray(length, np.float64)
    bfs = np.broadcast_to(np.asarray(bfs, np.float64), success.shape)  # (M,) shared or (S, M) per seed
    mask = np.ones(success.shape, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), success.shape)
    n = np.maximum(mask.sum(1), 1)
    ratio = length / np.maximum(bfs, 1.0)
    ok = success & mask
    with np.errstate(invalid="ignore"):
        mean_ratio = np.where(ok.sum(1) > 0, (ratio * ok).sum(1) / np.maximum(ok.sum(1), 1), np.nan)
    return {
        "success": (success & mask).sum(1) / n,
        "hazard": (hazard & mask).sum(1) / n,
        "optimal": (ok & (length == bfs)).sum(1) / n,
        "length_ratio": mean_ratio,
    }


def bucket_label(lo: int, hi: int | None) -> str:
    return f"{lo}+" if hi is None else (f"{lo}" if lo == hi else f"{lo}-{hi}")


def summarize(success, hazard, length, bfs, seed: int = 0, buckets=BUCKETS) -> dict:
    """Per-seed rates and their 95% bootstrap intervals over seeds, overall and by BFS length
    (``buckets``: [lo, hi] moves, hi None: and longer)."""
    bfs = np.asarray(bfs)
    rates = per_seed_rates(success, hazard, length, bfs)
    out: dict[str, Any] = {
        "per_seed": {k: [None if not math.isfinite(v) else float(v) for v in r] for k, r in rates.items()},
        **{k: ci(r, seed) for k, r in rates.items()},
        "buckets": [],
    }
    for lo, hi in buckets:
        mask = (bfs >= lo) & (bfs <= (hi if hi is not None else bfs.max(initial=0)))
        if not mask.any():
            continue
        r = per_seed_rates(success, hazard, length, bfs, mask)
        out["buckets"].append(
            {
                "bucket": bucket_label(lo, hi),
                "lo": lo,
                "hi": hi,
                "maps": int(mask.sum()),
                **{k: ci(v, seed) for k, v in r.items()},
            }
        )
    return out


def encode(ev: dict) -> dict:
    """Walk outcomes (S, M) in a compact JSON form (a 0/1 string per seed), paths as lists."""
    return {
        "success": ["".join("1" if v else "0" for v in row) for row in ev["success"]],
        "hazard": ["".join("1" if v else "0" for v in row) for row in ev["hazard"]],
        "length": [row.tolist() for row in ev["length"]],
        "paths": ev["paths"],
    }


def decode(data: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(success, hazard, length) (S, M) arrays back from a cell file's evaluation entry."""
    success = np.array([[c == "1" for c in row] for row in data["success"]], bool)
    hazard = np.array([[c == "1" for c in row] for row in data["hazard"]], bool)
    return success, hazard, np.asarray(data["length"], np.int32)
