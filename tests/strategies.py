"""Hypothesis strategies shared by the env and planning tests."""

import numpy as np
import reference_env as ref
from hypothesis import strategies as st

CELL_CHOICES = (ref.EMPTY, ref.EMPTY, ref.EMPTY, ref.WALL, ref.WALL, ref.HAZARD)  # 1/2 empty, 1/3 wall, 1/6 hazard


@st.composite
def layouts(draw, shapes):
    """(cells, start, goal): any layout of one of ``shapes`` with an empty start and one goal (reachable or not)."""
    h, w = draw(st.sampled_from(shapes))
    codes = draw(st.lists(st.sampled_from(CELL_CHOICES), min_size=h * w, max_size=h * w))
    start = draw(st.integers(0, h * w - 1))
    goal = draw(st.integers(0, h * w - 2))
    goal += goal >= start
    cells = np.array(codes, np.int8).reshape(h, w)
    start, goal = divmod(start, w), divmod(goal, w)
    cells[start] = ref.EMPTY
    cells[goal] = ref.GOAL
    return cells, start, goal
