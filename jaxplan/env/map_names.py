"""The map-name grammar, in one place: what every map argument of jaxplan may be.

=====================================  ==============================================================
``paper-5x5``, ``maze-10x10``, ...     a preset (``jaxplan presets`` lists them)
ASCII text (``S``, ``G``, ``.``, ...)  that map (rows separated by newlines)
a file path (``my-map.txt``)           the ASCII map it holds (``maps.read_map_spec``)
``suite-NxN-i``                        map ``i`` of the map suite's ``N x N`` maps (``env.suite``)
``random-HxW``                         a fresh random reachable ``H x W`` map every episode
``random-hxw-HxW``                     the same, each map ``h..H`` by ``w..W`` inside an ``H x W`` frame
``seeded-HxW[:walls=P][:hazards=P]``   one random reachable map per seed, fixed for the whole run
                                       (sweeps; ``P``: each cell's wall / hazard probability)
=====================================  ==============================================================

``Config.map`` takes presets, ASCII text, files (from the command line or a config file) and the
two ``random`` forms, not suite names (pass a suite map's ASCII); a sweep's maps axis takes
presets, files, the suite (plus ``suite`` and ``suite-NxN`` for groups) and ``seeded-HxW``.
Each parser here returns None for a name of another form and raises one ``ValueError`` ("map:
name; rule; fix") for a name of its form that breaks a rule.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from jaxplan.env import constants as C

RANDOM_FORMS = (
    "'random-HxW' (e.g. 'random-8x8') or 'random-hxw-HxW' (h..H rows and w..W cols inside an HxW frame,"
    " e.g. 'random-4x4-8x8')"
)
SEEDED_FORM = "seeded-HxW[:walls=P][:hazards=P], e.g. seeded-8x8"
# A seeded map's cell probabilities unless its name sets them (``generator.random_params``' defaults).
SEEDED_WALLS = 0.2
SEEDED_HAZARDS = 0.1

_RANDOM = re.compile(r"random-(\d+)x(\d+)(?:-(\d+)x(\d+))?")  # whole names only
_SEEDED = re.compile(r"seeded-(\d+)x(\d+)((?::[a-z_]+=[^:]*)*)")


def parse_random(name: str) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """``(min (h, w), frame (H, W))`` of ``random-HxW`` (the min is the frame) or
    ``random-hxw-HxW``; None for any other name. The sizes are checked by
    ``random_maps.distribution_problems``."""
    match = _RANDOM.fullmatch(name) if isinstance(name, str) else None
    if match is None:
        return None
    first = (int(match.group(1)), int(match.group(2)))
    if match.group(3) is None:
        return first, first
    return first, (int(match.group(3)), int(match.group(4)))


class SeededMaps(NamedTuple):
    """``seeded-HxW[:walls=P][:hazards=P]``: one random reachable map per seed."""

    shape: tuple[int, int]  # (H, W)
    walls: float  # probability that a cell is a wall
    hazards: float  # probability that a cell is a hazard


def parse_seeded(name: str) -> SeededMaps | None:
    """A ``seeded-...`` name as ``SeededMaps``; None for a name of another form; a ``ValueError``
    for a ``seeded`` name with a bad size, an unknown option, a value that is not a number or
    densities that leave no free cell."""
    if not isinstance(name, str) or not name.startswith("seeded"):
        return None
    match = _SEEDED.fullmatch(name)
    if match is None:
        raise ValueError(f"map: {name!r}; rule: {SEEDED_FORM}")
    h, w = int(match.group(1)), int(match.group(2))
    if not (C.MIN_SIZE <= h <= C.MAX_SIZE and C.MIN_SIZE <= w <= C.MAX_SIZE) or h * w < 2:
        raise ValueError(f"map: {name!r}; rule: {C.MIN_SIZE} <= H, W <= {C.MAX_SIZE} with at least 2 cells")
    opts = {"walls": SEEDED_WALLS, "hazards": SEEDED_HAZARDS}
    for part in filter(None, match.group(3).split(":")):
        key, _, value = part.partition("=")
        if key not in opts:
            raise ValueError(f"map: {name!r}: unknown option {key!r}; rule: walls=P and/or hazards=P")
        try:
            opts[key] = float(value)
        except ValueError:
            raise ValueError(f"map: {name!r}: {key}={value!r} is not a number") from None
    walls, hazards = opts["walls"], opts["hazards"]
    if not (walls >= 0.0 and hazards >= 0.0 and walls + hazards < 1.0):
        raise ValueError(f"map: {name!r}; rule: walls >= 0, hazards >= 0, walls + hazards < 1")
    return SeededMaps((h, w), walls, hazards)


def parse_suite(name: str) -> tuple[int, int] | None:
    """``(N, i)`` of a suite map's name ``suite-NxN-i``; None for any other name (whether map
    ``i`` of size ``N`` exists is ``env.suite``'s to say)."""
    match = re.fullmatch(r"suite-(\d+)x\1-(\d+)", name) if isinstance(name, str) else None
    return None if match is None else (int(match.group(1)), int(match.group(2)))
