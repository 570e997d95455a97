"""jaxplan.report.format: how every report prints numbers, intervals, rates, durations and tables."""

import math

import numpy as np

from jaxplan.report import format as F
from jaxplan.report import stats


def test_numbers_and_missing_values():
    assert [F.number(x) for x in (None, math.nan, math.inf, -math.inf)] == ["n/a", "n/a", "never", "-inf"]
    assert [F.number(x) for x in (0.590490, 4200.0, 12.3456, 0.0)] == ["0.59", "4200", "12.3", "0"]
    assert F.number(None, missing=F.DASH) == "–" and F.fixed(0.5) == "0.500" and F.fixed(None, 1, "x") == "x"
    assert [F.label_value(v) for v in (0.001, (64, 64), (), 3)] == ["0.001", "64x64", "()", "3"]


def test_rates_and_intervals():
    assert F.percent(0.969) == "96.9%" and F.percent(0.015, unit="", sign=True) == "+1.5"
    assert F.percent(None) == "n/a" and F.percent(0.5, 0) == "50%"
    ci = {"value": 0.5, "lo": 0.25, "hi": 0.75, "n": 4}
    assert F.ci_text(ci) == "0.5 [0.25, 0.75]"
    assert F.ci_text(ci, lambda x: F.percent(x, unit=""), unit="%") == "50.0% [25.0, 75.0]"
    assert F.ci_text({"value": 0.5, "lo": 0.5, "hi": 0.5}, point_if_tight=True) == "0.5"
    assert F.ci_text(None) == "n/a" and F.ci_text({"value": None, "lo": 1.0, "hi": 2.0}) == "n/a"
    # a censored median keeps its bounds: the missing value prints through the number formatter
    never = {"value": None, "lo": 4200.0, "hi": None}
    assert F.ci_text(never, lambda x: F.number(x, missing=F.NEVER), missing=None) == "never [4200, never]"


def test_durations_and_tables():
    assert F.seconds(12.345) == "12.3 s" and F.seconds(3.0, 0) == "3 s" and F.seconds(1.25, 1, 6) == "   1.2 s"
    assert F.clock(75) == "1:15" and F.clock(math.inf) == "?"
    assert F.markdown_table(["a", "b"], [[1, ""], ["", "x"]]) == "| a | b |\n|---|---|\n| 1 | |\n| | x |\n"


def test_bootstrap_and_first_optimal():
    x = np.array([0.0, 1.0, 1.0, math.nan, math.inf])
    assert F.bootstrap(x, "median") == stats.bootstrap_ci(x, "median", n_boot=stats.DEFAULT_BOOT)
    assert F.bootstrap(x, finite_only=True) == stats.bootstrap_ci(x[:3])
    assert F.BOOT == stats.DEFAULT_BOOT == 2000
    flags = np.array([[False, True, True], [False, False, False]])
    assert F.first_optimal_steps(flags, np.array([100, 200, 300])).tolist() == [200.0, math.inf]
