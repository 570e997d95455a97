"""Constants of the grid world: cell codes, actions and the move table.

Coordinates are always ``(row, col)``, row 0 at the top, col 0 at the left.
"""

import numpy as np

# Cell codes stored in ``EnvParams.cells`` (int8, shape (H, W)).
EMPTY = 0  # free cell, reward ``reward_step``
WALL = 1  # impassable: moving into it leaves the agent in place
HAZARD = 2  # the paper's black square: reward ``reward_hazard``, terminates
GOAL = 3  # the paper's yellow circle: reward ``reward_goal``, terminates
NUM_CELL_TYPES = 4

# Actions, in this order (index = action id).
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("up", "down", "left", "right")
NUM_ACTIONS = 4

# MOVES[a] = (d_row, d_col) for action a; shape (NUM_ACTIONS, 2), int32.
MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int32)

# ASCII characters of the map format.
CHAR_EMPTY = "."
CHAR_WALL = "#"
CHAR_HAZARD = "X"
CHAR_GOAL = "G"
CHAR_START = "S"
CHAR_TO_CELL = {
    CHAR_EMPTY: EMPTY,
    CHAR_START: EMPTY,
    CHAR_WALL: WALL,
    CHAR_HAZARD: HAZARD,
    CHAR_GOAL: GOAL,
}

# Observation modes (chosen statically on the env object).
OBS_MODES = ("offset", "onehot", "grid")
# Channels of the "grid" observation, in this order.
GRID_CHANNELS = ("wall", "hazard", "goal", "agent")

# Map size limits (cells per side).
MIN_SIZE = 1
MAX_SIZE = 64
