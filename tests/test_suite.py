"""The map suite (``jaxplan.env.suite``): its files are what the seeded generator gives, every
map qualifies, and sweeps take the suite by name."""

import json

import numpy as np
import pytest

from jaxplan.env import constants as C
from jaxplan.env import suite
from jaxplan.env.bfs import bfs_distances_host
from jaxplan.experiments.sweep_spec import SweepError, expand_maps, parse_args, parse_map


@pytest.mark.parametrize("size", [pytest.param(s, marks=pytest.mark.slow) if s > 5 else s for s in suite.SIZES])
def test_suite_files_are_the_seeded_generators_maps(size):
    saved, fresh = suite.load(size), suite.generate(size)
    assert saved.ascii() == fresh.ascii()


@pytest.mark.parametrize("size", suite.SIZES)
def test_every_suite_map_has_walls_hazards_and_a_long_enough_reachable_path(size):
    maps = suite.load(size)
    assert len(maps) == suite.MAPS_PER_SIZE and maps.shape == (size, size)
    assert len(set(maps.map_keys())) == len(maps), "no map twice"
    for i in range(len(maps)):
        cells = maps.cells[i]
        assert (cells == C.WALL).any() and (cells == C.HAZARD).any()
        d = bfs_distances_host(cells, tuple(maps.goal[i]))[tuple(maps.start[i])]
        assert d == maps.bfs[i] >= suite.min_path(size)


def test_sweeps_take_the_suite_by_name():
    names = expand_maps(("suite-8x8", "paper-5x5"))
    assert names == (*(f"suite-8x8-{i}" for i in range(8)), "paper-5x5")
    assert len(expand_maps(("suite",))) == len(suite.SIZES) * suite.MAPS_PER_SIZE
    spec = parse_map("suite-10x10-3")
    assert spec.shape == (10, 10) and spec.ascii == suite.load(10).ascii()[3]
    assert parse_args(["--maps", "suite-5x5", "--seeds", "2"]).maps == tuple(f"suite-5x5-{i}" for i in range(8))


@pytest.mark.parametrize(
    "name, message",
    [("suite-9x9", "rule: suite or one of suite-5x5"), ("suite-8x8-8", "suite-8x8-0 .. -7"), ("suite-7x7-0", "N in")],
)
def test_unknown_suite_names_are_refused(name, message):
    with pytest.raises(SweepError, match=message):
        parse_map(name) if name.count("-") == 2 else expand_maps((name,))


def test_suite_spec_file_names_the_suite_and_every_preset_map():
    spec = parse_args(["--spec", str(suite.FOLDER.parents[2] / "experiments" / "suite.toml")])
    assert set(spec.maps) >= set(expand_maps(("suite",)))
    assert {"paper-5x5", "tutorial-4x4", "maze-10x10", "rooms-16x16"} <= set(spec.maps)
    assert spec.presets == ("default",) and spec.seeds == 16 and not spec.overrides
    assert np.all([a in spec.algorithms for a in ("dqn", "double", "dueling", "double_dueling")])


# The suite's learning test: a small part of `make suite` (the 5x5 maps and the 8x8 maps of the
# commonest budget of at most 50k env steps, DQN and Double DQN, 2 seeds: one program per size,
# as a map of another budget would be a program of its own), through the sweep as the make
# target runs it, with nothing set but the map and the comparison's stop rule (each call ends
# once every seed in it is optimal from the start for STOP_ROWS rows and from every free cell).
SMALL_SUITE_SEEDS = 2
MIN_OPTIMAL_FROM_START = 0.9  # measured at 4 seeds: 64/64 runs optimal on 5x5, 47/48 on six 8x8 maps
STOP_ROWS = 10  # compare.STOP_ROWS


@pytest.mark.slow
@pytest.mark.xdist_group("suite-learning")
def test_default_preset_solves_small_suite_maps_with_nothing_set_but_the_map(tmp_path):
    import csv
    import statistics

    from jaxplan.experiments import sweep
    from jaxplan.presets import map_budget

    budgets = {name: map_budget(text)["total_steps"] for name, text in suite.named_maps((8,)).items()}
    common = statistics.mode(b for b in budgets.values() if b <= 50_000)
    eight = [name for name, budget in budgets.items() if budget == common]
    maps = ["suite-5x5", *eight]
    argv = ["--maps", *maps, "--algorithms", "dqn,double", "--presets", "default", "--seeds", str(SMALL_SUITE_SEEDS)]
    argv += ["--stop-when-solved", str(STOP_ROWS), "--stop-every-cell"]
    report = sweep.run(parse_args([*argv, "--out", str(tmp_path), "--no-plots"]))
    assert report.remaining == 0
    for cell in (tmp_path / "cells").glob("*.json"):  # each cell trained at most its map's budget
        data = json.loads(cell.read_text())
        budget = data["identity"]["config"]["total_steps"]
        assert data["steps_run"] <= budget and data["steps_run"] == data["curves"]["env_steps"][-1]
    with open(tmp_path / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == (8 + len(eight)) * 2 * SMALL_SUITE_SEEDS
    for size in ("5x5", "8x8"):
        mine = [r for r in rows if r["map"].startswith(f"suite-{size}")]
        rate = np.mean([r["optimal"] == "1" for r in mine])
        print(f"suite {size}: {rate:.3f} of {len(mine)} runs optimal from the start")
        assert rate >= MIN_OPTIMAL_FROM_START, (size, rate)
        assert all(r["diverged_row"] == "" for r in mine)
    table = (tmp_path / "by_shape.md").read_text()
    runs_5x5 = 8 * SMALL_SUITE_SEEDS
    assert f"| 5x5 | dqn | default | 8 | {runs_5x5} |" in table and "| 8x8 | double | default |" in table
