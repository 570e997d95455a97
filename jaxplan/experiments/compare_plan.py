"""The paper comparison's plan: its settings (presets, seeds, metrics rows, the stop rule), the
configs it trains, the units that share a compiled program and their split over the devices,
and which compiled programs are trainers. The run itself is ``jaxplan.experiments.compare``."""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxplan.errors import UsageError, one_line
from jaxplan.presets import fit_total_steps, preset
from jaxplan.report.compare import ALGORITHMS
from jaxplan.training.outcome import SolvedStop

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

# --------------------------------------------------------------------------- configs


def target_steps(config, steps: int | None, quick: bool, log_every: int) -> int:
    """The env steps a run of ``config`` aims at: ``steps`` when given (``--steps``), else
    ``QUICK_ROWS`` rows after the prefill with ``quick``, else the config's own budget."""
    if steps is not None:
        return steps
    if quick:
        return config.prefill + QUICK_ROWS * log_every
    return config.total_steps


def fit_steps(config, steps: int, log_every: int, who: str):
    """``config`` with ``log_every`` and ``total_steps`` near ``steps``, kept valid: ``total_steps -
    learning_starts`` rounded to a positive multiple of ``log_every``. Returns (config, note or None)."""
    ls = config.prefill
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
                cfg, note = fit_steps(cfg, target_steps(cfg, args.steps, args.quick, every), every, who)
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


def stop_rule(preset_name: str, algorithm: str, full_budget: bool) -> SolvedStop | None:
    """The stop rule of a run: ``STOP_ROWS`` solved rows and every cell for the DQN variants of
    the ``STOP_PRESETS``, none for the others or with ``full_budget``."""
    if full_budget or preset_name not in STOP_PRESETS or algorithm == "tabular":
        return None
    return SolvedStop(STOP_ROWS, every_cell=True)


# --------------------------------------------------------------------------- compile accounting


TRAINER_FUNCTIONS = ("train_one", "init", "run_rows", "evaluate_state")  # the driver's programs of a training call


def is_trainer(fun: str) -> bool:
    """Whether a compiled function is a trainer program: the driver's whole run (``train_one``),
    or the ``init``, ``run_rows`` and ``evaluate_state`` of a run that stops once solved."""
    return fun.split("(")[-1].rstrip(")") in TRAINER_FUNCTIONS


def unit_programs(unit: Unit, full_budget: bool) -> int:
    """The trainer programs a unit compiles: one for a whole run, three (init, one row, the
    evaluation) for runs that stop once solved."""
    name, alg, _ = unit.items[0]
    return 1 if stop_rule(name, alg, full_budget) is None else 3
