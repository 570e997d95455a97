"""``Config.keep_best``: a run hands over the policy of its best metrics row (greedy success +
optimal rate from the start, on the validation maps of a random-map run; later rows win ties)
instead of its last, and changes nothing else: the rows, the carry's own parameters and a
resumed run are those of a run without it."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_bitwise

import jaxplan
from jaxplan.config import preset
from jaxplan.training import Metrics, loop
from jaxplan.training.state import Best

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


def _row(success: float, optimal: float, env_steps: int) -> Metrics:
    zeros = {f: jnp.zeros(()) for f in Metrics._fields}
    return Metrics(
        **{
            **zeros,
            "greedy_success": jnp.float32(success),
            "greedy_optimal": jnp.float32(optimal),
            "env_steps": jnp.int32(env_steps),
        }
    )


def _expected_best(scores) -> list[int]:
    """The kept row after each row: the latest row of the highest score so far."""
    out, best = [], -np.inf
    for i, s in enumerate(scores):
        if s >= best:
            best, k = s, i
        out.append(k)
    return out


def test_keep_better_by_hand_ties_go_to_the_later_row():
    success = [0.0, 1.0, 1.0, 0.5, 1.0, 0.75]
    optimal = [0.0, 0.0, 1.0, 0.5, 1.0, 0.75]  # scores 0, 1, 2, 1, 2, 1.5
    best = Best(params={"w": jnp.float32(-1.0)}, score=jnp.float32(-jnp.inf), env_steps=jnp.int32(0))
    kept = []
    for i, (s, o) in enumerate(zip(success, optimal, strict=True)):
        state = SimpleNamespace(params={"w": jnp.float32(i)}, best=best)
        best = loop.keep_better(state, _row(s, o, 100 * (i + 1)))
        kept.append((float(best.params["w"]), int(best.env_steps), float(best.score)))
    assert kept == [(0, 100, 0.0), (1, 200, 1.0), (2, 300, 2.0), (2, 300, 2.0), (4, 500, 2.0), (4, 500, 2.0)]


def test_row_by_row_the_kept_params_are_those_of_the_best_row_so_far():
    step = jax.jit(lambda s: loop.run(RANDOM, s, 1))
    state = jax.jit(lambda k: loop.init(RANDOM, k))(jax.random.key(3))
    params, scores, not_current = [], [], 0
    for _ in range(RANDOM.num_rows):
        state, m = step(state)
        params.append(state.params)
        scores.append(float(loop.row_score(jax.tree.map(lambda x: x[0], m))))
        k = _expected_best(scores)[-1]
        assert_bitwise(state.best.params, params[k])
        assert float(state.best.score) == scores[k]
        not_current += k != len(scores) - 1
    assert not_current > 0, f"every row was the best so far ({scores}): the test shows nothing"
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
    scores = np.asarray(loop.row_score(kept.metrics))
    rows = [_expected_best(s)[-1] for s in scores]
    env_steps = np.asarray(kept.metrics.env_steps)
    assert np.asarray(kept.state.best.env_steps).tolist() == [int(env_steps[i, r]) for i, r in enumerate(rows)]
    # The handed-over evaluation is the kept row's: its walk from the start is that row's.
    optimal_then = np.asarray(kept.metrics.greedy_optimal)[np.arange(4), rows]
    np.testing.assert_array_equal(np.asarray(kept.evaluation.optimal), optimal_then)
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
