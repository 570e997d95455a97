"""The ``jaxplan`` command line: every command's --help, one-line errors for bad keys and bad
values, a tiny train -> evaluate round trip, and the pass-through commands.

Subprocesses run ``python -m jaxplan.cli`` (what the console script calls) with a persistent
JAX compilation cache shared with ``test_checkpoint``'s subprocess (same tiny program).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import TINY_PAPER_ARGS, subprocess_env

from jaxplan import cli
from jaxplan.config_io import parse_sets

pytestmark = pytest.mark.xdist_group("checkpoint")

REPO = Path(__file__).resolve().parents[1]
COMMANDS = ["train", "evaluate", "presets", "compare", "ablation", "sweep", "generalize", "bench", "render", "view"]
TINY = TINY_PAPER_ARGS


def jaxplan(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jaxplan.cli", *map(str, args)],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_one_line_error(stderr: str, field: str, code: int, expected: int = 2):
    assert code == expected, stderr
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"jaxplan: error: {field}"), lines[0]


# --------------------------------------------------------------------------- help


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_every_command_has_help(command):
    proc = jaxplan(*([command] if command else []), "--help", timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: jaxplan{' ' + command if command else ''}")
    assert proc.stderr == ""


def test_help_does_not_import_jax():
    code = "import sys; from jaxplan import cli; cli.build_parser(); print('jax' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "False", proc.stderr


# --------------------------------------------------------------------------- one-line errors


def test_the_command_gives_the_one_line_error():
    """The installed ``jaxplan`` command in its own process, as a user meets it."""
    proc = jaxplan("train", "--set", "nosuchkey=1", timeout=120)
    assert_one_line_error(proc.stderr, "nosuchkey: unknown config key", proc.returncode)
    assert proc.stdout == ""


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["train", "--set", "nosuchkey=1"], "nosuchkey: unknown config key"),
        (["train", "--set", "lr=abc"], "lr: 'abc' is not a number"),
        (["train", "--set", "lr=-1"], "lr: -1.0"),
        (["train", "--map", "nosuchmap"], "map: 'nosuchmap' is not a preset"),
        (["train", "--set", "lerning_rate=1"], "lerning_rate: unknown config key"),
        (["train", "--set", "lrr=1"], "lrr: unknown config key; did you mean lr?"),
        (["train", "--set", "hidden=a,b"], "hidden: 'a,b' is not a list of integers"),
        (["train", "--set", "batch_size=1.5"], "batch_size: '1.5' is not an integer"),
        (["train", "--set", "batch_size=0"], "batch_size: 0; rule: a positive integer"),
        (["train", "--set", "eps_end=0.9", "eps_start=0.1"], "eps_end"),
        (["train", "--set", "algorithm=sarsa"], "algorithm: 'sarsa' is unknown"),
        (["train", "--set", "lr"], "--set: 'lr' is not key=value"),
        (["train", "--preset", "fast"], "preset: 'fast' is unknown"),
        (["train", "--map", "S..\n###\n..G"], "map: goal (2, 2) is unreachable"),
        (["train", "--map", "S..\n.."], "map: row 1 has 2 characters"),
        (["train", "--seeds", "0"], "argument --seeds"),
        (["train", "--seeds", "many"], "argument --seeds"),
        (["train", "--chunk-rows", "-2"], "argument --chunk-rows"),
        (["train", "--config", "/no/such/file.json"], "config: cannot read"),
        (["train", "--bogus"], "unrecognized arguments: --bogus"),
        (["evaluate", "/no/such/run"], "model:"),
        (["frobnicate"], "argument COMMAND: invalid choice"),
        ([], "the following arguments are required"),
    ],
)
def test_one_line_errors_in_process(argv, field, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    assert_one_line_error(captured.err, field, code)
    assert captured.out == ""


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--seeds", "0"], "argument --seeds: 0; rule: a positive integer (see"),
        (["train", "--seeds", "many"], "argument --seeds: 'many' is not an integer (see"),
        (["train", "--seed", "1.5"], "argument --seed: '1.5' is not an integer (see"),
    ],
)
def test_flag_values_say_the_value_and_the_rule(argv, message, capsys):
    """The CLI's argparse types are the experiments' (``jaxplan.experiments.args``), old names kept."""
    from jaxplan.cli import common
    from jaxplan.experiments import args, runner

    assert common.positive_int is args.positive_int is runner.positive_int and common.integer is args.integer
    assert args.int_at_least(2)("1_000") == 1000 and args.probability("0.25") == 0.25
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err


def test_multiple_config_problems_stay_on_one_line(capsys):
    code = cli.main(["train", "--set", "lr=-1", "batch_size=0"])
    err = capsys.readouterr().err
    assert_one_line_error(err, "", code)
    assert "lr: -1.0" in err and "batch_size: 0" in err


# --------------------------------------------------------------------------- config building


def test_parse_sets_types_values_by_their_config_field():
    assert parse_sets(["total_steps=1e4", "lr=3e-4", "hidden=64,64", "map=paper-5x5"]) == {
        "total_steps": 10_000,
        "lr": 3e-4,
        "hidden": (64, 64),
        "map": "paper-5x5",
    }
    assert parse_sets(["total_steps=10_000", "hidden=(32, 16)", "eps_start=1"]) == {
        "total_steps": 10_000,
        "hidden": (32, 16),
        "eps_start": 1.0,
    }
    assert parse_sets(["hidden="]) == {"hidden": ()}
    with pytest.raises(ValueError, match="^lr: 'fast' is not a number"):
        parse_sets(["lr=fast"])


def test_build_config_layers_preset_file_map_and_sets(tmp_path):
    from jaxplan.presets import preset

    spec = tmp_path / "c.json"
    spec.write_text(json.dumps({"algorithm": "double", "lr": 0.002, "hidden": [32], "batch_size": "16"}))
    config = cli.build_config(None, "paper", "tutorial-4x4", str(spec), ["lr=5e-3", "hidden=8,8"])
    assert config == preset("double", "paper", map="tutorial-4x4", lr=5e-3, hidden=(8, 8), batch_size=16)
    run_json = tmp_path / "config.json"  # a run folder's config.json is accepted as is
    run_json.write_text(json.dumps({"config": config.to_dict(), "seeds": 3}))
    assert cli.build_config(config_file=str(run_json)) == config
    spec.write_text(json.dumps({"learning_rate": 0.1}))
    with pytest.raises(cli.CLIError, match="^learning_rate: unknown config key"):
        cli.build_config(config_file=str(spec))
    spec.write_text("{not json")
    with pytest.raises(cli.CLIError, match="^config: .* is not valid JSON"):
        cli.build_config(config_file=str(spec))


def test_presets_lists_maps_and_presets(capsys):
    assert cli.main(["presets", "--draw"]) == 0
    out = capsys.readouterr().out
    for word in ("paper-5x5", "tutorial-4x4", "maze-10x10", "paper", "default", "tabular", "rmsprop", "S...."):
        assert word in out


# --------------------------------------------------------------------------- train -> evaluate


def test_train_then_evaluate_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    proc = jaxplan("train", *TINY, "--seeds", 3, "--chunk-rows", 2, "--out", out, "--logdir", tmp_path / "tb")
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in (tmp_path / "tb").iterdir()} == {"mean", "seed_000", "seed_001", "seed_002", "metrics.csv"}
    assert list((tmp_path / "tb" / "mean").glob("events.out.tfevents.*"))
    assert (out / "metrics.csv").read_text().count("\n") == 1 + 3 * 6  # header, 3 seeds x 6 rows
    assert "greedy path from the start" in proc.stdout and "final loss" in proc.stdout
    assert "bias max_a Q - V* at start" in proc.stdout and "optimal" in proc.stdout
    assert len(proc.stdout.splitlines()) <= 24  # one screen
    assert "row 6/6" in proc.stderr
    assert (out / "model.msgpack").is_file() and (out / "config.json").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "ckpt_000004.json",
        "ckpt_000004.msgpack",
        "ckpt_000006.json",
        "ckpt_000006.msgpack",
    ]

    proc = jaxplan("evaluate", out)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "dqn trained on tutorial-4x4, 3 seeds, 1400 env steps" in lines[0]
    assert [line.split()[0] for line in lines[3:]] == ["0", "1", "2", "mean"]

    # in-process from here: no compile beyond the evaluation program
    assert cli.main(["evaluate", str(out), "--map", "maze-10x10"]) == 2
    assert_one_line_error(capsys.readouterr().err, "map: shape (10, 10) differs", 2)
    assert cli.main(["train", "--out", str(out), *TINY, "--seeds", "3"]) == 2
    assert_one_line_error(capsys.readouterr().err, "out:", 2)
    assert cli.main(["train", "--resume", "--out", str(out), *TINY, "lr=0.5", "--seeds", "3"]) == 2
    assert_one_line_error(capsys.readouterr().err, "config:", 2)
    # --resume with only --out reads the run's config back; a finished run just re-summarises
    assert cli.main(["train", "--resume", "--out", str(out), "-q"]) == 0
    assert "greedy path from the start" in capsys.readouterr().out


# --------------------------------------------------------------------------- experiments in process


@pytest.mark.parametrize("command", ["compare", "ablation", "sweep", "generalize", "bench"])
def test_experiment_commands_run_in_process_with_the_remaining_args(command, monkeypatch):
    import importlib

    module = importlib.import_module(f"jaxplan.experiments.{command}")
    calls = []
    monkeypatch.setattr(module, "main", lambda argv: calls.append(argv) or 3)
    assert cli.main([command, "--quick", "--seeds", "2"]) == 3
    assert cli.main([command, "--", "--help"]) == 3
    assert calls == [["--quick", "--seeds", "2"], ["--help"]]


def test_compare_help_is_its_own(capsys):
    """``jaxplan compare --help`` describes the command; ``-- --help`` reaches compare's own parser."""
    assert cli.main(["compare", "--", "--help"]) == 0
    assert "--quick" in capsys.readouterr().out


# --------------------------------------------------------------------------- divergence, resume, stop


def test_train_names_diverged_seeds_with_a_fix_and_exits_1_when_all_diverged(tmp_path, capsys):
    import warnings

    args = ["train", *TINY, "lr=1e4", "optimizer=sgd", "max_grad_norm=0", "--seeds", "2", "--out", tmp_path / "d"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "Mean of empty slice" or other numpy warning
        code = cli.main(list(map(str, args)))
    out, err = capsys.readouterr()
    assert code == 1, err
    assert "diverged: 2/2 seeds (non-finite loss or Q): seed 0 at row 0 (400 env steps)" in out
    assert "fix: lower lr (now 10000" in out and "clip gradients" in out
    v_star = float(out.split("V*(start) = ")[1].split(")")[0])
    assert v_star == pytest.approx(0.9**3)  # the oracle's value: four moves on tutorial-4x4, reward 1 at the goal
    assert err.strip().splitlines()[-1] == "jaxplan: error: every seed diverged (see above)"


def test_resume_into_a_folder_without_a_checkpoint_is_refused_before_compiling(tmp_path, capsys):
    missing = tmp_path / "runs" / "typo"
    assert cli.main(["train", "--resume", "--out", str(missing), *TINY]) == 2
    assert_one_line_error(capsys.readouterr().err, f"out: {missing} does not exist", 2)
    assert not missing.exists() and not missing.parent.exists()


def test_stop_when_solved_flags(tmp_path, capsys):
    assert cli.main(["train", *TINY, "--stop-every-cell", "--out", str(tmp_path / "x")]) == 2
    assert_one_line_error(capsys.readouterr().err, "--stop-every-cell: needs --stop-when-solved", 2)
    assert cli.main(["train", *TINY, "--stop-when-solved", "0"]) == 2
    assert "--stop-when-solved" in capsys.readouterr().err
