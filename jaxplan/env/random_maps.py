"""A grid world whose every episode starts on a fresh random reachable map.

The layout of the current episode lives in the state (it changes at each reset); the
parameters describe the map distribution. Same gymnax 1.x contract as ``GridWorld``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from jaxplan.env import constants as C
from jaxplan.env import prng
from jaxplan.env.generator import SPLITS, check_shapes, random_params
from jaxplan.env.gridworld import GridWorld, observation_shape, observe
from jaxplan.env.map_names import RANDOM_FORMS, parse_random
from jaxplan.env.spaces import Box, Discrete
from jaxplan.env.types import EnvParams, EnvState

FORMS = RANDOM_FORMS  # the random-map names, kept under their 0.1.0 name (``map_names``: the whole grammar)


def random_map_shape(name: str) -> tuple[int, int] | None:
    """The frame (H, W) of a map name ``"random-HxW"`` or ``"random-hxw-HxW"``, else None."""
    parsed = parse_random(name)
    return None if parsed is None else parsed[1]


def random_map_min_shape(name: str) -> tuple[int, int] | None:
    """The smallest window (h, w) of ``"random-hxw-HxW"``, (H, W) of ``"random-HxW"``, else None."""
    parsed = parse_random(name)
    return None if parsed is None else parsed[0]


def _fitting_name(min_shape: tuple[int, int], shape: tuple[int, int]) -> str:
    """The nearest valid ``random-hxw-HxW`` name: each min side clamped to 1..the frame's side,
    then a side raised to 2 if the window would have one cell (the frame has >= 2 cells)."""
    (h, w), (min_h, min_w) = shape, (min(max(side, 1), frame) for side, frame in zip(min_shape, shape, strict=True))
    if min_h * min_w < 2:
        min_h, min_w = (min_h, 2) if w >= 2 else (2, min_w)
    return f"random-{min_h}x{min_w}-{h}x{w}"


def distribution_problems(name: str, wall_density, hazard_density) -> list[str]:
    """Problems of a ``random-HxW`` or ``random-hxw-HxW`` name and its densities."""
    parsed = parse_random(name)
    problems = []
    if parsed is None:
        return [f"map: {name!r} is not of the form {RANDOM_FORMS}"]
    (min_h, min_w), (h, w) = parsed
    if not (C.MIN_SIZE <= h <= C.MAX_SIZE and C.MIN_SIZE <= w <= C.MAX_SIZE) or h * w < 2:
        what = "size" if (min_h, min_w) == (h, w) else "frame size"
        problems.append(f"map: {what} {h}x{w} is out of range; rule: {C.MIN_SIZE}..{C.MAX_SIZE} per side, >= 2 cells")
    elif (min_h, min_w) != (h, w):
        fix = _fitting_name((min_h, min_w), (h, w))
        if not (1 <= min_h <= h and 1 <= min_w <= w):
            problems.append(
                f"map: minimum size {min_h}x{min_w} does not fit the frame {h}x{w}; rule: each minimum side is"
                f" 1..the frame's side; fix: e.g. {fix!r}"
            )
        elif min_h * min_w < 2:
            problems.append(
                f"map: minimum size {min_h}x{min_w} has fewer than 2 cells; rule: room for a start and a goal;"
                f" fix: e.g. {fix!r}"
            )
    return problems + density_problems(wall_density, hazard_density, check_sum=not problems)


def density_problems(wall_density, hazard_density, check_sum: bool = True) -> list[str]:
    """Problems of the two densities: each a probability in [0, 1), their sum below 1."""
    problems = []
    for field, value in (("wall_density", wall_density), ("hazard_density", hazard_density)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < 1.0:
            problems.append(f"{field}: {value!r}; rule: a probability in [0, 1); fix: e.g. {field}=0.1")
    if check_sum and not problems and wall_density + hazard_density >= 1.0:
        problems.append(
            f"wall_density: {wall_density} + hazard_density {hazard_density} >= 1; rule: their sum is < 1;"
            " fix: wall_density=0.2"
        )
    return problems


@struct.dataclass
class MapDistribution:
    """Parameters of the random-map env (may vary across a vmap)."""

    wall_density: chex.Array  # () float32, probability that a cell is a wall
    hazard_density: chex.Array  # () float32, probability that a non-wall cell draw is a hazard
    max_steps: chex.Array  # () int32, time limit in steps
    reward_goal: chex.Array  # () float32
    reward_hazard: chex.Array  # () float32
    reward_step: chex.Array  # () float32
    reward_bump: chex.Array  # () float32


def make_distribution(
    wall_density: float = 0.2,
    hazard_density: float = 0.1,
    max_steps: int = 100,
    reward_goal: float = 1.0,
    reward_hazard: float = -1.0,
    reward_step: float = 0.0,
    reward_bump: float = 0.0,
) -> MapDistribution:
    """A ``MapDistribution`` with the env's dtypes."""
    f32 = jnp.float32
    return MapDistribution(
        wall_density=jnp.asarray(wall_density, f32),
        hazard_density=jnp.asarray(hazard_density, f32),
        max_steps=jnp.asarray(max_steps, jnp.int32),
        reward_goal=jnp.asarray(reward_goal, f32),
        reward_hazard=jnp.asarray(reward_hazard, f32),
        reward_step=jnp.asarray(reward_step, f32),
        reward_bump=jnp.asarray(reward_bump, f32),
    )


@struct.dataclass
class RandomMapState:
    """Position and time as in ``EnvState``, the current episode's map and the map pool."""

    pos: chex.Array  # (2,) int32
    time: chex.Array  # () int32
    layout: EnvParams  # this episode's map (cells (H, W), start, goal, limits and rewards)
    pool: EnvParams | None  # (P, ...) pre-drawn maps for the next resets (None: draw per reset)
    pool_next: chex.Array  # () int32, index of the pool map the next reset takes

    if TYPE_CHECKING:  # flax.struct adds ``replace``; declared for the type checker

        def replace(self, **changes: Any) -> RandomMapState: ...


class RandomMapGridWorld:
    """``GridWorld`` dynamics on a new random reachable map (``random_params``) every episode.

    ``split="train"`` never draws a (start, goal) pair reserved for held-out test maps
    (see ``generator.held_out_pair``); ``"test"`` draws only those; ``"all"`` draws any.
    Observations as in ``GridWorld``; use ``"grid"`` so the agent can see the map.

    ``min_shape=(h, w)`` mixes sizes: each map lies in a window of h..H rows and w..W cols at a
    random offset in the ``shape`` (H, W) frame, walls all around (``generator.random_params``);
    observations and states keep the frame's shape, so one program trains on every size.

    Drawing a map costs a few BFS sweeps, and inside ``vmap`` an auto-reset's work runs at
    every step. With ``pool_size=None`` each reset draws its map (exact, slow). With
    ``pool_size=P`` the state carries P maps drawn together (vectorised) at ``reset`` or
    ``refill``; each auto-reset takes the next one, wrapping after P episodes. A trainer that
    calls ``refill`` at least every P episodes gives every episode a fresh map at a fraction
    of the cost.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        obs_mode: str = "grid",
        split: str = "train",
        max_tries: int = 4,
        pool_size: int | None = None,
        min_shape: tuple[int, int] | None = None,
    ):
        if pool_size is not None and (isinstance(pool_size, bool) or not isinstance(pool_size, int) or pool_size < 1):
            raise ValueError(f"pool_size: {pool_size!r}; rule: None or a positive integer")
        self.pool_size = pool_size
        if obs_mode not in C.OBS_MODES:
            raise ValueError(f"obs_mode: {obs_mode!r} is unknown; rule: one of {C.OBS_MODES}")
        if split not in SPLITS:
            raise ValueError(f"split: {split!r} is unknown; rule: one of {', '.join(SPLITS)}")
        self.shape: tuple[int, int] = (int(shape[0]), int(shape[1]))
        if min_shape is not None:
            check_shapes(self.shape, split, min_shape)
        self.min_shape: tuple[int, int] = self.shape if min_shape is None else (int(min_shape[0]), int(min_shape[1]))
        self.obs_mode = obs_mode
        self.split = split
        self.max_tries = max_tries
        self._fixed = GridWorld(obs_mode=obs_mode)

    @property
    def name(self) -> str:
        """Environment name: ``RandomMapGridWorld-HxW-obs``, or ``-hxw-HxW-`` with mixed sizes."""
        sizes = f"{self.shape[0]}x{self.shape[1]}"
        if self.min_shape != self.shape:
            sizes = f"{self.min_shape[0]}x{self.min_shape[1]}-{sizes}"
        return f"RandomMapGridWorld-{sizes}-{self.obs_mode}"

    @property
    def num_actions(self) -> int:
        """Number of discrete actions (4)."""
        return C.NUM_ACTIONS

    @property
    def default_params(self) -> MapDistribution:
        """Walls 0.2, hazards 0.1, the paper's rewards, a 100-step limit."""
        return make_distribution()

    def action_space(self, params: MapDistribution | None = None) -> Discrete:
        """The four actions."""
        return Discrete(C.NUM_ACTIONS)

    def observation_space(self, params: MapDistribution | None = None) -> Box:
        """Box of the observation."""
        low = -1.0 if self.obs_mode == "offset" else 0.0
        return Box(low, 1.0, observation_shape(self.obs_mode, self.shape), jnp.float32)

    def sample_layout(self, key: chex.PRNGKey, params: MapDistribution) -> EnvParams:
        """One random reachable map of this env's split."""
        rewards = {f: getattr(params, f) for f in ("reward_goal", "reward_hazard", "reward_step", "reward_bump")}
        return random_params(
            key,
            self.shape,
            params.wall_density,
            params.hazard_density,
            max_tries=self.max_tries,
            max_steps=params.max_steps,
            split=self.split,
            min_shape=None if self.min_shape == self.shape else self.min_shape,
            **rewards,
        )

    def get_obs(self, state: RandomMapState, params: MapDistribution | None = None) -> chex.Array:
        """Observation of ``state`` on its own map."""
        return observe(self.obs_mode, state.pos, state.layout)

    def sample_pool(self, key: chex.PRNGKey, params: MapDistribution) -> EnvParams:
        """``pool_size`` maps drawn together: each field gets a leading (P,) axis."""
        if self.pool_size is None:
            raise ValueError("pool_size: None; rule: sample_pool needs an env made with a pool_size")
        return jax.vmap(lambda k: self.sample_layout(k, params))(prng.split(key, self.pool_size))

    def refill(self, key: chex.PRNGKey, state: RandomMapState, params: MapDistribution) -> RandomMapState:
        """Replace the pool with fresh maps (the current episode goes on on its map)."""
        if self.pool_size is None:
            return state
        return state.replace(pool=self.sample_pool(key, params), pool_next=jnp.zeros((), jnp.int32))

    def _start(self, layout: EnvParams, pool, pool_next) -> RandomMapState:
        return RandomMapState(
            pos=layout.start, time=jnp.zeros((), jnp.int32), layout=layout, pool=pool, pool_next=pool_next
        )

    def reset(self, key: chex.PRNGKey, params: MapDistribution | None = None) -> tuple[chex.Array, RandomMapState]:
        """Draw a map (and, with a pool, the pool) and start at the map's start cell."""
        params = self.default_params if params is None else params
        if self.pool_size is None:
            state = self._start(self.sample_layout(key, params), None, jnp.zeros((), jnp.int32))
        else:
            pool = self.sample_pool(key, params)
            state = self._start(jax.tree.map(lambda x: x[0], pool), pool, jnp.ones((), jnp.int32))
        return self.get_obs(state), state

    def _next_episode(self, key: chex.PRNGKey, state: RandomMapState, params: MapDistribution) -> RandomMapState:
        """The state of the next episode: a fresh map, or the pool's next one."""
        if self.pool_size is None:
            return self._start(self.sample_layout(key, params), None, state.pool_next)
        index = state.pool_next % self.pool_size
        layout = jax.tree.map(lambda x: x[index], state.pool)
        return self._start(layout, state.pool, state.pool_next + 1)

    def step(
        self, key: chex.PRNGKey, state: RandomMapState, action: chex.Array, params: MapDistribution | None = None
    ) -> tuple[chex.Array, RandomMapState, chex.Array, chex.Array, chex.Array, dict[str, Any]]:
        """One step; at an episode's end, auto-reset onto the next random map."""
        params = self.default_params if params is None else params
        key_step, key_reset = prng.split(key)
        inner = EnvState(pos=state.pos, time=state.time)
        _, inner, reward, terminated, truncated, info = self._fixed.step(key_step, inner, action, state.layout)
        continued = state.replace(pos=inner.pos, time=inner.time)
        fresh = self._next_episode(key_reset, state, params)
        done = terminated | truncated
        # Select everything but the pool (unchanged by a step; selecting it would copy it).
        state = jax.tree.map(
            lambda r, s: jnp.where(done, r, s), fresh.replace(pool=None), continued.replace(pool=None)
        ).replace(pool=state.pool)
        obs = jnp.where(done, self.get_obs(fresh), self.get_obs(continued))
        info = {**info, "final_layout": continued.layout}
        return obs, state, reward, terminated, truncated, info
