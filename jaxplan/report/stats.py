"""Across-seed statistics for comparing learners: bootstrap intervals and probability of improvement.

Plain numpy (no JAX), so results can be analysed anywhere. Conventions:

- A sample is a 1-D array of one number per seed. NaNs are dropped (the interval reports how
  many values it used); ``+inf`` is a legal value meaning "never" (a censored time), which
  medians and order statistics handle and means propagate.
- Intervals are percentile bootstrap intervals: resample the seeds with replacement
  ``n_boot`` times, compute the statistic each time, take the ``(1 - level) / 2`` and
  ``(1 + level) / 2`` order statistics. The same ``seed`` gives the same interval.
- The probability of improvement of ``x`` over ``y`` is ``P(X better than Y) + P(X = Y) / 2``
  for ``X`` drawn from ``x`` and ``Y`` from ``y`` independently, i.e. over all seed pairs (the
  Mann-Whitney / common-language effect size). 0.5 means no difference.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

DEFAULT_BOOT = 2000
DEFAULT_LEVEL = 0.95

Statistic = str | Callable[[np.ndarray], np.ndarray]


@dataclasses.dataclass(frozen=True)
class Interval:
    """A point estimate with a bootstrap interval."""

    value: float
    lo: float
    hi: float
    n: int  # values used (NaNs dropped)

    def contains(self, x: float) -> bool:
        """Whether ``lo <= x <= hi``."""
        return bool(self.lo <= x <= self.hi)

    def to_dict(self) -> dict:
        """JSON-friendly: non-finite numbers become ``None``."""
        return {
            "value": finite_or_none(self.value),
            "lo": finite_or_none(self.lo),
            "hi": finite_or_none(self.hi),
            "n": self.n,
        }


NAN_INTERVAL = Interval(math.nan, math.nan, math.nan, 0)


def finite_or_none(x) -> float | None:
    """``float(x)`` if finite, else ``None`` (JSON has no NaN or infinity)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _stat_fn(stat: Statistic) -> Callable[[np.ndarray], np.ndarray]:
    """A statistic over the last axis of a (..., n) array."""
    if callable(stat):
        return stat
    table = {
        "mean": lambda a: np.mean(a, axis=-1),
        "median": lambda a: np.median(a, axis=-1),
    }
    if stat not in table:
        raise ValueError(f"stat: {stat!r} is unknown; rule: 'mean', 'median' or a function of a (..., n) array")
    return table[stat]


def _clean(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    return a[~np.isnan(a)]


def _order_stat_interval(boot: np.ndarray, level: float) -> tuple[float, float]:
    """Percentile interval from bootstrap replicates by order statistics (safe with inf)."""
    b = np.sort(boot[~np.isnan(boot)])
    if b.size == 0:
        return math.nan, math.nan
    alpha = (1.0 - level) / 2.0
    lo_i = int(math.floor(alpha * (b.size - 1)))
    hi_i = int(math.ceil((1.0 - alpha) * (b.size - 1)))
    return float(b[lo_i]), float(b[hi_i])


def _check_level(level: float, n_boot: int) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: {level!r}; rule: 0 < level < 1")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot: {n_boot!r}; rule: a positive integer")


def bootstrap_ci(
    x, stat: Statistic = "mean", n_boot: int = DEFAULT_BOOT, level: float = DEFAULT_LEVEL, seed: int = 0
) -> Interval:
    """Percentile-bootstrap interval of ``stat`` over the seeds in ``x`` (1-D; NaNs dropped).

    Constant data gives a zero-width interval at the constant; no data (all NaN) gives NaNs.
    """
    _check_level(level, n_boot)
    a = _clean(x)
    if a.size == 0:
        return NAN_INTERVAL
    fn = _stat_fn(stat)
    value = float(fn(a[None, :])[0])
    if np.all(a == a[0]):  # constant (includes a single value): every resample is identical
        return Interval(value, value, value, int(a.size))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(n_boot, a.size))
    with np.errstate(invalid="ignore"):
        boot = np.asarray(fn(a[idx]), dtype=np.float64)
    lo, hi = _order_stat_interval(boot, level)
    return Interval(value, lo, hi, int(a.size))


def bootstrap_columns(
    x, stat: Statistic = "mean", n_boot: int = 1000, level: float = DEFAULT_LEVEL, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``bootstrap_ci`` of every column of ``x`` (seeds, T): (value, lo, hi), each (T,).

    Each column drops its own NaNs; a column with no data gives NaN. Used for the bands of
    learning curves (the mean across seeds at every logged step).
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"x: shape {a.shape}; rule: a 2-D (seeds, T) array")
    out = np.full((3, a.shape[1]), np.nan)
    if not np.isnan(a).any():  # fast path: one resample of the seeds for all columns
        _check_level(level, n_boot)
        fn = _stat_fn(stat)
        out[0] = fn(a.T)
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, a.shape[0], size=(n_boot, a.shape[0]))
        boot = fn(np.moveaxis(a[idx], 1, -1))  # (n_boot, T)
        for t in range(a.shape[1]):
            if np.all(a[:, t] == a[0, t]):
                out[1, t] = out[2, t] = out[0, t]
            else:
                out[1, t], out[2, t] = _order_stat_interval(boot[:, t], level)
        return out[0], out[1], out[2]
    for t in range(a.shape[1]):
        ci = bootstrap_ci(a[:, t], stat, n_boot, level, seed + t)
        out[:, t] = ci.value, ci.lo, ci.hi
    return out[0], out[1], out[2]


def prob_improvement(x, y, lower_is_better: bool = True) -> float:
    """``P(X better than Y) + P(X == Y) / 2`` over all pairs of a value of ``x`` and one of ``y``.

    With ``lower_is_better`` "better" is "smaller" (bias, steps to converge); otherwise
    "larger". NaNs are dropped; ``inf`` compares as a value (two "never"s tie). NaN if
    either sample is empty.
    """
    a, b = _clean(x), _clean(y)
    if a.size == 0 or b.size == 0:
        return math.nan
    return float(_prob_matrix(a[None, :], b[None, :], lower_is_better)[0])


def _prob_matrix(a: np.ndarray, b: np.ndarray, lower_is_better: bool) -> np.ndarray:
    """Row-wise probability of improvement of a (R, n) over b (R, m)."""
    d_less = a[:, :, None] < b[:, None, :]
    d_more = a[:, :, None] > b[:, None, :]
    better = d_less if lower_is_better else d_more
    ties = ~(d_less | d_more)
    return better.mean(axis=(1, 2)) + 0.5 * ties.mean(axis=(1, 2))


def prob_improvement_ci(
    x,
    y,
    lower_is_better: bool = True,
    n_boot: int = DEFAULT_BOOT,
    level: float = DEFAULT_LEVEL,
    seed: int = 0,
) -> Interval:
    """``prob_improvement(x, y)`` with a bootstrap interval (both samples resampled independently)."""
    _check_level(level, n_boot)
    a, b = _clean(x), _clean(y)
    if a.size == 0 or b.size == 0:
        return NAN_INTERVAL
    value = prob_improvement(a, b, lower_is_better)
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, a.size, size=(n_boot, a.size))
    ib = rng.integers(0, b.size, size=(n_boot, b.size))
    boot = np.empty(n_boot)
    chunk = max(1, 2_000_000 // (a.size * b.size))
    for s in range(0, n_boot, chunk):
        boot[s : s + chunk] = _prob_matrix(a[ia[s : s + chunk]], b[ib[s : s + chunk]], lower_is_better)
    lo, hi = _order_stat_interval(boot, level)
    return Interval(value, lo, hi, int(min(a.size, b.size)))


def diff_ci(
    x, y, stat: Statistic = "mean", n_boot: int = DEFAULT_BOOT, level: float = DEFAULT_LEVEL, seed: int = 0
) -> Interval:
    """``stat(x) - stat(y)`` for independent samples, with a bootstrap interval."""
    _check_level(level, n_boot)
    a, b = _clean(x), _clean(y)
    if a.size == 0 or b.size == 0:
        return NAN_INTERVAL
    fn = _stat_fn(stat)
    with np.errstate(invalid="ignore"):
        value = float(fn(a[None, :])[0] - fn(b[None, :])[0])
        rng = np.random.default_rng(seed)
        boot = fn(a[rng.integers(0, a.size, size=(n_boot, a.size))]) - fn(
            b[rng.integers(0, b.size, size=(n_boot, b.size))]
        )
    if np.all(a == a[0]) and np.all(b == b[0]):
        return Interval(value, value, value, int(min(a.size, b.size)))
    lo, hi = _order_stat_interval(np.asarray(boot, dtype=np.float64), level)
    return Interval(value, lo, hi, int(min(a.size, b.size)))


def verdict(ci: Interval, null: float = 0.5) -> str:
    """Classify a probability-of-improvement (or difference) interval against ``null``.

    ``"supported"`` when the whole interval is above ``null``, ``"contradicted"`` when it is
    below, ``"inconclusive"`` when it contains ``null``, ``"no data"`` when it is NaN.
    """
    if math.isnan(ci.lo) or math.isnan(ci.hi):
        return "no data"
    if ci.lo > null:
        return "supported"
    if ci.hi < null:
        return "contradicted"
    return "inconclusive"


def first_true_steps(flags, steps) -> np.ndarray:
    """Per seed, ``steps`` at the first ``True`` in ``flags`` (seeds, T); ``inf`` if never."""
    f = np.asarray(flags, dtype=bool)
    s = np.broadcast_to(np.asarray(steps, dtype=np.float64), f.shape)
    if f.ndim != 2:
        raise ValueError(f"flags: shape {f.shape}; rule: a 2-D (seeds, T) array")
    first = np.argmax(f, axis=1)
    hit = f.any(axis=1)
    return np.where(hit, s[np.arange(f.shape[0]), first], np.inf)
