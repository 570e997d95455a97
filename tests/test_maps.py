"""Maps: presets, the ASCII format, and validation (every problem, named by field, in one ValueError)."""

import math

import numpy as np
import pytest
import reference_env as ref
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxplan.env import PRESETS, GridMap, GridWorld, check_map, get_map, make, make_params, parse, preset_names
from jaxplan.env import constants as C
from jaxplan.env.maps import layout_problems

# --------------------------------------------------------------------------- presets and format


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets__parse_validate_and_round_trip(name):
    grid_map = get_map(name)
    assert grid_map.name == name
    assert grid_map.cells.dtype == np.int8
    assert ref.path_exists(grid_map.cells, grid_map.start, grid_map.goal)
    assert parse(grid_map.to_ascii()) == grid_map
    cells, start, goal = ref.from_ascii(PRESETS[name])
    np.testing.assert_array_equal(grid_map.cells, cells)
    assert (grid_map.start, grid_map.goal) == (start, goal)


def test_presets__names_include_the_paper_tutorial_and_larger_maps():
    names = preset_names()
    assert {"paper-5x5", "tutorial-4x4"} <= set(names)
    sizes = [get_map(n).shape for n in names]
    assert (10, 10) in sizes and (16, 16) in sizes


def test_presets__paper_5x5_is_the_two_hazard_layout_on_a_5x5_grid():
    m = get_map("paper-5x5")
    assert m.shape == (5, 5) and m.start == (0, 0) and m.goal == (2, 2)
    assert sorted(zip(*np.nonzero(m.cells == C.HAZARD), strict=True)) == [(1, 2), (2, 1)]
    assert not (m.cells == C.WALL).any()


def test_presets__tutorial_4x4_is_the_tutorials_maze():
    m = get_map("tutorial-4x4")
    assert m.shape == (4, 4) and m.start == (0, 0) and m.goal == (2, 2)
    assert list(zip(*np.nonzero(m.cells == C.HAZARD), strict=True)) == [(1, 2)]
    assert not (m.cells == C.WALL).any()


def test_parse__ignores_indentation_and_surrounding_blank_lines():
    a = parse("\n\n    S.#\n    X.G\n\n   \n")
    b = parse("S.#\nX.G")
    assert a == b and hash(a) == hash(b)
    assert a.start == (0, 0) and a.goal == (1, 2)
    np.testing.assert_array_equal(a.cells, [[C.EMPTY, C.EMPTY, C.WALL], [C.HAZARD, C.EMPTY, C.GOAL]])


def test_parse__ascii_map_and_preset_name_give_equal_params():
    text = PRESETS["tutorial-4x4"]
    assert get_map(text) == get_map("tutorial-4x4")
    a, b = make_params(text), make_params("tutorial-4x4")
    np.testing.assert_array_equal(a.cells, b.cells)
    np.testing.assert_array_equal(a.start, b.start)


def test_grid_map__equality_depends_on_layout_start_and_goal():
    a = parse("S..\n..G")
    assert a != parse("..S\n..G") and a != parse("S.G\n...") and a != parse("S#.\n..G")
    assert a == GridMap(a.cells.copy(), a.start, a.goal, name="other")


# --------------------------------------------------------------------------- validation


def raises_naming(field, *fragments, **kwargs):
    """``make(**kwargs)`` raises one ValueError naming ``field`` (as 'field:') and each fragment."""
    with pytest.raises(ValueError) as info:
        make(**kwargs)
    message = str(info.value)
    assert f"{field}:" in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


@pytest.mark.parametrize("text", ["", "   ", "\n\n", "  \n  \n"])
def test_validation__empty_map_names_the_map(text):
    raises_naming("map", "empty", map=text)


def test_validation__ragged_map_names_the_row():
    msg = raises_naming("map", "ragged", "row 1 has 2 characters", map="S..\n..\n..G")
    assert "row 2" not in msg


def test_validation__unknown_character_is_named_with_its_position():
    raises_naming("map", "unknown character '?'", "row 0, col 2", map="S.?\n..G")
    raises_naming("map", "unknown character '\\t'", map="S\t.\n..G")


@pytest.mark.parametrize(
    "text, size",
    [
        ("S" + "." * 63 + "G", "1x65"),
        ("\n".join(["S."] + [".."] * 63 + [".G"]), "65x2"),
    ],
)
def test_validation__size_out_of_range_names_the_size(text, size):
    raises_naming("map", f"size {size}", "64", map=text)


def test_validation__largest_allowed_size_is_accepted():
    make_params("S" + "." * 62 + "G")  # 1x64
    with pytest.raises(ValueError, match="preset"):
        make(map="no-such-preset")


@pytest.mark.parametrize(
    "text, field, fragment",
    [
        ("...\n..G", "start", "no 'S'"),
        ("S.S\n..G", "start", "2 'S'"),
        ("S..\n...", "goal", "no 'G'"),
        ("S.G\n..G", "goal", "2 'G'"),
    ],
)
def test_validation__start_and_goal_must_each_appear_once(text, field, fragment):
    raises_naming(field, fragment, "exactly one", map=text)


@pytest.mark.parametrize("code, kind", [(C.WALL, "a wall"), (C.HAZARD, "a hazard"), (C.GOAL, "the goal")])
def test_validation__start_on_a_wall_or_hazard_is_rejected(code, kind):
    cells = np.array([[code, C.EMPTY, C.GOAL]], np.int8)
    if code == C.GOAL:
        cells[0, 2] = C.EMPTY
    grid_map = GridMap(cells, start=(0, 0), goal=(0, 0) if code == C.GOAL else (0, 2))
    for call in (get_map, make_params, lambda m: make(m)):
        with pytest.raises(ValueError, match=f"start: .* is on {kind}"):
            call(grid_map)
    found, problems = check_map(grid_map)
    assert found is None and len(problems) == 1 and problems[0].startswith("start:")


def test_validation__explicit_layouts_check_goal_and_coordinates():
    cells = np.array([[C.EMPTY, C.EMPTY, C.GOAL]], np.int8)
    assert any(p.startswith("goal:") for p in layout_problems(cells, (0, 0), (0, 1)))  # goal not at a 'G'
    two_goals = np.array([[C.EMPTY, C.GOAL, C.GOAL]], np.int8)
    assert any("2 goal cells" in p for p in layout_problems(two_goals, (0, 0), (0, 1)))
    assert any(p.startswith("start:") and "off the" in p for p in layout_problems(cells, (1, 0), (0, 2)))
    assert any(p.startswith("goal:") and "off the" in p for p in layout_problems(cells, (0, 0), (0, 3)))
    assert any("unknown cell codes [7]" in p for p in layout_problems(np.array([[0, 7, 3]]), (0, 0), (0, 2)))
    assert any("2-D" in p for p in layout_problems(np.zeros(3), (0, 0), (0, 2)))
    assert any("size 1x1" in p for p in layout_problems(np.zeros((1, 1)), (0, 0), (0, 0)))
    assert layout_problems(cells, (0, 0), (0, 2)) == []


def test_validation__unreachable_goal_says_how_many_cells_bfs_reached():
    raises_naming("map", "unreachable", "BFS reached 1 of 3 cells", map="S#G")
    raises_naming("map", "unreachable", "BFS reached 3 of 9 cells", map="S.X\n.X.\nX.G")
    # The goal itself never blocks: it is entered (and ends the episode), so it is reachable.
    make_params("SG")


@pytest.mark.parametrize("max_steps", [0, -3, 2.5, True, "100", None, 2**31])
def test_validation__time_limit_must_be_a_positive_integer(max_steps):
    raises_naming("max_steps", repr(max_steps), map="paper-5x5", max_steps=max_steps)


def test_validation__numpy_integer_time_limit_and_numpy_float_rewards_are_accepted():
    env, params = make("paper-5x5", max_steps=np.int64(7), reward_step=np.float32(-0.5), reward_goal=np.float64(2))
    assert int(params.max_steps) == 7 and float(params.reward_step) == -0.5 and float(params.reward_goal) == 2.0


def test_validation__unknown_observation_mode_is_named():
    raises_naming("obs_mode", "'pixels'", "offset", map="paper-5x5", obs_mode="pixels")
    with pytest.raises(ValueError, match="obs_mode:"):
        GridWorld("pixels")


@pytest.mark.parametrize("field", ["reward_goal", "reward_hazard", "reward_step", "reward_bump"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float32("nan"), "1", None])
def test_validation__rewards_must_be_finite_numbers(field, value):
    raises_naming(field, "finite", map="paper-5x5", **{field: value})
    with pytest.raises(ValueError, match=f"{field}:"):
        make_params("paper-5x5", **{field: value})


def test_validation__unknown_reward_setting_is_named():
    raises_naming("reward_wall", "unknown setting", map="paper-5x5", reward_wall=-1.0)


def test_validation__every_problem_is_reported_in_one_error():
    msg = raises_naming(
        "map",
        "4 problems",
        "max_steps: 0",
        "reward_step: nan",
        "obs_mode: 'rgb'",
        "unknown character 'Z'",
        map="S.Z\n..G",
        max_steps=0,
        reward_step=math.nan,
        obs_mode="rgb",
    )
    assert msg.count("\n  - ") == 4
    msg = raises_naming("start", "start:", "goal:", "ragged", map="...\n.", max_steps=1)
    msg = raises_naming("map", "2 problems", "size 1x66", "start:", map="SS" + "." * 63 + "G")


def test_validation__happens_before_any_compile_and_good_settings_pass():
    env, params = make("maze-10x10", obs_mode="grid", max_steps=1, reward_step=-0.01, reward_bump=-0.1)
    assert env.obs_mode == "grid" and int(params.max_steps) == 1
    np.testing.assert_allclose(float(params.reward_bump), -0.1, rtol=1e-6)


# --------------------------------------------------------------------------- hypothesis: validator iff BFS


@st.composite
def ascii_maps(draw):
    """ASCII maps with exactly one S and one G (so reachability is the only rule that can fail)."""
    h = draw(st.integers(1, 7))
    w = draw(st.integers(2 if h == 1 else 1, 7))
    chars = draw(st.lists(st.sampled_from("..#X"), min_size=h * w, max_size=h * w))
    s = draw(st.integers(0, h * w - 1))
    g = draw(st.integers(0, h * w - 2))
    g += g >= s
    chars[s], chars[g] = "S", "G"
    return "\n".join("".join(chars[r * w : (r + 1) * w]) for r in range(h))


@settings(max_examples=300, deadline=None)
@given(text=ascii_maps())
def test_property__validator_accepts_a_map_iff_bfs_finds_a_path(text):
    cells, start, goal = ref.from_ascii(text)
    reached = ref.reachable_from(cells, start)
    has_path = bool(reached[goal])
    grid_map, problems = check_map(text)
    assert (grid_map is not None) == has_path == (problems == [])
    assert (layout_problems(cells, start, goal) == []) == has_path
    if has_path:
        parsed = parse(text)
        assert parsed.to_ascii() == text
        assert (parsed.start, parsed.goal) == (start, goal)
        np.testing.assert_array_equal(parsed.cells, cells)
    else:
        with pytest.raises(ValueError) as info:
            parse(text)
        message = str(info.value)
        assert message.startswith("map:") and "unreachable" in message
        assert f"BFS reached {int(reached.sum())} of {cells.size} cells" in message
        with pytest.raises(ValueError, match="unreachable"):
            make(text)


@settings(max_examples=200, deadline=None)
@given(text=ascii_maps(), extra=st.sampled_from(["S", "G", "?"]), where=st.integers(0, 48))
def test_property__a_second_start_or_goal_or_a_bad_character_is_always_reported(text, extra, where):
    chars = list(text)
    spots = [i for i, ch in enumerate(chars) if ch in ".#X"]
    if not spots:
        return
    chars[spots[where % len(spots)]] = extra
    _, problems = check_map("".join(chars))
    field = {"S": "start:", "G": "goal:", "?": "map: unknown character"}[extra]
    assert any(p.startswith(field) for p in problems), problems
