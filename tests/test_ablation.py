"""experiments/ablation.py: the components table, the variants and effects it reads, the verdict
rule by hand-worked intervals, bad input refused before anything compiles, and one --quick run
end to end (its files, their numbers against the per-seed values, nothing left on failure)."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_PAPER

from jaxplan.errors import UsageError
from jaxplan.experiments import ablation
from jaxplan.experiments import ablation_plan as plan_
from jaxplan.report import ablation as report
from jaxplan.report import plotting

# The quick run: the canonical tiny paper-preset run (``helpers.TINY_PAPER``: tutorial-4x4, 1,400
# env steps, 3 seeds) for DQN and Double DQN, one n-step program for the other two variants.
QUICK = ["--quick", "--maps", "tutorial-4x4", "--preset", "paper", "--steps", "1400", "--components", "double,n_step"]
VARIANTS = ["dqn", "dqn+double", "dqn+n_step", "all"]

pytestmark = pytest.mark.xdist_group("ablation")  # one worker: one shared quick run


def _args(*argv: str) -> argparse.Namespace:
    return ablation.build_parser().parse_args(list(argv))


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """One --quick run in this process, shared by the end-to-end checks: (folder, results.json)."""
    out = tmp_path_factory.mktemp("ablation") / "out"
    assert ablation.main([*QUICK, "--out", str(out)]) == 0
    return out, json.loads((out / "results.json").read_text())


# --------------------------------------------------------------------------- the table and the variants


def test_variants_are_dqn_each_alone_all_and_all_less_each_once():
    four = ("double", "dueling", "n_step", "prioritized")
    sets = plan_.variants(four)
    labels = [plan_.label(s, four) for s in sets]
    assert labels == [
        "dqn",
        "dqn+double",
        "dqn+dueling",
        "dqn+n_step",
        "dqn+prioritized",
        "all",
        "all-double",
        "all-dueling",
        "all-n_step",
        "all-prioritized",
    ]
    # With two components "all less one" is "DQN plus the other": trained once.
    assert [plan_.label(s, ("a", "b")) for s in plan_.variants(("a", "b"))] == ["dqn", "dqn+a", "dqn+b", "all"]


def test_each_component_is_read_added_to_dqn_and_removed_from_all():
    pairs = plan_.effect_pairs(("a", "b", "c"))
    assert [(e.component, e.direction) for e in pairs] == [
        ("a", "added"),
        ("a", "removed"),
        ("b", "added"),
        ("b", "removed"),
        ("c", "added"),
        ("c", "removed"),
    ]
    removed = pairs[1]
    assert removed.with_ == {"a", "b", "c"} and removed.without == {"b", "c"}
    assert len(plan_.effect_pairs(("a",))) == 1  # one component: both readings are one pair


def test_settings_turn_the_flags_into_the_algorithm_and_the_rest_off_at_the_defaults():
    table = plan_.COMPONENTS
    off = {"n_step": 1, "prioritized": False, "distributional": False, "noisy": False}
    assert plan_.settings(frozenset(), table) == ("dqn", off)
    assert plan_.settings(frozenset({"double", "n_step"}), table) == ("double", {**off, "n_step": 3})
    on = {"n_step": 3, "prioritized": True, "distributional": True, "noisy": True}
    assert plan_.settings(frozenset(table), table) == ("double_dueling", on)
    assert plan_.table_problems(table) == []


def test_any_boolean_or_integer_config_field_is_a_component():
    table = {"double": {"double": True}, "starts": {"exploring_starts": True}, "period": {"target_period": 50}}
    plan = plan_.build_plan(_args("--maps", "tutorial-4x4", "--preset", "paper"), table)
    configs = plan.configs["tutorial-4x4"]
    assert len(configs) == 8
    assert configs["dqn"].exploring_starts is False and configs["dqn"].target_period == 100  # off: the defaults
    assert configs["dqn+starts"].exploring_starts is True and configs["dqn+starts"].algorithm == "dqn"
    assert configs["all"].target_period == 50 and configs["all"].algorithm == "double"
    assert configs["all-double"].algorithm == "dqn" and configs["all-double"].exploring_starts is True


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"x": {"no_such_field": True}}, "component x: 'no_such_field' is not a Config field; rule:"),
        ({"x": {"n_step": 1}}, "component x: n_step=1 is the field's default (off); rule:"),
        ({"x": {"double": 1}}, "component x: double=1; rule: an algorithm flag is True; fix: double=True"),
        ({"x": {"algorithm": "double"}}, "component x: sets algorithm; rule:"),
        ({"x": {"n_step": 3}, "y": {"n_step": 5}}, "component y: n_step is set by x too"),
        ({"x": {}}, "component x: no settings"),
    ],
)
def test_a_bad_table_is_one_clear_error(table, message):
    with pytest.raises(UsageError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        plan_.build_plan(_args("--maps", "tutorial-4x4"), table)


# --------------------------------------------------------------------------- the verdict rule


@pytest.mark.parametrize(
    ("lo", "hi", "better", "expected"),
    [
        (-5.0, -1.0, "lower", "helps"),
        (1.0, 5.0, "lower", "hurts"),
        (1.0, 5.0, "higher", "helps"),
        (-5.0, -1.0, "higher", "hurts"),
        (-1.0, 1.0, "lower", "inconclusive"),
        (-0.2, 0.3, "lower", "negligible"),  # inside +-0.5 whatever its sign
        (0.1, 0.4, "higher", "negligible"),  # detectable, and too small to matter
        (0.0, 0.0, "lower", "no difference"),
        (None, None, "lower", "no data"),
    ],
)
def test_verdict_of_a_difference_interval(lo, hi, better, expected):
    assert report.verdict({"value": 0.0, "lo": lo, "hi": hi}, better, tolerance=0.5) == expected


def test_combined_verdict_over_the_readings():
    assert report.combine(["helps", "inconclusive"]) == "helps"
    assert report.combine(["hurts", "negligible"]) == "hurts"
    assert report.combine(["helps", "hurts"]) == "mixed"
    assert report.combine(["helps", "mixed", "negligible"]) == "mixed"  # the overall over statistics
    assert report.combine(["negligible", "no difference"]) == "negligible"
    assert report.combine(["inconclusive", "negligible"]) == "inconclusive"


# --------------------------------------------------------------------------- bad input, before any compile


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--components", "double,bogus"], "--components: 'bogus' is unknown; rule:"),
        (["--components", "double,double"], "--components: 'double' is listed twice"),
        (["--maps", "seeded-8x8"], "--maps: 'seeded-8x8' is one random map per seed; rule:"),
        (["--maps", "suite-8x8-9"], "map: 'suite-8x8-9' is unknown"),
        (["--preset", "nope"], "--preset: 'nope' is unknown; rule:"),
        (["--preset", "pqn"], "--preset: 'pqn' with the ablation; rule:"),
        (["--steps", "100"], "--steps: 100 must be greater than learning_starts"),
        (["--seeds", "1"], "argument --seeds: 1; rule: an integer >= 2"),
    ],
)
def test_bad_input_is_one_line_and_nothing_runs(argv, field, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(ablation, "run_all", lambda *a, **k: pytest.fail("trained despite bad input"))
    out = tmp_path / "out"
    assert ablation.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err, err
    assert not out.exists()


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    assert ablation.main(["--maps", "tutorial-4x4", "--out", str(tmp_path / "f")]) == 2
    assert "--out:" in capsys.readouterr().err


# --------------------------------------------------------------------------- end to end


def test_quick_run_writes_its_three_files_and_nothing_beside(quick):
    out, doc = quick
    assert {f.name for f in out.iterdir()} == {"summary.md", "results.json", "ablation.png"}
    assert [f.name for f in out.parent.iterdir()] == ["out"]  # no temporary folder left
    assert doc["settings"]["variants"] == VARIANTS
    assert doc["settings"]["stop"] is None  # the paper preset trains its budgets
    m = doc["maps"]["tutorial-4x4"]
    assert list(m["variants"]) == VARIANTS
    assert m["configs"]["dqn"] == TINY_PAPER.to_dict()  # the canonical tiny run
    assert m["configs"]["all"]["algorithm"] == "double" and m["configs"]["all"]["n_step"] == 3
    assert [(e["component"], e["direction"], e["with"], e["without"]) for e in m["effects"]] == [
        ("double", "added", "dqn+double", "dqn"),
        ("double", "removed", "all", "dqn+n_step"),
        ("n_step", "added", "dqn+n_step", "dqn"),
        ("n_step", "removed", "all", "dqn+double"),
    ]
    for v in m["variants"].values():
        assert v["steps_run"] == 1400 and all(len(x) == 3 for x in v["per_seed"].values())
    for c in ("double", "n_step"):
        assert doc["verdicts"][c]["overall"] in report.VERDICTS
        assert all(doc["verdicts"][c][s.key]["readings"] == 2 for s in report.STATISTICS)


def test_quick_run_effects_are_the_differences_of_the_per_seed_values(quick):
    _, doc = quick
    m = doc["maps"]["tutorial-4x4"]
    for e in m["effects"]:
        w, wo = m["variants"][e["with"]]["per_seed"], m["variants"][e["without"]]["per_seed"]
        budget = m["budget"]
        first = [np.mean([budget if x is None else x for x in p["first_optimal_steps"]]) for p in (w, wo)]
        expected = {
            "first_optimal": first[0] - first[1],
            "optimal_all": np.mean(w["optimal_all"]) - np.mean(wo["optimal_all"]),
            "peak_bias": np.mean(np.abs(w["peak_bias"])) - np.mean(np.abs(wo["peak_bias"])),
            "final_bias": np.mean(np.abs(w["final_bias"])) - np.mean(np.abs(wo["final_bias"])),
        }
        for key, value in expected.items():
            d = e[key]["difference"]
            assert d["value"] == pytest.approx(value, abs=1e-9), (e["component"], e["direction"], key)
            assert d["lo"] <= d["value"] <= d["hi"]


def test_quick_run_summary_and_figure(quick):
    from PIL import Image

    out, doc = quick
    text = (out / "summary.md").read_text()
    for needle in ("## Verdict per component", "`double=True`", "`n_step=3`", "## `tutorial-4x4`", "*helps* when"):
        assert needle in text, needle
    h, w = plotting.pixel_size("ablation")
    assert doc["figures"] == {"ablation.png": {"kind": "ablation", "height": h, "width": w}}
    with Image.open(out / "ablation.png") as im:
        assert im.size == (w, h)
        assert np.asarray(im.convert("L")).std() > 5  # not blank


def test_a_failure_while_writing_leaves_nothing(quick, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ablation, "figure_ablation", broken)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="disk full"):
        ablation.main([*QUICK, "--out", str(out)])  # the programs are the fixture's: no compile
    assert list(Path(tmp_path).iterdir()) == []
