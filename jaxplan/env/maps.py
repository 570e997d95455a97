"""Maps: an ASCII format, validation in plain Python, and named presets.

Format: one line per row, all rows the same length, one character per cell::

    S  start (an empty cell where every episode begins)   .  empty
    G  goal (reward +1, terminates)                       #  wall (impassable)
    X  hazard (reward -1, terminates)

Leading/trailing blank lines and the common indentation are ignored, so presets can be
written as indented triple-quoted strings.
"""

from __future__ import annotations

import dataclasses
import os
import textwrap
from pathlib import Path

import numpy as np

from jaxplan.env import constants as C
from jaxplan.env.bfs import UNREACHABLE, bfs_distances_host


@dataclasses.dataclass(frozen=True)
class GridMap:
    """A validated map in plain numpy: the static description of a layout.

    Attributes:
      cells: (H, W) int8 cell codes (EMPTY/WALL/HAZARD/GOAL).
      start: (row, col) of the start.
      goal: (row, col) of the goal.
      name: a label (preset name or "custom").
    """

    cells: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    name: str = "custom"

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return tuple(self.cells.shape)

    def to_ascii(self) -> str:
        """The map in the ASCII format (round-trips through ``parse``)."""
        inv = {C.EMPTY: C.CHAR_EMPTY, C.WALL: C.CHAR_WALL, C.HAZARD: C.CHAR_HAZARD, C.GOAL: C.CHAR_GOAL}
        rows = [[inv[int(v)] for v in row] for row in self.cells]
        rows[self.start[0]][self.start[1]] = C.CHAR_START
        return "\n".join("".join(r) for r in rows)

    def __hash__(self):
        return hash((self.cells.tobytes(), self.cells.shape, self.start, self.goal))

    def __eq__(self, other):
        return (
            isinstance(other, GridMap)
            and self.cells.shape == other.cells.shape
            and bool(np.array_equal(self.cells, other.cells))
            and self.start == other.start
            and self.goal == other.goal
        )


# --------------------------------------------------------------------------- presets

PRESETS: dict[str, str] = {
    # The paper's grid is 5x5 (its Sec. IV), but the layout of its Fig. 4 is not given in the
    # text; this is the tutorial's two-hazard layout (hazards at (1,2) and (2,1), goal at (2,2))
    # placed on the paper's 5x5 grid. Shortest path: 6 moves; V*(start) = 0.9**5 at gamma 0.9.
    "paper-5x5": """
        S....
        ..X..
        .XG..
        .....
        .....
    """,
    # The tutorial's exact 4x4 DQN maze: start (0,0), hazard (1,2), goal (2,2).
    # Shortest path: 4 moves; V*(start) = 0.9**3 = 0.729 at gamma 0.9.
    "tutorial-4x4": """
        S...
        ..X.
        ..G.
        ....
    """,
    # A 1x4 corridor: the smallest map with a known answer (3 moves right).
    "corridor-1x4": """
        S..G
    """,
    # A 10x10 maze with walls and hazards on the way.
    "maze-10x10": """
        S..#......
        .#.#.####.
        .#...#....
        .####X.##.
        ......#...
        .##X#.#.#.
        ..#...#.#.
        #.#.###.#.
        ..X...X.#G
        .####.....
    """,
    # Four 7x7 rooms joined by single doorways, with a hazard in two of them.
    "rooms-16x16": """
        S......#........
        .......#........
        .......#...X....
        .......#........
        ...X............
        .......#........
        .......#........
        ###.#######.####
        .......#........
        .......#........
        .......#....X...
        ................
        .......#........
        ..X....#........
        .......#.......G
        .......#........
    """,
}


def preset_names() -> tuple[str, ...]:
    """Names of the shipped maps."""
    return tuple(PRESETS)


# --------------------------------------------------------------------------- parsing


def layout_problems(cells: np.ndarray, start, goal) -> list[str]:
    """Every rule a layout (cells, start, goal) breaks, as messages naming field, value, rule, fix."""
    problems = []
    cells = np.asarray(cells)
    if cells.ndim != 2:
        return [f"map: cells have shape {cells.shape}; rule: a 2-D (H, W) array; fix: pass one row per line"]
    h, w = cells.shape
    if not (C.MIN_SIZE <= h <= C.MAX_SIZE and C.MIN_SIZE <= w <= C.MAX_SIZE) or h * w < 2:
        problems.append(
            f"map: size {h}x{w} is out of range; rule: {C.MIN_SIZE} <= height, width <= {C.MAX_SIZE}"
            " with at least 2 cells; fix: resize the map"
        )
        return problems
    bad = sorted(set(np.unique(cells).tolist()) - {C.EMPTY, C.WALL, C.HAZARD, C.GOAL})
    if bad:
        problems.append(f"map: unknown cell codes {bad}; rule: codes are 0 empty, 1 wall, 2 hazard, 3 goal")
    start = tuple(int(v) for v in start)
    goal = tuple(int(v) for v in goal)
    for field, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < h and 0 <= c < w):
            problems.append(f"{field}: {(r, c)} is off the {h}x{w} grid; rule: 0 <= row < H, 0 <= col < W")
    if problems:
        return problems
    n_goals = int((cells == C.GOAL).sum())
    if n_goals != 1 or cells[goal] != C.GOAL:
        problems.append(
            f"goal: the map has {n_goals} goal cells and goal={goal} holds code {int(cells[goal])};"
            " rule: exactly one goal cell, at `goal`; fix: keep a single 'G'"
        )
    if cells[start] != C.EMPTY:
        kind = {C.WALL: "a wall", C.HAZARD: "a hazard", C.GOAL: "the goal"}.get(int(cells[start]), "?")
        problems.append(f"start: {start} is on {kind}; rule: the start must be an empty cell; fix: move 'S'")
    if not problems:
        dist = bfs_distances_host(cells, start)  # moves are reversible: distances from the start
        if dist[goal] == UNREACHABLE:
            problems.append(
                f"map: goal {goal} is unreachable from start {start} (BFS reached {int((dist >= 0).sum())}"
                f" of {h * w} cells; walls and hazards block); rule: a path must exist;"
                " fix: open a wall or move a hazard"
            )
    return problems


def _ascii_problems(text: str) -> tuple[list[str], list[str]]:
    """Split ``text`` into rows and list character-level problems."""
    lines = textwrap.dedent(text).strip("\n").split("\n")
    rows = [line.rstrip() for line in lines]
    while rows and not rows[-1]:
        rows.pop()
    problems = []
    if not rows or not any(rows):
        return [], ["map: empty; rule: at least one row of cells; fix: e.g. 'S.G'"]
    widths = [len(r) for r in rows]
    if len(set(widths)) > 1:
        for i, width in enumerate(widths):
            if width != widths[0]:
                problems.append(
                    f"map: row {i} has {width} characters, row 0 has {widths[0]}; rule: all rows the"
                    f" same length (ragged map); fix: pad row {i} with '{C.CHAR_EMPTY}'"
                )
    unknown = [(i, j, ch) for i, r in enumerate(rows) for j, ch in enumerate(r) if ch not in C.CHAR_TO_CELL]
    for i, j, ch in unknown[:10]:
        problems.append(
            f"map: unknown character {ch!r} at row {i}, col {j}; rule: one of"
            f" {''.join(C.CHAR_TO_CELL)!r}; fix: replace it"
        )
    for ch, field in ((C.CHAR_START, "start"), (C.CHAR_GOAL, "goal")):
        n = sum(r.count(ch) for r in rows)
        if n != 1:
            what = "no" if n == 0 else f"{n}"
            problems.append(f"{field}: the map has {what} '{ch}' cells; rule: exactly one; fix: keep one '{ch}'")
    return rows, problems


def parse(text: str, name: str = "custom") -> GridMap:
    """Parse and validate an ASCII map; raise one ``ValueError`` listing every problem."""
    problems = map_problems(text)
    if problems:
        raise ValueError(format_problems(problems))
    rows, _ = _ascii_problems(text)
    cells = np.array([[C.CHAR_TO_CELL[ch] for ch in r] for r in rows], dtype=np.int8)
    start = next((i, r.index(C.CHAR_START)) for i, r in enumerate(rows) if C.CHAR_START in r)
    goal = next((i, r.index(C.CHAR_GOAL)) for i, r in enumerate(rows) if C.CHAR_GOAL in r)
    return GridMap(cells=cells, start=start, goal=goal, name=name)


def map_problems(text: str) -> list[str]:
    """Every problem of an ASCII map (empty list when valid)."""
    if not isinstance(text, str):
        return [f"map: {text!r} is a {type(text).__name__}; rule: an ASCII string or a preset name"]
    rows, problems = _ascii_problems(text)
    if rows:  # the size is checked alongside the character-level problems, so all are reported
        h, w = len(rows), max(len(r) for r in rows)
        if not (C.MIN_SIZE <= h <= C.MAX_SIZE and C.MIN_SIZE <= w <= C.MAX_SIZE):
            problems.append(
                f"map: size {h}x{w} is out of range; rule: {C.MIN_SIZE} <= height, width <= {C.MAX_SIZE};"
                " fix: resize the map"
            )
    if problems:
        return problems
    cells = np.array([[C.CHAR_TO_CELL[ch] for ch in r] for r in rows], dtype=np.int8)
    start = next((i, r.index(C.CHAR_START)) for i, r in enumerate(rows) if C.CHAR_START in r)
    goal = next((i, r.index(C.CHAR_GOAL)) for i, r in enumerate(rows) if C.CHAR_GOAL in r)
    return layout_problems(cells, start, goal)


def format_problems(problems: list[str]) -> str:
    """One message for a ``ValueError`` from a list of problems."""
    if len(problems) == 1:
        return problems[0]
    return f"{len(problems)} problems:\n" + "\n".join(f"  - {p}" for p in problems)


def is_preset(name: str) -> bool:
    """Whether ``name`` is a shipped map."""
    return isinstance(name, str) and name in PRESETS


def check_map(map_or_name: str | GridMap) -> tuple[GridMap | None, list[str]]:
    """Resolve a preset name, an ASCII string or a ``GridMap``: (map or None, problems)."""
    if isinstance(map_or_name, GridMap):
        problems = layout_problems(map_or_name.cells, map_or_name.start, map_or_name.goal)
        return (None if problems else map_or_name), problems
    if is_preset(map_or_name):
        return parse(PRESETS[map_or_name], name=map_or_name), []
    if isinstance(map_or_name, str) and _names_a_file(map_or_name):
        return None, [
            f"map: {map_or_name!r} names a file; rule: a map here is a preset name or ASCII text;"
            f" fix: pass the file's text (maps.read_map_spec({map_or_name!r})), or jaxplan train -m FILE"
        ]
    if (
        isinstance(map_or_name, str)
        and map_or_name.strip()  # a blank string is an empty map, reported as such below
        and "\n" not in map_or_name.strip()
        and not set(map_or_name) & set("SG")
    ):
        return None, [
            f"map: {map_or_name!r} is not a preset; rule: one of {', '.join(PRESETS)}, an ASCII map"
            " with 'S' and 'G', or (from the command line or a config file) an ASCII map file;"
            " fix: pick a preset or pass the ASCII text"
        ]
    problems = map_problems(map_or_name)
    return (None if problems else parse(map_or_name)), problems


MAP_FILE_SUFFIXES = (".txt", ".map")  # a one-line map spec ending so is a file, as is one with a path separator


def _names_a_file(spec: str) -> bool:
    """Whether a one-line map spec is a path rather than a name or ASCII text: an existing file,
    a separator in it, or a ``MAP_FILE_SUFFIXES`` suffix (preset names never are)."""
    text = spec.strip()
    if not text or "\n" in text or is_preset(text):
        return False
    return os.path.isfile(text) or "/" in text or os.sep in text or text.lower().endswith(MAP_FILE_SUFFIXES)


def read_map_spec(spec: str, base: str | os.PathLike | None = None) -> str:
    """A map as a config holds it: a spec naming a file (an existing file, a path with a separator,
    or a ``.txt`` / ``.map`` name; relative paths from ``base``, default the working folder) gives
    that file's ASCII text; any other spec (a preset, ``random-HxW``, ASCII text) comes back as it
    is. A missing or unreadable file is a one-line ``ValueError`` naming it."""
    if not isinstance(spec, str) or not _names_a_file(spec):
        return spec
    path = Path(spec.strip()).expanduser()
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(
            f"map: {str(path)!r}: no such file; rule: a map file holds an ASCII map (S start, G goal, . free,"
            " # wall, X hazard); fix: check the path, or pass a preset name (jaxplan presets)"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ValueError(f"map: {str(path)!r} cannot be read ({why}); rule: a readable text file") from None
    if not text.strip():
        raise ValueError(f"map: {str(path)!r} is empty; rule: an ASCII map with 'S' and 'G'; fix: e.g. 'S.G'")
    return text


def get_map(map_or_name: str | GridMap) -> GridMap:
    """A validated ``GridMap`` from a preset name, an ASCII string or a ``GridMap``."""
    grid_map, problems = check_map(map_or_name)
    if problems or grid_map is None:
        raise ValueError(format_problems(problems))
    return grid_map
