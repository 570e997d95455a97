"""What is drawn, in plain numpy: the colours, a map as a ``Layout`` (from a ``GridMap``,
``EnvParams``, preset name or ASCII map), a policy's greedy ``Walk`` on it, and the ``Scene``
``jaxplan render`` and ``jaxplan view`` show (an exact policy's, or a trained model's). The
frames and the GIF are ``jaxplan.report.render``'s, the matplotlib figure
``jaxplan.report.map_figure``'s."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxplan.env import constants as C
from jaxplan.env.maps import GridMap, get_map
from jaxplan.errors import one_line

# --------------------------------------------------------------------------- colours

WHITE = (255, 255, 255)
GRID_LINE = (190, 190, 190)
WALL_GREY = (64, 64, 64)
HAZARD_BLACK = (0, 0, 0)
GOAL_YELLOW = (255, 204, 0)
AGENT_RED = (220, 20, 20)
TRAIL = (255, 214, 170)  # cells the agent has visited (pale orange)
PATH_ORANGE = (255, 127, 14)  # the greedy path line of the PNG
PROGRESS_BG = (225, 225, 225)
PROGRESS_FG = (70, 110, 200)

CELL_RGB = {C.EMPTY: WHITE, C.WALL: WALL_GREY, C.HAZARD: HAZARD_BLACK, C.GOAL: WHITE}
HEAT_CMAP = "Blues"

AGENT_INSET = 0.15  # the agent square leaves this fraction of a cell on each side
GOAL_RADIUS = 0.38  # the goal circle's radius, in cells


def rgb01(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    """An 8-bit RGB colour as matplotlib's floats in [0, 1]."""
    return tuple(v / 255.0 for v in rgb)


# --------------------------------------------------------------------------- layouts


class Layout(NamedTuple):
    """A map in plain numpy, whatever it was given as."""

    cells: np.ndarray  # (H, W) int8 cell codes
    start: tuple[int, int]
    goal: tuple[int, int]
    name: str


def as_layout(obj: Any) -> Layout:
    """A ``Layout`` from a ``Layout``, ``GridMap``, ``EnvParams`` (one map), or a preset name / ASCII map."""
    if isinstance(obj, Layout):
        return obj
    if isinstance(obj, str):
        obj = get_map(obj)
    if isinstance(obj, GridMap):
        return Layout(np.asarray(obj.cells, np.int8), tuple(obj.start), tuple(obj.goal), obj.name)
    if all(hasattr(obj, f) for f in ("cells", "start", "goal")):
        cells = np.asarray(obj.cells)
        if cells.ndim != 2:
            raise ValueError(
                f"map: cells have shape {cells.shape}; rule: one (H, W) map, no batch axis;"
                " fix: index the batch first, e.g. jax.tree.map(lambda x: x[0], env_params)"
            )
        start = tuple(int(v) for v in np.asarray(obj.start))
        goal = tuple(int(v) for v in np.asarray(obj.goal))
        return Layout(cells.astype(np.int8), start, goal, getattr(obj, "name", "custom"))
    raise TypeError(f"map: {type(obj).__name__} is not a map; rule: a GridMap, EnvParams, preset name or ASCII map")


def q_array(q_table, shape: tuple[int, int]) -> np.ndarray:
    """``q_table`` as a float64 (H, W, 4) array, checked against the map's ``shape``."""
    q = np.asarray(q_table, dtype=np.float64)
    if q.shape != (*shape, C.NUM_ACTIONS):
        raise ValueError(
            f"q_table: shape {q.shape}; rule: (H, W, {C.NUM_ACTIONS}) = {(*shape, C.NUM_ACTIONS)} for this map"
            " (one seed, actions up, down, left, right)"
        )
    return q


# --------------------------------------------------------------------------- greedy walk


class Walk(NamedTuple):
    """A greedy walk, trimmed where it ends."""

    positions: np.ndarray  # (moves + 1, 2) int, the start first
    outcome: str  # "goal", "hazard", "loop" (a cell repeated: it never ends) or "timeout"
    moves: int  # number of moves taken

    def describe(self) -> str:
        """e.g. 'reached the goal in 6 moves'."""
        what = {
            "goal": "reached the goal",
            "hazard": "hit a hazard",
            "loop": "loops forever",
            "timeout": "stopped",
        }[self.outcome]
        return f"{what} after {self.moves} move{'s' * (self.moves != 1)}"


def greedy_path(layout, policy, start=None, max_steps: int | None = None) -> Walk:
    """Walk greedily from ``start`` (default: the map's start) with ``planning.greedy_rollout``.

    ``policy`` is a Q table (H, W, 4) (ties go to the lowest action, as ``jnp.argmax``) or an
    action table (H, W). The walk ends on the goal or a hazard; a deterministic walk that
    revisits a cell loops forever, so it stops there (outcome ``"loop"``, the repeated cell
    included). ``max_steps`` (default H*W, as ``planning.greedy_rollout``) caps the moves.
    """
    import jax
    import jax.numpy as jnp

    from jaxplan import planning
    from jaxplan.env import make_env_params
    from jaxplan.training.programs import program

    lay = as_layout(layout)
    h, w = lay.cells.shape
    table = np.asarray(policy)
    if table.ndim == 3:
        table = np.argmax(q_array(table, (h, w)), axis=-1)
    if table.shape != (h, w):
        raise ValueError(f"policy: shape {table.shape}; rule: a Q table (H, W, 4) or an action table {(h, w)}")
    max_steps = h * w if max_steps is None else int(max_steps)
    walk_fn = program(("greedy_walk",), lambda: jax.jit(planning.greedy_rollout, static_argnums=3))
    start = lay.start if start is None else tuple(int(v) for v in start)
    params = make_env_params(lay.cells, lay.start, lay.goal)
    walk = jax.device_get(walk_fn(jnp.asarray(table, jnp.int32), params, jnp.asarray(start, jnp.int32), max_steps))
    ended = bool(walk.reached_goal or walk.hit_hazard)
    end = int(walk.length) if ended else max_steps
    positions = np.asarray(walk.path, np.int32)[: end + 1]
    seen: set[tuple[int, int]] = set()
    for i, pos in enumerate(map(tuple, positions.tolist())):
        if pos in seen:  # a deterministic walk that repeats a cell never ends
            return Walk(positions[: i + 1], "loop", i)
        seen.add(pos)
    outcome = "goal" if walk.reached_goal else ("hazard" if walk.hit_hazard else "timeout")
    return Walk(positions, outcome, end)


def episode_positions(positions, length: int | None = None) -> np.ndarray:
    """(T + 1, 2) positions of one episode: the first ``length + 1`` rows if ``length`` is
    given, else with the trailing repeats of the last cell dropped (the padding of
    ``planning.greedy_rollout`` and ``planning.shortest_path``)."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    if len(pos) == 0:
        raise ValueError("positions: empty; rule: at least the start cell")
    if length is not None:
        return pos[: int(length) + 1]
    end = len(pos)
    while end > 1 and np.array_equal(pos[end - 1], pos[end - 2]):
        end -= 1
    return pos[:end]


# --------------------------------------------------------------------------- what to show


class Scene(NamedTuple):
    """What ``jaxplan render`` / ``jaxplan view`` show: a map, a policy's Q and its walk."""

    layout: Layout
    q_table: np.ndarray | None  # (H, W, 4), or None (a path with no Q)
    walk: Walk
    label: str  # e.g. "optimal policy (value iteration)"


POLICIES = ("optimal", "shortest", "none")


def scene_for_policy(map_name: str, policy: str = "optimal", discount: float = 0.9) -> Scene:
    """A map with an exact policy: ``optimal`` = greedy on Q* (value iteration at ``discount``),
    ``shortest`` = a BFS-shortest path (no Q), ``none`` = the map alone."""
    from jaxplan.env import make_params

    if policy not in POLICIES:
        raise ValueError(f"policy: {policy!r} is unknown; rule: one of {', '.join(POLICIES)}")
    grid_map = get_map(map_name)
    lay = as_layout(grid_map)
    if policy == "none":
        return Scene(lay, None, Walk(np.asarray([lay.start], np.int32), "timeout", 0), "map")
    import jax

    from jaxplan import planning

    params = make_params(grid_map)
    if policy == "optimal":
        if not 0.0 <= float(discount) < 1.0:
            raise ValueError(f"discount: {discount}; rule: 0 <= discount < 1 for value iteration")
        q = np.asarray(jax.jit(planning.value_iteration)(params, discount).q)
        return Scene(lay, q, greedy_path(lay, q), f"optimal policy (value iteration, gamma {discount:g})")
    sp = jax.jit(planning.shortest_path)(params)
    length = int(sp.length)
    pos = np.asarray(sp.positions)[: max(length, 0) + 1]
    walk = Walk(pos.astype(np.int32), "goal" if length >= 0 else "timeout", max(length, 0))
    return Scene(lay, None, walk, "BFS shortest path")


def _take(tree, i: int):
    import jax

    return jax.tree.map(lambda x: x[i], tree)


def scene_for_model(model_dir: str, seed_index: int = 0, map_name: str | None = None) -> Scene:
    """The greedy policy of one seed of a saved model (``jaxplan.training.checkpoint.load_run``);
    ``map_name`` evaluates the network on another map of the same shape."""
    from jaxplan.env import make_params
    from jaxplan.training.checkpoint import load_run
    from jaxplan.training.loop import policy_params, q_values

    try:
        run = load_run(model_dir)
    except (ValueError, OSError) as e:
        raise ValueError(f"--model: {model_dir}: {one_line(e)}") from None
    config, state = run.config, run.state
    n = int(np.shape(state.env_steps)[0])
    if not 0 <= seed_index < n:
        raise ValueError(f"--seed-index: {seed_index}; rule: 0 <= index < {n} (seeds in the model)")
    net_params = _take(policy_params(state), seed_index)  # keep_best: the best row's network
    if config.random_maps and map_name is None:
        raise ValueError(f"--map: {config.map} draws a new map every episode; fix: pass --map with a map of that size")
    if map_name is None:
        env_params = _take(state.env_params, seed_index)
    else:
        env_params = make_params(map_name, config.max_steps)
        if tuple(env_params.cells.shape) != tuple(config.map_shape):
            h, w = config.map_shape
            raise ValueError(
                f"--map: {map_name!r} is {env_params.cells.shape[0]}x{env_params.cells.shape[1]}; rule: the model's"
                f" map shape {h}x{w}; fix: drop --map or pick that size"
            )
    q = np.asarray(q_values(config, net_params, env_params), dtype=np.float64)
    lay = as_layout(env_params)
    name = map_name or config.map
    if "\n" not in name:
        lay = lay._replace(name=name)
    return Scene(lay, q, greedy_path(lay, q), f"{config.algorithm} (seed {seed_index})")
