"""The stated public API: each public package's ``__all__`` (a change here is a release note), and
the names moved or renamed since 0.1.0 still working under their old paths with a ``DeprecationWarning``."""

import importlib
import subprocess
import sys

import pytest

from jaxplan import moved

PUBLIC = {
    "jaxplan": ["Config", "HyperParams", "TrainResult", "__version__", "evaluate", "make_train", "preset", "train"],
    "jaxplan.config": [
        "ALGORITHMS", "ALIASES", "Config", "DQN_ALGORITHMS", "HyperParams", "INITS", "LOSSES", "MAX_ATOMS",
        "MAX_COUNT", "MAX_N_STEP", "NETWORKS", "OPTIMIZERS", "PLANNING_NETWORKS", "field_names",
    ],
    "jaxplan.presets": ["BUDGET_FIELDS", "PRESETS", "fit_total_steps", "map_budget", "preset"],
    "jaxplan.config_io": ["build", "check_field", "coerce", "parse_sets", "read_table"],
    "jaxplan.env": [
        "Box", "Discrete", "EnvParams", "EnvState", "GridMap", "GridWorld", "PRESETS", "check_map",
        "check_settings", "constants", "get_map", "make", "make_env_params", "make_params",
        "observation_shape", "observe", "parse", "preset_names", "random_params", "read_map_spec",
    ],
    "jaxplan.planning": [
        "Evaluation", "Path", "Rollout", "UNREACHABLE", "ValueIteration", "Walks", "bfs_distances",
        "evaluate_policy", "greedy_rollout", "greedy_walks", "nonterminal_mask", "optimal_walks",
        "random_rollout", "rollout", "shortest_path", "transition_table", "value_iteration",
    ],
    "jaxplan.training": [
        "CSVLogger", "Chunk", "CycleNoise", "Metrics", "ProgressLogger", "SolvedStop", "StepInfo",
        "TensorBoardLogger", "TrainResult", "TrainState", "act", "batch_inputs", "check_fits",
        "diverged_rows", "evaluate_params_on_maps", "evaluate_result", "evaluate_seeds", "evaluate_state",
        "init", "learn", "make_train", "program", "programs", "q_values", "row", "row_noise", "run",
        "score_seeds_on_maps", "seed_keys", "solved_rows", "train", "train_one",
    ],
    "jaxplan.agents": [
        "NoisyDense", "QNetwork", "QTable", "Replay", "Transition", "categorical_projection",
        "categorical_q_td", "double_q_learning_td", "epsilon_greedy",
        "epsilon_greedy_uniform", "linear_epsilon", "make_network", "noisy_sample", "permutation", "q_learning_td",
        "replay_add", "replay_gather", "replay_init", "replay_sample", "sample_slots", "td_error", "uniform_index",
        "unit_uniform",
    ],
}  # fmt: skip


@pytest.mark.parametrize("module", PUBLIC)
def test_each_public_package_states_its_names_and_every_one_resolves(module):
    m = importlib.import_module(module)
    assert sorted(m.__all__) == sorted(PUBLIC[module])
    for name in m.__all__:
        assert getattr(m, name) is not None, name


def test_the_version_is_the_changelogs_newest():
    import pathlib

    import jaxplan

    changelog = (pathlib.Path(__file__).resolve().parents[1] / "CHANGELOG.md").read_text()
    newest = next(line for line in changelog.splitlines() if line.startswith("## ") and line != "## Unreleased")
    assert newest.startswith(f"## {jaxplan.__version__} ("), newest


def test_modules_moved_since_0_1_0_import_under_their_old_paths_with_a_warning():
    """In one fresh interpreter (so the imports really run): each old path warns, naming the new
    one, at the importing line, and the old name is the module at the new path."""
    code = (
        "import importlib, sys, warnings\n"
        "from jaxplan import moved\n"
        "for old, new in moved.MOVED_MODULES.items():\n"
        "    with warnings.catch_warnings(record=True) as caught:\n"
        "        warnings.simplefilter('always')\n"
        "        a = importlib.import_module(old)\n"
        "    (w,) = [c for c in caught if c.category is DeprecationWarning]\n"
        "    assert f'{old} moved to {new}' in str(w.message), w.message\n"
        "    assert a is importlib.import_module(new) and sys.modules[old] is a, old\n"
        "    exec(f'import {old} as b', {})\n"  # a plain import statement, now cached
        "print('ok', len(moved.MOVED_MODULES))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip() == f"ok {len(moved.MOVED_MODULES)}"


def test_a_moved_module_warning_points_at_the_import_line(tmp_path):
    script = tmp_path / "old_script.py"
    script.write_text("import warnings\nwarnings.simplefilter('always')\nfrom jaxplan.runtime import use_cpu_devices\n")
    err = subprocess.run([sys.executable, str(script)], check=True, capture_output=True, text=True).stderr
    assert f"{script}:3: DeprecationWarning: jaxplan.runtime moved to jaxplan.training.runtime" in err, err


@pytest.mark.parametrize("package, name", [(p, n) for p, names in moved.MOVED_NAMES.items() for n in names])
def test_a_name_moved_out_of_a_package_still_resolves_with_a_warning(package, name):
    where = moved.MOVED_NAMES[package][name]
    with pytest.warns(DeprecationWarning, match=f"{package}.{name} moved to {where}.{name}"):
        got = getattr(importlib.import_module(package), name)
    assert got is getattr(importlib.import_module(where), name)
    with pytest.raises(AttributeError):
        importlib.import_module(package).no_such_name  # noqa: B018


@pytest.mark.parametrize("module, old", [(m, o) for m, names in moved.RENAMED_NAMES.items() for o in names])
def test_a_renamed_name_still_resolves_to_the_new_object_with_a_warning_naming_it(module, old):
    new = moved.RENAMED_NAMES[module][old]
    m = importlib.import_module(module)
    with pytest.warns(DeprecationWarning, match=f"{module}.{old} is renamed {module}.{new};") as caught:
        got = getattr(m, old)
    assert got is getattr(m, new), (module, old)
    assert caught[0].filename == __file__  # the warning points at the line that used the old name
    assert old not in getattr(m, "__all__", ())  # the new name is the one listed
    with pytest.raises(AttributeError):
        m.no_such_name  # noqa: B018


def test_the_evaluate_renames_keep_the_public_evaluate_and_import_the_old_names(recwarn):
    """``jaxplan.evaluate`` stays ``evaluate_result`` (a ``TrainResult``, no warning); an old
    ``from ... import`` line still runs."""
    import jaxplan
    from jaxplan.training import evaluation, loop

    assert jaxplan.evaluate is evaluation.evaluate_result
    assert not [w for w in recwarn if w.category is DeprecationWarning]
    from jaxplan.training import evaluate_on_maps
    from jaxplan.training.loop import evaluate

    assert evaluate is loop.evaluate_state
    assert evaluate_on_maps is evaluation.score_seeds_on_maps
    assert [w for w in recwarn if w.category is DeprecationWarning]
