"""The ``jaxplan`` command line: argument parsing and dispatch.

Examples::

    jaxplan train --algorithm dqn --preset paper --map paper-5x5 --seeds 8 --out runs/dqn
    jaxplan train --set lr=3e-4 --set hidden=64,64 --set total_steps=50000 --logdir runs/tb
    jaxplan train --config my.json --resume --out runs/long
    jaxplan train --resume --out runs/dqn          # continue (or re-summarise) a run
    jaxplan evaluate runs/dqn --map tutorial-4x4   # needs a map of the model's shape
    jaxplan compare --quick                        # the paper comparison, in this process
    jaxplan presets

Errors in what was asked for (an unknown ``--set`` key, a value of the wrong type, a value
the config rejects, a bad map) are one line on stderr, ``jaxplan: error: <field>: ...``, exit
status 2. JAX is imported only by the commands that need it, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from jaxplan.errors import UsageError, one_line

PROG = "jaxplan"


class CLIError(UsageError):
    """A one-line user error (exit status ``code``)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(one_line(message))
        self.code = code


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (raised, then printed by ``main``)."""

    def error(self, message):
        raise CLIError(f"{message} (see '{self.prog} --help')")


# --------------------------------------------------------------------------- config building


def build_config(algorithm=None, preset_name=None, map_name=None, config_file=None, sets=None):
    """``jaxplan.config_io.build`` with its errors as one-line ``CLIError``s."""
    from jaxplan.config_io import build

    try:
        return build(algorithm, preset_name, map_name, config_file, sets)
    except (ValueError, TypeError) as e:
        raise CLIError(str(e)) from None


# --------------------------------------------------------------------------- train


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}; rule: a positive integer")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _map_label(config) -> str:
    """The map's name (preset or random-HxW), or ``custom`` for an ASCII map."""
    return config.map if "\n" not in config.map.strip() else "custom"


def _fmt(values, digits: int = 4, sign: str = "") -> str:
    """Mean (min, max) of the finite values; ``sign="+"`` for signed quantities."""
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    spec = f"{sign}.{digits}g"
    if finite.size == 0:
        return "n/a"
    if finite.size == 1:
        return format(finite[0], spec)
    lo, hi = format(finite.min(), spec), format(finite.max(), spec)
    return f"{format(finite.mean(), spec)} (mean; min {lo}, max {hi})"


def _count(flags) -> str:
    """``k/n (p%)`` of per-seed flags; the mean for per-seed fractions (random-map configs)."""
    import numpy as np

    f = np.asarray(flags)
    if f.dtype != bool:
        return _fmt(f, 3)
    return f"{int(f.sum())}/{f.size} ({100.0 * f.mean():.0f}%)"


def cmd_train(args) -> int:
    if args.stop_every_cell and not args.stop_when_solved:
        raise CLIError("--stop-every-cell: needs --stop-when-solved K; e.g. --stop-when-solved 3 --stop-every-cell")
    config_flags = any(x is not None for x in (args.algorithm, args.preset, args.map, args.config)) or args.set
    seeds, seed = args.seeds, args.seed
    saved = Path(args.out) / "config.json" if args.out else None
    if args.resume and saved is not None and saved.exists() and not config_flags:
        try:
            info = json.loads(saved.read_text())
        except (OSError, ValueError) as e:
            raise CLIError(f"out: {saved} is unreadable ({e}); fix: pass the config flags again") from None
        config = build_config(config_file=str(saved))
        seeds = info.get("seeds", 8) if seeds is None else seeds
        seed = info.get("seed", 0) if seed is None else seed
    else:
        config = build_config(args.algorithm, args.preset, args.map, args.config, args.set)
    seeds = 8 if seeds is None else seeds
    seed = 0 if seed is None else seed

    from jaxplan.training import checkpoint, runtime
    from jaxplan.training.driver import check_fits, train
    from jaxplan.training.loggers import CSVLogger, ProgressLogger, TensorBoardLogger
    from jaxplan.training.outcome import NEVER, SolvedStop, diverged_rows

    try:  # before JAX starts: one XLA CPU device per core shards the seeds; compiles are kept on disk
        runtime.setup_jax(args.devices, args.cache_dir, not args.no_cache)
    except ValueError as e:  # a bad $JAXPLAN_CPU_DEVICES
        raise CLIError(str(e)) from None
    try:
        check_fits(config, seeds)
    except ValueError as e:
        raise CLIError(str(e)) from None
    spec = checkpoint.run_spec(config, seeds, seed)
    out = args.out or str(Path("runs") / f"{config.algorithm}-{_map_label(config)}-{checkpoint.spec_hash(spec)[:8]}")
    try:
        checkpoint.prepare_out_dir(out, spec, args.resume)  # refuse a used or different run before compiling
    except checkpoint.CheckpointError as e:
        raise CLIError(str(e)) from None
    steps = config.learning_starts + config.num_rows * config.log_every
    if not args.quiet:
        print(
            f"{PROG} train: {config.algorithm} on {_map_label(config)}, {seeds} seeds x {steps} env steps"
            f" ({config.num_rows} rows) -> {out}",
            file=sys.stderr,
        )
    loggers = [] if args.quiet else [ProgressLogger("  train")]
    if args.logdir:
        loggers += [TensorBoardLogger(args.logdir), CSVLogger(Path(args.logdir) / "metrics.csv")]
    stop = SolvedStop(args.stop_when_solved, args.stop_every_cell) if args.stop_when_solved else None
    t0 = time.perf_counter()
    try:
        result = train(
            config,
            seeds,
            seed,
            out_dir=out,
            chunk_rows=args.chunk_rows,
            resume=args.resume,
            loggers=loggers,
            stop=stop,
        )
    except checkpoint.CheckpointError as e:
        raise CLIError(str(e)) from None
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; continue with: {PROG} train --resume --out {out}", file=sys.stderr)
        return 130
    print(train_summary(config, result, seeds, out, time.perf_counter() - t0, stop))
    if (diverged_rows(result.metrics) != NEVER).all():
        print(f"{PROG}: error: every seed diverged (see above)", file=sys.stderr)
        return 1
    return 0


def train_summary(config, result, seeds: int, out: str | None = None, elapsed: float | None = None, stop=None) -> str:
    """The one-screen summary of a ``TrainResult``: the greedy policy, loss and bias, when the
    seeds were solved, whether the run stopped early, and which seeds diverged (with a fix)."""
    import numpy as np

    from jaxplan.training.outcome import SolvedStop, divergence_report, solved_report

    ev, m = result.evaluation, result.metrics
    steps = int(np.asarray(m.env_steps)[0, -1])
    head = f"{config.algorithm} on {_map_label(config)} ({seeds} seeds, {steps} env steps"
    head += f", {elapsed:.1f} s)" if elapsed is not None else ")"
    lines = [
        head,
        f"  greedy path from the start   success {_count(ev.success)}, optimal {_count(ev.optimal)}",
        f"  greedy from every free cell  success {_fmt(ev.success_all, 3)}",
        f"                               optimal {_fmt(ev.optimal_all, 3)}",
        f"  final loss                   {_fmt(m.loss[:, -1])}",
        f"  bias max_a Q - V* at start   {_fmt(m.bias_start[:, -1], sign='+')}"
        + ("" if config.random_maps else f"   (V*(start) = {_v_star_start(result):.4g})"),
        f"  bias averaged over cells     {_fmt(m.bias_mean[:, -1], sign='+')}",
        f"  episode success (last row)   {_fmt(m.success_rate[:, -1], 3)}",
        f"  solved                       {solved_report(m, (stop or SolvedStop()).rows)}",
    ]
    best = result.state.best
    if best is not None:  # keep_best: the greedy lines above are the kept rows' policies
        kept = np.asarray(best.env_steps)
        lines.append(
            f"  policy kept (keep_best)      each seed's best row, at env steps {_fmt(kept, 7)};"
            f" {int((kept < steps).sum())}/{seeds} seeds before the last"
        )
    if stop is not None and steps < config.total_steps:
        lines.append(f"  stopped early                every seed solved; the cap was {config.total_steps} env steps")
    diverged = divergence_report(config, m)
    if diverged is not None:
        lines.append(f"  {diverged}")
    if out is not None:
        lines.append(f"  saved {out}/model.msgpack, config.json, metrics.csv, checkpoints/")
        lines.append(f"  next: {PROG} evaluate {out}")
    return "\n".join(lines)


def _v_star_start(result) -> float:
    """V*(start) of the first seed's map, from the oracle (finite even when training diverged)."""
    import numpy as np

    start = np.asarray(result.state.env_params.start)[0]
    return float(np.asarray(result.state.v_star)[0, start[0], start[1]])


# --------------------------------------------------------------------------- evaluate

EVALUATION_COLUMNS = (  # (Evaluation field, title, width)
    ("success", "success", 7),
    ("optimal", "optimal", 7),
    ("hit_hazard", "hazard", 6),
    ("length", "length", 6),
    ("length_ratio", "ratio", 5),
    ("success_all", "success_all", 11),
    ("optimal_all", "optimal_all", 11),
    ("hazard_all", "hazard_all", 10),
)


def cmd_evaluate(args) -> int:
    import numpy as np

    from jaxplan.env import make_params, read_map_spec
    from jaxplan.training import checkpoint, evaluation

    try:
        run = checkpoint.load_run(args.model)
        config, state = run.config, run.state
        env_params = None if args.map is None else make_params(read_map_spec(args.map), config.max_steps)
        ev, _ = evaluation.evaluate(config, state, env_params)
    except ValueError as e:
        raise CLIError(str(e)) from None
    label = _map_label(config) if args.map is None else (args.map if "\n" not in args.map else "custom")
    ev = {k: np.asarray(v) for k, v in ev._asdict().items()}
    seeds = ev["success"].shape[0]
    steps = int(np.asarray(state.env_steps)[0])
    if args.json:
        print(json.dumps({k: v.tolist() for k, v in ev.items()}, allow_nan=True))
        return 0
    print(f"model {args.model}: {config.algorithm} trained on {_map_label(config)}, {seeds} seeds, {steps} env steps")
    print(f"greedy policy on {label}:")
    if config.random_maps and args.map is None:
        print("  (each value: the mean over the config's held-out validation maps)")
    print(" seed" + "".join(f"  {title:>{width}}" for _, title, width in EVALUATION_COLUMNS))
    for i in range(seeds):
        print(f" {i:4d}" + "".join(f"  {_cell(ev[name][i]):>{width}}" for name, _, width in EVALUATION_COLUMNS))
    means = {name: _column_mean(ev[name]) for name, _, _ in EVALUATION_COLUMNS}
    print(" mean" + "".join(f"  {means[name]:>{width}}" for name, _, width in EVALUATION_COLUMNS))
    return 0


def _cell(value) -> str:
    """One evaluation value: yes/no for flags, an integer, or a fraction."""
    import numpy as np

    value = np.asarray(value)
    if value.dtype == bool:
        return "yes" if value else "no"
    if np.issubdtype(value.dtype, np.integer):
        return str(int(value))
    return f"{float(value):.2f}" if np.isfinite(value) else str(float(value))


def _column_mean(values) -> str:
    """The mean of a column: a percentage for flags, blank for lengths, else the finite mean."""
    import numpy as np

    values = np.asarray(values)
    if values.dtype == bool:
        return f"{100 * values.mean():.0f}%"
    if np.issubdtype(values.dtype, np.integer):
        return ""
    finite = values[np.isfinite(values)]
    return f"{finite.mean():.3f}" if finite.size else "n/a"


# --------------------------------------------------------------------------- presets


def cmd_presets(args) -> int:
    from jaxplan.config import ALGORITHMS, ALIASES, field_names
    from jaxplan.env import PRESETS as MAPS
    from jaxplan.env import get_map
    from jaxplan.presets import PRESETS, preset

    print("maps (--map NAME, or an ASCII map with S, G, . free, # wall, X hazard):")
    for name in MAPS:
        h, w = get_map(name).shape
        print(f"  {name:16s} {h}x{w}")
        if args.draw:
            for row in get_map(name).to_ascii().splitlines():
                print(f"      {row}")
    aliases = ", ".join(f"{a} = {b}" for a, b in ALIASES.items())
    print(f"\nalgorithms (--algorithm): {', '.join(ALGORITHMS)}  (aliases: {aliases})")
    columns = {name: preset("dqn", name).to_dict() for name in PRESETS}
    columns["tabular"] = preset("tabular", "default").to_dict()
    print("\nconfig presets (--preset NAME; tabular is what --algorithm tabular uses), by field:")
    print(f"  {'field':16s}" + "".join(f"{name:>14s}" for name in columns))
    for field in field_names():
        if field in ("algorithm",):
            continue
        cells = []
        for values in columns.values():
            v = values[field]
            text = ",".join(map(str, v)) if isinstance(v, list) else str(v)
            cells.append(f"{text if len(text) <= 13 else text[:10] + '...':>14s}")
        print(f"  {field:16s}" + "".join(cells))
    print("\noverride any field: --set key=value (e.g. --set lr=3e-4 --set hidden=64,64)")
    return 0


# --------------------------------------------------------------------------- render and view


def _scene(args):
    from jaxplan.env import read_map_spec
    from jaxplan.report import render

    if args.model is not None:
        if args.policy is not None:
            raise ValueError("--policy: only without --model; rule: a model shows its own greedy policy")
        return render.scene_for_model(args.model, args.seed_index, args.map and read_map_spec(args.map))
    return render.scene_for_policy(read_map_spec(args.map or "paper-5x5"), args.policy or "optimal", args.discount)


def cmd_render(args) -> int:
    from jaxplan.report import render

    if args.out is None and args.gif is None:
        raise CLIError("render: nothing to write; fix: give --out FILE.png and/or --gif FILE.gif")
    if args.dpi <= 0 or args.fps <= 0 or args.cell_px < 4:
        raise CLIError("render: --dpi, --fps: > 0 and --cell-px: >= 4")
    try:
        scene = _scene(args)
        title = args.title or f"{scene.layout.name}, {scene.label}: {scene.walk.describe()}"
        if args.out is not None:
            written = render.render_map_png(
                scene.layout, args.out, scene.q_table, scene.walk.positions, title=title, dpi=args.dpi
            )
            print(f"wrote {written}")
        if args.gif is not None:
            positions, moves = scene.walk.positions, scene.walk.moves
            written = render.render_episode_gif(
                scene.layout, positions, args.gif, fps=args.fps, cell_px=args.cell_px, length=moves
            )
            print(f"wrote {written} ({moves + 1} frames)")
    except (ValueError, TypeError, OSError) as e:
        raise CLIError(str(e)) from None
    return 0


def cmd_view(args) -> int:
    from jaxplan.report import viewer

    if args.cell_px < 4:
        raise CLIError(f"--cell-px: {args.cell_px}; rule: at least 4")
    try:
        scene = _scene(args)
        outcome = scene.walk.describe()
        shown = viewer.view(
            scene.layout,
            scene.walk.positions,
            delay_ms=args.delay_ms,
            frames=args.frames,
            once=args.once,
            cell_px=args.cell_px,
            title=f"jaxplan: {scene.layout.name}, {scene.label}",
            status=outcome,
            length=scene.walk.moves,
        )
    except (ValueError, TypeError, RuntimeError, OSError) as e:
        raise CLIError(str(e)) from None
    print(f"{PROG} view: showed {shown} frames of {scene.layout.name} ({scene.label}: {outcome})")
    return 0


def _add_scene_args(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("what to show")
    src.add_argument("--model", metavar="DIR", help="a run folder written by 'jaxplan train'")
    src.add_argument(
        "--map",
        metavar="NAME",
        help="a preset map name or an ASCII map (default paper-5x5); with --model, another map of the same shape",
    )
    src.add_argument(
        "--policy",
        choices=("optimal", "shortest", "none"),
        help="without --model: optimal (greedy on Q* by value iteration, the default), shortest (BFS path), none",
    )
    src.add_argument("--discount", type=float, default=0.9, help="discount of value iteration (default 0.9)")
    src.add_argument("--seed-index", type=int, default=0, help="which seed of a multi-seed model (default 0)")


# --------------------------------------------------------------------------- experiments (in process)


def _experiment(name: str):
    """``jaxplan.experiments.<name>.main`` with every argument after the command."""

    def run(argv: list[str]) -> int:
        import importlib

        return importlib.import_module(f"jaxplan.experiments.{name}").main(argv)

    return run


EXPERIMENTS = {
    "compare": "the paper comparison (DQN vs the improved DQN), as make compare",
    "sweep": "a multi-seed sweep over algorithms x maps x settings, as make sweep",
    "generalize": "one agent on random maps, scored on held-out maps, as make generalize",
    "bench": "the benchmark, as make bench",
}


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Grid-world path planning with DQN, Double DQN and Dueling DQN in JAX.",
        epilog=f"'{PROG} COMMAND --help' describes each command.",
    )
    from jaxplan import __version__

    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    p = sub.add_parser(
        "train",
        help="train seeds of one config (checkpointed, resumable)",
        description="Train SEEDS independent runs of one config in one compiled program, in chunks,\n"
        "checkpointing after each chunk into OUT, then print a summary. The config is the preset\n"
        "for the algorithm, then --config's fields, then --map, then every --set.",
        epilog="examples:\n  jaxplan train -a dqn -p paper -m paper-5x5 --seeds 8 --out runs/dqn\n"
        "  jaxplan train --set lr=3e-4 --set hidden=64,64 total_steps=50000\n"
        "  jaxplan train --resume --out runs/dqn   (the config is read back from runs/dqn)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-a", "--algorithm", help="dqn | double | dueling | double_dueling (improved) | tabular")
    p.add_argument("-p", "--preset", help="config preset: paper | default (default: default)")
    p.add_argument("-m", "--map", help="map preset name or an ASCII map (see 'jaxplan presets')")
    p.add_argument(
        "-s",
        "--set",
        action="extend",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, typed by the field (hidden as 64,64); repeatable",
    )
    p.add_argument("-c", "--config", metavar="FILE", help="JSON or TOML file of config fields, or a run's config.json")
    p.add_argument("--seeds", type=_positive_int, help="independent seeds, vmapped (default 8)")
    p.add_argument("--seed", type=_int, help="base seed (default 0)")
    p.add_argument("-o", "--out", help="run folder (default runs/ALGORITHM-MAP-HASH)")
    p.add_argument(
        "--chunk-rows", type=_positive_int, help="metrics rows per chunk / checkpoint (default: about 8 chunks)"
    )
    p.add_argument("--resume", action="store_true", help="continue from the newest good checkpoint in OUT")
    p.add_argument("--logdir", help="also write TensorBoard event files (and metrics.csv) here")
    p.add_argument(
        "--stop-when-solved",
        type=_positive_int,
        metavar="K",
        help="stop once every seed's greedy path from the start was BFS-optimal for K rows running"
        " (total_steps stays the cap)",
    )
    p.add_argument(
        "--stop-every-cell", action="store_true", help="with --stop-when-solved: also optimal from every free cell"
    )
    p.add_argument(
        "--devices",
        type=_positive_int,
        help="CPU devices to shard the seeds over (default $JAXPLAN_CPU_DEVICES, else one per core)",
    )
    p.add_argument(
        "--cache-dir", help="persistent compilation cache (default $JAXPLAN_CACHE_DIR or ~/.cache/jaxplan/xla)"
    )
    p.add_argument("--no-cache", action="store_true", help="compile afresh, without the persistent compilation cache")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="evaluate a trained model's greedy policy per seed",
        description="Load a model folder written by 'jaxplan train' and evaluate every seed's greedy policy "
        "from the start and from every free cell, on its map or on another --map of the same shape.",
    )
    p.add_argument("model", help="a run folder (or its model.msgpack)")
    p.add_argument("-m", "--map", help="evaluate on this map instead (same shape as the training map)")
    p.add_argument("--json", action="store_true", help="print the evaluation as JSON")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("presets", help="list maps, algorithms and config presets", description="List maps and presets.")
    p.add_argument("--draw", action="store_true", help="draw every map")
    p.set_defaults(func=cmd_presets)

    p = sub.add_parser(
        "render",
        help="PNG / GIF of a map, a greedy path and the learned Q",
        description="Render a map with a policy's greedy path: a PNG with the Q heat map and arrows, and/or an"
        " animated GIF of the episode.",
    )
    _add_scene_args(p)
    out = p.add_argument_group("output")
    out.add_argument("--out", metavar="FILE.png", help="write the PNG here")
    out.add_argument("--gif", metavar="FILE.gif", help="write the episode's animated GIF here")
    out.add_argument("--title", help="the PNG's title (default: map name and what the walk did)")
    out.add_argument("--dpi", type=int, default=100, help="PNG resolution (default 100)")
    out.add_argument("--fps", type=float, default=4.0, help="GIF frames per second (default 4)")
    out.add_argument("--cell-px", type=int, default=32, help="GIF pixels per cell (default 32)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser(
        "view",
        help="a live Tk window animating a trained agent",
        description="A live Tk window animating a policy's greedy walk on its map (space pauses, q closes).",
    )
    _add_scene_args(p)
    win = p.add_argument_group("window")
    win.add_argument("--delay-ms", type=int, default=300, help="milliseconds between frames (default 300)")
    win.add_argument("--frames", type=int, help="close after this many frames (default: run until closed)")
    win.add_argument("--once", action="store_true", help="close after showing the episode once")
    win.add_argument("--cell-px", type=int, default=48, help="pixels per cell (default 48)")
    p.set_defaults(func=cmd_view)

    for name, text in EXPERIMENTS.items():
        p = sub.add_parser(
            name,
            help=text,
            description=f"{text[0].upper()}{text[1:]}: every argument after '{name}' goes to it;"
            f" '{PROG} {name} -- --help' shows its own options.",
        )
        p.add_argument("args", nargs=argparse.REMAINDER, help="its arguments")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in EXPERIMENTS and argv[1:] not in (["-h"], ["--help"]):
            rest = argv[2:] if argv[1:2] == ["--"] else argv[1:]
            return _experiment(argv[0])(rest)
        args = build_parser().parse_args(argv)
        return args.func(args)
    except CLIError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return e.code


if __name__ == "__main__":
    sys.exit(main())
