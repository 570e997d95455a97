"""Sets of maps of one shape, in plain numpy: a held-out test set, a map suite, any batch of
generated maps.

``MapSet.from_params`` takes batched ``EnvParams`` (e.g. ``jax.vmap(random_params)`` of keys);
``params()`` gives them back for evaluation; ``ascii()`` writes them in the format of
``jaxplan.env.maps`` and ``load_ascii`` reads a file of such maps (blank lines between maps,
``;`` lines are comments). Files of arrays are written by the experiments
(``jaxplan.experiments.heldout.save_maps``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.env.bfs import bfs_distances_host
from jaxplan.env.maps import GridMap, parse
from jaxplan.env.types import EnvParams, make_env_params


@dataclasses.dataclass(frozen=True, eq=False)
class MapSet:
    """``M`` maps of one shape."""

    cells: np.ndarray  # (M, H, W) int8 cell codes (``constants``: EMPTY, WALL, HAZARD, GOAL)
    start: np.ndarray  # (M, 2) int32 (row, col)
    goal: np.ndarray  # (M, 2) int32 (row, col)
    info: dict = dataclasses.field(default_factory=dict)  # how they were made (JSON-friendly)

    @classmethod
    def from_params(cls, params: EnvParams, **info) -> MapSet:
        """The maps of batched ``EnvParams`` (leading axis M)."""
        cells, start, goal = (np.asarray(x) for x in jax.device_get((params.cells, params.start, params.goal)))
        return cls(cells.astype(np.int8), start.astype(np.int32), goal.astype(np.int32), info)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every map."""
        return int(self.cells.shape[1]), int(self.cells.shape[2])

    @property
    def name(self) -> str:
        """``HxW``."""
        return f"{self.shape[0]}x{self.shape[1]}"

    def __len__(self) -> int:
        return int(self.cells.shape[0])

    @functools.cached_property
    def bfs(self) -> np.ndarray:
        """(M,) int32 shortest number of moves from each map's start to its goal."""
        maps = zip(self.cells, self.start, self.goal, strict=True)
        return np.array([bfs_distances_host(c, tuple(g))[tuple(s)] for c, s, g in maps], np.int32)

    @property
    def fingerprint(self) -> str:
        """A short hash of the maps (cells, starts, goals)."""
        h = hashlib.sha256()
        for a in (self.cells, self.start, self.goal):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def map_keys(self) -> list[bytes]:
        """One hashable key per map, to find maps two sets share."""
        return [self.cells[i].tobytes() + self.start[i].tobytes() + self.goal[i].tobytes() for i in range(len(self))]

    def params(self, max_steps: int = 100, **rewards) -> EnvParams:
        """Batched ``EnvParams`` (leading axis M; the paper's rewards unless given)."""
        one = make_env_params(self.cells, self.start, self.goal, max_steps, **rewards)  # scalar limits and rewards
        return jax.tree.map(lambda x: x if jnp.ndim(x) else jnp.broadcast_to(x, (len(self),)), one)

    def grid_map(self, i: int) -> GridMap:
        """Map ``i`` as a ``GridMap``."""
        (r, c), (gr, gc) = self.start[i], self.goal[i]
        return GridMap(self.cells[i], (int(r), int(c)), (int(gr), int(gc)))

    def ascii(self) -> list[str]:
        """Every map in the ASCII format."""
        return [self.grid_map(i).to_ascii() for i in range(len(self))]

    @classmethod
    def load_ascii(cls, path: str | os.PathLike, **info) -> MapSet:
        """Maps from a text file of ASCII maps separated by blank lines (``;`` lines are comments);
        every map is validated (``jaxplan.env.maps.parse``) and all must have one shape."""
        blocks = [
            "\n".join(line for line in block.splitlines() if not line.lstrip().startswith(";"))
            for block in Path(path).read_text().split("\n\n")
        ]
        grids = [parse(b, name=f"{Path(path).name}#{i}") for i, b in enumerate(filter(str.strip, blocks))]
        if not grids or len({g.shape for g in grids}) != 1:
            shapes = sorted({g.shape for g in grids})
            raise ValueError(f"maps: {path} holds maps of shapes {shapes}; rule: at least one map, all of one shape")
        return cls(
            np.stack([g.cells for g in grids]).astype(np.int8),
            np.asarray([g.start for g in grids], np.int32),
            np.asarray([g.goal for g in grids], np.int32),
            info,
        )
