#!/usr/bin/env python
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
one after the other through ``jaxplan.trainer.train``'s compile cache; programs are spread
over ``--workers`` CPU devices (threads, one device each) so both cores of a small machine
work; compiled programs are kept in JAX's persistent cache (``--cache-dir``; ``--no-cache``
for a cold run).

Usage: ``python experiments/compare.py [--seeds 32] [--steps N] [--preset both] [--map paper-5x5]
[--out results/compare] [--quick] [--seed 0]``.
"""

from __future__ import annotations

import time

_T0 = time.perf_counter()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import warnings  # noqa: E402
import zlib  # noqa: E402
from importlib import metadata  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from jaxplan import stats  # noqa: E402  (numpy only; JAX is imported after the flags are checked)

PROG = "compare.py"
ALGORITHMS = ("dqn", "double", "dueling", "double_dueling", "tabular")
BASELINE, IMPROVED = "dqn", "double_dueling"
PRESETS = ("paper", "default")
DEFAULT_SEEDS = 32
QUICK_SEEDS = 4
LOG_EVERY = 200  # env steps per metrics row (all configs; see build_configs)
QUICK_LOG_EVERY = 200  # env steps per metrics row in --quick
QUICK_ROWS = 3
N_BOOT = 2000
COMPILE_COST_S = 5.0  # Unit.cost: one trainer compile while the other device trains
DUELING_COST = 1.3  # Unit.cost: a dueling network's update time over a plain one's (measured)
NEVER = "never"
NULL_IS_NEVER = ("first_optimal_steps",)  # in results.json, null there means "never" (censored, infinite)
SCHEMA = "jaxplan.compare/1"
VERSIONED = ("jax", "jaxlib", "flax", "optax", "numpy", "chex", "matplotlib")

# The per-algorithm table: (key in results.json "final", column header).
TABLE_COLUMNS = (
    ("success_rate", "success rate"),
    ("optimal_rate", "optimal-path rate"),
    ("bias_start", "bias at start"),
    ("bias_mean", "bias over states"),
    ("final_loss", "final loss"),
    ("first_optimal_steps", "first optimal path (median env steps)"),
)


# --------------------------------------------------------------------------- command line


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value} is below the minimum {lo}")
        return value

    parse.__name__ = f"integer >= {lo}"
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="DQN vs the paper's improved DQN (Double + Dueling), with a tabular baseline, over many seeds.",
    )
    p.add_argument(
        "--seeds",
        type=_int_at_least(2),
        default=None,
        help=f"seeds per algorithm and preset (default {DEFAULT_SEEDS}; {QUICK_SEEDS} with --quick)",
    )
    p.add_argument(
        "--steps",
        type=_int_at_least(2),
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
        type=_int_at_least(1),
        default=None,
        help=f"env steps per metrics row, for every config (default {LOG_EVERY}); must be a multiple of"
        " each config's train_freq (4 default, 5 paper, 1 tabular)",
    )
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="base random seed (default 0)")
    p.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=2,
        help="CPU devices (threads) to spread the compiled programs over (default 2)",
    )
    p.add_argument(
        "--cache-dir",
        default=None,
        help="JAX persistent compilation cache (default $JAXPLAN_CACHE_DIR or ~/.cache/jaxplan/xla)",
    )
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache (a cold run)")
    return p


class UsageError(ValueError):
    """A bad setting, reported as one line with exit code 2."""


def _one_line(e: BaseException) -> str:
    return " ".join(part.strip() for part in str(e).splitlines() if part.strip())


# --------------------------------------------------------------------------- the plan


def _map_arg(text: str) -> str:
    """A map preset name or ASCII map; a path to an existing file means its contents."""
    if "\n" not in text and os.path.isfile(text):
        return Path(text).read_text()
    return text


def fit_steps(config, steps: int, log_every: int, who: str):
    """``config`` with ``log_every`` and ``total_steps`` near ``steps``, kept valid: ``total_steps -
    learning_starts`` rounded to a positive multiple of ``log_every``. Returns (config, note or None)."""
    ls = config.learning_starts
    if steps <= ls:
        raise UsageError(
            f"--steps: {steps} must be greater than learning_starts ({ls}) of {who}; fix: --steps {ls + log_every}"
        )
    rows = max(1, round((steps - ls) / log_every))
    total = ls + rows * log_every
    note = None
    if total != steps:
        note = (
            f"{who}: total_steps {steps} -> {total} (learning_starts {ls} + {rows} rows x log_every {log_every};"
            " total_steps - learning_starts must be a positive multiple of log_every)"
        )
    return config.replace(total_steps=total, log_every=log_every), note


def build_configs(args) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """{preset: {algorithm: Config}} and notes about adjusted settings.

    Every config logs a metrics row every ``--log-every`` env steps (default 200, finer than the
    ``default`` preset's 1000 so that "steps to the first optimal path" has a 200-step
    resolution; rows only observe, the training itself is unchanged).
    """
    from jaxplan.agents.config import preset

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
                raise UsageError(f"{who}: {_one_line(e)}") from None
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

_TLS = threading.local()
_EVENTS: list[dict] = []  # appended from the compiling thread (list.append is atomic)


def _is_trainer(fun: str) -> bool:
    """Whether a compiled function is the trainer program (``jit(train)``)."""
    return fun == "train" or fun.endswith("(train)")


def _cpu_s() -> float:
    """CPU seconds (user + system) used by this process so far, all threads."""
    t = os.times()
    return t.user + t.system


def _on_duration(event: str, duration: float, **kw) -> None:
    if event.endswith("backend_compile_duration"):
        _EVENTS.append(
            {
                "call": getattr(_TLS, "call", None),
                "fun": kw.get("fun_name", "?"),
                "seconds": float(duration),
                "kind": "compile",
            }
        )


def _on_event(event: str, **kw) -> None:
    if event.endswith("compilation_cache/cache_hits"):
        _EVENTS.append({"call": getattr(_TLS, "call", None), "fun": "?", "seconds": 0.0, "kind": "cache_hit"})


# --------------------------------------------------------------------------- training


def _host(result) -> dict:
    """The parts of a TrainResult we keep, as numpy (drops the big final carry)."""
    import jax

    m, ev, q = jax.device_get((result.metrics, result.evaluation, result.q_table))
    return {
        "metrics": {f: np.asarray(getattr(m, f)) for f in m._fields},
        "evaluation": {f: np.asarray(getattr(ev, f)) for f in ev._fields},
        "q_table": np.asarray(q),
    }


def run_all(units: list[Unit], seeds: int, seed: int, devices: list, log) -> tuple[dict, list[dict]]:
    """Train every unit, one thread per device, each with its share from ``assign``."""
    import jax

    from jaxplan.trainer import train

    lanes = assign(units, len(devices))
    for device, share in zip(devices, lanes, strict=True):
        log(f"{device}: " + ", ".join(u.label for u in share))
    results: dict[tuple[str, str], dict] = {}
    calls: list[dict] = []
    errors: list[BaseException] = []

    def worker(device, share: list[Unit]):
        with jax.default_device(device):
            for unit in share:
                for name, alg, cfg in unit.items:
                    if errors:
                        return
                    call = f"{name}/{alg}"
                    _TLS.call = call
                    try:
                        t0 = time.perf_counter()
                        res = train(cfg, seeds=seeds, seed=seed, devices=1)
                        t1 = time.perf_counter()
                        host = _host(res)
                        t2 = time.perf_counter()
                    except BaseException as e:  # reported by the main thread
                        errors.append(e)
                        return
                    finally:
                        _TLS.call = None
                    del res
                    results[(name, alg)] = host
                    ev = [e for e in _EVENTS if e["call"] == call]
                    rec = {
                        "preset": name,
                        "algorithm": alg,
                        "program": unit.label,
                        "device": str(device),
                        "seeds": seeds,
                        "total_steps": cfg.total_steps,
                        "compile_and_dispatch_s": round(t1 - t0, 3),
                        "run_s": round(t2 - t1, 3),
                        "wall_s": round(t2 - t0, 3),
                        "trainer_compiles": sum(1 for e in ev if e["kind"] == "compile" and _is_trainer(e["fun"])),
                        "other_compiles": sum(1 for e in ev if e["kind"] == "compile" and not _is_trainer(e["fun"])),
                        "compile_s": round(sum(e["seconds"] for e in ev if e["kind"] == "compile"), 3),
                        "cache_hits": sum(1 for e in ev if e["kind"] == "cache_hit"),
                    }
                    calls.append(rec)
                    log(
                        f"{call:22s} {seeds} seeds x {cfg.total_steps} steps on {device}: compile+dispatch"
                        f" {rec['compile_and_dispatch_s']:.1f} s ({rec['trainer_compiles']} trainer compile,"
                        f" {rec['cache_hits']} cache hit), run {rec['run_s']:.1f} s"
                    )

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
    return results, calls


def oracles(configs, results) -> dict:
    """Exact values and paths on the map (value iteration, BFS) and the final greedy walks."""
    import jax
    import jax.numpy as jnp

    from jaxplan import planning
    from jaxplan.env import get_map, make_params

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


# --------------------------------------------------------------------------- statistics


def _seed_for(base: int, *parts: str) -> int:
    return (zlib.crc32("/".join(parts).encode()) + 7919 * base) % (2**32)


def first_optimal(host: dict) -> np.ndarray:
    """Env steps at the first metrics row whose greedy walk is optimal; inf if never."""
    m = host["metrics"]
    return stats.first_true_steps(m["greedy_optimal"], m["env_steps"])


def final_stats(host: dict, cfg, base_seed: int, who: str) -> dict:
    m, ev = host["metrics"], host["evaluation"]
    boot = dict(n_boot=N_BOOT)

    def ci(x, metric, stat="mean"):
        return stats.bootstrap_ci(x, stat, seed=_seed_for(base_seed, who, metric), **boot).to_dict()

    steps = first_optimal(host)
    reached = int(np.isfinite(steps).sum())
    n = int(steps.size)
    at_budget = np.where(np.isfinite(steps), steps, float(cfg.total_steps))
    return {
        "success_rate": ci(ev["success"].astype(float), "success"),
        "optimal_rate": ci(ev["optimal"].astype(float), "optimal"),
        "bias_start": ci(m["bias_start"][:, -1], "bias_start"),
        "bias_mean": ci(m["bias_mean"][:, -1], "bias_mean"),
        "peak_bias_mean": ci(m["bias_mean"].max(axis=1), "peak_bias_mean"),
        "final_loss": ci(m["loss"][:, -1], "loss"),
        "first_optimal_steps": ci(steps, "first_optimal", "median"),
        "first_optimal": {
            "reached": reached,
            "n": n,
            "reached_rate": reached / n,
            "budget": int(cfg.total_steps),
            "resolution": int(cfg.log_every),
            "mean_never_at_budget": ci(at_budget, "first_optimal_budget"),
        },
        "optimal_all": ci(ev["optimal_all"].astype(float), "optimal_all"),
        "success_all": ci(ev["success_all"].astype(float), "success_all"),
    }


def _sign_text(ci: dict) -> str:
    lo, hi = ci["lo"], ci["hi"]
    if lo is None or hi is None:
        return "unknown"
    if lo > 0:
        return "overestimates"
    if hi < 0:
        return "underestimates"
    return "no clear bias (interval contains 0)"


def compare(hosts: dict, cfgs: dict, base_seed: int, preset_name: str) -> dict:
    """Improved DQN against DQN: probabilities of improvement and differences, with verdicts."""
    imp, base = hosts[IMPROVED], hosts[BASELINE]

    def pci(x, y, tag, lower=True):
        return stats.prob_improvement_ci(x, y, lower, n_boot=N_BOOT, seed=_seed_for(base_seed, preset_name, tag))

    def dci(x, y, tag):
        return stats.diff_ci(x, y, "mean", n_boot=N_BOOT, seed=_seed_for(base_seed, preset_name, tag, "diff"))

    rows = []

    def add(key, label, x, y, tag, diff_x=None, diff_y=None):
        p = pci(x, y, tag)
        d = dci(x if diff_x is None else diff_x, y if diff_y is None else diff_y, tag)
        rows.append(
            {
                "key": key,
                "label": label,
                "p_improved_better": p.to_dict(),
                "difference": d.to_dict(),
                "status": stats.verdict(p),
            }
        )
        return p, d

    b_imp, b_base = imp["metrics"]["bias_mean"][:, -1], base["metrics"]["bias_mean"][:, -1]
    s_imp, s_base = imp["metrics"]["bias_start"][:, -1], base["metrics"]["bias_start"][:, -1]
    add("lower_bias_mean", "lower final bias over states (less overestimation)", b_imp, b_base, "bias_mean")
    add("lower_bias_start", "lower final bias at the start state", s_imp, s_base, "bias_start")
    add(
        "smaller_abs_bias_mean",
        "smaller abs(bias) over states (more accurate)",
        np.abs(b_imp),
        np.abs(b_base),
        "abs_bias",
    )
    # Overestimation while learning (the paper's Fig. 9 is over training): the peak of the
    # state-averaged bias over the metrics rows.
    peak_imp, peak_base = imp["metrics"]["bias_mean"].max(axis=1), base["metrics"]["bias_mean"].max(axis=1)
    add("lower_peak_bias_mean", "lower peak bias over states during training", peak_imp, peak_base, "peak_bias")
    f_imp, f_base = first_optimal(imp), first_optimal(base)
    budget_imp = np.where(np.isfinite(f_imp), f_imp, cfgs[IMPROVED].total_steps)
    budget_base = np.where(np.isfinite(f_base), f_base, cfgs[BASELINE].total_steps)
    add(
        "earlier_first_optimal",
        "earlier first optimal greedy path (faster convergence)",
        f_imp,
        f_base,
        "first_optimal",
        budget_imp,
        budget_base,
    )
    return {"baseline": BASELINE, "improved": IMPROVED, "rows": rows}


def _fmt_ci(ci: dict | None, digits: int = 3, none: str = "n/a") -> str:
    if ci is None:
        return none
    return f"{fmt(ci['value'], digits, none)} [{fmt(ci['lo'], digits, none)}, {fmt(ci['hi'], digits, none)}]"


def fmt(x, digits: int = 3, none: str = "n/a") -> str:
    """How summary.md prints a number: ``none`` for missing (JSON null), 3 significant digits, whole env
    steps at 1000 and above. Steps to the first optimal path print null (infinite: censored) as ``never``."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    x = float(x)
    if math.isinf(x):
        return "never" if x > 0 else "-inf"
    if abs(x) >= 1000:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


NEGLIGIBLE = 0.01  # a bias difference whose interval lies within +-1% of V*(start) is negligible in size


def verdicts(preset_name: str, cmp: dict, final: dict, v_start: float) -> dict:
    """Plain-language verdicts on the paper's two claims for one preset."""
    rows = {r["key"]: r for r in cmp["rows"]}
    base_bias = final[BASELINE]["bias_mean"]
    over = _sign_text(base_bias)

    def p_text(r):
        return f"P(improved better) = {_fmt_ci(r['p_improved_better'])}"

    # Claim: less overestimation.
    r = rows["lower_bias_mean"]
    status = r["status"]
    if status == "supported" and over != "overestimates":
        status = "not supported"
        why = (
            f"the improved DQN's final bias over states is lower ({p_text(r)}), but DQN itself {over} here,"
            " so there is no overestimation to reduce"
        )
    elif status == "supported":
        why = f"the improved DQN's final bias over states is lower than DQN's ({p_text(r)}, interval above 0.5)"
    elif status == "contradicted":
        why = f"the improved DQN's final bias over states is higher than DQN's ({p_text(r)}, interval below 0.5)"
    elif status == "no data":
        why = "no data"
    else:
        why = f"{p_text(r)}; the interval contains 0.5 (no detectable difference)"
    acc, peak = rows["smaller_abs_bias_mean"], rows["lower_peak_bias_mean"]
    d = r["difference"]
    tol = NEGLIGIBLE * abs(v_start)
    negligible = d["lo"] is not None and d["hi"] is not None and -tol <= d["lo"] and d["hi"] <= tol
    size = (
        f" In size the difference is negligible: its interval lies within +-{NEGLIGIBLE:.0%} of V*(start) ="
        f" {fmt(v_start, 4)}."
        if negligible
        else ""
    )
    label = _status_label(status)
    if negligible and status in ("supported", "contradicted"):
        label += " statistically, but negligible in size"
    overest = {
        "status": status,
        "label": label,
        "negligible": bool(negligible),
        "text": (
            f"{label}: {why}.{size} Mean difference (improved - DQN) {_fmt_ci(r['difference'])};"
            f" DQN's own final bias {_fmt_ci(base_bias)} ({over}). Accuracy (abs(bias) smaller):"
            f" {_status_label(acc['status'])} ({p_text(acc)}). Peak bias during training lower:"
            f" {_status_label(peak['status'])} ({p_text(peak)})."
        ),
    }
    # Claim: faster convergence.
    r = rows["earlier_first_optimal"]
    fi, fb = final[IMPROVED]["first_optimal"], final[BASELINE]["first_optimal"]
    reach = f"reached by {fi['reached']}/{fi['n']} improved vs {fb['reached']}/{fb['n']} DQN runs"
    status = r["status"]
    if fi["reached"] == 0 and fb["reached"] == 0:
        status = "inconclusive"
        why = f"no run of either reached an optimal greedy path within {fb['budget']} env steps"
    elif status == "supported":
        why = (
            f"the improved DQN reaches its first optimal greedy path earlier ({p_text(r)}, interval above 0.5; {reach})"
        )
    elif status == "contradicted":
        why = f"DQN reaches its first optimal greedy path earlier ({p_text(r)}, interval below 0.5; {reach})"
    else:
        why = f"{p_text(r)}; the interval contains 0.5 ({reach})"
    conv = {
        "status": status,
        "label": _status_label(status),
        "text": (
            f"{_status_label(status)}: {why}. Median env steps to the first optimal path:"
            f" improved {_fmt_ci(final[IMPROVED]['first_optimal_steps'], none=NEVER)}, DQN"
            f" {_fmt_ci(final[BASELINE]['first_optimal_steps'], none=NEVER)}; difference of means with 'never'"
            f" counted at the budget (improved - DQN) {_fmt_ci(r['difference'])}."
        ),
    }
    return {"faster_convergence": conv, "less_overestimation": overest}


ROW_RESULT = {
    "supported": "improved better",
    "contradicted": "DQN better",
    "inconclusive": "no detectable difference",
    "no data": "no data",
}


def _status_label(status: str) -> str:
    return {
        "supported": "SUPPORTED",
        "contradicted": "CONTRADICTED (the opposite holds)",
        "inconclusive": "NOT SUPPORTED at this sample size",
        "not supported": "NOT SUPPORTED",
        "no data": "NO DATA",
    }[status]


# --------------------------------------------------------------------------- figures


def make_figures(folder: Path, configs, results, orc, base_seed: int) -> dict:
    from jaxplan import plotting
    from jaxplan.plotting import Paths, Series

    grid = orc["grid"]
    figs: dict[str, dict] = {}

    def record(kind, path):
        h, w = plotting.pixel_size(kind)
        figs[Path(path).name] = {"kind": kind, "height": h, "width": w}

    first = next(iter(orc["per_preset"].values()))
    record(
        "map", plotting.figure_map(folder / "map.png", grid.cells, grid.start, grid.goal, grid.name, first["shortest"])
    )
    for name, by_alg in configs.items():
        o = orc["per_preset"][name]
        bfs_len = float(o["bfs"][grid.start])
        tag = f"'{name}' preset, {len(next(iter(results.values()))['evaluation']['success'])} seeds"

        def series(alg, field, transform=None, name=name):
            m = results[(name, alg)]["metrics"]
            y = m[field] if transform is None else transform(m)
            return Series(alg, m["env_steps"][0].astype(float), np.asarray(y, dtype=float))

        runs = []
        for alg in (BASELINE, IMPROVED):
            h = results[(name, alg)]
            runs.append(
                Paths(
                    alg, h["walk"]["positions"], h["walk"]["lengths"], h["walk"]["reached"], h["evaluation"]["optimal"]
                )
            )
        record(
            "paths",
            plotting.figure_paths(
                folder / f"{name}_paths.png",
                grid.cells,
                grid.start,
                grid.goal,
                runs,
                o["shortest"],
                f"Learned greedy paths after training ({tag}; cf. Figs. 5-6)",
            ),
        )
        loss_name = {"mse": "MSE, (reward units)^2", "huber": "Huber, ~(reward units)^2 / 2"}[by_alg[BASELINE].loss]
        record(
            "cost",
            plotting.figure_cost(
                folder / f"{name}_cost.png",
                [series(BASELINE, "loss"), series(IMPROVED, "loss")],
                f"TD loss per update ({loss_name})",
                f"Cost curves: mean TD loss of each metrics row's updates ({tag}; cf. Figs. 7-8)",
            ),
        )
        v_start = float(o["v_star"][grid.start])
        v_run = [
            dataclasses.replace(series(a, "v_running"), label=f"{plotting.LABELS[a]}: same average of V*")
            for a in (BASELINE, IMPROVED)
        ]
        record(
            "q_estimate",
            plotting.figure_q_estimate(
                folder / f"{name}_q_estimate.png",
                [series(BASELINE, "q_start"), series(IMPROVED, "q_start")],
                v_start,
                [series(BASELINE, "q_running"), series(IMPROVED, "q_running")],
                v_run,
                f"Q estimates against exact values from value iteration ({tag}; cf. Fig. 9)",
            ),
        )
        record(
            "bias",
            plotting.figure_bias(
                folder / f"{name}_bias.png",
                [series(a, "bias_start") for a in ALGORITHMS],
                [series(a, "bias_mean") for a in ALGORITHMS],
                f"Overestimation bias against V* over training ({tag})",
            ),
        )

        def ratio(m, bfs_len=bfs_len):
            return np.where(m["greedy_success"], m["greedy_length"] / max(bfs_len, 1.0), np.nan)

        record(
            "success",
            plotting.figure_success(
                folder / f"{name}_success.png",
                [series(a, "greedy_success", lambda m: m["greedy_success"].astype(float)) for a in ALGORITHMS],
                [series(a, "greedy_optimal", lambda m: m["greedy_optimal"].astype(float)) for a in ALGORITHMS],
                [series(a, "greedy_length", ratio) for a in ALGORITHMS],
                f"Greedy policy from the start over training ({tag})",
            ),
        )
    return figs


# --------------------------------------------------------------------------- provenance


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def provenance(devices) -> dict:
    import jax

    commit = _git("rev-parse", "HEAD") or "unknown"
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "versions": _versions(),
        "device": str(jax.devices()[0]),
        "devices": [str(d) for d in jax.devices()],
        "devices_used": [str(d) for d in devices],
        "platform": jax.default_backend(),
        "host": {"machine": platform.machine(), "system": platform.system(), "cpu_count": os.cpu_count()},
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
    }


# --------------------------------------------------------------------------- summary.md


def summary_markdown(doc: dict) -> str:
    s = doc["settings"]
    lines = [
        f"# DQN vs the improved DQN (Double + Dueling) on `{s['map_name']}`",
        "",
        "Section IV of *Research on Virtual Path Planning Based on Improved DQN*, redone with"
        f" {s['seeds']} seeds per algorithm and preset and 95% bootstrap intervals across seeds."
        " The paper's two claims: the improved DQN **converges faster** and **overestimates Q less** than DQN.",
        "",
        "## Verdict",
        "",
    ]
    for name, p in doc["presets"].items():
        lines.append(f"**`{name}` preset** ({PRESET_BLURB[name]}):")
        lines.append("")
        lines.append(f"- Faster convergence — {p['verdict']['faster_convergence']['text']}")
        lines.append(f"- Less overestimation — {p['verdict']['less_overestimation']['text']}")
        lines.append("")
    for name, p in doc["presets"].items():
        cfg = p["configs"][BASELINE]
        lines += [
            f"## `{name}` preset: per algorithm",
            "",
            f"Mean [95% bootstrap CI] across seeds; {cfg['total_steps']} env steps per run (prefill"
            f" {cfg['learning_starts']} included); V*(start) = {fmt(p['oracle']['v_star_start'], 5)},"
            f" shortest path {p['oracle']['bfs_length']} moves.",
            "",
            "| algorithm | seeds | " + " | ".join(h for _, h in TABLE_COLUMNS) + " | reached optimal |",
            "|---|---|" + "---|" * len(TABLE_COLUMNS) + "---|",
        ]
        for alg, a in p["algorithms"].items():
            f = a["final"]
            cells = [_fmt_ci(f[k], none=NEVER if k in NULL_IS_NEVER else "n/a") for k, _ in TABLE_COLUMNS]
            fo = f["first_optimal"]
            lines.append(f"| {alg} | {a['seeds']} | " + " | ".join(cells) + f" | {fo['reached']}/{fo['n']} |")
        lines += [
            "",
            f"### `{name}` preset: improved DQN (`{IMPROVED}`) vs DQN (`{BASELINE}`)",
            "",
            "| comparison | P(improved better) [95% CI] | mean difference improved - DQN [95% CI] |"
            " P interval vs 0.5 |",
            "|---|---|---|---|",
        ]
        for r in p["comparison"]["rows"]:
            lines.append(
                f"| {r['label']} | {_fmt_ci(r['p_improved_better'])} | {_fmt_ci(r['difference'])} |"
                f" {ROW_RESULT[r['status']]} |"
            )
        lines.append("")
    t = doc["timing"]
    prov = doc["provenance"]
    lines += [
        "## How the numbers are computed",
        "",
        "- *success rate* / *optimal-path rate*: share of seeds whose final greedy policy walks from the start to"
        " the goal / does so in the BFS-shortest number of moves (`TrainResult.evaluation`).",
        "- *bias*: `max_a Q(s, a) - V*(s)` of the final network, V* exact by value iteration with the config's"
        " discount; *at start* is s = start, *over states* averages the non-terminal cells (last metrics row).",
        "- *final loss*: the mean TD loss of the last metrics row (MSE for `paper`, Huber for `default`; not"
        " comparable across presets).",
        "- *peak bias*: the largest state-averaged bias over all metrics rows of a run (overestimation while"
        " learning, which the paper's Fig. 9 is about; the final bias is what the verdict uses).",
        "- *first optimal path*: env steps (prefill included) at the first metrics row whose greedy walk from the"
        f" start is optimal, resolution one row (`log_every` = {doc['settings']['log_every']} env steps for every"
        " config here, finer than the `default` preset's own 1000; rows only observe, training is unchanged)."
        " Runs that never get there are censored: the"
        " median counts them as `never` (infinite), so it is `never` when half the runs or more never get there,"
        " and its interval bound is `never` when resamples can be; the comparison's mean difference counts"
        " `never` at the budget (`total_steps`), a lower bound on the true time.",
        "- *P(improved better)*: over all pairs of an improved-DQN seed and a DQN seed, the probability that the"
        " improved one is better (lower bias / earlier first optimal path), ties counted half; 0.5 is no"
        f" difference. Intervals: percentile bootstrap with {N_BOOT} resamples of the seeds (seeded, reproducible)."
        " A claim is SUPPORTED only when the whole interval lies on its side of 0.5; a bias difference whose"
        f" interval lies within +-{NEGLIGIBLE:.0%} of V*(start) is called negligible in size.",
        '- The paper\'s "convergence" is read off cost curves; loss levels of different networks do not measure'
        ' convergence, so this uses the first optimal greedy path. Its "Q estimate" figure is the tutorial\'s'
        " running average of `max_a Q(s_t, a)`; the figures show it next to the same average of exact V*.",
        "",
        "## Run",
        "",
        f"- Command: `{doc['command']}`",
        f"- Wall time: {t['wall_s']:.1f} s in all (training {t['train_wall_s']:.1f} s, statistics and figures"
        f" {t['post_s']:.1f} s; CPU time {t['cpu_s']:.1f} s); {t['trainer_programs']} compiled trainer programs for"
        f" {len(t['calls'])} training calls, {t['trainer_compiles']} trainer compiles"
        f" ({t['cache_hits']} from the persistent cache), {t['compile_s']:.1f} s compiling.",
        f"- Device: {prov['device']} ({prov['platform']}; used: {', '.join(prov['devices_used'])}); jax"
        f" {prov['versions']['jax']}, jaxlib {prov['versions']['jaxlib']}, flax {prov['versions']['flax']}, optax"
        f" {prov['versions']['optax']}, numpy {prov['versions']['numpy']}; git commit `{prov['git_commit']}`"
        + (" (with uncommitted changes)" if prov["git_dirty"] else ""),
        "- Configs, per-seed values and curves: `results.json`.",
    ]
    for note in doc["settings"]["notes"]:
        lines.append(f"- Note: {note}")
    lines += ["", "## Figures", ""]
    for fname, info in doc["figures"].items():
        lines.append(f"- `{fname}` ({info['kind']}, {info['width']}x{info['height']} px): ![{info['kind']}]({fname})")
    lines.append("")
    return "\n".join(lines)


PRESET_BLURB = {
    "paper": "the paper's Table I: 10-unit MLP, RMSProp, MSE, fixed epsilon 0.1",
    "default": "64x64 MLP, Adam, Huber, epsilon annealed 1.0 -> 0.05",
}


# --------------------------------------------------------------------------- main


def _curves(host: dict, base_seed: int, who: str) -> dict:
    m = host["metrics"]
    out = {"env_steps": m["env_steps"][0].astype(int).tolist()}
    for field in ("loss", "q_start", "q_running", "bias_start", "bias_mean", "greedy_success", "greedy_optimal"):
        v, lo, hi = stats.bootstrap_columns(
            m[field].astype(float), "mean", n_boot=500, seed=_seed_for(base_seed, who, "curve", field)
        )
        out[field] = {k: [stats.finite_or_none(x) for x in arr] for k, arr in (("mean", v), ("lo", lo), ("hi", hi))}
    return out


def _per_seed(host: dict) -> dict:
    m, ev = host["metrics"], host["evaluation"]
    steps = first_optimal(host)
    return {
        "success": ev["success"].astype(bool).tolist(),
        "optimal": ev["optimal"].astype(bool).tolist(),
        "bias_start": m["bias_start"][:, -1].astype(float).tolist(),
        "bias_mean": m["bias_mean"][:, -1].astype(float).tolist(),
        "final_loss": m["loss"][:, -1].astype(float).tolist(),
        "first_optimal_steps": [stats.finite_or_none(x) for x in steps],
    }


def _write_atomically(out: Path, fill) -> None:
    """Build the results in a temporary folder next to ``out``, then swap it in."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        fill(tmp)
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args, argv)
    except UsageError as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 2


def _main(args, argv) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {args.out} exists and is not a folder")
    args.map = _map_arg(args.map)
    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else DEFAULT_SEEDS)

    import jax

    if not args.no_cache:
        cache = args.cache_dir or os.environ.get("JAXPLAN_CACHE_DIR") or str(Path.home() / ".cache/jaxplan/xla")
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    # Several CPU devices, one per worker thread (no effect on accelerators); if the backend is
    # already up (e.g. called in-process), use what is there.
    from jaxplan.runtime import use_cpu_devices

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        use_cpu_devices(args.workers)
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)

    configs, notes = build_configs(args)
    units = make_units(configs)

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - _T0:6.1f} s] {msg}", flush=True)

    for note in notes:
        log(f"note: {note}")
    devices = jax.devices()[: args.workers]
    log(
        f"{len(units)} programs, {sum(len(u.items) for u in units)} training calls x {seeds} seeds on"
        f" {', '.join(map(str, devices))}"
    )
    t_train, c_train = time.perf_counter(), _cpu_s()
    results, calls = run_all(units, seeds, args.seed, devices, log)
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
                    "final": final[alg],
                    "per_seed": _per_seed(results[(name, alg)]),
                    "curves": _curves(results[(name, alg)], args.seed, f"{name}/{alg}"),
                }
                for alg in by_alg
            },
            "comparison": cmp,
            "verdict": verdicts(name, cmp, final, float(o["v_star"][grid.start])),
        }

    def fill(folder: Path) -> None:
        doc["figures"] = make_figures(folder, configs, results, orc, args.seed)
        trainer_ev = [e for e in _EVENTS if e["kind"] == "compile" and _is_trainer(e["fun"])]
        doc["timing"] = {
            "wall_s": round(time.perf_counter() - _T0, 3),
            "train_wall_s": round(train_wall, 3),
            "cpu_s": round(_cpu_s(), 3),
            "train_cpu_s": round(train_cpu, 3),
            "post_s": round(time.perf_counter() - t_post, 3),
            "trainer_programs": len(units),
            "trainer_compiles": len(trainer_ev),
            "compiles_total": sum(1 for e in _EVENTS if e["kind"] == "compile"),
            "compile_s": round(sum(e["seconds"] for e in _EVENTS if e["kind"] == "compile"), 3),
            "cache_hits": sum(1 for e in _EVENTS if e["kind"] == "cache_hit"),
            "calls": sorted(calls, key=lambda c: (c["preset"], ALGORITHMS.index(c["algorithm"]))),
            "note": "wall_s runs from process start to writing results.json (imports, compiles, training,"
            " statistics, figures); cpu_s is this process's user + system CPU time over the same span (all"
            " threads; above wall_s when both cores work); compile_and_dispatch_s includes tracing and compiling"
            " (or loading from the persistent cache)",
        }
        doc["provenance"] = provenance(devices)
        (folder / "results.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
        (folder / "summary.md").write_text(summary_markdown(doc))

    _write_atomically(out, fill)
    t = doc["timing"]
    for name, p in doc["presets"].items():
        print(f"\n== {name} preset ==")
        print(f"faster convergence:  {p['verdict']['faster_convergence']['text']}")
        print(f"less overestimation: {p['verdict']['less_overestimation']['text']}")
    print(
        f"\nwrote {out}/ (summary.md, results.json, {len(doc['figures'])} figures) in {time.perf_counter() - _T0:.1f} s"
        f" (training {t['train_wall_s']:.1f} s, CPU {t['cpu_s']:.1f} s; {t['trainer_programs']} programs,"
        f" {t['trainer_compiles']} trainer compiles, {t['cache_hits']} cache hits)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
