"""The tables and plots of ``make sweep`` (``jaxplan.experiments.sweep``): ``runs.csv`` (one row
per cell and seed), ``aggregate.csv`` / ``aggregate.md`` (mean and 95% bootstrap interval over
seeds per cell), ``by_shape.md`` (the same pooled over the maps of each shape, e.g. the map
suite's sizes) and ``final_rates.png`` / ``curves.png``. Cells are anything with ``hash``,
``label``, ``axes()``, ``algorithm`` and ``map.label``; results are the cells' files."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxplan.report import format as fmt_
from jaxplan.report.format import DASH, fixed
from jaxplan.training.files import atomic_write

BOOTSTRAP_SAMPLES = fmt_.BOOT  # bootstrap resamples (the one count, stats.DEFAULT_BOOT)

# Per-seed columns of runs.csv after the axes and ``seed``, and the aggregated ones.
EVAL_FIELDS = ("success", "optimal", "length", "length_ratio", "success_all", "optimal_all", "hazard_all")
FINAL_FIELDS = ("bias_mean", "bias_start", "loss")
KEPT_FIELDS = ("kept_env_steps", "last_optimal", "last_optimal_all")  # keep_best runs: the kept row, the last's
RUN_FIELDS = (
    *EVAL_FIELDS,
    *FINAL_FIELDS,
    "steps_to_optimal",
    "diverged_row",
    *KEPT_FIELDS,
    "total_steps",
    "wall_s",
    "compile_s",
)
AGG_FIELDS = (
    "success",
    "optimal",
    "length_ratio",
    "success_all",
    "optimal_all",
    "hazard_all",
    "bias_mean",
    "bias_start",
    "loss",
    "steps_to_optimal",
)
MD_FIELDS = ("success", "optimal", "length_ratio", "optimal_all", "bias_start", "bias_mean", "loss", "steps_to_optimal")
CURVE_FIELDS = ("greedy_success", "greedy_optimal", "loss", "bias_mean", "bias_start")


def bootstrap_ci(values, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0, level: float = fmt_.LEVEL):
    """(mean, lo, hi): the mean of the finite ``values`` and its percentile-bootstrap interval
    (``jaxplan.report.format.bootstrap``); no values give NaNs, constant values a zero-width interval."""
    ci = fmt_.bootstrap(values, "mean", seed, finite_only=True, n_boot=samples, level=level)
    return float(ci.value), float(ci.lo), float(ci.hi)


def _metric_values(rows: list[dict], field: str) -> list[float]:
    out = []
    for r in rows:
        v = r.get(field)
        if v is None:
            continue
        out.append(float(v))
    return out


def aggregate(cells: list, results: dict[str, dict]) -> list[dict]:
    """One row per cell with results: axes, n, wall time, mean/lo/hi per metric."""
    table = []
    for cell in cells:
        data = results.get(cell.hash)
        if data is None:
            continue
        row: dict[str, Any] = {**cell.axes(), "cell": cell.hash, "n": len(data["rows"])}
        for field in AGG_FIELDS:
            values = _metric_values(data["rows"], field)
            finite = [v for v in values if math.isfinite(v)]
            row[f"{field}_mean"], row[f"{field}_lo"], row[f"{field}_hi"] = bootstrap_ci(finite)
            if field in ("length_ratio", "steps_to_optimal"):
                row[f"{field}_n"] = len(finite)
        row["wall_s"] = data["timing"]["wall_s"]
        row["compile_s"] = data["timing"]["compile_s"]
        table.append(row)
    return table


def _num(v: float, field: str) -> str:
    """A number of the aggregate table: whole env steps for ``steps_to_optimal``, else
    ``format.number``; missing prints ``DASH``."""
    return fixed(v, 0, DASH) if field == "steps_to_optimal" else fmt_.number(v, 3, DASH)


def markdown_table(table: list[dict], axis_names: list[str]) -> str:
    """aggregate.md's table: per cell its axes, n, mean [95% CI] of each of ``MD_FIELDS`` and the
    wall time (``format.markdown_table`` of this table type)."""
    rows = []
    for row in table:
        cells = [str(row[a]) for a in axis_names] + [str(row["n"])]
        for f in MD_FIELDS:
            m, lo, hi = row[f"{f}_mean"], row[f"{f}_lo"], row[f"{f}_hi"]
            text = fmt_.interval(m, lo, hi, lambda v, f=f: _num(v, f), missing=DASH)
            if f in ("length_ratio", "steps_to_optimal") and row[f"{f}_n"] < row["n"]:
                text += f" (n={row[f'{f}_n']})"
            cells.append(text)
        cells.append(fixed(row["wall_s"], 1))
        rows.append(cells)
    return fmt_.markdown_table([*axis_names, "n", *MD_FIELDS, "wall_s"], rows)


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    return v


def _write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _csv_value(r.get(k)) for k in columns})
    atomic_write(path, buf.getvalue())


def run_rows(cells: list, results: dict[str, dict]) -> list[dict]:
    """One row per (cell, seed): axes, seed, final metrics, timing."""
    rows = []
    for cell in cells:
        data = results.get(cell.hash)
        if data is None:
            continue
        for r in data["rows"]:
            rows.append(
                {
                    **cell.axes(),
                    **r,
                    "total_steps": cell.config.total_steps,
                    "wall_s": data["timing"]["wall_s"],
                    "compile_s": data["timing"]["compile_s"],
                    "cell": cell.hash,
                }
            )
    return rows


def shape_table(cells: list, results: dict[str, dict], axis_names: list[str]) -> str:
    """Markdown: per map shape and the other axes, every (map, seed) run pooled: the optimal
    rate from the start (95% bootstrap interval over runs), the mean optimal rate from every
    free cell, success, env-step budget, median steps to the first optimal greedy path,
    diverged runs and wall time (training, compiles excluded)."""
    groups: dict[tuple, list] = {}
    for cell in cells:
        if cell.hash in results:
            axes = cell.axes()
            key = (f"{cell.map.shape[0]}x{cell.map.shape[1]}", *(axes[a] for a in axis_names if a != "map"))
            groups.setdefault(key, []).append(cell)
    others = [a for a in axis_names if a != "map"]
    kept = any("last_optimal" in r for g in groups.values() for c in g for r in results[c.hash]["rows"])
    head = ["shape", *others, "maps", "runs", "optimal", "optimal_all", "success", "budget", "steps_to_optimal"]
    head += ["diverged", "wall_s"] + (["last row: optimal", "last row: optimal_all"] if kept else [])
    body = []
    for key, group in sorted(groups.items(), key=lambda kv: (int(kv[0][0].split("x")[0]), kv[0][1:])):
        rows = [r for c in group for r in results[c.hash]["rows"]]
        optimal = bootstrap_ci([float(r["optimal"]) for r in rows])
        steps = [r["steps_to_optimal"] for r in rows if r.get("steps_to_optimal") is not None]
        budgets = sorted({c.config.total_steps for c in group})
        budget = str(budgets[0]) if len(budgets) == 1 else f"{budgets[0]}-{budgets[-1]}"
        diverged = sum(r.get("diverged_row") is not None for r in rows)
        cols = [*map(str, key), str(len(group)), str(len(rows))]
        cols.append(fmt_.interval(*optimal, lambda v: fixed(v, 3, DASH), missing=DASH))
        cols.append(fixed(np.mean([r["optimal_all"] for r in rows]), 3))
        cols.append(fixed(np.mean([float(r["success"]) for r in rows]), 3))
        cols.append(budget)
        cols.append(f"{fixed(np.median(steps), 0)} (n={len(steps)})" if steps else DASH)
        cols.append(str(diverged))
        cols.append(fixed(sum(results[c.hash]["timing"]["wall_s"] for c in group), 1))
        if kept:  # keep_best: the last row's policy beside the kept one (DASH for runs without it)
            last = [r for r in rows if "last_optimal" in r]
            cols.append(fixed(np.mean([float(r["last_optimal"]) for r in last]), 3) if last else DASH)
            cols.append(fixed(np.mean([r["last_optimal_all"] for r in last]), 3) if last else DASH)
        body.append(cols)
    return fmt_.markdown_table(head, body)


def _variant(row_or_cell_axes: dict, axis_names: list[str]) -> str:
    extra = [a for a in axis_names if a not in ("algorithm", "map")]
    return " ".join(f"{row_or_cell_axes[a]}" if a == "preset" else f"{a}={row_or_cell_axes[a]}" for a in extra)


def write_plots(out: Path, cells: list, results: dict[str, dict], table: list[dict], axis_names):
    """final_rates.png and curves.png (matplotlib, Agg canvas, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    maps = list(dict.fromkeys(r["map"] for r in table))
    algorithms = list(dict.fromkeys(r["algorithm"] for r in table))
    variants = list(dict.fromkeys(_variant(r, axis_names) for r in table))
    if not maps:
        return []
    paths = []

    fig = Figure(figsize=(max(4.5, 3.6 * len(maps)), 6.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(maps), squeeze=False, sharey=True)
    width = 0.8 / max(len(variants), 1)
    for col, m in enumerate(maps):
        for row, metric in enumerate(("success", "optimal")):
            ax = axes[row][col]
            for k, var in enumerate(variants):
                xs, ys, err = [], [], [[], []]
                for a_i, alg in enumerate(algorithms):
                    hit = [
                        r for r in table if r["map"] == m and r["algorithm"] == alg and _variant(r, axis_names) == var
                    ]
                    if not hit:
                        continue
                    r = hit[0]
                    mean, lo, hi = r[f"{metric}_mean"], r[f"{metric}_lo"], r[f"{metric}_hi"]
                    xs.append(a_i - 0.4 + width * (k + 0.5))
                    ys.append(mean)
                    err[0].append(max(mean - lo, 0.0))
                    err[1].append(max(hi - mean, 0.0))
                if xs:
                    bars = ax.bar(xs, ys, width=width * 0.95, label=var or None)
                    color = bars.patches[0].get_facecolor()
                    ax.errorbar(xs, ys, yerr=np.array(err), fmt="o", ms=3, capsize=2, color="k", mec=color)
            ax.set_ylim(0, 1.05)
            ax.set_xticks(range(len(algorithms)))
            ax.set_xticklabels(algorithms, rotation=30, ha="right", fontsize=8)
            ax.grid(axis="y", alpha=0.3)
            if row == 0:
                ax.set_title(m, fontsize=10)
            if col == 0:
                ax.set_ylabel(f"{metric} rate (95% CI)")
    if len(variants) > 1 or variants[0]:
        axes[0][0].legend(fontsize=7)
    fig.suptitle("Final greedy policy: success and optimal-path rate over seeds")
    paths.append(out / "final_rates.png")
    fig.savefig(paths[-1], dpi=110)

    fig = Figure(figsize=(max(4.5, 3.6 * len(maps)), 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(maps), squeeze=False, sharey=True)[0]
    styles = ("-", "--", ":", "-.")
    for col, m in enumerate(maps):
        ax = axes[col]
        for cell in cells:
            data = results.get(cell.hash)
            if data is None or cell.map.label != m:
                continue
            c = data["curves"]
            var = _variant(cell.axes(), axis_names)
            ax.plot(
                c["env_steps"],
                c["greedy_optimal"]["mean"],
                label=f"{cell.algorithm} {var}".strip(),
                lw=1.2,
                color=f"C{algorithms.index(cell.algorithm) % 10}",
                ls=styles[variants.index(var) % len(styles)],
            )
        ax.set_title(m, fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("greedy optimal-path rate")
    axes[0].legend(fontsize=6)
    paths.append(out / "curves.png")
    fig.savefig(paths[-1], dpi=110)
    return paths


def write_tables(
    out: Path, cells, results: dict[str, dict], axis_names: list[str], seeds: int, plots: bool
) -> list[Path]:
    """runs.csv (+ runs.parquet when pyarrow is installed), aggregate.csv/.md and the plots."""
    rows = run_rows(cells, results)
    _write_csv(out / "runs.csv", rows, [*axis_names, "seed", *RUN_FIELDS, "cell"])
    paths = [out / "runs.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.Table.from_pylist(rows), out / "runs.parquet")
        paths.append(out / "runs.parquet")
    except ImportError:
        pass
    table = aggregate(cells, results)
    agg_cols = [*axis_names, "n"]
    for f in AGG_FIELDS:
        agg_cols += [f"{f}_mean", f"{f}_lo", f"{f}_hi"] + (
            [f"{f}_n"] if f in ("length_ratio", "steps_to_optimal") else []
        )
    agg_cols += ["wall_s", "compile_s", "cell"]
    _write_csv(out / "aggregate.csv", table, agg_cols)
    done = sum(c.hash in results for c in cells)
    header = (
        f"# Sweep: {done}/{len(cells)} cells x {seeds} seeds\n\n"
        "Mean over seeds [95% bootstrap interval]. `length_ratio` is over successful seeds and"
        " `steps_to_optimal` over seeds that reached an optimal greedy path (n shown when fewer).\n\n"
    )
    atomic_write(out / "aggregate.md", header + markdown_table(table, axis_names))
    by_shape = (
        f"# Sweep by map shape: {done}/{len(cells)} cells x {seeds} seeds\n\n"
        "Every (map, seed) run of a shape pooled. `optimal`: greedy path from the start BFS-optimal"
        " (mean [95% bootstrap interval] over runs); `optimal_all`: mean fraction of free cells walked"
        " optimally; `budget`: total_steps (env steps); `steps_to_optimal`: median env steps to the"
        " first optimal greedy path (over the runs that reached one); `wall_s`: training time"
        " (compiles excluded); with `keep_best`, `last row: ...` gives the same rates for the last row's"
        " policy, where the columns before them are the kept (best) row's.\n\n"
    )
    atomic_write(out / "by_shape.md", by_shape + shape_table(cells, results, axis_names))
    paths += [out / "aggregate.csv", out / "aggregate.md", out / "by_shape.md"]
    if plots and table:
        paths += write_plots(out, cells, results, table, axis_names)
    return paths
