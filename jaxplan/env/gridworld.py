"""The functional grid-world environment (gymnax 1.x contract, no gymnax dependency)."""

from __future__ import annotations

import math
import numbers
from typing import Any

import chex
import jax
import jax.numpy as jnp

from jaxplan.env import constants as C
from jaxplan.env import dynamics, prng
from jaxplan.env.maps import GridMap, check_map, format_problems
from jaxplan.env.spaces import Box, Discrete
from jaxplan.env.types import EnvParams, EnvState, make_env_params


def observe(obs_mode: str, pos: chex.Array, params: EnvParams) -> chex.Array:
    """Observation of an agent at ``pos`` (2,) on the map in ``params``.

    Shapes: ``"offset"`` (2,), ``"onehot"`` (H*W,), ``"grid"`` (H, W, 4); float32.
    """
    h, w = params.cells.shape
    if obs_mode == "offset":
        # The tutorial's features, in (row, col) order: (agent - goal) / grid size.
        return ((pos - params.goal) / jnp.array([h, w], jnp.float32)).astype(jnp.float32)
    if obs_mode == "onehot":
        return jax.nn.one_hot(pos[0] * w + pos[1], h * w, dtype=jnp.float32)
    if obs_mode == "grid":
        agent = jnp.zeros((h, w), jnp.float32).at[pos[0], pos[1]].set(1.0)
        cells = params.cells
        layers = [cells == C.WALL, cells == C.HAZARD, cells == C.GOAL, agent]
        return jnp.stack([x.astype(jnp.float32) for x in layers], axis=-1)
    raise ValueError(f"obs_mode: {obs_mode!r} is unknown; rule: one of {C.OBS_MODES}")


def observation_shape(obs_mode: str, shape: tuple[int, int]) -> tuple[int, ...]:
    """Static observation shape for a map of ``shape`` (H, W)."""
    h, w = shape
    return {"offset": (2,), "onehot": (h * w,), "grid": (h, w, len(C.GRID_CHANNELS))}[obs_mode]


class GridWorld:
    """A deterministic grid world for path planning.

    - Observation (float32, mode chosen statically): ``"offset"`` (2,) the agent's offset from
      the goal in cells divided by (H, W) — the paper's two features; ``"onehot"`` (H*W,) the
      agent's cell; ``"grid"`` (H, W, 4) channels wall, hazard, goal, agent.
    - Action: int32 in ``0..3``: up, down, left, right (``constants.MOVES``).
    - Reward: ``reward_goal`` on entering the goal, ``reward_hazard`` on entering a hazard,
      plus ``reward_step`` every step and ``reward_bump`` when a move hits a wall or the border.
    - Termination: the goal or a hazard is entered. Truncation: ``time == max_steps`` without
      termination. Both auto-reset; ``info["final_observation"]`` holds the pre-reset obs.
    - State: ``EnvState(pos (2,) int32, time () int32)``; the map lives in ``EnvParams``.

    Example::

        env, params = jaxplan.env.make("paper-5x5", obs_mode="offset")
        obs, state = env.reset(jax.random.key(0), params)
        obs, state, reward, terminated, truncated, info = env.step(key, state, 3, params)
    """

    def __init__(self, obs_mode: str = "offset", default_map: str | GridMap = "paper-5x5"):
        if obs_mode not in C.OBS_MODES:
            raise ValueError(f"obs_mode: {obs_mode!r} is unknown; rule: one of {C.OBS_MODES}")
        self.obs_mode = obs_mode
        self._default_map = default_map
        self._default_settings: dict[str, Any] = {}  # max_steps and rewards given to ``make``

    @property
    def name(self) -> str:
        """Environment name."""
        return f"GridWorld-{self.obs_mode}"

    @property
    def num_actions(self) -> int:
        """Number of discrete actions (4)."""
        return C.NUM_ACTIONS

    @property
    def default_params(self) -> EnvParams:
        """Parameters of the default map: the settings given to ``make``, else the paper's rewards
        and a 100-step limit."""
        return make_params(self._default_map, **self._default_settings)

    def action_space(self, params: EnvParams | None = None) -> Discrete:
        """The four actions."""
        return Discrete(C.NUM_ACTIONS)

    def observation_space(self, params: EnvParams | None = None) -> Box:
        """Box of the observation for the map in ``params``."""
        params = self.default_params if params is None else params
        low = -1.0 if self.obs_mode == "offset" else 0.0
        return Box(low, 1.0, observation_shape(self.obs_mode, params.cells.shape), jnp.float32)

    def get_obs(self, state: EnvState, params: EnvParams) -> chex.Array:
        """Observation of ``state``."""
        return observe(self.obs_mode, state.pos, params)

    def reset(self, key: chex.PRNGKey, params: EnvParams | None = None) -> tuple[chex.Array, EnvState]:
        """Start an episode at ``params.start``: returns (obs, state)."""
        params = self.default_params if params is None else params
        state = EnvState(pos=params.start.astype(jnp.int32), time=jnp.zeros((), jnp.int32))
        return self.get_obs(state, params), state

    def step(
        self,
        key: chex.PRNGKey,
        state: EnvState,
        action: chex.Array,
        params: EnvParams | None = None,
    ) -> tuple[chex.Array, EnvState, chex.Array, chex.Array, chex.Array, dict[str, Any]]:
        """One step with auto-reset: (obs, state, reward, terminated, truncated, info)."""
        params = self.default_params if params is None else params
        key_reset, _ = prng.split(key)
        out = dynamics.outcome(params, state.pos, jnp.asarray(action, jnp.int32))
        time = state.time + 1
        terminated = out.terminated
        truncated = (time >= params.max_steps) & ~terminated
        next_state = EnvState(pos=out.pos, time=time)
        final_obs = self.get_obs(next_state, params)
        reset_obs, reset_state = self.reset(key_reset, params)
        done = terminated | truncated
        state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, next_state)
        obs = jnp.where(done, reset_obs, final_obs)
        info = {
            "final_observation": final_obs,
            "final_pos": out.pos,
            "reached_goal": out.reached_goal,
            "hit_hazard": out.hit_hazard,
            "bumped": out.bumped,
        }
        return obs, state, out.reward, terminated, truncated, info


# --------------------------------------------------------------------------- construction

# The settings of a map's rewards (fields of EnvParams).
REWARD_FIELDS = ("reward_goal", "reward_hazard", "reward_step", "reward_bump")


def settings_problems(max_steps=100, obs_mode: str | None = None, **rewards) -> list[str]:
    """Problems of the non-map settings: time limit, observation mode, rewards."""
    problems = []
    if isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral) or not 0 < int(max_steps) < 2**31:
        problems.append(
            f"max_steps: {max_steps!r} is not a positive integer; rule: the time limit is >= 1 step"
            " (and fits in int32); fix: e.g. max_steps=100"
        )
    if obs_mode is not None and obs_mode not in C.OBS_MODES:
        problems.append(f"obs_mode: {obs_mode!r} is unknown; rule: one of {', '.join(C.OBS_MODES)}")
    for field, value in rewards.items():
        if field not in REWARD_FIELDS:
            problems.append(f"{field}: unknown setting; rule: one of {', '.join(REWARD_FIELDS)}")
        elif isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            problems.append(f"{field}: {value!r} is not a finite number; rule: rewards are finite floats")
    return problems


def value_range(
    discount: float,
    reward_goal: float = 1.0,
    reward_hazard: float = -1.0,
    reward_step: float = 0.0,
    reward_bump: float = 0.0,
) -> tuple[float, float]:
    """(lowest, highest) discounted return any policy can get from any cell, rewards as in
    ``make_env_params`` (the paper's by default: (-1, 1) at every discount). A return is k
    non-terminal steps (``reward_step``, plus ``reward_bump`` on a bump), then maybe one terminal
    step (``reward_step`` plus the goal's or the hazard's reward); the time limit truncates and
    bootstraps, so a return may also never end. Its bounds are the terminal step's alone (k = 0)
    or the endless non-terminal ones' (``r / (1 - discount)``; infinite at ``discount = 1``)."""
    moves = (reward_step, reward_step + reward_bump)
    ends = (reward_step + reward_goal, reward_step + reward_hazard)

    def endless(r: float) -> float:
        if r == 0:
            return 0.0
        return r / (1.0 - discount) if discount < 1 else math.copysign(math.inf, r)

    return min(min(ends), endless(min(moves))), max(max(ends), endless(max(moves)))


def check_settings(
    map: str | GridMap, max_steps=100, obs_mode: str | None = None, **rewards
) -> tuple[GridMap | None, list[str]]:
    """Every problem of a map plus its settings, collected (nothing compiled)."""
    grid_map, problems = check_map(map)
    return grid_map, problems + settings_problems(max_steps, obs_mode, **rewards)


def make_params(map: str | GridMap = "paper-5x5", max_steps: int = 100, **rewards) -> EnvParams:
    """Validated ``EnvParams`` for a preset name, an ASCII map or a ``GridMap``.

    Rewards default to the paper's Table II: ``reward_goal=1``, ``reward_hazard=-1``,
    ``reward_step=0``, ``reward_bump=0``. Every problem is raised in one ``ValueError``.
    """
    grid_map, problems = check_settings(map, max_steps, None, **rewards)
    if problems or grid_map is None:
        raise ValueError(format_problems(problems))
    return make_env_params(grid_map.cells, grid_map.start, grid_map.goal, max_steps, **rewards)


def make(
    map: str | GridMap = "paper-5x5", obs_mode: str = "offset", max_steps: int = 100, **rewards
) -> tuple[GridWorld, EnvParams]:
    """``(env, params)`` for a map, validating every setting first (one ``ValueError``)."""
    _, problems = check_settings(map, max_steps, obs_mode, **rewards)
    if problems:
        raise ValueError(format_problems(problems))
    env = GridWorld(obs_mode=obs_mode, default_map=map)
    env._default_settings = {"max_steps": max_steps, **rewards}
    return env, make_params(map, max_steps, **rewards)
