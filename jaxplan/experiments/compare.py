"""The paper's Section IV, done properly: DQN against the "improved DQN" on the 5x5 grid world.

Trains DQN, Double DQN, Dueling DQN, Double+Dueling (the paper's improved DQN) and a tabular
Q-learning baseline on one map, under the ``paper`` preset (the paper's Table I settings with
the tutorial's run loop) and the ``default`` preset (settings that learn reliably), over many
seeds each, in one process. Writes into ``--out`` (default ``results/compare``):

- ``map.png`` (Fig. 4) and, per preset ``P``: ``P_paths.png`` (Figs. 5-6), ``P_cost.png``
  (Figs. 7-8), ``P_q_estimate.png`` (Fig. 9, with the exact V*), ``P_bias.png`` (bias against
  V* over training) and ``P_success.png`` (success rate, path-length ratio over training);
- ``summary.md``: the verdict on the paper's two claims (faster convergence, less
  overestimation) and tables, every number with a 95% bootstrap interval across seeds;
- ``results.json``: the same numbers (and more), configs, versions, device, git commit,
  wall times and compile counts.

Everything is first written to a temporary folder next to ``--out`` and renamed at the end,
so a failed run leaves no half-written results.

Speed: algorithms that share a compiled program (dqn/double, dueling/double_dueling) run
one after the other through the driver's program cache; programs are spread
over ``--workers`` CPU devices (threads, one device each) so both cores of a small machine
work; compiled programs are kept in JAX's persistent cache (``--cache-dir``; ``--no-cache``
for a cold run).

Usage: ``python experiments/compare.py [--seeds 32] [--steps N] [--preset both] [--map paper-5x5]
[--out results/compare] [--quick] [--seed 0]``.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan import planning
from jaxplan.env import get_map, make_params, read_map_spec
from jaxplan.errors import UsageError
from jaxplan.experiments.args import Parser, add_jax_flags, int_at_least
from jaxplan.experiments.compare_plan import (  # noqa: F401 (re-exported: the plan's names)
    COMPILE_COST_S,
    DEFAULT_SEEDS,
    DUELING_COST,
    LOG_EVERY,
    PRESETS,
    QUICK_LOG_EVERY,
    QUICK_ROWS,
    QUICK_SEEDS,
    STOP_PRESETS,
    STOP_ROWS,
    TRAINER_FUNCTIONS,
    Unit,
    assign,
    build_configs,
    fit_steps,
    is_trainer,
    make_units,
    stop_rule,
    unit_programs,
)
from jaxplan.experiments.runner import provenance, run_main
from jaxplan.report.compare import (
    ALGORITHMS,
    BASELINE,
    IMPROVED,
    N_BOOT,
    TABLE_COLUMNS,
    compare,
    curves,
    final_stats,
    make_figures,
    per_seed,
    summary_markdown,
    verdicts,
)
from jaxplan.report.format import seconds
from jaxplan.training.driver import train
from jaxplan.training.files import atomic_folder, atomic_write
from jaxplan.training.loggers import ProgressDisplay, folder_loggers
from jaxplan.training.outcome import SolvedStop, divergence_report
from jaxplan.training.runtime import setup_jax
from jaxplan.training.xla import compile_events

PROG = "compare.py"
SCHEMA = "jaxplan.compare/1"

# --------------------------------------------------------------------------- command line


def build_parser() -> Parser:
    p = Parser(
        prog=PROG,
        description="DQN vs the paper's improved DQN (Double + Dueling), with a tabular baseline, over many seeds.",
    )
    p.add_argument(
        "--seeds",
        type=int_at_least(2),
        default=None,
        help=f"seeds per algorithm and preset (default {DEFAULT_SEEDS}; {QUICK_SEEDS} with --quick)",
    )
    p.add_argument(
        "--steps",
        type=int_at_least(2),
        default=None,
        help="total env steps per run (prefill included), for every config; rounded so that"
        " total_steps - learning_starts is a multiple of log_every (default: each preset's own)",
    )
    p.add_argument("--preset", choices=(*PRESETS, "both"), default="both", help="which config preset(s) (default both)")
    p.add_argument(
        "--map", default="paper-5x5", help="map preset name, ASCII map, or a file holding one (default paper-5x5)"
    )
    p.add_argument("--out", default="results/compare", help="output folder (default results/compare)")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"tiny run for tests: {QUICK_SEEDS} seeds, {QUICK_ROWS} rows of {QUICK_LOG_EVERY} steps",
    )
    p.add_argument(
        "--log-every",
        type=int_at_least(1),
        default=None,
        help=f"env steps per metrics row, for every config (default {LOG_EVERY}); must be a multiple of"
        " each config's train_freq (4 default, 5 paper, 1 tabular)",
    )
    p.add_argument("--seed", type=int_at_least(0), default=0, help="base random seed (default 0)")
    p.add_argument(
        "--full-budget",
        action="store_true",
        help=f"run the default preset to its whole budget instead of stopping once solved ({STOP_ROWS} optimal rows)",
    )
    add_jax_flags(p)
    return p


# --------------------------------------------------------------------------- compile accounting


def _cpu_s() -> float:
    """CPU seconds (user + system) used by this process so far, all threads."""
    t = os.times()
    return t.user + t.system


# --------------------------------------------------------------------------- training


def _host(result) -> dict:
    """The parts of a TrainResult we keep, as numpy (drops the big final carry)."""
    m, ev, q = jax.device_get((result.metrics, result.evaluation, result.q_table))
    return {
        "metrics": {f: np.asarray(getattr(m, f)) for f in m._fields},
        "evaluation": {f: np.asarray(getattr(ev, f)) for f in ev._fields},
        "q_table": np.asarray(q),
    }


def steps_run(host: dict) -> int:
    """The env steps a run trained (prefill included): its budget, or fewer if it stopped once solved."""
    return int(host["metrics"]["env_steps"][0, -1])


def run_loggers(logdir: str | None, *names: str) -> list:
    """``folder_loggers`` of ``logdir/names...``: TensorBoard event files and ``metrics.csv``
    (none without ``logdir``)."""
    return [] if logdir is None else folder_loggers(Path(logdir).joinpath(*names))


def run_all(
    units: list[Unit],
    seeds: int,
    seed: int,
    devices: list,
    log,
    logdir=None,
    full_budget: bool = False,
    stop: Callable[[str, str], SolvedStop | None] | None = None,
) -> tuple[dict, list[dict], list[dict]]:
    """Train every unit through the driver, one thread per device, each with its share from
    ``assign`` (a config's seeds stay on one device, in one vmap); runs of the ``STOP_PRESETS``
    end once solved unless ``full_budget`` (``stop_rule``). ``stop(name, algorithm)``, when
    given, is the stop rule of each unit item instead (the ablation's items are (map, variant)).
    Returns ``({(name, algorithm): host arrays}, call records, compile events)``."""

    def rule(name: str, alg: str) -> SolvedStop | None:
        return stop(name, alg) if stop is not None else stop_rule(name, alg, full_budget)

    lanes = assign(units, len(devices))
    for device, share in zip(devices, lanes, strict=True):
        log(f"{device}: " + ", ".join(u.label for u in share))
    results: dict[tuple[str, str], dict] = {}
    calls: list[dict] = []
    events: list[dict] = []
    errors: list[BaseException] = []

    def worker(device, share: list[Unit]):
        for unit in share:
            for name, alg, cfg in unit.items:
                if errors:
                    return
                call = f"{name}/{alg}"
                try:
                    with compile_events() as ev:
                        t0 = time.perf_counter()
                        res = train(
                            cfg,
                            seeds,
                            seed,
                            devices=[device],
                            loggers=run_loggers(logdir, name, alg),
                            stop=rule(name, alg),
                        )
                        t1 = time.perf_counter()
                        host = _host(res)
                        t2 = time.perf_counter()
                except BaseException as e:  # reported by the main thread
                    errors.append(e)
                    return
                diverged = divergence_report(cfg, res.metrics)
                del res
                results[(name, alg)] = host
                rec = {
                    "preset": name,
                    "algorithm": alg,
                    "program": unit.label,
                    "device": str(device),
                    "seeds": seeds,
                    "total_steps": cfg.total_steps,
                    "steps_run": steps_run(host),
                    "compile_and_dispatch_s": round(t1 - t0, 3),
                    "run_s": round(t2 - t1, 3),
                    "wall_s": round(t2 - t0, 3),
                    "trainer_compiles": sum(1 for e in ev if e["kind"] == "compile" and is_trainer(e["fun"])),
                    "other_compiles": sum(1 for e in ev if e["kind"] == "compile" and not is_trainer(e["fun"])),
                    "compile_s": round(sum(e["seconds"] for e in ev if e["kind"] == "compile"), 3),
                    "cache_hits": sum(1 for e in ev if e["kind"] == "cache_hit"),
                }
                calls.append(rec)
                events.extend(ev)
                log(
                    f"{call:22s} {seeds} seeds x {rec['steps_run']} steps on {device}: compile+dispatch"
                    f" {seconds(rec['compile_and_dispatch_s'])} ({rec['trainer_compiles']} trainer compile,"
                    f" {rec['cache_hits']} cache hit), run {seconds(rec['run_s'])}"
                )
                if diverged is not None:
                    log(f"{call}: {diverged}")

    threads = [
        threading.Thread(target=worker, args=(d, share), daemon=True, name=f"compare-{d}")
        for d, share in zip(devices, lanes, strict=True)
    ]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(0.2)
    if errors:
        raise errors[0]
    return results, calls, events


def oracles(configs, results) -> dict:
    """Exact values and paths on the map (value iteration, BFS) and the final greedy walks."""
    any_cfg = next(iter(next(iter(configs.values())).values()))
    grid = get_map(any_cfg.map)
    params = make_params(grid, any_cfg.max_steps)

    @jax.jit
    def exact(discount):
        vi = planning.value_iteration(params, discount)
        path = planning.shortest_path(params)
        return vi.v, planning.bfs_distances(params), path.positions, path.length

    out = {"grid": grid, "per_preset": {}}
    for name, by_alg in configs.items():
        v, dist, sp, sp_len = jax.device_get(exact(jnp.float32(by_alg[BASELINE].discount)))
        n = int(sp_len)
        out["per_preset"][name] = {
            "v_star": np.asarray(v),
            "bfs": np.asarray(dist),
            "shortest": np.asarray(sp)[: n + 1],
        }
    keys = sorted(results)
    q = np.concatenate([results[k]["q_table"] for k in keys])
    walk = jax.device_get(jax.jit(jax.vmap(lambda qt: planning.greedy_rollout(qt, params)))(jnp.asarray(q)))
    s = 0
    for k in keys:
        n = results[k]["q_table"].shape[0]
        results[k]["walk"] = {
            "positions": np.asarray(walk.path[s : s + n]),
            "lengths": np.asarray(walk.length[s : s + n]),
            "reached": np.asarray(walk.reached_goal[s : s + n]),
        }
        s += n
    return out


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    """``python experiments/compare.py`` / ``jaxplan compare``: 0 done, 2 bad input, 130 interrupted."""
    return run_main(PROG, lambda: build_parser().parse_args(argv), lambda args: _main(args, argv))


def _main(args, argv) -> int:
    t0 = time.perf_counter()
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {args.out} exists and is not a folder")
    try:
        args.map = read_map_spec(args.map)
    except ValueError as e:
        raise UsageError(f"--{e}") from None
    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else DEFAULT_SEEDS)
    configs, notes = build_configs(args)  # every config validated before JAX starts
    # Several CPU devices, one per worker thread (no effect on accelerators); if the backend is
    # already up (e.g. called in-process), use what is there.
    devices = setup_jax(args.workers, args.cache_dir, not args.no_cache)
    units = make_units(configs)

    display = ProgressDisplay("compare")  # progress lines on stderr: "compare: m:ss | ..."

    def log(msg: str) -> None:
        display.say(msg, stamp=True)

    for note in notes:
        log(f"note: {note}")
    log(
        f"{len(units)} programs, {sum(len(u.items) for u in units)} training calls x {seeds} seeds on"
        f" {', '.join(map(str, devices))}"
    )
    t_train, c_train = time.perf_counter(), _cpu_s()
    results, calls, events = run_all(units, seeds, args.seed, devices, log, args.logdir, args.full_budget)
    train_wall, train_cpu = time.perf_counter() - t_train, _cpu_s() - c_train
    t_post = time.perf_counter()

    orc = oracles(configs, results)
    grid = orc["grid"]
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "command": " ".join(["python experiments/compare.py", *(argv if argv is not None else sys.argv[1:])]),
        "settings": {
            "seeds": seeds,
            "seed": args.seed,
            "presets": list(configs),
            "map_name": grid.name,
            "map": grid.to_ascii(),
            "quick": bool(args.quick),
            "steps": args.steps,
            "workers": args.workers,
            "log_every": sorted({c.log_every for by in configs.values() for c in by.values()})[0],
            "persistent_cache": not args.no_cache,
            "stop": None
            if args.full_budget
            else {"presets": [p for p in STOP_PRESETS if p in configs], "rows": STOP_ROWS, "every_cell": True},
            "n_boot": N_BOOT,
            "level": 0.95,
            "notes": notes,
            "baseline": BASELINE,
            "improved": IMPROVED,
        },
        "table_columns": [list(c) for c in TABLE_COLUMNS],
        "presets": {},
    }
    for name, by_alg in configs.items():
        o = orc["per_preset"][name]
        final = {alg: final_stats(results[(name, alg)], cfg, args.seed, f"{name}/{alg}") for alg, cfg in by_alg.items()}
        cmp = compare({a: results[(name, a)] for a in by_alg}, by_alg, args.seed, name)
        doc["presets"][name] = {
            "oracle": {
                "v_star_start": float(o["v_star"][grid.start]),
                "bfs_length": int(o["bfs"][grid.start]),
                "v_star": o["v_star"].tolist(),
            },
            "configs": {alg: cfg.to_dict() for alg, cfg in by_alg.items()},
            "algorithms": {
                alg: {
                    "seeds": seeds,
                    "steps_run": steps_run(results[(name, alg)]),
                    "final": final[alg],
                    "per_seed": per_seed(results[(name, alg)]),
                    "curves": curves(results[(name, alg)], args.seed, f"{name}/{alg}"),
                }
                for alg in by_alg
            },
            "comparison": cmp,
            "verdict": verdicts(name, cmp, final, float(o["v_star"][grid.start])),
        }

    with atomic_folder(out) as folder:  # a failed run leaves no half-written results
        doc["figures"] = make_figures(folder, configs, results, orc, args.seed)
        trainer_ev = [e for e in events if e["kind"] == "compile" and is_trainer(e["fun"])]
        doc["timing"] = {
            "wall_s": round(time.perf_counter() - t0, 3),
            "train_wall_s": round(train_wall, 3),
            "cpu_s": round(_cpu_s(), 3),
            "train_cpu_s": round(train_cpu, 3),
            "post_s": round(time.perf_counter() - t_post, 3),
            "trainer_programs": sum(unit_programs(u, args.full_budget) for u in units),
            "trainer_compiles": len(trainer_ev),
            "compiles_total": sum(1 for e in events if e["kind"] == "compile"),
            "compile_s": round(sum(e["seconds"] for e in events if e["kind"] == "compile"), 3),
            "cache_hits": sum(1 for e in events if e["kind"] == "cache_hit"),
            "calls": sorted(calls, key=lambda c: (c["preset"], ALGORITHMS.index(c["algorithm"]))),
            "note": "wall_s runs from the start of main() to writing results.json (compiles, training,"
            " statistics, figures); cpu_s is this process's user + system CPU time over the same span (all"
            " threads; above wall_s when both cores work); compile_and_dispatch_s includes tracing and compiling"
            " (or loading from the persistent cache)",
        }
        doc["provenance"] = provenance(devices)
        atomic_write(folder / "results.json", json.dumps(doc, indent=1, allow_nan=False) + "\n")
        atomic_write(folder / "summary.md", summary_markdown(doc))
    t = doc["timing"]
    for name, p in doc["presets"].items():
        print(f"\n== {name} preset ==")
        print(f"faster convergence:  {p['verdict']['faster_convergence']['text']}")
        print(f"less overestimation: {p['verdict']['less_overestimation']['text']}")
    print(
        f"\nwrote {out}/ (summary.md, results.json, {len(doc['figures'])} figures)"
        f" in {seconds(time.perf_counter() - t0)}"
        f" (training {seconds(t['train_wall_s'])}, CPU {seconds(t['cpu_s'])}; {t['trainer_programs']} programs,"
        f" {t['trainer_compiles']} trainer compiles, {t['cache_hits']} cache hits)"
    )
    return 0
