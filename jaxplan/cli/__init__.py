"""The ``jaxplan`` command line: argument parsing and dispatch (the commands live in
``jaxplan.cli.train``: train, evaluate; ``jaxplan.cli.show``: presets, render, view; the
experiments run in this process through their own ``main``).

Examples::

    jaxplan train --algorithm dqn --preset paper --map paper-5x5 --seeds 8 --out runs/dqn
    jaxplan train --set lr=3e-4 --set hidden=64,64 --set total_steps=50000 --logdir runs/tb
    jaxplan train --config my.json --resume --out runs/long
    jaxplan train --resume --out runs/dqn          # continue (or re-summarise) a run
    jaxplan evaluate runs/dqn --map tutorial-4x4   # needs a map of the model's shape
    jaxplan compare --quick                        # the paper comparison, in this process
    jaxplan ablation --quick                       # which component helps, in this process
    jaxplan presets

Errors in what was asked for (an unknown ``--set`` key, a value of the wrong type, a value
the config rejects, a bad map) are one line on stderr, ``jaxplan: error: <field>: ...``, exit
status 2. JAX is imported only by the commands that need it, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import sys

from jaxplan.cli.common import PROG, CLIError, build_config, integer, positive_int
from jaxplan.cli.show import add_scene_args, cmd_presets, cmd_render, cmd_view
from jaxplan.cli.train import EVALUATION_COLUMNS, cmd_evaluate, cmd_train, train_summary
from jaxplan.experiments.args import Parser

__all__ = [
    "EVALUATION_COLUMNS",
    "EXPERIMENTS",
    "PROG",
    "CLIError",
    "build_config",
    "build_parser",
    "cmd_evaluate",
    "cmd_presets",
    "cmd_render",
    "cmd_train",
    "cmd_view",
    "main",
    "train_summary",
]


class _Parser(Parser):
    """The experiments' one-line-error ``Parser``, its error raised (then printed by ``main``)."""

    def error(self, message):
        raise CLIError(f"{message} (see '{self.prog} --help')")


# --------------------------------------------------------------------------- experiments (in process)


def _experiment(name: str):
    """``jaxplan.experiments.<name>.main`` with every argument after the command."""

    def run(argv: list[str]) -> int:
        import importlib

        return importlib.import_module(f"jaxplan.experiments.{name}").main(argv)

    return run


EXPERIMENTS = {
    "compare": "the paper comparison (DQN vs the improved DQN), as make compare",
    "ablation": "each DQN component added to DQN and removed from all, as make ablation",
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
    p.add_argument("-p", "--preset", help="config preset: paper | default | rainbow | pqn (default: default)")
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
    p.add_argument("--seeds", type=positive_int, help="independent seeds, vmapped (default 8)")
    p.add_argument("--seed", type=integer, help="base seed (default 0)")
    p.add_argument("-o", "--out", help="run folder (default runs/ALGORITHM-MAP-HASH)")
    p.add_argument(
        "--chunk-rows", type=positive_int, help="metrics rows per chunk / checkpoint (default: about 8 chunks)"
    )
    p.add_argument("--resume", action="store_true", help="continue from the newest good checkpoint in OUT")
    p.add_argument("--logdir", help="also write TensorBoard event files (and metrics.csv) here")
    p.add_argument(
        "--stop-when-solved",
        type=positive_int,
        metavar="K",
        help="stop once every seed's greedy path from the start was BFS-optimal for K rows running"
        " (total_steps stays the cap)",
    )
    p.add_argument(
        "--stop-every-cell", action="store_true", help="with --stop-when-solved: also optimal from every free cell"
    )
    p.add_argument(
        "--devices",
        type=positive_int,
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
    add_scene_args(p)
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
    add_scene_args(p)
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
