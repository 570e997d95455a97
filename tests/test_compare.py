"""experiments/compare.py: the paper comparison end to end (--quick), its files, and its errors."""

import argparse
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxplan.experiments import compare as compare_module
from jaxplan.report import compare as report
from jaxplan.training.files import atomic_folder
from jaxplan.training.outcome import SolvedStop

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments" / "compare.py"
ALGORITHMS = ("dqn", "double", "dueling", "double_dueling", "tabular")
PRESETS = ("paper", "default")
FIGURE_KINDS = ("paths", "cost", "q_estimate", "bias", "success")
CELL = re.compile(r"^(\S+) \[(\S+), (\S+)\]$")  # "value [lo, hi]"


def _run(*args, timeout=600):
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """One --quick run shared by the end-to-end checks, in a fresh process with no cache (its
    compile accounting is exact)."""
    out = tmp_path_factory.mktemp("compare") / "out"
    proc = _run("--quick", "--out", str(out), "--no-cache")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
@pytest.mark.xdist_group("compare")  # one shared --quick run: one xdist worker
def test_quick_writes_every_file(quick):
    out, proc = quick
    expected = {"summary.md", "results.json", "map.png"}
    expected |= {f"{p}_{k}.png" for p in PRESETS for k in FIGURE_KINDS}
    assert {f.name for f in out.iterdir()} == expected
    # Written through a temporary folder that is renamed at the end: nothing left beside it.
    assert [f.name for f in out.parent.iterdir()] == ["out"]
    assert "faster convergence" in proc.stdout and "less overestimation" in proc.stdout


@pytest.mark.slow
@pytest.mark.xdist_group("compare")  # one shared --quick run: one xdist worker
def test_quick_pngs_are_real_images_of_the_stated_size(quick):
    import matplotlib.image as mpimg
    from PIL import Image

    from jaxplan.report import plotting

    out, _ = quick
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["figures"]) == {f.name for f in out.glob("*.png")}
    for name, info in doc["figures"].items():
        path = out / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        h, w = plotting.pixel_size(info["kind"])
        assert (info["height"], info["width"]) == (h, w)
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.size == (w, h), name
        pixels = mpimg.imread(path)
        assert pixels.shape[:2] == (h, w), name
        assert pixels[..., :3].std() > 0.05, f"{name} looks blank"


@pytest.mark.slow
@pytest.mark.xdist_group("compare")  # one shared --quick run: one xdist worker
def test_quick_results_json_has_the_promised_content(quick):
    out, _ = quick
    doc = json.loads((out / "results.json").read_text())
    assert doc["schema"] == "jaxplan.compare/1"
    s = doc["settings"]
    assert s["quick"] is True and s["seeds"] == 4 and s["presets"] == list(PRESETS)
    assert s["map_name"] == "paper-5x5"
    prov = doc["provenance"]
    for pkg in ("jax", "jaxlib", "flax", "optax", "numpy"):
        assert prov["versions"][pkg], pkg
    assert prov["devices"] and prov["device"]
    assert re.fullmatch(r"[0-9a-f]{40}|unknown", prov["git_commit"])
    t = doc["timing"]
    assert t["wall_s"] > 0 and t["train_wall_s"] > 0 and t["cpu_s"] > 0
    # One compile per static program; dqn/double and dueling/double_dueling share theirs.
    assert t["trainer_compiles"] == t["trainer_programs"]
    calls = {(c["preset"], c["algorithm"]): c for c in t["calls"]}
    assert set(calls) == {(p, a) for p in PRESETS for a in ALGORITHMS}
    for p in PRESETS:
        assert calls[(p, "double")]["program"] == calls[(p, "dqn")]["program"]
        assert calls[(p, "double_dueling")]["program"] == calls[(p, "dueling")]["program"]
        assert calls[(p, "double")]["trainer_compiles"] == 0
        assert calls[(p, "double_dueling")]["trainer_compiles"] == 0
    # The default preset's DQN runs stop once solved (rows one compiled row at a time: three
    # programs), the rest train their budget (here 3 rows: no run is solved that soon).
    assert s["stop"] == {"presets": ["default"], "rows": compare_module.STOP_ROWS, "every_cell": True}
    stopping = {c["program"] for c in t["calls"] if c["preset"] == "default" and c["algorithm"] != "tabular"}
    assert len(stopping) == 2 and t["trainer_programs"] == len({c["program"] for c in t["calls"]}) + 2 * len(stopping)
    for p in PRESETS:
        for a in ALGORITHMS:
            assert doc["presets"][p]["algorithms"][a]["steps_run"] == calls[(p, a)]["total_steps"]
    for p in PRESETS:
        block = doc["presets"][p]
        assert block["oracle"]["v_star_start"] == pytest.approx(0.9**5, rel=1e-5)
        assert block["oracle"]["bfs_length"] == 6
        assert set(block["configs"]) == set(ALGORITHMS)
        assert block["configs"]["dqn"]["algorithm"] == "dqn"
        assert block["configs"]["double_dueling"]["algorithm"] == "double_dueling"
        for a in ALGORITHMS:
            alg = block["algorithms"][a]
            assert alg["seeds"] == 4
            for key, _ in doc["table_columns"]:
                assert set(alg["final"][key]) == {"value", "lo", "hi", "n"}
            fo = alg["final"]["first_optimal"]
            assert 0 <= fo["reached"] <= fo["n"] == 4
            for key in ("success_rate", "optimal_rate"):
                v = alg["final"][key]
                assert 0.0 <= v["lo"] <= v["value"] <= v["hi"] <= 1.0
            per_seed = alg["per_seed"]
            assert np.mean(per_seed["success"]) == pytest.approx(alg["final"]["success_rate"]["value"])
            assert np.mean(per_seed["bias_mean"]) == pytest.approx(alg["final"]["bias_mean"]["value"])
            assert len(alg["curves"]["env_steps"]) == len(alg["curves"]["loss"]["mean"])
        keys = [r["key"] for r in block["comparison"]["rows"]]
        assert "lower_bias_mean" in keys and "earlier_first_optimal" in keys
        for r in block["comparison"]["rows"]:
            p_ = r["p_improved_better"]
            assert 0.0 <= p_["lo"] <= p_["value"] <= p_["hi"] <= 1.0
        for claim in ("faster_convergence", "less_overestimation"):
            assert block["verdict"][claim]["status"] in {
                "supported",
                "contradicted",
                "inconclusive",
                "not supported",
                "no data",
            }


def _number(text: str):
    """A printed number back: None for n/a and never."""
    if text in ("n/a", "never"):
        return None
    return float(text)


def _close(printed: str, value) -> bool:
    got = _number(printed)
    if got is None or value is None:
        return got is None and value is None
    return math.isclose(got, value, rel_tol=6e-3, abs_tol=0.51 if abs(value) >= 1000 else 1e-12)


def _tables(summary: str) -> dict:
    """{section heading: [row cells]} for every markdown table in summary.md."""
    tables, heading = {}, None
    for line in summary.splitlines():
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        elif line.startswith("|") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            tables.setdefault(heading, []).append(cells)
    return tables


@pytest.mark.slow
@pytest.mark.xdist_group("compare")  # one shared --quick run: one xdist worker
def test_quick_summary_prints_what_results_json_holds(quick):
    out, _ = quick
    doc = json.loads((out / "results.json").read_text())
    summary = (out / "summary.md").read_text()
    tables = _tables(summary)
    columns = doc["table_columns"]
    for p in PRESETS:
        block = doc["presets"][p]
        # The verdicts, word for word.
        for claim in ("faster_convergence", "less_overestimation"):
            assert block["verdict"][claim]["text"] in summary
        # The per-algorithm table: every cell against results.json.
        header, *rows = tables[f"`{p}` preset: per algorithm"]
        assert header[:2] == ["algorithm", "seeds"]
        assert header[2 : 2 + len(columns)] == [h for _, h in columns]
        assert [r[0] for r in rows] == list(ALGORITHMS)
        for row in rows:
            alg = block["algorithms"][row[0]]
            assert int(row[1]) == alg["seeds"]
            for (key, _), cell in zip(columns, row[2:], strict=False):
                m = CELL.match(cell)
                assert m, cell
                want = alg["final"][key]
                for printed, field in zip(m.groups(), ("value", "lo", "hi"), strict=True):
                    assert _close(printed, want[field]), (p, row[0], key, field, printed, want[field])
            fo = alg["final"]["first_optimal"]
            assert row[-1] == f"{fo['reached']}/{fo['n']}"
        # The comparison table.
        header, *rows = tables[f"`{p}` preset: improved DQN (`double_dueling`) vs DQN (`dqn`)"]
        assert len(rows) == len(block["comparison"]["rows"])
        assert header[1].startswith("P(improved better)")
        for row, want in zip(rows, block["comparison"]["rows"], strict=True):
            assert row[0] == want["label"]
            assert row[3] == report.ROW_RESULT[want["status"]]
            for cell, field in ((row[1], "p_improved_better"), (row[2], "difference")):
                m = CELL.match(cell)
                assert m, cell
                for printed, k in zip(m.groups(), ("value", "lo", "hi"), strict=True):
                    assert _close(printed, want[field][k]), (p, want["key"], field, k, printed)
    for name in doc["figures"]:
        assert f"({name})" in summary
    # The stop rule and the steps actually run, for the preset it applies to.
    stopped = summary.split("## `default` preset: per algorithm")[1].split("###")[0]
    assert f"optimal from the start for {compare_module.STOP_ROWS} metrics rows running" in stopped
    steps = doc["presets"]["default"]["algorithms"]["dqn"]["steps_run"]
    assert f"env steps run: dqn {steps}" in stopped
    assert "stopped once solved" not in summary.split("## `paper` preset: per algorithm")[1].split("###")[0]


def _fill(out, name, fail=False):
    with atomic_folder(out) as folder:
        (folder / name).write_text("half" if fail else name)
        if fail:
            raise RuntimeError("failed mid-way")


def test_results_are_written_atomically(tmp_path):
    out = tmp_path / "res"
    with pytest.raises(RuntimeError):
        _fill(out, "summary.md", fail=True)
    assert list(tmp_path.iterdir()) == []  # nothing half-written, no temporary folder left

    _fill(out, "a.txt")
    _fill(out, "b.txt")
    assert [f.name for f in tmp_path.iterdir()] == ["res"]
    assert [f.name for f in out.iterdir()] == ["b.txt"]  # replaced as a whole
    with pytest.raises(RuntimeError):
        _fill(out, "summary.md", fail=True)
    assert [f.name for f in out.iterdir()] == ["b.txt"]  # a failure keeps the previous results


# --------------------------------------------------------------------------- errors (fast)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--seeds", "0"], "--seeds"),
        (["--seeds", "many"], "--seeds"),
        (["--steps", "-5"], "--steps"),
        (["--preset", "fancy"], "--preset"),
        (["--bogus"], "unrecognized arguments"),
        (["--seed", "-1"], "--seed"),
        (["--steps", "100"], "--steps"),  # not above the default preset's learning_starts
        (["--log-every", "7"], "log_every"),  # not a multiple of train_freq
        (["--map", "no-such-map"], "map"),
        (["--map", "S#G"], "unreachable"),  # a map whose goal cannot be reached
        (["--map", "random-5x5"], "fixed map"),  # random maps per episode: no single V*
    ],
)
def test_bad_flags_give_a_one_line_error_and_exit_2(tmp_path, args, fragment, capsys):
    """In this process (every check runs before JAX starts); the script's own process is
    ``test_the_script_gives_the_one_line_error_and_exit_2``."""
    out = tmp_path / "out"
    code = compare_module.main([*args, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2, captured.out + captured.err
    _assert_one_line_error(captured.err, fragment)
    assert not out.exists()


def _assert_one_line_error(stderr: str, fragment: str) -> None:
    err = stderr.strip()
    assert "\n" not in err, err
    assert err.startswith("compare.py: error:"), err
    assert fragment in err, err
    assert "Traceback" not in stderr


def test_the_script_gives_the_one_line_error_and_exit_2(tmp_path):
    out = tmp_path / "out"
    proc = _run("--seeds", "0", "--out", str(out), timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    _assert_one_line_error(proc.stderr, "--seeds")
    assert not out.exists()


def test_help_works():
    proc = _run("--help", timeout=60)
    assert proc.returncode == 0
    for flag in ("--seeds", "--steps", "--preset", "--map", "--out", "--quick", "--seed"):
        assert flag in proc.stdout


def test_fit_steps_keeps_configs_valid_and_says_so():
    compare = compare_module
    from jaxplan.presets import preset

    cfg = preset("dqn", "default")
    same, note = compare.fit_steps(cfg, 25_000, 200, "default/dqn")
    assert (same.total_steps, same.log_every, note) == (25_000, 200, None)
    rounded, note = compare.fit_steps(cfg, 5_050, 200, "default/dqn")
    assert rounded.total_steps == 5_000 and "5050 -> 5000" in note
    tiny, note = compare.fit_steps(cfg, 1_001, 200, "default/dqn")
    assert tiny.total_steps == 1_200 and note  # at least one metrics row
    with pytest.raises(compare_module.UsageError, match="learning_starts"):
        compare.fit_steps(cfg, 1_000, 200, "default/dqn")


def test_build_configs_defaults_and_program_sharing():
    compare = compare_module
    args = argparse.Namespace(
        preset="both", map="paper-5x5", quick=False, steps=None, log_every=None, seeds=None, seed=0
    )
    configs, notes = compare.build_configs(args)
    assert notes == []
    assert set(configs) == set(PRESETS)
    assert configs["paper"]["dqn"].total_steps == 20_200 and configs["default"]["dqn"].total_steps == 25_000
    assert configs["paper"]["dqn"].hidden == (10,) and configs["default"]["dqn"].hidden == (64, 64)
    units = compare.make_units(configs)
    assert len(units) == 6
    by_alg = {tuple(sorted(a for _, a, _ in u.items)) for u in units}
    assert ("double", "dqn") in by_alg and ("double_dueling", "dueling") in by_alg
    # The two long default-preset programs go to different devices, the same way every run.
    lanes = compare.assign(units, 2)
    assert [[u.label for u in lane] for lane in lanes] == [[u.label for u in lane] for lane in compare.assign(units, 2)]
    firsts = {lane[0].label for lane in lanes}
    assert firsts == {"default/dqn+default/double", "default/dueling+default/double_dueling"}
    assert sorted(u.label for lane in lanes for u in lane) == sorted(u.label for u in units)
    assert [len(lane) for lane in compare.assign(units, 1)] == [6]


def test_the_stop_rule_ends_the_default_presets_dqn_runs_once_solved():
    rule = compare_module.stop_rule("default", "dqn", full_budget=False)
    assert rule == SolvedStop(compare_module.STOP_ROWS, every_cell=True)
    assert compare_module.stop_rule("default", "dqn", full_budget=True) is None
    assert compare_module.stop_rule("default", "tabular", full_budget=False) is None
    assert compare_module.stop_rule("paper", "double_dueling", full_budget=False) is None
    assert compare_module.build_parser().parse_args(["--full-budget"]).full_budget


def test_fmt_prints_numbers_the_tests_can_read_back():
    assert report.fmt(None) == "n/a"
    assert report.fmt(None, none="never") == "never"
    assert report.fmt(math.inf) == "never"
    assert report.fmt(0.590490) == "0.59"
    assert report.fmt(4200.0) == "4200"
    assert float(report.fmt(1.234e-5)) == pytest.approx(1.23e-5)
