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

import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan import planning
from jaxplan.env import get_map, make_params, read_map_spec
from jaxplan.errors import UsageError, one_line
from jaxplan.experiments.runner import (
    Parser,
    add_jax_flags,
    int_at_least,
    provenance,
    run_main,
)
from jaxplan.presets import fit_total_steps, preset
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
from jaxplan.training.driver import train
from jaxplan.training.files import atomic_folder, atomic_write
from jaxplan.training.loggers import CSVLogger, TensorBoardLogger
from jaxplan.training.outcome import SolvedStop, divergence_report
from jaxplan.training.runtime import setup_jax
from jaxplan.training.xla import compile_events

PROG = "compare.py"
PRESETS = ("paper", "default")
DEFAULT_SEEDS = 32
QUICK_SEEDS = 4
LOG_EVERY = 200  # env steps per metrics row (all configs; see build_configs)
QUICK_LOG_EVERY = 200  # env steps per metrics row in --quick
QUICK_ROWS = 3
# The ``default`` preset's runs end once solved: every seed's greedy walk BFS-optimal from the
# start for STOP_ROWS metrics rows running (200 env steps each) and the policy handed over
# optimal from every free cell (``outcome.SolvedStop``; ``--full-budget`` runs the whole budget).
# Its curves are flat by then; the rows are long enough to hold the peak of the bias, which
# comes a few rows after the first optimal path (docs/results/2026-12-22-quick-to-trust.md).
STOP_ROWS = 10
STOP_PRESETS = ("default",)  # its DQN variants; the Q table keeps its budget (it trains in about a second)
COMPILE_COST_S = 5.0  # Unit.cost: one trainer compile while the other device trains
# Unit.cost: a dueling unit's time over a plain one's. Measured 1.3x for the default preset's
# update; since its value layer's weight gradient became a dot (``heads._small_matmul_bwd``,
# 2026-12-18) the updates take about as long (48 s against 47 s per 32-seed run), but the dueling
# programs still compile 1.3-1.5x longer, and at 1.3 the two devices finished 5 s apart.
DUELING_COST = 1.3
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


# --------------------------------------------------------------------------- the plan


def fit_steps(config, steps: int, log_every: int, who: str):
    """``config`` with ``log_every`` and ``total_steps`` near ``steps``, kept valid: ``total_steps -
    learning_starts`` rounded to a positive multiple of ``log_every``. Returns (config, note or None)."""
    ls = config.learning_starts
    if steps <= ls:
        raise UsageError(
            f"--steps: {steps} must be greater than learning_starts ({ls}) of {who}; fix: --steps {ls + log_every}"
        )
    total = fit_total_steps(steps, ls, log_every)
    note = None
    if total != steps:
        note = (
            f"{who}: total_steps {steps} -> {total} (learning_starts {ls} + {(total - ls) // log_every} rows x"
            f" log_every {log_every}; total_steps - learning_starts must be a positive multiple of log_every)"
        )
    return config.replace(total_steps=total, log_every=log_every), note


def build_configs(args) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """{preset: {algorithm: Config}} and notes about adjusted settings.

    Every config logs a metrics row every ``--log-every`` env steps (default 200, finer than the
    ``default`` preset's 1000 so that "steps to the first optimal path" has a 200-step
    resolution; rows only observe, the training itself is unchanged).
    """
    presets = PRESETS if args.preset == "both" else (args.preset,)
    every = args.log_every if args.log_every is not None else (QUICK_LOG_EVERY if args.quick else LOG_EVERY)
    configs: dict[str, dict[str, Any]] = {}
    notes: list[str] = []
    for name in presets:
        configs[name] = {}
        for alg in ALGORITHMS:
            who = f"{name}/{alg}"
            try:
                cfg = preset(alg, name, map=args.map)
                if getattr(cfg, "random_maps", False):
                    raise UsageError(
                        f"--map: {args.map!r} draws a random map per episode; rule: the paper comparison needs one"
                        " fixed map (for its V*, BFS path and figures); fix: a preset such as paper-5x5 or an ASCII map"
                    )
                if args.steps is not None:
                    target = args.steps
                elif args.quick:
                    target = cfg.learning_starts + QUICK_ROWS * every
                else:
                    target = cfg.total_steps
                cfg, note = fit_steps(cfg, target, every, who)
                if note:
                    notes.append(note)
            except UsageError:
                raise
            except ValueError as e:
                raise UsageError(f"{who}: {one_line(e)}") from None
            configs[name][alg] = cfg
    return configs, notes


@dataclasses.dataclass
class Unit:
    """Configs sharing one compiled program: run one after the other on one device."""

    key: tuple
    items: list  # [(preset, algorithm, Config)]

    @property
    def label(self) -> str:
        return "+".join(f"{p}/{a}" for p, a, _ in self.items)

    def cost(self) -> float:
        """Rough seconds on one of two busy cores (a compile, then each call), to balance devices.

        Calibrated on this 2-core CPU with 32 seeds (a cold run: compiles ~5 s; default/dqn
        13.5 s; the dueling head ~1.3x that; paper/dqn 0.7 s).
        """
        total = COMPILE_COST_S
        for _, _, cfg in self.items:
            h, w = cfg.map_shape
            obs = {"offset": 2, "onehot": h * w, "grid": 4 * h * w}[cfg.obs_mode]
            widths = [obs, *cfg.hidden, 4] if cfg.network != "table" else [obs, 4]
            macs = sum(a * b for a, b in zip(widths, widths[1:], strict=False))
            updates = (cfg.total_steps - cfg.learning_starts) / cfg.train_freq
            learn = 5.2e-9 * updates * cfg.batch_size * macs * (DUELING_COST if cfg.dueling else 1.0)
            total += learn + 6e-5 * cfg.total_steps
        return total


def assign(units: list[Unit], n_workers: int) -> list[list[Unit]]:
    """Longest-processing-time-first split of the programs over the workers, deterministic (the
    same program lands on the same device every run, so the persistent cache, keyed by device,
    hits)."""
    lanes: list[list[Unit]] = [[] for _ in range(n_workers)]
    load = [0.0] * n_workers
    for u in sorted(units, key=lambda u: -u.cost()):
        i = min(range(n_workers), key=lambda k: (load[k], k))
        lanes[i].append(u)
        load[i] += u.cost()
    return lanes


def make_units(configs) -> list[Unit]:
    units: dict[tuple, Unit] = {}
    for name, by_alg in configs.items():
        for alg, cfg in by_alg.items():
            key = cfg.static_key()
            units.setdefault(key, Unit(key, [])).items.append((name, alg, cfg))
    return sorted(units.values(), key=lambda u: -u.cost())


# --------------------------------------------------------------------------- compile accounting


TRAINER_FUNCTIONS = ("train_one", "init", "run_rows", "evaluate")  # the driver's programs of a training call


def _is_trainer(fun: str) -> bool:
    """Whether a compiled function is a trainer program: the driver's whole run (``train_one``),
    or the ``init``, ``run_rows`` and ``evaluate`` of a run that stops once solved."""
    return fun.split("(")[-1].rstrip(")") in TRAINER_FUNCTIONS


def unit_programs(unit: Unit, full_budget: bool) -> int:
    """The trainer programs a unit compiles: one for a whole run, three (init, one row, the
    evaluation) for runs that stop once solved."""
    name, alg, _ = unit.items[0]
    return 1 if stop_rule(name, alg, full_budget) is None else 3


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
    """TensorBoard event files and ``metrics.csv`` under ``logdir/names...`` (none without ``logdir``)."""
    if logdir is None:
        return []
    folder = Path(logdir).joinpath(*names)
    return [TensorBoardLogger(folder), CSVLogger(folder / "metrics.csv")]


def stop_rule(preset_name: str, algorithm: str, full_budget: bool) -> SolvedStop | None:
    """The stop rule of a run: ``STOP_ROWS`` solved rows and every cell for the DQN variants of
    the ``STOP_PRESETS``, none for the others or with ``full_budget``."""
    if full_budget or preset_name not in STOP_PRESETS or algorithm == "tabular":
        return None
    return SolvedStop(STOP_ROWS, every_cell=True)


def run_all(
    units: list[Unit], seeds: int, seed: int, devices: list, log, logdir=None, full_budget: bool = False
) -> tuple[dict, list[dict], list[dict]]:
    """Train every unit through the driver, one thread per device, each with its share from
    ``assign`` (a config's seeds stay on one device, in one vmap); runs of the ``STOP_PRESETS``
    end once solved unless ``full_budget`` (``stop_rule``)."""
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
                            stop=stop_rule(name, alg, full_budget),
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
                    "trainer_compiles": sum(1 for e in ev if e["kind"] == "compile" and _is_trainer(e["fun"])),
                    "other_compiles": sum(1 for e in ev if e["kind"] == "compile" and not _is_trainer(e["fun"])),
                    "compile_s": round(sum(e["seconds"] for e in ev if e["kind"] == "compile"), 3),
                    "cache_hits": sum(1 for e in ev if e["kind"] == "cache_hit"),
                }
                calls.append(rec)
                events.extend(ev)
                log(
                    f"{call:22s} {seeds} seeds x {rec['steps_run']} steps on {device}: compile+dispatch"
                    f" {rec['compile_and_dispatch_s']:.1f} s ({rec['trainer_compiles']} trainer compile,"
                    f" {rec['cache_hits']} cache hit), run {rec['run_s']:.1f} s"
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

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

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
        trainer_ev = [e for e in events if e["kind"] == "compile" and _is_trainer(e["fun"])]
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
        f"\nwrote {out}/ (summary.md, results.json, {len(doc['figures'])} figures) in {time.perf_counter() - t0:.1f} s"
        f" (training {t['train_wall_s']:.1f} s, CPU {t['cpu_s']:.1f} s; {t['trainer_programs']} programs,"
        f" {t['trainer_compiles']} trainer compiles, {t['cache_hits']} cache hits)"
    )
    return 0
