"""The generalization experiment's settings (flags as a validated ``Settings``) and its training
recipe: the random-map ``Config`` of each algorithm and size, measured on this CPU (see
``RECIPE``), the fixed-map baseline and the map distribution with its reward shaping."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Any

from jaxplan.config import ALIASES, DQN_ALGORITHMS, PLAN_OPTIONS, PLANNING_NETWORKS
from jaxplan.config_io import coerce
from jaxplan.env.random_maps import distribution_problems, make_distribution, random_map_shape
from jaxplan.errors import UsageError, one_line
from jaxplan.experiments.args import Parser, add_jax_flags, int_at_least, names, probability
from jaxplan.presets import preset

PROG = "generalize.py"
# Part of every cell's identity: bumped when trained results change for the same config (3: the
# VIN's dueling head got a value stream of its own; 4: MVProp's readout of the plan per action and
# its goal map's prior), so cells of an earlier version train again.
SCHEMA = "jaxplan.generalize/4"
ALGORITHMS = DQN_ALGORITHMS  # the tabular learner has no observation of a new map
DEFAULT_SIZES = ("8x8",)
DEFAULT_SEEDS = 4  # the bar is over 4 seeds (more seeds, tighter intervals: --seeds 8)
# Sizes every planning network is also scored on, never trained on (size generalization),
# less any size the run trains on; --eval-sizes replaces them (none: no such scoring).
DEFAULT_EVAL_SIZES = ("5x5", "12x12", "16x16", "24x24", "32x32", "64x64")
DEFAULT_TEST_MAPS = 1000
DEFAULT_OUT = "results/generalize"
DEFAULT_WALLS = 0.2
DEFAULT_HAZARDS = 0.1
SEEN_MAPS = 500  # at most this many maps of each seed's last pool are re-scored (maps it trained on)
FRESH_MAPS = 500  # fresh training-split maps scored (the training distribution, not trained on)
FRESH_SEED = 424_242  # training maps drawn to check that none is a held-out map
TARGET_SIZE = (8, 8)
BASELINE_MAP = "paper-5x5"  # the fixed-map agent's one map
TRAINED_KINDS = ("random", "imitation")  # cells that keep their parameters (scored on other sizes too)
TARGET_SUCCESS = 0.90
TARGET_RATIO = 1.10

# How the agents are trained. Each choice below was measured on this project's 2-core CPU; the
# figures and what was tried and dropped: docs/decisions.md, "The planning network's recipe".
RECIPE: dict[str, Any] = dict(
    obs_mode="grid",
    network="mvprop",
    hidden=(64,),
    lr=1e-3,
    discount=0.9,
    buffer_size=50_000,
    batch_size=32,
    learning_starts=1_000,
    eps_start=1.0,
    eps_end=0.2,
    num_eval_maps=100,
    keep_best=False,
    lr_decay_to=1.0,
)
# The value propagation network's options for maps larger than trained on (config ``plan_*``;
# ``--plan`` picks others): docs/results/2026-12-25-any-size.md has each one's ablation row.
PLAN = ("scale_free", "goal_gate", "wall_gate", "fixed_point")
TARGET_ENV_STEPS = 8_000  # env steps between hard target copies (target_period * train_freq)
# A small penalty for bumping into a wall or the border: the optimal policy is unchanged (a
# shortest path never bumps) and a stuck greedy walk stops looking safe (MLP, 5x5: +0.07 held-out
# success at 300k steps, 4 of 4 paired lanes).
SHAPING = dict(reward_bump=-0.05, reward_step=0.0)
ROWS = 40  # metrics rows per training run (curve resolution)
EPS_FRACTION = 1.0  # share of the training steps over which epsilon anneals
CHUNKS = 8  # compiled chunks per training run: the progress bar moves (and loggers write) between them
QUICK = dict(seeds=2, test_maps=100, sizes=("5x5",), steps=6_000, rows=5, hidden=(32,), imitation_updates=20)
# The imitation baseline (``training.imitation``): the DQN agent's network trained on BFS-optimal
# actions, this many updates of ``imitation.MAPS_PER_UPDATE`` fresh training maps each.
IMITATION_UPDATES = 2_000


def train_freq_for(shape: tuple[int, int]) -> int:
    """Env steps per gradient update: 8 on maps of up to 36 cells, 16 on larger ones."""
    return 8 if shape[0] * shape[1] <= 36 else 16


def default_steps(shape: tuple[int, int]) -> int:
    """Env steps per training run (prefill included) for maps of ``shape``: what fits the whole
    default run in well under 30 minutes on a loaded 2-core CPU."""
    table = {(5, 5): 150_000, (8, 8): 300_000}
    h, w = shape
    return table.get((h, w), int(round(2_000 * h * w, -4)))


def max_steps_for(shape: tuple[int, int]) -> int:
    """Env time limit on ``shape`` maps: 1.25x the cell count, at least 50 (a stuck agent wastes
    at most that many steps of a fresh map; the longest BFS path is far shorter)."""
    return max(50, int(1.25 * shape[0] * shape[1]))


# =========================================================================== settings


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything a run depends on (the resolved command line)."""

    algorithms: tuple[str, ...] = ALGORITHMS
    sizes: tuple[tuple[int, int], ...] = ((5, 5), (8, 8))
    eval_sizes: tuple[tuple[int, int], ...] = ()  # held-out sizes scored only, never trained on
    # Train each size on a mix of map sizes from this one up to it, padded with walls in its frame
    # (``map="random-hxw-HxW"``); None: on maps of that size only.
    mix_from: tuple[int, int] | None = None
    seeds: int = DEFAULT_SEEDS
    seed: int = 0
    steps: int | None = None  # None: ``default_steps`` per size
    walls: float = DEFAULT_WALLS
    hazards: float = DEFAULT_HAZARDS
    test_maps: int = DEFAULT_TEST_MAPS
    network: str = RECIPE["network"]
    hidden: tuple[int, ...] = RECIPE["hidden"]
    lr: float = RECIPE["lr"]
    lr_decay_to: float = RECIPE["lr_decay_to"]
    keep_best: bool = RECIPE["keep_best"]
    plan: tuple[str, ...] = PLAN  # mvprop's options on (``PLAN_OPTIONS`` less the ``plan_`` prefix)
    imitation_updates: int = IMITATION_UPDATES  # 0: no imitation baseline
    rows: int = ROWS
    out: str = DEFAULT_OUT
    quick: bool = False
    baseline: bool = True
    workers: int = 2
    cache: bool = True
    cache_dir: str | None = None
    logdir: str | None = None
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sizes"] = [size_name(s) for s in self.sizes]
        d["eval_sizes"] = [size_name(s) for s in self.eval_sizes]
        d["mix_from"] = None if self.mix_from is None else size_name(self.mix_from)
        d["hidden"] = list(self.hidden)
        d["algorithms"] = list(self.algorithms)
        d["plan"] = list(self.plan)
        return d


def size_name(shape: tuple[int, int]) -> str:
    return f"{shape[0]}x{shape[1]}"


def training_map(shape: tuple[int, int], settings: Settings) -> str:
    """The training map distribution's name on ``shape``: ``random-HxW``, or with ``mix_from``
    ``random-hxw-HxW`` (every size from hxw to HxW, padded with walls in the HxW frame)."""
    if settings.mix_from is None or settings.mix_from == shape:
        return f"random-{size_name(shape)}"
    return f"random-{size_name(settings.mix_from)}-{size_name(shape)}"


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Train on a stream of random maps, score on held-out maps against BFS.")
    p.add_argument("--algorithms", default=None, help=f"comma list among {','.join(ALGORITHMS)} (default all four)")
    p.add_argument("--sizes", default=None, help="comma list of map sizes HxW (default 8x8; --quick 5x5)")
    p.add_argument(
        "--eval-sizes",
        default=None,
        help="comma list of further sizes HxW that every trained agent is scored on, never trained on"
        f" (size generalization; default {','.join(DEFAULT_EVAL_SIZES)} less the trained sizes; none: no such"
        " scoring)",
    )
    p.add_argument(
        "--mix-from",
        default=None,
        help="train each --sizes size HxW on a mix of map sizes from this one (hxw) up to HxW, every episode a"
        " random size at a random place in the HxW frame, the rest walls (default: HxW maps only)",
    )
    p.add_argument(
        "--seeds", type=int_at_least(1), default=None, help=f"seeds per algorithm and size (default {DEFAULT_SEEDS})"
    )
    p.add_argument(
        "--steps",
        type=int_at_least(2),
        default=None,
        help="env steps per training run, prefill included, rounded to whole metrics rows"
        " (default per size: 5x5 150000, 8x8 300000)",
    )
    p.add_argument("--walls", type=probability, default=DEFAULT_WALLS, help="wall density (default 0.2)")
    p.add_argument("--hazards", type=probability, default=DEFAULT_HAZARDS, help="hazard density (default 0.1)")
    p.add_argument(
        "--test-maps", type=int_at_least(1), default=None, help=f"held-out maps per size (default {DEFAULT_TEST_MAPS})"
    )
    p.add_argument(
        "--network",
        choices=("mvprop", "vin", "cnn", "mlp"),
        default=RECIPE["network"],
        help=f"Q-network (default {RECIPE['network']}: the max-propagation value network)",
    )
    p.add_argument("--hidden", default=None, help="dense widths after the torso, comma list (default 64)")
    p.add_argument(
        "--lr",
        type=float,  # the config's rule (finite, > 0) is checked with every training config below
        default=RECIPE["lr"],
        help=f"Adam learning rate of the random-map agents (default {RECIPE['lr']:g}; the fixed-map baseline"
        " keeps its preset's)",
    )
    p.add_argument(
        "--lr-decay-to",
        type=float,  # the config's rule ([0, 1]) is checked with every training config below
        default=RECIPE["lr_decay_to"],
        help="final fraction of the learning rate, reached by a cosine over the run"
        f" (default {RECIPE['lr_decay_to']:g}: constant)",
    )
    p.add_argument(
        "--keep-best",
        action="store_true",
        default=RECIPE["keep_best"],
        help="score each seed's network at its best metrics row on the validation maps, not its last"
        " (the last row's is scored beside it)",
    )
    p.add_argument(
        "--plan",
        default=None,
        help=f"comma list of the mvprop network's options among {','.join(PLAN)} (default all; none: the"
        " network of 2026-12-18)",
    )
    p.add_argument("--rows", type=int_at_least(1), default=None, help=f"metrics rows per run (default {ROWS})")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument(
        "--quick", action="store_true", help="a tiny run for tests (2 seeds, 5x5, 100 maps, 6000 steps, hidden 32)"
    )
    p.add_argument("--seed", type=int_at_least(0), default=0, help="base random seed of the training runs")
    p.add_argument("--no-baseline", action="store_true", help="skip the paper's fixed-map agent")
    p.add_argument(
        "--imitation-updates",
        type=int_at_least(0),
        default=None,
        help="updates of the imitation baseline (the DQN agent's network trained on BFS-optimal actions,"
        f" planning networks only; default {IMITATION_UPDATES}, --quick {QUICK['imitation_updates']}; 0: none)",
    )
    add_jax_flags(p)
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    return p


def _sizes(text: str, walls: float, hazards: float, flag: str = "--sizes") -> tuple[tuple[int, int], ...]:
    out = []
    for part in text.split(","):
        shape = random_map_shape(f"random-{part.strip()}")
        if shape is None:
            raise UsageError(f"{flag}: {part.strip()!r} is not of the form HxW (e.g. 8x8)")
        problems = distribution_problems(f"random-{part.strip()}", walls, hazards)
        if problems:
            raise UsageError(f"{flag}/--walls/--hazards: {problems[0]}")
        if shape in out:
            raise UsageError(f"{flag}: {part.strip()} is listed twice")
        out.append(shape)
    return tuple(out)


def parse_args(argv: list[str] | None = None) -> Settings:
    """The run's ``Settings``; ``UsageError`` (or argparse's ``SystemExit``) on bad flags."""
    a = build_parser().parse_args(argv)
    q = a.quick
    sizes = _sizes(a.sizes or ",".join(QUICK["sizes"] if q else DEFAULT_SIZES), a.walls, a.hazards)
    if a.eval_sizes is not None and a.eval_sizes.strip().lower() != "none":
        eval_sizes = _sizes(a.eval_sizes, a.walls, a.hazards, "--eval-sizes")
    elif a.eval_sizes is None and not q and a.network in PLANNING_NETWORKS:
        default = _sizes(",".join(DEFAULT_EVAL_SIZES), a.walls, a.hazards, "--eval-sizes")
        eval_sizes = tuple(shape for shape in default if shape not in sizes)
    else:
        eval_sizes = ()
    if eval_sizes and a.network not in PLANNING_NETWORKS:
        raise UsageError(
            f"--eval-sizes: the {a.network} network's dense layers take the flattened grid, so its parameters fit"
            " one map size only; use --network mvprop (the default) or vin to score on other sizes"
        )
    for shape in eval_sizes:
        if shape in sizes:
            raise UsageError(
                f"--eval-sizes: {size_name(shape)} is also in --sizes (agents trained on it are scored there"
                " already); list only sizes nobody trains on"
            )
    mix_from = None
    if a.mix_from is not None:
        mixes = _sizes(a.mix_from, a.walls, a.hazards, "--mix-from")
        if len(mixes) != 1:
            raise UsageError(f"--mix-from: {a.mix_from!r} lists {len(mixes)} sizes; rule: one size hxw (e.g. 4x4)")
        mix_from = mixes[0]
        for shape in sizes:
            if mix_from[0] > shape[0] or mix_from[1] > shape[1]:
                raise UsageError(
                    f"--mix-from: {size_name(mix_from)} is larger than --sizes {size_name(shape)} on some side;"
                    " rule: the mix runs from it up to each trained size, so give a size no larger than every one"
                )
    if a.plan is None:
        plan = PLAN if a.network == "mvprop" else ()
    elif a.plan.strip().lower() == "none":
        plan = ()
    else:
        plan = names(a.plan, "--plan (or none)", PLAN, {})
        if a.network != "mvprop":
            raise UsageError(
                f"--plan: {a.plan!r} with --network {a.network}; rule: options of mvprop; fix: --plan none"
            )
    updates = a.imitation_updates
    if updates is None:
        updates = QUICK["imitation_updates"] if q else IMITATION_UPDATES
    if a.network not in PLANNING_NETWORKS:
        if a.imitation_updates:
            raise UsageError(
                f"--imitation-updates: {a.imitation_updates} with --network {a.network}; rule: the imitation"
                " baseline plans over the whole grid (--network mvprop or vin); fix: --imitation-updates 0"
            )
        updates = 0
    settings = Settings(
        algorithms=names(a.algorithms, "--algorithms", ALGORITHMS, ALIASES) if a.algorithms else ALGORITHMS,
        sizes=sizes,
        eval_sizes=eval_sizes,
        mix_from=mix_from,
        seeds=a.seeds or (QUICK["seeds"] if q else DEFAULT_SEEDS),
        seed=a.seed,
        steps=a.steps or (QUICK["steps"] if q else None),
        walls=a.walls,
        hazards=a.hazards,
        test_maps=a.test_maps or (QUICK["test_maps"] if q else DEFAULT_TEST_MAPS),
        network=a.network,
        hidden=coerce("hidden", a.hidden) if a.hidden else (QUICK["hidden"] if q else RECIPE["hidden"]),
        lr=a.lr,
        lr_decay_to=a.lr_decay_to,
        keep_best=a.keep_best,
        plan=plan,
        imitation_updates=updates,
        rows=a.rows or (QUICK["rows"] if q else ROWS),
        out=a.out,
        quick=q,
        baseline=not a.no_baseline,
        workers=a.workers,
        cache=not a.no_cache,
        cache_dir=a.cache_dir,
        logdir=a.logdir,
        progress=not a.no_progress,
    )
    out = Path(settings.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {settings.out} exists and is not a folder")
    for shape in settings.sizes:  # validate every training config before anything is compiled
        for alg in settings.algorithms:
            try:
                training_config(alg, shape, settings)
            except ValueError as e:
                raise UsageError(f"{alg} on {size_name(shape)}: {one_line(e)}") from None
    return settings


# =========================================================================== configs


def training_config(algorithm: str, shape: tuple[int, int], settings: Settings):
    """The random-map training ``Config`` of ``algorithm`` on ``shape`` maps."""
    steps = settings.steps or default_steps(shape)
    learning_starts = RECIPE["learning_starts"]
    freq = train_freq_for(shape)
    rows = max(1, min(settings.rows, (steps - learning_starts) // freq))
    unit = math.lcm(100, freq)  # tidy rows: a multiple of 100 and of train_freq
    if (steps - learning_starts) / rows < unit:
        unit = freq
    log_every = max(unit, int(round((steps - learning_starts) / rows / unit)) * unit)
    rows = max(1, int(round((steps - learning_starts) / log_every)))  # the total closest to ``steps``
    total = learning_starts + rows * log_every
    fields = dict(RECIPE)
    fields.update(
        map=training_map(shape, settings),
        network=settings.network,
        hidden=tuple(settings.hidden),
        lr=settings.lr,
        lr_decay_to=settings.lr_decay_to,
        keep_best=settings.keep_best,
        # mvprop's options (``Settings(network=...)`` made in code keeps the default ``plan``)
        **{f: m in settings.plan and settings.network == "mvprop" for f, m in PLAN_OPTIONS.items()},
        total_steps=total,
        log_every=log_every,
        train_freq=freq,
        target_period=max(1, TARGET_ENV_STEPS // freq),
        eps_decay_steps=max(1, int(total * EPS_FRACTION)),
        max_steps=max_steps_for(shape),
        wall_density=settings.walls,
        hazard_density=settings.hazards,
        buffer_size=min(RECIPE["buffer_size"], total),
        num_eval_maps=min(RECIPE["num_eval_maps"], settings.test_maps),
    )
    return preset(algorithm, "default", **fields)


def baseline_config(algorithm: str):
    """The fixed-map agent: trained on paper-5x5 alone (``preset(algorithm, "default")``, its own
    one-hot observation of the agent's cell): it can only replay the route of that map."""
    return preset(algorithm, "default", map=BASELINE_MAP)


def training_distribution(config):
    """The map distribution (``MapDistribution``) of a training config, with ``SHAPING``."""
    return make_distribution(config.wall_density, config.hazard_density, config.max_steps, **SHAPING)
