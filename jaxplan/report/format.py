"""How the report edge prints things, once: numbers, intervals, rates, durations, missing
values and Markdown tables; plus the bootstrap wrapper every report uses (``stats.DEFAULT_BOOT``
resamples) and the one "first optimal row" helper.

Conventions, shared by every function here:

- A *missing* value is ``None`` (JSON null) or NaN; each formatter prints it as its ``missing``
  text (``MISSING`` unless the report says otherwise, e.g. ``DASH`` in the sweep's tables).
- ``+inf`` is a legal value meaning "never" (a censored time), printed as ``NEVER``.
- An *interval* is a JSON dict ``{"value", "lo", "hi", ...}`` (``stats.Interval.to_dict()``) or
  the three numbers; it prints as ``value [lo, hi]``.
- A *rate* is a fraction in [0, 1]; it prints in percent.
- A *duration* is in seconds.

Host-side Python and NumPy (no matplotlib), so any report or script can import it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from jaxplan.report import stats
from jaxplan.training.loggers import clock

__all__ = [
    "BOOT",
    "DASH",
    "LEVEL",
    "MISSING",
    "NEVER",
    "bootstrap",
    "ci_text",
    "clock",
    "first_optimal_steps",
    "fixed",
    "interval",
    "is_missing",
    "label_value",
    "markdown_table",
    "number",
    "percent",
    "seconds",
    "table_lines",
]

MISSING = "n/a"  # how summary.md prints a missing value (JSON null, NaN)
DASH = "–"  # the sweep tables' missing value (an en dash)
NEVER = "never"  # how +inf (an event that never happened: a censored time) prints
BOOT = stats.DEFAULT_BOOT  # bootstrap resamples of the seeds behind every reported interval
LEVEL = stats.DEFAULT_LEVEL  # coverage of every reported interval (0.95: 95%)

Formatter = Callable[[object], str]


# --------------------------------------------------------------------------- numbers


def is_missing(x) -> bool:
    """Whether ``x`` is a missing value: ``None`` or a float NaN."""
    return x is None or (isinstance(x, float) and math.isnan(x))


def number(x, digits: int = 3, missing: str = MISSING) -> str:
    """``x`` with ``digits`` significant digits, whole (no decimals) at 1000 and above.

    Missing (``None``, NaN) prints ``missing``; ``+inf`` prints ``NEVER``, ``-inf`` ``"-inf"``.
    E.g. ``0.59049 -> "0.59"``, ``4200.0 -> "4200"``, ``1.234e-5 -> "1.23e-05"``.
    """
    if is_missing(x):
        return missing
    x = float(x)
    if math.isinf(x):
        return NEVER if x > 0 else "-inf"
    if abs(x) >= 1000:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def fixed(x, decimals: int = 3, missing: str = MISSING) -> str:
    """``x`` with exactly ``decimals`` decimals (``0.5 -> "0.500"``); missing prints ``missing``."""
    if is_missing(x):
        return missing
    return f"{float(x):.{decimals}f}"


def percent(x, decimals: int = 1, unit: str = "%", sign: bool = False, missing: str = MISSING) -> str:
    """A rate (a fraction) in percent: ``100 * x`` with ``decimals`` decimals, then ``unit``
    (``0.969 -> "96.9%"``; ``unit=""`` for a bare number, ``sign=True`` for a signed difference in
    percentage points, ``+1.5``). Missing prints ``missing``."""
    if is_missing(x):
        return missing
    return f"{100 * float(x):{'+' if sign else ''}.{decimals}f}{unit}"


def label_value(v) -> str:
    """A setting as it appears in labels and sweep axes: floats by ``:g`` (``0.001 -> "0.001"``),
    tuples joined by ``x`` (``(64, 64) -> "64x64"``, ``() -> "()"``), anything else by ``str``."""
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple):
        return "x".join(str(x) for x in v) or "()"
    return str(v)


# --------------------------------------------------------------------------- intervals


def interval(
    value,
    lo,
    hi,
    one: Formatter = number,
    *,
    missing: str | None = MISSING,
    unit: str = "",
    point_if_tight: bool = False,
) -> str:
    """``"value [lo, hi]"``, each number printed by ``one`` and ``unit`` after the value alone.

    ``missing``: printed alone when ``value`` is missing; ``None`` prints a missing value through
    ``one`` with its bounds instead (a censored median: ``"never [4200, never]"``).
    ``point_if_tight``: the value alone when a bound is missing or ``lo == hi`` (a constant sample).
    """
    if missing is not None and is_missing(value):
        return missing
    head = f"{one(value)}{unit}"
    if point_if_tight and (is_missing(lo) or is_missing(hi) or lo == hi):
        return head
    return f"{head} [{one(lo)}, {one(hi)}]"


def ci_text(
    ci: Mapping | None,
    one: Formatter = number,
    *,
    missing: str | None = MISSING,
    unit: str = "",
    point_if_tight: bool = False,
) -> str:
    """``interval`` of a JSON interval dict (``value``, ``lo``, ``hi``); ``None`` or an empty
    dict prints ``missing`` (with ``missing=None``: ``one(None)``)."""
    if not ci:
        return one(None) if missing is None else missing
    return interval(
        ci.get("value"), ci.get("lo"), ci.get("hi"), one, missing=missing, unit=unit, point_if_tight=point_if_tight
    )


# --------------------------------------------------------------------------- durations


def seconds(x: float, decimals: int = 1, width: int = 0) -> str:
    """A duration in seconds as ``"12.3 s"`` (``decimals`` decimals, the number right-aligned
    in ``width`` characters). ``clock`` (re-exported from ``training.loggers``) prints
    ``m:ss`` / ``h:mm:ss``, and ``"?"`` when not finite."""
    return f"{float(x):{width}.{decimals}f} s"


# --------------------------------------------------------------------------- Markdown tables


def _row(cells: Sequence[object]) -> str:
    return "|" + "".join(f" {c} |" if str(c) else " |" for c in cells)


def table_lines(header: Sequence[object], rows: Sequence[Sequence[object]]) -> list[str]:
    """A Markdown table as lines: the header, the ``|---|`` rule, one line per row. Cells are
    printed by ``str`` (an empty cell as ``| |``); every row should have ``len(header)`` cells."""
    return [_row(header), "|" + "---|" * len(header), *(_row(r) for r in rows)]


def markdown_table(header: Sequence[object], rows: Sequence[Sequence[object]]) -> str:
    """``table_lines`` joined into one string, ending in a newline."""
    return "\n".join(table_lines(header, rows)) + "\n"


# --------------------------------------------------------------------------- statistics


def bootstrap(
    values,
    stat: stats.Statistic = "mean",
    seed: int = 0,
    *,
    finite_only: bool = False,
    n_boot: int = BOOT,
    level: float = LEVEL,
) -> stats.Interval:
    """The report's interval of ``stat`` over the seeds in ``values`` (1-D): ``stats.bootstrap_ci``
    with ``BOOT`` resamples at ``LEVEL``. NaNs are dropped; with ``finite_only`` infinities too
    (otherwise ``+inf`` counts as "never"). ``.to_dict()`` gives the JSON form."""
    x = np.asarray(values, dtype=np.float64).ravel()
    if finite_only:
        x = x[np.isfinite(x)]
    return stats.bootstrap_ci(x, stat, n_boot=n_boot, level=level, seed=seed)


def first_optimal_steps(greedy_optimal, env_steps) -> np.ndarray:
    """(seeds,) float64: per seed, the env steps at the first metrics row whose greedy walk was
    optimal (``greedy_optimal`` (seeds, T) bool, ``env_steps`` (seeds, T) or (T,)); ``+inf`` if
    never. Stored formats that need ``None`` (sweep cells) or ``-1`` convert at their edge.

    Two "first" conventions, on purpose: env *steps* are a float with ``+inf`` for never (here);
    a row *index* is an int with ``training.outcome.NEVER`` (-1) for never (``outcome.solved_rows``,
    ``outcome.diverged_rows``)."""
    return stats.first_true_steps(greedy_optimal, env_steps)
