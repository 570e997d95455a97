"""``Config.keep_best``: a run hands over the policy of its best metrics row (greedy success and
optimality from the start plus the optimal rate from every free cell, means over the validation
maps of a random-map run; later rows win ties) instead of its last, and changes nothing else: the
rows, the carry's own parameters and a resumed run are those of a run without it."""

import functools
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_bitwise

import jaxplan
from jaxplan.presets import preset
from jaxplan.training import Metrics, loop
from jaxplan.training.state import Best, Scores

pytestmark = pytest.mark.xdist_group("keep_best")  # one worker: the module's runs (``fixed_pair``) are made once

FIXED = preset(
    "dqn", "default", map="paper-5x5", total_steps=5000, log_every=500, exploring_starts=False, keep_best=False
)
# A small MLP on random 5x5 maps, scored on 16 validation maps: its validation rate moves up
# and down from row to row, so the best row is often not the current one.
RANDOM = preset(
    "dqn",
    "default",
    map="random-5x5",
    obs_mode="grid",
    network="mlp",
    hidden=(16,),
    total_steps=2600,
    log_every=200,
    num_eval_maps=16,
    keep_best=True,
)


def _row(success: float, optimal: float, optimal_all: float) -> Scores:
    """A row's greedy scores with the fields ``row_score`` reads; the rest zero."""
    zeros = {f: jnp.zeros(()) for f in Scores._fields}
    given = {"success": success, "optimal": optimal, "optimal_all": optimal_all}
    return Scores(**{**zeros, **{f: jnp.float32(v) for f, v in given.items()}})


def _expected_best(scores) -> list[int]:
    """The kept row after each row: the latest row of the highest score so far."""
    out, best = [], -np.inf
    for i, s in enumerate(scores):
        if s >= best:
            best, k = s, i
        out.append(k)
    return out


def test_keep_better_by_hand_ties_go_to_the_later_row():
    success = [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    optimal = [0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0]
    optimal_all = [0.0, 0.5, 0.25, 0.9, 0.25, 0.75, 0.5]  # scores 0, 1.5, 2.25, 1.9, 2.25, 2.75, 2.5
    best = Best(params={"w": jnp.float32(-1.0)}, score=jnp.float32(-jnp.inf), env_steps=jnp.int32(0))
    kept = []
    for i, row in enumerate(zip(success, optimal, optimal_all, strict=True)):
        state = SimpleNamespace(params={"w": jnp.float32(i)}, best=best, env_steps=jnp.int32(100 * (i + 1)))
        best = loop.keep_better(state, _row(*row))
        kept.append((float(best.params["w"]), int(best.env_steps), float(best.score)))
    # Row 3 walks more free cells optimally than row 2 but not the start's path: row 2 stays.
    assert kept == [
        (0, 100, 0.0),
        (1, 200, 1.5),
        (2, 300, 2.25),
        (2, 300, 2.25),
        (4, 500, 2.25),
        (5, 600, 2.75),
        (5, 600, 2.75),
    ]


def test_row_by_row_the_kept_params_are_those_of_the_best_row_so_far():
    step = jax.jit(lambda s: loop.run(RANDOM, s, 1))
    source, q_fn = loop.parts(RANDOM).source, functools.partial(loop.q_values, RANDOM)
    score = jax.jit(lambda s: loop.row_score(source.scores(q_fn, s)[0]))
    state = jax.jit(lambda k: loop.init(RANDOM, k))(jax.random.key(3))
    params, scores, not_current = [], [], 0
    for _ in range(RANDOM.num_rows):
        state, _ = step(state)
        params.append(state.params)
        scores.append(float(score(state)))  # the row's own policy, scored as the loop does
        k = _expected_best(scores)[-1]
        assert_bitwise(state.best.params, params[k])
        np.testing.assert_allclose(float(state.best.score), scores[k], rtol=1e-6)
        not_current += k != len(scores) - 1
    assert not_current > 0, f"every row was the best so far ({scores}): the test shows nothing"
    assert len(set(scores)) > 2, f"the score hardly moves ({scores}): the test shows little"
    assert_bitwise(loop.policy_params(state), params[_expected_best(scores)[-1]])


@pytest.fixture(scope="module")
def fixed_pair():
    """The same fixed-map run with and without keep_best (4 seeds, one program each)."""
    return jaxplan.train(FIXED.replace(keep_best=True), 4, 1), jaxplan.train(FIXED, 4, 1)


def test_keep_best_changes_no_row_and_hands_over_the_best_rows_policy(fixed_pair):
    kept, plain = fixed_pair
    for f in Metrics._fields:
        np.testing.assert_array_equal(getattr(kept.metrics, f), getattr(plain.metrics, f), err_msg=f)
    assert_bitwise(kept.state.params, plain.state.params)  # the carry continues from the last row
    env_steps = np.asarray(kept.metrics.env_steps)
    rows = [env_steps[i].tolist().index(s) for i, s in enumerate(np.asarray(kept.state.best.env_steps))]
    # The handed-over evaluation is the kept row's: its walk from the start is that row's, its
    # score the one kept, and no row's walk from the start beat it.
    seeds = np.arange(4)
    for field in ("greedy_optimal", "greedy_success"):
        then = np.asarray(getattr(kept.metrics, field))[seeds, rows]
        np.testing.assert_array_equal(np.asarray(getattr(kept.evaluation, field.removeprefix("greedy_"))), then)
    kept_score = np.asarray(kept.state.best.score)
    np.testing.assert_allclose(np.asarray(loop.row_score(kept.evaluation)), kept_score, rtol=1e-6)
    start_scores = np.asarray(kept.metrics.greedy_success, float) + np.asarray(kept.metrics.greedy_optimal, float)
    assert (start_scores.max(axis=1) <= start_scores[seeds, rows]).all()
    assert plain.state.best is None


def test_a_resumed_keep_best_run_equals_an_uninterrupted_one(tmp_path):
    config = FIXED.replace(keep_best=True, total_steps=3000)

    def interrupt(chunk):
        if chunk.rows_done + chunk.metrics.env_steps.shape[1] >= 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jaxplan.train(config, 2, out_dir=tmp_path / "run", chunk_rows=2, loggers=[interrupt])
    resumed = jaxplan.train(config, 2, out_dir=tmp_path / "run", chunk_rows=2, resume=True)
    whole = jaxplan.train(config, 2, chunk_rows=2)
    assert_bitwise(resumed.state, whole.state)
    assert_bitwise(resumed.evaluation, whole.evaluation)


def test_the_train_summary_says_which_rows_were_kept(fixed_pair):
    from jaxplan.cli import train_summary

    kept, plain = fixed_pair
    steps = np.asarray(kept.state.best.env_steps)
    text = train_summary(FIXED.replace(keep_best=True), kept, 4)
    assert f"policy kept (keep_best)      each seed's best row, at env steps {steps.mean():.7g} (mean;" in text
    assert f"{int((steps < FIXED.total_steps).sum())}/4 seeds before the last" in text
    assert "policy kept" not in train_summary(FIXED, plain, 4)
