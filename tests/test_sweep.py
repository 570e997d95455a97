"""``make sweep``: tidy outputs, resuming an interrupted sweep, spec files and bad input.

Compiles dominate (tens of seconds each on a loaded 2-core machine), so the training tests share
one tiny sweep whose four cells (dqn and double on paper-5x5 and a random 5x5 map) all run in
one compiled program: every later run in this module reuses it from the in-process cache.
"""

import csv
import dataclasses
import io
import json
import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxplan.experiments import runner, sweep, sweep_spec
from jaxplan.report import sweep as tables
from jaxplan.training import programs

pytestmark = pytest.mark.xdist_group("sweep")

SEEDS = 3
TINY = [
    "--algorithms", "dqn,double",
    "--maps", "paper-5x5,seeded-5x5",
    "--presets", "paper",
    "--seeds", str(SEEDS),
    "--steps", "600",
    "--set", "log_every=200",
    "--cells-per-call", "1",
]  # fmt: skip


def _cells(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}


def _read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """A sweep interrupted (Ctrl-C) right after its first cell file, then rerun to the end."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    calls = []

    def interrupt(cell):
        calls.append(cell.hash)
        raise KeyboardInterrupt

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep, "_cell_written", interrupt)
        rc = sweep.main([*TINY, "--out", str(out), "--no-progress"])
    after_interrupt = _cells(out)
    first = (out / "cells" / next(iter(after_interrupt))).read_text()
    stream = io.StringIO()
    report = sweep.run(sweep.parse_args([*TINY, "--out", str(out)]), stream=stream)
    return dict(
        out=out, rc=rc, calls=calls, after_interrupt=after_interrupt, first=first, report=report, log=stream.getvalue()
    )


def test_interrupted_sweep_reruns_only_the_missing_cells(resumed):
    assert resumed["rc"] == 130
    assert len(resumed["calls"]) == 1 and len(resumed["after_interrupt"]) == 1
    assert not list((resumed["out"] / "cells").glob(".*tmp")), "no temporary files left behind"
    report = resumed["report"]
    assert report.cells == 4 and report.skipped == 1 and len(report.trained) == 3 and report.remaining == 0
    assert resumed["calls"][0] not in report.trained
    now = _cells(resumed["out"])
    assert len(now) == 4
    (name, mtime), *_ = resumed["after_interrupt"].items()
    assert now[name] == mtime and (resumed["out"] / "cells" / name).read_text() == resumed["first"]
    # non-TTY progress: a start line, one line per trained cell, a summary
    lines = resumed["log"].strip().splitlines()
    assert len(lines) == 2 + 3 and all("ETA" in line for line in lines[1:4]) and "3 trained" in lines[-1]


def test_outputs_are_tidy(resumed):
    out = resumed["out"]
    rows = _read_csv(out / "runs.csv")
    assert len(rows) == 4 * SEEDS
    expected = {"algorithm", "map", "preset", "seed", "success", "optimal", "length_ratio", "success_all"}
    expected |= {"optimal_all", "hazard_all", "bias_mean", "bias_start", "loss", "steps_to_optimal", "wall_s"}
    assert expected <= set(rows[0])
    assert {(r["algorithm"], r["map"]) for r in rows} == {
        (a, m) for a in ("dqn", "double") for m in ("paper-5x5", "seeded-5x5")
    }
    assert sorted({r["seed"] for r in rows}) == [str(i) for i in range(SEEDS)]
    for r in rows:
        assert r["success"] in ("0", "1") and r["optimal"] in ("0", "1")
        assert r["steps_to_optimal"] == "" or int(r["steps_to_optimal"]) in (400, 600)
        assert math.isfinite(float(r["loss"])) and float(r["wall_s"]) > 0
        assert (r["length_ratio"] == "inf") == (r["success"] == "0")
    agg = _read_csv(out / "aggregate.csv")
    assert len(agg) == 4
    for a in agg:
        assert int(a["n"]) == SEEDS
        for f in ("success", "optimal", "optimal_all", "bias_mean", "loss"):
            lo, mean, hi = (float(a[f"{f}_{s}"]) for s in ("lo", "mean", "hi"))
            assert lo <= mean + 1e-9 and mean <= hi + 1e-9
        per_seed = [float(r["optimal_all"]) for r in rows if r["cell"] == a["cell"]]
        assert float(a["optimal_all_mean"]) == pytest.approx(np.mean(per_seed))
    md = (out / "aggregate.md").read_text()
    assert md.count("\n| dqn |") + md.count("\n| double |") == 4 and "bootstrap" in md
    import matplotlib.image

    for name in ("final_rates.png", "curves.png"):
        img = matplotlib.image.imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["complete"] and len(manifest["cells"]) == 4 and "jax" in manifest["provenance"]["versions"]
    for path in (out / "cells").glob("*.json"):
        assert json.loads(path.read_text())["divergence"] is None  # outcome.divergence_report: no seed diverged


def test_random_map_cells_get_one_reachable_map_per_seed_shared_across_algorithms(resumed):
    from jaxplan.env.maps import check_map

    cells = {c.label: c for c in sweep.plan(sweep.parse_args([*TINY, "--out", str(resumed["out"])]))}
    maps = {}
    for alg in ("dqn", "double"):
        data = json.loads(sweep.cell_path(resumed["out"], cells[f"{alg} seeded-5x5 paper"]).read_text())
        maps[alg] = data["maps"]
        assert len(set(data["maps"])) == SEEDS
        assert all(check_map(m)[1] == [] and len(m.split("\n")) == 5 for m in data["maps"])
    assert maps["dqn"] == maps["double"]
    assert cells["dqn seeded-5x5 paper"].config.map == sweep_spec.open_grid(5, 5)


def test_rerun_skips_complete_cells_and_retrains_damaged_ones(resumed, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(resumed["out"], out)
    args = [*TINY, "--out", str(out), "--no-progress", "--no-plots"]
    assert sweep.run(sweep.parse_args(args)).trained == []
    before = _cells(out)
    deleted, truncated, kept = sorted(before)[:3]
    (out / "cells" / deleted).unlink()
    text = (out / "cells" / truncated).read_text()
    (out / "cells" / truncated).write_text(text[: len(text) // 2])
    (out / "cells" / f".{kept}.123.tmp").write_text("{")  # a crash mid-write leaves only a temp file
    report = sweep.run(sweep.parse_args(args))
    assert sorted(f"{h}.json" for h in report.trained) == sorted([deleted, truncated])
    after = _cells(out)
    assert set(after) == set(before)
    assert all(after[n] == before[n] for n in before if n not in (deleted, truncated))
    assert len(_read_csv(out / "runs.csv")) == 4 * SEEDS


def test_changed_settings_never_mix_with_old_cells(resumed, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(resumed["out"], out)
    old = set(_cells(out))
    # max_steps is traced: new cells, same compiled program
    args = [*TINY, "--set", "max_steps=50", "--out", str(out), "--no-progress", "--no-plots"]
    report = sweep.run(sweep.parse_args(args))
    assert len(report.trained) == 4 and report.skipped == 0 and report.stale == 4
    assert not old & {f"{h}.json" for h in report.trained}
    rows = _read_csv(out / "runs.csv")
    assert len(rows) == 4 * SEEDS and {r["cell"] for r in rows} == set(report.trained)
    assert len(_read_csv(out / "aggregate.csv")) == 4


@pytest.mark.slow
def test_batched_and_chunked_calls_match_one_cell_per_call(resumed, tmp_path):
    out = tmp_path / "out"
    args = [*TINY, "--cells-per-call", "4", "--chunks", "2", "--out", str(out), "--no-progress", "--no-plots"]
    report = sweep.run(sweep.parse_args(args))
    assert len(report.trained) == 4
    assert sorted(_cells(out)) == sorted(_cells(resumed["out"]))  # same hashes: batching is not a setting
    for name in _cells(out):
        a = json.loads((out / "cells" / name).read_text())
        b = json.loads((resumed["out"] / "cells" / name).read_text())
        assert a["timing"]["cells_in_call"] == 4 and b["timing"]["cells_in_call"] == 1
        for ra, rb in zip(a["rows"], b["rows"], strict=True):
            for key in ("success", "optimal", "length", "steps_to_optimal"):
                assert ra[key] == rb[key]
            for key in ("success_all", "optimal_all", "bias_mean", "bias_start", "loss"):
                assert ra[key] == pytest.approx(rb[key], rel=1e-4, abs=1e-6)


# --------------------------------------------------------------------------- planning (no compile)


TOML_SPEC = """
algorithms = ["dqn", "double_dueling"]
maps = ["paper-5x5", "seeded-8x8:walls=0.25:hazards=0.05"]
presets = ["paper"]
seeds = 4
steps = 1_000

[grid]
lr = [1e-3, 3e-4]
hidden = [[16], [8, 8]]

[set]
max_steps = 50
"""

FLAGS = [
    "--algorithms", "dqn", "double_dueling",
    "--maps", "paper-5x5,seeded-8x8:walls=0.25:hazards=0.05",
    "--presets", "paper", "--seeds", "4", "--steps", "1000",
    "--grid", "lr=1e-3,3e-4", "hidden=16,8x8",
    "--set", "max_steps=50",
]  # fmt: skip


def _hashes(spec):
    return [c.hash for c in sweep.plan(spec)]


def test_spec_files_toml_and_json_equal_the_flags(tmp_path):
    toml_path = tmp_path / "sweep.toml"
    toml_path.write_text(TOML_SPEC)
    json_path = tmp_path / "sweep.json"
    json_path.write_text(
        json.dumps(
            {
                "algorithms": ["dqn", "double_dueling"],
                "maps": ["paper-5x5", "seeded-8x8:walls=0.25:hazards=0.05"],
                "presets": ["paper"],
                "seeds": 4,
                "steps": 1000,
                "grid": {"lr": [1e-3, 3e-4], "hidden": [[16], [8, 8]]},
                "set": {"max_steps": 50},
            }
        )
    )
    from_flags = sweep.parse_args(FLAGS)
    from_toml = sweep.parse_args(["--spec", str(toml_path)])
    from_json = sweep.parse_args(["--spec", str(json_path)])
    assert from_toml.to_dict() == from_flags.to_dict() == from_json.to_dict()
    cells = sweep.plan(from_toml)
    assert len(cells) == 2 * 2 * 1 * 4 and _hashes(from_json) == [c.hash for c in cells]
    assert {c.config.max_steps for c in cells} == {50} and {c.config.total_steps for c in cells} == {1000}
    assert {c.config.hidden for c in cells} == {(16,), (8, 8)}
    # flags override the file
    assert sweep.parse_args(["--spec", str(toml_path), "--seeds", "2", "--grid", "lr=0.01"]).seeds == 2
    assert sweep.parse_args(["--spec", str(toml_path), "--grid", "lr=0.01"]).grid["lr"] == [0.01]


def test_the_stop_rule_is_part_of_every_cell_and_its_hash(tmp_path):
    """``--stop-when-solved K [--stop-every-cell]``: one ``SolvedStop`` for every cell, in its
    identity (results at a stop never mix with whole-budget ones); without it the identity has
    no stop key, so the cells of a sweep from before the rule keep their hashes."""
    from jaxplan.training.outcome import SolvedStop

    plain = sweep.plan(sweep.parse_args(FLAGS))
    assert {c.stop for c in plain} == {None} and all("stop" not in c.identity() for c in plain)
    stopped = sweep.plan(sweep.parse_args([*FLAGS, "--stop-when-solved", "10", "--stop-every-cell"]))
    assert {c.stop for c in stopped} == {SolvedStop(10, every_cell=True)}
    assert stopped[0].identity()["stop"] == {"rows": 10, "every_cell": True}
    assert not {c.hash for c in plain} & {c.hash for c in stopped}
    assert sweep.plan(sweep.parse_args([*FLAGS, "--stop-when-solved", "0"]))[0].hash == plain[0].hash  # 0: off
    spec_file = tmp_path / "stop.toml"
    spec_file.write_text("stop_when_solved = 10\nstop_every_cell = true\n" + TOML_SPEC)  # before the tables
    assert [c.hash for c in sweep.plan(sweep.parse_args(["--spec", str(spec_file)]))] == [c.hash for c in stopped]


def test_cells_sharing_a_static_key_share_one_program():
    spec = sweep.parse_args(
        ["--algorithms", "dqn,double,dueling,tabular", "--maps", "paper-5x5,seeded-5x5,tutorial-4x4",
         "--presets", "paper", "--grid", "lr=1e-3,3e-4", "discount=0.9,0.99", "--seeds", "2"]
    )  # fmt: skip
    cells = sweep.plan(spec)
    groups = sweep._groups(cells)
    assert len(cells) == 4 * 3 * 4
    # (plain: dqn+double, dueling, tabular) x (5x5 shape, 4x4 shape)
    assert len(groups) == 3 * 2
    assert max(len(g) for g in groups.values()) == 2 * 2 * 4
    widths = sweep.parse_args(
        ["--algorithms", "dqn", "--maps", "paper-5x5", "--presets", "paper", "--grid", "hidden=8,16"]
    )
    assert len(sweep._groups(sweep.plan(widths))) == 2
    # --steps fits every preset's prefill and log_every; hashes are stable and distinct
    planned = sweep.plan(sweep.parse_args(["--algorithms", "dqn,tabular", "--maps", "paper-5x5", "--steps", "2000"]))
    steps = {(c.algorithm, c.preset): c.config.total_steps for c in planned}
    assert steps == {
        ("dqn", "paper"): 2000,
        ("dqn", "default"): 2000,
        ("tabular", "paper"): 2001,
        ("tabular", "default"): 2001,
    }
    assert len(set(_hashes(spec))) == len(cells) and _hashes(spec) == _hashes(spec)


def test_defaults_cover_the_issue():
    spec = sweep.parse_args([])
    assert spec.seeds == 64 and spec.presets == ("paper", "default")
    assert set(spec.algorithms) == {"dqn", "double", "dueling", "double_dueling", "tabular"}
    assert {"paper-5x5", "tutorial-4x4", "maze-10x10", "rooms-16x16"} < set(spec.maps)
    assert any(m.startswith("seeded-") for m in spec.maps)
    assert len(sweep.plan(spec)) == 5 * 5 * 2


def test_dry_run_and_map_files(tmp_path, capsys):
    map_file = tmp_path / "corridor.txt"
    map_file.write_text("S..#\n...G\n")
    out = tmp_path / "out"
    assert sweep.main(["--maps", str(map_file), "--algorithms", "dqn", "--dry-run", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "2 cells" in err and "[todo]" in err and str(map_file) in err
    assert not out.exists()


def test_logdir_and_chunks_log_each_cell_of_a_batched_call(tmp_path):
    """Two cells in one call (dqn and double share a program), in 3 chunks: each cell's lanes go
    to its own TensorBoard run and metrics.csv; the chunked call gives the one-shot call's rows."""
    args = ["--algorithms", "dqn,double", "--maps", "paper-5x5", "--presets", "paper", "--seeds", "2"]
    args += ["--steps", "800", "--set", "log_every=200", "--no-progress", "--no-plots"]
    assert sweep.main([*args, "--out", str(tmp_path / "a"), "--chunks", "3", "--logdir", str(tmp_path / "tb")]) == 0
    runs = sorted(p.name for p in (tmp_path / "tb").iterdir())
    assert runs == ["double_paper-5x5_paper", "dqn_paper-5x5_paper"]
    for run in runs:
        assert {"mean", "seed_000", "seed_001", "metrics.csv"} <= {p.name for p in (tmp_path / "tb" / run).iterdir()}
        assert (tmp_path / "tb" / run / "metrics.csv").read_text().count("\n") == 1 + 2 * 3  # 2 seeds x 3 rows
    assert sweep.main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = (_read_csv(tmp_path / x / "runs.csv") for x in "ab")
    drop = ("wall_s", "compile_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in a] == [
        {k: v for k, v in r.items() if k not in drop} for r in b
    ]


def test_random_hxw_is_the_seeded_maps_old_name_with_a_warning():
    seeded = sweep_spec.parse_map("seeded-6x7:walls=0.3")
    with pytest.warns(FutureWarning, match="fix: seeded-6x7:walls=0.3"):
        old = sweep_spec.parse_map("random-6x7:walls=0.3")
    assert old.label == "random-6x7:walls=0.3" and old.identity(3) == seeded.identity(3)
    assert dataclasses.replace(old, label=seeded.label) == seeded


BAD = [
    (["--algorithms", "dqn,nope"], "algorithm: 'nope' is unknown"),
    (["--maps", "paper-5x5,atlantis"], "map: 'atlantis' is unknown"),
    (["--maps", "seeded-8"], "seeded-HxW"),
    (["--maps", "seeded-8x8:walls=0.9:hazards=0.2"], "walls + hazards < 1"),
    (["--maps", "seeded-8x8:trees=0.1"], "unknown option 'trees'"),
    (["--presets", "fast"], "preset: 'fast' is unknown"),
    (["--grid", "lr"], "--grid: 'lr' is not KEY=VALUE"),
    (["--grid", "lr=1e-3,,3e-4"], "empty value"),
    (["--grid", "lr="], "is not KEY=VALUE"),
    (["--grid", "learning_rate=1e-3"], "learning_rate: unknown config key"),
    (["--grid", "algorithm=dqn"], "use --algorithms"),
    (["--grid", "batch_size=32.5"], "batch_size: '32.5' is not an integer"),
    (["--grid", "lr=fast"], "lr: 'fast' is not a number"),
    (["--set", "colour=red"], "colour: unknown config key"),
    (["--set", "lr=1e-3,3e-4"], "use --grid"),
    (["--set", "total_steps=601"], "total_steps: 601"),
    (["--set", "lr=-1"], "lr: -1.0"),
    (["--seeds", "0"], "--seeds: 0"),
    (["--grid", "lr=1e-3", "--set", "lr=1e-3"], "also a --grid axis"),
    (["--maps", "seeded-8x8,seeded-8x8:walls=0.2"], "are the same run"),
    (["--algorithms", "double_dueling,improved"], "listed twice"),
    (["--stop-when-solved", "-1"], "--stop-when-solved: -1"),
    (["--stop-every-cell"], "needs --stop-when-solved K"),
]


@pytest.mark.parametrize("extra,message", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_input_is_one_line_and_exit_2_before_any_compile(extra, message, tmp_path, capsys):
    before = programs.cached_keys()
    out = tmp_path / "out"
    argv = ["--algorithms", "dqn", "--maps", "paper-5x5", "--presets", "paper", "--out", str(out), *extra]
    assert sweep.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert err.startswith("jaxplan sweep: error: ")
    assert not out.exists() and programs.cached_keys() == before


def test_bad_spec_files(tmp_path, capsys, monkeypatch):
    cases = {
        "unknown.toml": ('seeds = 2\ncolour = "red"\n', "unknown key 'colour'"),
        "broken.toml": ("seeds = [\n", "is not valid TOML"),
        "broken.json": ('{"seeds": ', "is not valid JSON"),
        "grid.json": ('{"grid": [1, 2]}', "grid must be a table"),
        "spec.yaml": ("seeds: 2\n", "a .toml or .json file"),
        "key.json": ('{"grid": {"gamma": [0.9]}}', "gamma: unknown config key"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        assert sweep.main(["--spec", str(tmp_path / name), "--dry-run"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (name, err)
    with monkeypatch.context() as mp:  # Python 3.10 has no tomllib: TOML is refused, JSON still works
        mp.setitem(sys.modules, "tomllib", None)
        assert sweep.main(["--spec", str(tmp_path / "unknown.toml"), "--dry-run"]) == 2
        assert "Python 3.11+" in capsys.readouterr().err
    assert sweep.main(["--spec", str(tmp_path / "missing.toml")]) == 2
    assert "is not a file" in capsys.readouterr().err
    assert sweep.main(["--help"]) == 0
    assert "--grid" in capsys.readouterr().out


# --------------------------------------------------------------------------- pieces


def test_bootstrap_ci():
    assert all(math.isnan(v) for v in tables.bootstrap_ci([]))
    assert tables.bootstrap_ci([0.5, 0.5, 0.5]) == (0.5, 0.5, 0.5)
    assert tables.bootstrap_ci([2.0, math.inf, math.nan]) == (2.0, 2.0, 2.0)  # only finite values count
    x = np.random.default_rng(1).normal(3.0, 1.0, 200)
    mean, lo, hi = tables.bootstrap_ci(x)
    assert mean == pytest.approx(x.mean()) and lo < mean < hi and lo < 3.0 < hi and 0.15 < hi - lo < 0.4
    assert tables.bootstrap_ci(x) == (mean, lo, hi)  # deterministic


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_draws_on_a_tty_and_prints_lines_otherwise(monkeypatch):
    from jaxplan.training.loggers import Chunk

    monkeypatch.setenv("COLUMNS", "200")  # the redrawn line is cut at the terminal's width
    from jaxplan.training.state import Metrics

    metrics = Metrics(*(np.zeros((2, 3)) for _ in Metrics._fields))
    chunk = Chunk(None, metrics, 0, 6, 0, seconds=0.5)
    chunk = chunk._replace(config=type("Cfg", (), {"log_every": 100})())
    tty = _Tty()
    bar = runner.Progress("sweep", [1.0, 1.0], tty)
    bar.start("dqn paper-5x5 paper", note="compiling")
    bar.logger()(chunk)
    assert "row 3/6" in tty.getvalue() and "0/2 cells" in tty.getvalue() and "1,200 env steps/s" in tty.getvalue()
    bar.finish("optimal 0.50")
    bar.close()
    text = tty.getvalue()
    assert text.count("\r") >= 3 and "1/2 cells" in text and "ETA" in text and text.endswith("\n")
    plain = io.StringIO()
    bar = runner.Progress("sweep", [1.0, 1.0], plain)
    bar.start("dqn paper-5x5 paper")
    bar.logger()(chunk)
    bar.finish("optimal 0.50")
    bar.close()
    lines = plain.getvalue().splitlines()
    assert len(lines) == 2 and "row 3/6" in lines[0] and "1/2 cells" in lines[1] and "optimal 0.50" in lines[1]
    assert "\r" not in plain.getvalue()


def test_experiments_wrapper_calls_main():
    text = (Path(__file__).parent.parent / "experiments" / "sweep.py").read_text()
    assert "from jaxplan.experiments.sweep import main" in text and "sys.exit(main())" in text
    assert os.path.exists(Path(__file__).parent.parent / "Makefile")


def test_keep_best_sweeps_report_the_last_rows_policy_beside_the_kept_one(tmp_path):
    steps = [200 * k for k in range(1, 5)]
    args = ["--algorithms", "dqn", "--maps", "paper-5x5", "--presets", "paper", "--seeds", str(SEEDS)]
    args += ["--steps", "1000", "--set", "log_every=200", "keep_best=true", "--out", str(tmp_path), "--no-plots"]
    assert sweep.run(sweep.parse_args(args)).remaining == 0
    rows = _read_csv(tmp_path / "runs.csv")
    assert len(rows) == SEEDS
    for r in rows:
        assert int(r["kept_env_steps"]) in [200 + s for s in steps]  # a row's end (prefill 200 first)
        assert int(r["last_optimal"]) <= int(r["optimal"])  # the kept row scores at least the last
        assert 0.0 <= float(r["last_optimal_all"]) <= 1.0
    table = (tmp_path / "by_shape.md").read_text()
    assert "last row: optimal | last row: optimal_all |" in table and "`keep_best`" in table
