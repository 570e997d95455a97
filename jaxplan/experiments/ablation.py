"""``make ablation``: which improvement of DQN helps path planning? Each component of
``ablation_plan.COMPONENTS`` (the Double target, the Dueling head, n-step returns, prioritized
replay, the C51 head, noisy layers) added to DQN alone and removed from the combination of all,
on the paper's map and the map suite's first 8x8 and 12x12 maps, 16 seeds per variant and map,
under the ``default`` preset (each map's own budget). Writes into ``--out`` (default ``results/ablation``):

- ``summary.md``: a verdict per component and statistic (steps to the first optimal path,
  optimal from every free cell, peak and final bias against V*), per map every variant's
  statistics and every effect with its 95% bootstrap interval, and the rules behind them
  (``jaxplan.report.ablation``);
- ``results.json``: the same numbers, per-seed values, configs, timings and provenance;
- ``ablation.png``: every effect with its interval (``jaxplan.report.ablation_figure``).

Everything is validated (components, maps, every variant's config, memory) before anything
compiles, and written into a temporary folder renamed at the end: a failed run leaves nothing.
Training reuses the paper comparison's runner (``compare.run_all``: programs shared by configs
of one static key, spread over ``--workers`` CPU devices, the ``default`` preset's runs ended
once solved unless ``--full-budget``).

Usage: ``python experiments/ablation.py [--maps M,N] [--components a,b] [--seeds 16] [--preset
default] [--steps N] [--out results/ablation] [--quick] [--full-budget] [--seed 0]``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from jaxplan import planning
from jaxplan.env import get_map, make_params
from jaxplan.errors import UsageError
from jaxplan.experiments.ablation_plan import (
    ABLATION_PRESETS,
    COMPONENTS,
    DEFAULT_MAPS,
    DEFAULT_PRESET,
    DEFAULT_SEEDS,
    QUICK_SEEDS,
    Plan,
    build_plan,
    effect_pairs,
)
from jaxplan.experiments.args import Parser, add_jax_flags, int_at_least
from jaxplan.experiments.compare import run_all
from jaxplan.experiments.compare_plan import LOG_EVERY, QUICK_ROWS, STOP_ROWS, is_trainer, make_units
from jaxplan.experiments.runner import provenance, run_main
from jaxplan.report import ablation as report
from jaxplan.report.ablation_figure import KIND, figure_ablation
from jaxplan.report.format import seconds
from jaxplan.report.plotting import pixel_size
from jaxplan.training.driver import check_fits
from jaxplan.training.files import atomic_folder, atomic_write
from jaxplan.training.loggers import ProgressDisplay
from jaxplan.training.runtime import setup_jax

PROG = "ablation.py"
SCHEMA = "jaxplan.ablation/1"
FIGURE = "ablation.png"


def build_parser() -> Parser:
    """The ablation's command line (``--help`` lists it)."""
    p = Parser(
        prog=PROG,
        description="Each DQN component added to DQN alone and removed from all of them, on several maps, over"
        " many seeds: steps to the first optimal path, optimal from every cell, bias against V*, with verdicts.",
    )
    p.add_argument(
        "--components",
        default=None,
        help=f"comma list of components (default all: {','.join(COMPONENTS)})",
    )
    p.add_argument(
        "--maps",
        default=None,
        help=f"comma list of maps: presets, suite-NxN-i or map files (default {','.join(DEFAULT_MAPS)})",
    )
    p.add_argument(
        "--seeds",
        type=int_at_least(2),
        default=None,
        help=f"seeds per variant and map (default {DEFAULT_SEEDS}; {QUICK_SEEDS} with --quick)",
    )
    p.add_argument(
        "--preset",
        default=DEFAULT_PRESET,
        help=f"config preset, one of {', '.join(ABLATION_PRESETS)} (default {DEFAULT_PRESET})",
    )
    p.add_argument(
        "--steps",
        type=int_at_least(2),
        default=None,
        help="total env steps per run (prefill included), rounded to whole metrics rows (default: each map's budget)",
    )
    p.add_argument(
        "--log-every",
        type=int_at_least(1),
        default=None,
        help=f"env steps per metrics row, the resolution of the first optimal path (default {LOG_EVERY})",
    )
    p.add_argument("--out", default="results/ablation", help="output folder (default results/ablation)")
    p.add_argument(
        "--quick", action="store_true", help=f"tiny run for tests: {QUICK_SEEDS} seeds, {QUICK_ROWS} metrics rows"
    )
    p.add_argument("--seed", type=int_at_least(0), default=0, help="base random seed (default 0)")
    p.add_argument(
        "--full-budget",
        action="store_true",
        help=f"train every budget to the end instead of stopping once solved ({STOP_ROWS} optimal rows)",
    )
    add_jax_flags(p)
    return p


# --------------------------------------------------------------------------- the run


def _oracle(cfg) -> dict:
    """V* (value iteration with the config's discount) and the BFS length of the config's map."""
    grid = get_map(cfg.map)
    params = make_params(grid, cfg.max_steps)
    v = jax.device_get(planning.value_iteration(params, jnp.float32(cfg.discount)).v)
    bfs = jax.device_get(planning.bfs_distances(params))
    return {"v_star_start": float(v[grid.start]), "bfs_length": int(bfs[grid.start])}


def _maps_doc(plan: Plan, results: dict, seed: int) -> dict:
    """Per map: its oracle, budget, every variant's record and every effect (``report.ablation``)."""
    out: dict[str, Any] = {}
    for name, by_variant in plan.configs.items():
        base = by_variant[plan.label(frozenset())]
        oracle = _oracle(base)
        tol = report.tolerances(base, oracle["v_star_start"])
        values = {v: report.seed_values(results[(name, v)], cfg.total_steps) for v, cfg in by_variant.items()}
        effects = []
        for e in effect_pairs(plan.components):
            w, wo = plan.label(e.with_), plan.label(e.without)
            effects.append(
                report.effect_record(e.component, e.direction, (w, values[w]), (wo, values[wo]), tol, seed, name)
            )
        out[name] = {
            "shape": list(base.map_shape),
            "map": get_map(base.map).to_ascii(),
            "oracle": oracle,
            "discount": base.discount,
            "budget": base.total_steps,
            "log_every": base.log_every,
            "variants": {
                v: {
                    "components": [c for c in plan.components if c in on],
                    **report.variant_record(results[(name, v)], by_variant[v], seed, f"{name}/{v}"),
                }
                for on in plan.variants
                for v in [plan.label(on)]
            },
            "configs": {v: cfg.to_dict() for v, cfg in by_variant.items()},
            "effects": effects,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """``python experiments/ablation.py`` / ``jaxplan ablation``: 0 done, 2 bad input, 130 interrupted."""
    return run_main(PROG, lambda: build_parser().parse_args(argv), lambda args: _main(args, argv))


def _main(args, argv) -> int:
    t0, c0 = time.perf_counter(), _cpu_s()
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {args.out} exists and is not a folder; fix: --out results/ablation")
    plan = build_plan(args)  # every config validated before JAX starts
    devices = setup_jax(args.workers, args.cache_dir, not args.no_cache)
    for by_variant in plan.configs.values():  # every run fits in one device's memory, before any compile
        for cfg in by_variant.values():
            check_fits(cfg, plan.seeds, [devices[0]])
    units = make_units(plan.configs)
    display = ProgressDisplay("ablation")

    def log(msg: str) -> None:
        display.say(msg, stamp=True)

    for note in plan.notes:
        log(f"note: {note}")
    log(
        f"{len(plan.components)} components, {len(plan.variants)} variants x {len(plan.maps)} maps x"
        f" {plan.seeds} seeds: {len(units)} programs on {', '.join(map(str, devices))}"
    )
    t_train, c_train = time.perf_counter(), _cpu_s()
    results, calls, events = run_all(
        units, plan.seeds, args.seed, devices, log, args.logdir, stop=lambda name, variant: plan.stop
    )
    train_wall, train_cpu = time.perf_counter() - t_train, _cpu_s() - c_train

    maps = _maps_doc(plan, results, args.seed)
    stop = None if plan.stop is None else {"rows": plan.stop.rows, "every_cell": plan.stop.every_cell}
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "command": " ".join(["python experiments/ablation.py", *(argv if argv is not None else sys.argv[1:])]),
        "settings": {
            "preset": plan.preset,
            "seeds": plan.seeds,
            "seed": args.seed,
            "components": list(plan.components),
            "table": plan.table,
            "maps": list(plan.maps),
            "variants": [plan.label(on) for on in plan.variants],
            "quick": bool(args.quick),
            "steps": args.steps,
            "workers": args.workers,
            "stop": stop,
            "n_boot": report.N_BOOT,
            "level": 0.95,
            "statistics": [
                {"key": s.key, "label": s.label, "better": s.better, "compared": s.compared} for s in report.STATISTICS
            ],
            "notes": plan.notes,
        },
        "maps": maps,
    }
    doc["verdicts"] = report.component_verdicts(maps, list(plan.components))
    with atomic_folder(out) as folder:  # a failed run leaves no half-written results
        figure_ablation(folder / FIGURE, doc)
        h, w = pixel_size(KIND)
        doc["figures"] = {FIGURE: {"kind": KIND, "height": h, "width": w}}
        trainer = [e for e in events if e["kind"] == "compile" and is_trainer(e["fun"])]
        doc["timing"] = {
            "wall_s": round(time.perf_counter() - t0, 3),
            "train_wall_s": round(train_wall, 3),
            "cpu_s": round(_cpu_s() - c0, 3),
            "train_cpu_s": round(train_cpu, 3),
            "trainer_programs": len(units) * (1 if plan.stop is None else 3),
            "trainer_compiles": len(trainer),
            "compiles_total": sum(1 for e in events if e["kind"] == "compile"),
            "compile_s": round(sum(e["seconds"] for e in events if e["kind"] == "compile"), 3),
            "cache_hits": sum(1 for e in events if e["kind"] == "cache_hit"),
            "calls": [{"map": c.pop("preset"), "variant": c.pop("algorithm"), **c} for c in calls],
        }
        doc["provenance"] = provenance(devices)
        atomic_write(folder / "results.json", json.dumps(doc, indent=1, allow_nan=False) + "\n")
        atomic_write(folder / "summary.md", report.summary_markdown(doc))
    print(f"\n{'component':14s} " + " | ".join(f"{s.key:>16s}" for s in report.STATISTICS) + " | overall")
    for c, v in doc["verdicts"].items():
        print(f"{c:14s} " + " | ".join(f"{v[s.key]['verdict']:>16s}" for s in report.STATISTICS) + f" | {v['overall']}")
    print(f"\nwrote {out}/ (summary.md, results.json, {FIGURE}) in {seconds(time.perf_counter() - t0)}")
    return 0


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process so far, all threads."""
    t = os.times()
    return t.user + t.system
