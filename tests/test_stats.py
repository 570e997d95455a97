"""jaxplan.report.stats: bootstrap intervals, probability of improvement, verdicts, censored times."""

import math
import subprocess
import sys

import numpy as np
import pytest

from jaxplan.report import stats


def test_bootstrap_mean_interval_covers_the_true_mean_at_about_the_nominal_rate():
    rng = np.random.default_rng(123)
    trials, n, mu = 400, 32, 1.5
    hits = 0
    for t in range(trials):
        x = rng.normal(mu, 2.0, size=n)
        ci = stats.bootstrap_ci(x, "mean", n_boot=1000, seed=t)
        assert ci.lo <= ci.value <= ci.hi
        hits += ci.contains(mu)
    coverage = hits / trials
    # Percentile bootstrap at n = 32 undercovers slightly (about 93-94%); 400 trials give a
    # binomial standard error near 1.2 points.
    assert 0.89 <= coverage <= 0.985, coverage


def test_bootstrap_coverage_for_a_success_rate():
    rng = np.random.default_rng(7)
    trials, n, p = 300, 40, 0.3
    hits = sum(stats.bootstrap_ci(rng.random(n) < p, n_boot=1000, seed=t).contains(p) for t in range(trials))
    assert 0.87 <= hits / trials <= 0.99


def test_bootstrap_is_deterministic_for_a_fixed_seed():
    x = np.random.default_rng(0).exponential(size=50)
    a = stats.bootstrap_ci(x, seed=42)
    b = stats.bootstrap_ci(x, seed=42)
    c = stats.bootstrap_ci(x, seed=43)
    assert a == b
    assert (a.lo, a.hi) != (c.lo, c.hi)
    assert a.value == pytest.approx(x.mean())


def test_bootstrap_constant_data_gives_a_zero_width_interval():
    for x in ([3.0] * 10, [0.0] * 2, [7.5]):
        ci = stats.bootstrap_ci(x)
        assert (ci.value, ci.lo, ci.hi) == (x[0], x[0], x[0])
        assert ci.n == len(x)


def test_bootstrap_drops_nans_and_reports_empty_data_as_nan():
    x = [1.0, 2.0, np.nan, 3.0, np.nan]
    a = stats.bootstrap_ci(x, seed=1)
    b = stats.bootstrap_ci([1.0, 2.0, 3.0], seed=1)
    assert a == b
    assert a.n == 3
    empty = stats.bootstrap_ci([np.nan, np.nan])
    assert empty.n == 0
    assert all(math.isnan(v) for v in (empty.value, empty.lo, empty.hi))
    assert empty.to_dict() == {"value": None, "lo": None, "hi": None, "n": 0}


def test_bootstrap_median_handles_never_as_infinity():
    steps = [200.0, 400.0, np.inf, np.inf, np.inf]
    ci = stats.bootstrap_ci(steps, "median", seed=0)
    assert math.isinf(ci.value)  # more than half never get there
    assert ci.hi == math.inf
    assert ci.to_dict()["value"] is None  # JSON has no infinity
    mostly = stats.bootstrap_ci([200.0, 400.0, 400.0, 600.0, np.inf], "median", seed=0)
    assert mostly.value == 400.0
    assert mostly.lo >= 200.0


def test_bootstrap_rejects_bad_arguments():
    with pytest.raises(ValueError, match="stat"):
        stats.bootstrap_ci([1.0, 2.0], "mode")
    with pytest.raises(ValueError, match="level"):
        stats.bootstrap_ci([1.0, 2.0], level=1.5)
    with pytest.raises(ValueError, match="n_boot"):
        stats.bootstrap_ci([1.0, 2.0], n_boot=0)


def test_bootstrap_columns_agree_with_column_means_and_handle_nan_columns():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(16, 5))
    y[:, 2] = 4.0  # a constant column
    v, lo, hi = stats.bootstrap_columns(y, seed=0)
    assert np.allclose(v, y.mean(axis=0))
    assert np.all(lo <= v) and np.all(v <= hi)
    assert lo[2] == hi[2] == 4.0
    y[:, 0] = np.nan
    y[:3, 1] = np.nan
    v, lo, hi = stats.bootstrap_columns(y, seed=0)
    assert math.isnan(v[0]) and math.isnan(lo[0])
    assert v[1] == pytest.approx(np.nanmean(y[:, 1]))
    with pytest.raises(ValueError, match="2-D"):
        stats.bootstrap_columns(np.zeros(3))


@pytest.mark.parametrize(
    "x, y, lower, expected",
    [
        ([1, 2], [3, 4], True, 1.0),  # every x below every y
        ([3, 4], [1, 2], True, 0.0),
        ([3, 4], [1, 2], False, 1.0),  # higher is better
        ([5, 5], [5], True, 0.5),  # all ties
        ([1, 3], [2], True, 0.5),  # one better, one worse
        ([1, 2], [2], True, 0.75),  # one better, one tie
        ([np.inf], [np.inf], True, 0.5),  # both never: a tie
        ([800.0], [np.inf], True, 1.0),  # reached vs never
        ([1, np.nan, 2], [3], True, 1.0),  # NaNs dropped
    ],
)
def test_prob_improvement_hand_cases(x, y, lower, expected):
    assert stats.prob_improvement(x, y, lower_is_better=lower) == pytest.approx(expected)


def test_prob_improvement_is_complementary_and_nan_when_empty():
    rng = np.random.default_rng(5)
    x, y = rng.integers(0, 5, 20).astype(float), rng.integers(0, 5, 30).astype(float)
    assert stats.prob_improvement(x, y) + stats.prob_improvement(y, x) == pytest.approx(1.0)
    assert math.isnan(stats.prob_improvement([], [1.0]))
    assert stats.prob_improvement_ci([np.nan], [1.0]).n == 0


def test_prob_improvement_interval():
    rng = np.random.default_rng(11)
    x, y = rng.normal(0.0, 1.0, 32), rng.normal(1.5, 1.0, 32)  # x clearly lower
    ci = stats.prob_improvement_ci(x, y, seed=0)
    assert ci.lo <= ci.value <= ci.hi
    assert ci.lo > 0.5
    assert stats.verdict(ci) == "supported"
    assert stats.verdict(stats.prob_improvement_ci(y, x, seed=0)) == "contradicted"
    assert ci == stats.prob_improvement_ci(x, y, seed=0)
    separated = stats.prob_improvement_ci([1, 2, 3], [10, 11, 12], seed=0)
    assert (separated.value, separated.lo, separated.hi) == (1.0, 1.0, 1.0)
    same = stats.prob_improvement_ci(x, x.copy(), seed=0)
    assert same.value == pytest.approx(0.5)
    assert stats.verdict(same) == "inconclusive"


def test_diff_ci():
    rng = np.random.default_rng(2)
    x, y = rng.normal(2.0, 1.0, 64), rng.normal(0.0, 1.0, 64)
    d = stats.diff_ci(x, y, seed=0)
    assert d.value == pytest.approx(x.mean() - y.mean())
    assert d.lo < 2.0 < d.hi
    assert stats.verdict(d, null=0.0) == "supported"
    c = stats.diff_ci([1.0, 1.0], [3.0, 3.0])
    assert (c.value, c.lo, c.hi) == (-2.0, -2.0, -2.0)


def test_verdict_classes():
    assert stats.verdict(stats.Interval(0.7, 0.55, 0.8, 32)) == "supported"
    assert stats.verdict(stats.Interval(0.3, 0.2, 0.45, 32)) == "contradicted"
    assert stats.verdict(stats.Interval(0.5, 0.4, 0.6, 32)) == "inconclusive"
    assert stats.verdict(stats.Interval(0.5, 0.5, 0.5, 32)) == "inconclusive"
    assert stats.verdict(stats.NAN_INTERVAL) == "no data"


def test_first_true_steps():
    flags = np.array([[False, True, True], [False, False, False], [True, False, True]])
    steps = np.array([200, 400, 600])
    out = stats.first_true_steps(flags, steps)
    assert out.tolist() == [400.0, math.inf, 200.0]
    with pytest.raises(ValueError, match="2-D"):
        stats.first_true_steps(np.array([True]), np.array([1]))


def test_stats_does_not_import_jax():
    code = "import sys, jaxplan.report.stats; assert 'jax' not in sys.modules, [m for m in sys.modules if 'jax' in m]"
    subprocess.run([sys.executable, "-c", code], check=True)
