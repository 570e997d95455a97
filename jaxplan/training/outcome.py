"""Per-seed outcomes read from a run's metrics rows: when each seed diverged, when each was solved,
and the stop rule that ends a run once every seed is solved.

All of it is host-side NumPy over ``Metrics`` with a leading seed axis (``(seeds, rows)`` per
field), so it works the same on a finished run, a run loaded from disk and the rows of a run
in progress. Nothing here is traced: the compiled loop is unchanged.

- **Diverged**: a row whose mean TD loss or Q estimate (``loss``, ``q_visited``, ``q_start``,
  ``bias_mean``) is not finite. A non-finite value in any update or step of a row makes that
  row's mean non-finite, so the rows track divergence exactly without a field of their own.
- **Solved** (``K`` rows): the greedy walk from the start has been BFS-optimal in ``K``
  consecutive rows (on random maps: on every validation map). The row where that first holds
  is the seed's ``solved_rows`` entry.

"First row" convention: ``solved_rows`` and ``diverged_rows`` give a metrics-row *index*, an
``int`` array with ``NEVER`` (-1) for a seed where it never happened (an integer array cannot
hold inf). The reports' ``jaxplan.report.format.first_optimal_steps`` gives *env steps* instead,
a ``float64`` array with ``+inf`` for never (a censored time, so medians and bootstraps order it
last). Convert at the edge: ``np.where(rows == NEVER, np.inf, env_steps[rows])``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxplan.training.state import Metrics

NEVER = -1  # row index of an event that did not happen
DIVERGENCE_FIELDS = ("loss", "q_visited", "q_start", "bias_mean")  # a non-finite row mean means divergence


@dataclasses.dataclass(frozen=True)
class SolvedStop:
    """Stop a run at the first metrics row where every seed is solved (see the module).

    rows: K, consecutive rows of a BFS-optimal greedy walk from the start.
    every_cell: also require, at that row, an optimal greedy walk from every free cell of
      every seed (checked with one evaluation of the state when the start condition holds).
    """

    rows: int = 3
    every_cell: bool = False

    def __post_init__(self):
        if isinstance(self.rows, bool) or not isinstance(self.rows, (int, np.integer)) or self.rows < 1:
            raise ValueError(f"stop rows: {self.rows!r}; rule: a positive integer K (consecutive solved rows)")


def solved_flags(metrics: Metrics) -> np.ndarray:
    """(seeds, rows) bool: the greedy walk from the start was BFS-optimal at the end of the row
    (a fraction of validation maps on random maps: solved when it is 1)."""
    return np.asarray(metrics.greedy_optimal, dtype=np.float64) >= 1.0


def streaks(flags: np.ndarray) -> np.ndarray:
    """(seeds, rows) int: consecutive True flags ending at each row."""
    out = np.zeros(flags.shape, dtype=np.int64)
    run = np.zeros(flags.shape[0], dtype=np.int64)
    for r in range(flags.shape[1]):
        run = np.where(flags[:, r], run + 1, 0)
        out[:, r] = run
    return out


def solved_rows(metrics: Metrics, rows: int) -> np.ndarray:
    """(seeds,) int: the first row (an index) at which the seed had been solved for ``rows``
    consecutive rows; ``NEVER`` (-1) if it never was (see the module for the +inf convention
    of env steps)."""
    reached = streaks(solved_flags(metrics)) >= rows
    return np.where(reached.any(axis=1), reached.argmax(axis=1), NEVER)


def diverged_rows(metrics: Metrics) -> np.ndarray:
    """(seeds,) int: the first row (an index) whose loss or Q estimate is not finite; ``NEVER``
    (-1) if none."""
    bad = np.zeros(np.shape(metrics.loss), dtype=bool)
    for name in DIVERGENCE_FIELDS:
        bad |= ~np.isfinite(np.asarray(getattr(metrics, name), dtype=np.float64))
    return np.where(bad.any(axis=1), bad.argmax(axis=1), NEVER)


def _seed_list(seeds: np.ndarray, limit: int = 12) -> str:
    shown = ", ".join(str(int(s)) for s in seeds[:limit])
    return shown + (f", ... ({len(seeds)} in all)" if len(seeds) > limit else "")


def divergence_hint(config) -> str:
    """How to make a diverging config stable, from its own fields."""
    hints = [f"lower lr (now {config.lr:g}, e.g. lr={config.lr / 10:g})"]
    if config.max_grad_norm == 0:
        hints.append("clip gradients (max_grad_norm=10; now 0, off)")
    if config.optimizer == "sgd" and config.algorithm != "tabular":
        hints.append("use optimizer=adam")
    if config.loss == "mse":
        hints.append("use loss=huber")
    return "; ".join(hints)


def divergence_report(config, metrics: Metrics) -> str | None:
    """One line naming the seeds that diverged, at which row and env step, and a fix; ``None``
    when no seed did."""
    rows = diverged_rows(metrics)
    bad = np.flatnonzero(rows != NEVER)
    if bad.size == 0:
        return None
    env_steps = np.asarray(metrics.env_steps)
    where = ", ".join(f"seed {s} at row {rows[s]} ({env_steps[s, rows[s]]} env steps)" for s in bad[:6])
    more = f", and {bad.size - 6} more" if bad.size > 6 else ""
    return (
        f"diverged: {bad.size}/{rows.size} seeds (non-finite loss or Q): {where}{more}; fix: {divergence_hint(config)}"
    )


def solved_report(metrics: Metrics, rows: int) -> str:
    """One line: how many seeds were solved (``rows`` consecutive optimal rows), by when, and
    which never were."""
    at = solved_rows(metrics, rows)
    ok = at != NEVER
    env_steps = np.asarray(metrics.env_steps)
    line = f"{int(ok.sum())}/{at.size} seeds optimal from the start for {rows} rows running"
    if ok.any():
        steps = env_steps[np.flatnonzero(ok), at[ok]]
        line += f", from env step {int(np.median(steps))} (median; max {int(steps.max())})"
    if not ok.all():
        line += f"; never: seed {_seed_list(np.flatnonzero(~ok))}"
    return line
