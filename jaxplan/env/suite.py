"""The map suite: seeded random reachable maps of several sizes, with walls and hazards, kept as
ASCII files beside this module (``suite/suite-HxW.txt``), so that "does the default preset
solve a map nobody tuned it for" is asked of the same maps by everyone.

The files were written once by ``python -m jaxplan.env.suite`` (``generate`` and ``write``) and
are read by ``load``; a test checks that they are what ``generate`` gives. A suite map has at
least one wall and one hazard and a shortest path from its start of at least ``size - 1`` moves
(a user's map asks for a real path, not a neighbouring goal).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from jaxplan.env import constants as C
from jaxplan.env.generator import random_params
from jaxplan.env.mapset import MapSet

SIZES = (5, 8, 10, 12, 16)  # side of the square maps
MAPS_PER_SIZE = 8
SEED = 13_013  # base key of the suite; size s draws from fold_in(key(SEED), s)
WALL_DENSITY = 0.2  # probability that a cell is a wall
HAZARD_DENSITY = 0.1  # probability that a cell is a hazard
CANDIDATES = 256  # random reachable maps drawn per size; the first MAPS_PER_SIZE that qualify are kept
FOLDER = Path(__file__).resolve().parent / "suite"


def min_path(size: int) -> int:
    """The shortest path (moves) a suite map of side ``size`` must have at least."""
    return size - 1


def generate(size: int, n: int = MAPS_PER_SIZE, seed: int = SEED) -> MapSet:
    """The first ``n`` of ``CANDIDATES`` seeded random reachable ``size`` x ``size`` maps that have
    a wall, a hazard and a path of at least ``min_path(size)`` moves."""
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), size), CANDIDATES)
    params = jax.vmap(lambda k: random_params(k, (size, size), WALL_DENSITY, HAZARD_DENSITY))(keys)
    maps = MapSet.from_params(params)
    walls = (maps.cells == C.WALL).any(axis=(1, 2))
    hazards = (maps.cells == C.HAZARD).any(axis=(1, 2))
    keep = np.flatnonzero(walls & hazards & (maps.bfs >= min_path(size)))[:n]
    if keep.size < n:
        raise ValueError(f"suite: only {keep.size} of {CANDIDATES} {size}x{size} maps qualify; rule: {n} needed")
    info = dict(seed=seed, size=size, wall_density=WALL_DENSITY, hazard_density=HAZARD_DENSITY, picked=keep.tolist())
    return MapSet(maps.cells[keep], maps.start[keep], maps.goal[keep], info)


def path(size: int) -> Path:
    """The suite's file of ``size`` x ``size`` maps."""
    return FOLDER / f"suite-{size}x{size}.txt"


def write(size: int, folder: str | os.PathLike = FOLDER) -> Path:
    """Write ``generate(size)`` as ASCII maps, one comment line naming each, to ``folder``."""
    maps = generate(size)
    out = Path(folder) / path(size).name
    blocks = [
        f"; suite-{size}x{size}-{i}: BFS {int(maps.bfs[i])} moves, free cells {free_cells(maps, i)}\n{text}"
        for i, text in enumerate(maps.ascii())
    ]
    header = (
        f"; jaxplan map suite, {size}x{size}: generate({size}) of jaxplan.env.suite (seed {SEED}, walls"
        f" {WALL_DENSITY}, hazards {HAZARD_DENSITY}, paths of at least {min_path(size)} moves)\n"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + "\n\n".join(blocks) + "\n")
    return out


def free_cells(maps: MapSet, i: int) -> int:
    """Empty cells of map ``i`` (the start included, the goal not)."""
    return int((maps.cells[i] == C.EMPTY).sum())


def load(size: int) -> MapSet:
    """The suite's ``size`` x ``size`` maps, read from their file."""
    if size not in SIZES:
        raise ValueError(f"size: {size!r}; rule: one of {', '.join(map(str, SIZES))}")
    return MapSet.load_ascii(path(size), size=size)


def named_maps(sizes=SIZES) -> dict[str, str]:
    """``{"suite-HxW-i": ASCII map}`` for every suite map of ``sizes``, in order."""
    out = {}
    for size in sizes:
        for i, text in enumerate(load(size).ascii()):
            out[f"suite-{size}x{size}-{i}"] = text
    return out


if __name__ == "__main__":
    for s in SIZES:
        print(write(s))
