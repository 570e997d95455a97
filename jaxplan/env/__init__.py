"""The functional grid-world environment: maps, dynamics, the env and a random map generator.

Public API: ``GridWorld``, ``make``, ``make_params``, ``EnvState``, ``EnvParams``,
``GridMap``, ``parse``, ``get_map``, ``read_map_spec``, ``PRESETS``, ``random_params``, and the constants module.
"""

from jaxplan.env import constants
from jaxplan.env.generator import random_params
from jaxplan.env.gridworld import GridWorld, check_settings, make, make_params, observation_shape, observe
from jaxplan.env.maps import PRESETS, GridMap, check_map, get_map, parse, preset_names, read_map_spec
from jaxplan.env.spaces import Box, Discrete
from jaxplan.env.types import EnvParams, EnvState, make_env_params

__all__ = [
    "Box",
    "Discrete",
    "EnvParams",
    "EnvState",
    "GridMap",
    "GridWorld",
    "PRESETS",
    "check_map",
    "check_settings",
    "constants",
    "get_map",
    "make",
    "make_env_params",
    "make_params",
    "observation_shape",
    "observe",
    "parse",
    "preset_names",
    "random_params",
    "read_map_spec",
]
