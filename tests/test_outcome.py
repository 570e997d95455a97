"""Per-seed outcomes (``jaxplan.training.outcome``) on rows worked out by hand, and the driver's
stop rule on real runs: it stops at the first row where every seed has been solved for K rows,
and the rows before the stop are those of an unstopped run, bitwise."""

import jax
import numpy as np
import pytest
from helpers import assert_bitwise

import jaxplan
from jaxplan.presets import preset
from jaxplan.training import Metrics
from jaxplan.training.checkpoint import CheckpointError
from jaxplan.training.outcome import (
    NEVER,
    SolvedStop,
    diverged_rows,
    divergence_report,
    solved_report,
    solved_rows,
    streaks,
)

pytestmark = pytest.mark.xdist_group("outcome")  # one worker: the unstopped run (``unstopped``) is made once


def rows_of(**fields) -> Metrics:
    """Metrics of (seeds, rows) zeros (env_steps 100, 200, ...) with ``fields`` set."""
    shape = np.shape(next(iter(fields.values())))
    base = {f: np.zeros(shape) for f in Metrics._fields}
    base["env_steps"] = np.broadcast_to(100 * np.arange(1, shape[1] + 1), shape)
    return Metrics(**{**base, **{k: np.asarray(v) for k, v in fields.items()}})


OPTIMAL = np.array(
    [
        [0, 1, 1, 0, 1, 1, 1],  # streak of 3 first at row 6
        [1, 1, 1, 1, 1, 1, 1],  # at row 2
        [0, 0, 0, 0, 0, 1, 1],  # never 3 in a row
    ],
    dtype=bool,
)


def test_streaks_and_solved_rows_by_hand():
    assert streaks(OPTIMAL).tolist() == [
        [0, 1, 2, 0, 1, 2, 3],
        [1, 2, 3, 4, 5, 6, 7],
        [0, 0, 0, 0, 0, 1, 2],
    ]
    m = rows_of(greedy_optimal=OPTIMAL)
    assert solved_rows(m, 3).tolist() == [6, 2, NEVER]
    assert solved_rows(m, 1).tolist() == [1, 0, 5]
    assert solved_report(m, 3) == (
        "2/3 seeds optimal from the start for 3 rows running, from env step 500 (median; max 700); never: seed 2"
    )


def test_random_map_fractions_count_as_solved_only_at_one():
    m = rows_of(greedy_optimal=np.array([[1.0, 0.98, 1.0, 1.0]], np.float32))
    assert solved_rows(m, 2).tolist() == [3]


def test_diverged_rows_by_hand_and_the_report_names_seeds_rows_and_a_fix():
    loss = np.array([[0.1, 0.2, 0.3], [0.1, np.nan, np.nan], [0.1, 0.1, 0.1]])
    q = np.array([[0.0, 0.0, np.inf], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    m = rows_of(loss=loss, q_visited=q)
    assert diverged_rows(m).tolist() == [2, 1, NEVER]
    config = preset("dqn", "paper", map="tutorial-4x4", lr=1e4, optimizer="sgd")
    report = divergence_report(config, m)
    assert report.startswith("diverged: 2/3 seeds (non-finite loss or Q): seed 0 at row 2 (300 env steps)")
    assert "seed 1 at row 1 (200 env steps)" in report
    assert "lower lr (now 10000" in report and "max_grad_norm=10" in report and "optimizer=adam" in report
    assert divergence_report(config, rows_of(loss=np.zeros((2, 3)))) is None


def test_stop_rule_rejects_bad_k():
    with pytest.raises(ValueError, match="stop rows: 0"):
        SolvedStop(0)
    with pytest.raises(ValueError, match="stop: 3; rule"):
        jaxplan.train(preset("dqn", "paper", map="corridor-1x4"), 2, stop=3)


# The corridor's goal is three moves away: a short default preset finds it within a few rows
# (every seed by row 5, two rows running by row 9), so the stop comes before the cap.
CORRIDOR = preset(
    "dqn", "default", map="corridor-1x4", learning_starts=200, total_steps=200 + 12 * 100, log_every=100
).replace(eps_decay_steps=600, batch_size=32)
SEEDS = 3


@pytest.fixture(scope="module")
def unstopped():
    """The unstopped run, row by row as a stopped run goes (for this 64x64 network XLA fuses
    one-row and whole-run programs differently: the floats would differ in their last bits)."""
    return jax.block_until_ready(jaxplan.train(CORRIDOR, SEEDS, devices=1, chunk_rows=1))


@pytest.mark.parametrize("k", [1, 2])
def test_a_run_stops_at_the_first_row_where_every_seed_was_solved_k_rows(unstopped, k):
    flags = streaks(np.asarray(unstopped.metrics.greedy_optimal)) >= k
    first = int(np.flatnonzero(flags.all(axis=0))[0])  # the first row where every seed holds
    assert first < CORRIDOR.num_rows - 1, "the corridor should be solved before the cap"
    stopped = jaxplan.train(CORRIDOR, SEEDS, devices=1, stop=SolvedStop(k), chunk_rows=4)
    assert stopped.metrics.loss.shape == (SEEDS, first + 1)
    assert_bitwise(stopped.metrics, jax.tree.map(lambda x: x[:, : first + 1], unstopped.metrics))
    # The state, evaluation and Q at the stop are those of a run whose budget ends at that row.
    short = CORRIDOR.replace(total_steps=CORRIDOR.learning_starts + (first + 1) * CORRIDOR.log_every)
    reference = jaxplan.train(short, SEEDS, devices=1, chunk_rows=1)
    assert_bitwise((stopped.state, stopped.evaluation, stopped.q_table), reference[:1] + reference[2:])


def test_with_the_paper_preset_a_run_under_a_stop_rule_equals_the_one_program_run(tiny_paper, tiny_paper_run):
    under_rule = jaxplan.train(tiny_paper, 3, devices=1, stop=SolvedStop(tiny_paper.num_rows + 1))  # never fires
    assert_bitwise(under_rule, tiny_paper_run)


def test_stop_every_cell_waits_for_every_free_cell(unstopped):
    start_only = jaxplan.train(CORRIDOR, SEEDS, devices=1, stop=SolvedStop(1))
    every = jaxplan.train(CORRIDOR, SEEDS, devices=1, stop=SolvedStop(1, every_cell=True))
    assert every.metrics.loss.shape[1] >= start_only.metrics.loss.shape[1]
    if every.metrics.loss.shape[1] < CORRIDOR.num_rows:
        assert (np.asarray(every.evaluation.optimal_all) == 1.0).all()


def test_a_stopped_run_resumes_to_the_same_stop_and_without_the_rule_trains_on(tmp_path, unstopped):
    out = tmp_path / "run"
    stopped = jaxplan.train(CORRIDOR, SEEDS, devices=1, stop=SolvedStop(2), out_dir=out, chunk_rows=4)
    again = jaxplan.train(CORRIDOR, SEEDS, devices=1, stop=SolvedStop(2), out_dir=out, resume=True)
    assert_bitwise(again, stopped)
    on = jaxplan.train(CORRIDOR, SEEDS, devices=1, out_dir=out, resume=True)
    assert on.metrics.loss.shape == (SEEDS, CORRIDOR.num_rows)
    assert_bitwise(on.metrics, unstopped.metrics)


def test_resume_of_a_folder_without_checkpoints_is_refused_and_creates_nothing(tmp_path):
    missing = tmp_path / "typo"
    with pytest.raises(CheckpointError, match="does not exist; rule: resume continues"):
        jaxplan.train(CORRIDOR, SEEDS, out_dir=missing, resume=True)
    assert not missing.exists()
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        jaxplan.train(CORRIDOR, SEEDS, out_dir=tmp_path / "empty", resume=True)
    assert not any((tmp_path / "empty").iterdir())
