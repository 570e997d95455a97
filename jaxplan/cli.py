"""The ``jaxplan`` command line: train, evaluate, compare, sweep, render, view, presets.

Examples::

    jaxplan train --algorithm dqn --preset paper --map paper-5x5 --seeds 8 --out runs/dqn
    jaxplan train --set lr=3e-4 --set hidden=64,64 --set total_steps=50000
    jaxplan train --config my.json --resume --out runs/long
    jaxplan train --resume --out runs/dqn          # continue (or re-summarise) a run
    jaxplan evaluate runs/dqn --map tutorial-4x4   # needs a map of the model's shape
    jaxplan presets

Errors in what was asked for (an unknown ``--set`` key, a value of the wrong type, a value
the config rejects, a bad map) are one line on stderr, ``jaxplan: error: <field>: ...``, exit
status 2. JAX is imported only by the commands that need it, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import json
import subprocess
import sys
import time
import typing
from pathlib import Path

PROG = "jaxplan"
REPO_ROOT = Path(__file__).resolve().parents[1]
COMPARE_SCRIPT = REPO_ROOT / "experiments" / "compare.py"


class CLIError(Exception):
    """A one-line user error (exit status ``code``)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def _one_line(message: str) -> str:
    """Collapse a (maybe multi-problem) message into one line."""
    lines = [line.strip().removeprefix("- ").strip() for line in str(message).splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].endswith("problems:"):
        lines = lines[1:]
    return " | ".join(lines)


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (raised, then printed by ``main``)."""

    def error(self, message):
        raise CLIError(f"{message} (see '{self.prog} --help')")


# --------------------------------------------------------------------------- config building


def _field_types() -> dict[str, typing.Any]:
    from jaxplan.agents.config import Config

    return typing.get_type_hints(Config)


def parse_value(key: str, text: str, kind) -> typing.Any:
    """``text`` as a value of the Config field type ``kind`` (int, float, str, bool, tuple of ints)."""
    origin = typing.get_origin(kind)
    text = text.strip()
    if kind is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise CLIError(f"{key}: {text!r} is not a boolean; rule: true or false")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            pass
        try:
            value = float(text)
        except ValueError:
            raise CLIError(f"{key}: {text!r} is not an integer; e.g. --set {key}=1000") from None
        if not value.is_integer():
            raise CLIError(f"{key}: {text!r} is not an integer; e.g. --set {key}={int(value)}")
        return int(value)
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise CLIError(f"{key}: {text!r} is not a number; e.g. --set {key}=3e-4") from None
    if origin is tuple:
        inner = text.strip("()[] ")
        if inner.lower() in ("", "none"):
            return ()
        try:
            return tuple(int(part) for part in inner.replace(" ", ",").split(",") if part)
        except ValueError:
            raise CLIError(f"{key}: {text!r} is not a list of integers; e.g. --set {key}=64,64") from None
    return text


def parse_sets(items: list[str]) -> dict[str, typing.Any]:
    """``['lr=3e-4', 'hidden=64,64']`` -> typed overrides; unknown keys and bad values raise ``CLIError``."""
    types = _field_types()
    out: dict[str, typing.Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise CLIError(f"--set: {item!r} is not key=value; e.g. --set lr=3e-4")
        _check_key(key, types)
        out[key] = parse_value(key, text, types[key])
    return out


def _check_key(key: str, types: dict) -> None:
    if key not in types:
        close = difflib.get_close_matches(key, list(types), n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise CLIError(f"{key}: unknown config key{hint} (keys: {', '.join(types)})")


def _read_config_file(path: str) -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise CLIError(f"config: cannot read {path!r} ({e.strerror or e})") from None
    try:
        if p.suffix.lower() == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                raise CLIError("config: TOML needs Python 3.11+; use a JSON file") from None
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except (ValueError, TypeError) as e:
        raise CLIError(f"config: {path!r} is not valid {p.suffix.lstrip('.').upper() or 'JSON'} ({e})") from None
    if isinstance(data, dict) and isinstance(data.get("config"), dict):  # a run's config.json
        data = data["config"]
    if not isinstance(data, dict):
        raise CLIError(f"config: {path!r} must hold an object of config fields")
    types = _field_types()
    out = {}
    for key, value in data.items():
        _check_key(key, types)
        kind = types[key]
        if typing.get_origin(kind) is tuple and isinstance(value, list):
            value = tuple(value)
        elif isinstance(value, str) and kind is not str:  # "3e-4", "64,64" in a file: typed like --set
            value = parse_value(key, value, kind)
        out[key] = value
    return out


def build_config(
    algorithm: str | None = None,
    preset_name: str | None = None,
    map_name: str | None = None,
    config_file: str | None = None,
    sets: list[str] | None = None,
):
    """A ``Config``: the preset (default ``default``) for the algorithm, then the file's fields,
    then ``--map``, then ``--set`` overrides. Problems raise one-line ``CLIError``."""
    from jaxplan.agents.config import preset

    fields = _read_config_file(config_file) if config_file else {}
    file_algorithm = fields.pop("algorithm", None)
    overrides = dict(fields)
    if map_name is not None:
        overrides["map"] = map_name
    overrides.update(parse_sets(sets or []))
    set_algorithm = overrides.pop("algorithm", None)
    algorithm = set_algorithm or algorithm or file_algorithm or "double_dueling"
    try:
        return preset(algorithm, preset_name or "default", **overrides)
    except (ValueError, TypeError) as e:
        raise CLIError(_one_line(str(e))) from None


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

    from jaxplan import checkpoint

    out = args.out
    if out is None:
        digest = checkpoint.spec_hash(checkpoint.run_spec(config, seeds, seed))[:8]
        out = str(Path("runs") / f"{config.algorithm}-{_map_label(config)}-{digest}")
    try:
        checkpoint.check_out_dir(out, checkpoint.run_spec(config, seeds, seed), args.resume)
    except checkpoint.CheckpointError as e:
        raise CLIError(_one_line(str(e))) from None
    steps = config.learning_starts + config.num_rows * config.log_every
    if not args.quiet:
        print(
            f"{PROG} train: {config.algorithm} on {_map_label(config)}, {seeds} seeds x {steps} env steps"
            f" ({config.num_rows} rows) -> {out}",
            file=sys.stderr,
        )
    t0 = time.perf_counter()

    def progress(p):
        if args.quiet:
            return
        import numpy as np

        if p.rows_done - p.metrics.loss.shape[1] == p.resumed_from and p.resumed_from:
            print(f"  resumed from row {p.resumed_from}", file=sys.stderr)
        loss = np.nanmean(p.metrics.loss[:, -1])
        opt = int(np.asarray(p.metrics.greedy_optimal[:, -1]).sum())
        print(
            f"  row {p.rows_done}/{p.num_rows}  env steps {config.learning_starts + p.rows_done * config.log_every}"
            f"  loss {loss:.4g}  greedy optimal {opt}/{seeds}  [{time.perf_counter() - t0:.1f} s]",
            file=sys.stderr,
        )

    try:
        result = checkpoint.train_chunked(
            config, seeds, seed, out_dir=out, chunk_rows=args.chunk_rows, resume=args.resume, callback=progress
        )
    except checkpoint.CheckpointError as e:
        raise CLIError(_one_line(str(e))) from None
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; continue with: {PROG} train --resume --out {out}", file=sys.stderr)
        return 130
    elapsed = time.perf_counter() - t0
    print(train_summary(config, result, seeds, out, elapsed))
    return 0


def train_summary(config, result, seeds: int, out: str | None = None, elapsed: float | None = None) -> str:
    """The one-screen summary of a ``TrainResult``."""
    import numpy as np

    ev, m = result.evaluation, result.metrics
    steps = config.learning_starts + config.num_rows * config.log_every
    head = f"{config.algorithm} on {_map_label(config)} ({seeds} seeds, {steps} env steps"
    head += f", {elapsed:.1f} s)" if elapsed is not None else ")"
    v_start = np.asarray(m.q_start[:, -1]) - np.asarray(m.bias_start[:, -1])
    lines = [
        head,
        f"  greedy path from the start   success {_count(ev.success)}, optimal {_count(ev.optimal)}",
        f"  greedy from every free cell  success {_fmt(ev.success_all, 3)}",
        f"                               optimal {_fmt(ev.optimal_all, 3)}",
        f"  final loss                   {_fmt(m.loss[:, -1])}",
        f"  bias max_a Q - V* at start   {_fmt(m.bias_start[:, -1], sign='+')}"
        + ("" if config.random_maps else f"   (V*(start) = {float(v_start[0]):.4g})"),
        f"  bias averaged over cells     {_fmt(m.bias_mean[:, -1], sign='+')}",
        f"  episode success (last row)   {_fmt(m.success_rate[:, -1], 3)}",
    ]
    if out is not None:
        lines.append(f"  saved {out}/model.msgpack, config.json, checkpoints/")
        lines.append(f"  next: {PROG} evaluate {out}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- evaluate


def cmd_evaluate(args) -> int:
    import numpy as np

    from jaxplan import checkpoint
    from jaxplan.env import make_params

    try:
        run = checkpoint.load_run(args.model)
    except checkpoint.CheckpointError as e:
        raise CLIError(_one_line(str(e))) from None
    config, state = run.config, run.state
    env_params = None
    label = _map_label(config)
    if args.map is not None:
        try:
            env_params = make_params(args.map, config.max_steps)
        except ValueError as e:
            raise CLIError(_one_line(str(e))) from None
        label = args.map if "\n" not in args.map else "custom"
    try:
        ev, _ = checkpoint.evaluate_model(config, state, env_params)
    except checkpoint.CheckpointError as e:
        raise CLIError(_one_line(str(e))) from None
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
    columns = [
        ("success", "success", 7),
        ("optimal", "optimal", 7),
        ("hit_hazard", "hazard", 6),
        ("length", "length", 6),
        ("length_ratio", "ratio", 5),
        ("success_all", "success_all", 11),
        ("optimal_all", "optimal_all", 11),
        ("hazard_all", "hazard_all", 10),
    ]
    print(" seed" + "".join(f"  {title:>{width}}" for _, title, width in columns))
    for i in range(seeds):
        print(f" {i:4d}" + "".join(f"  {_cell(ev[name][i]):>{width}}" for name, _, width in columns))
    means = {name: _column_mean(ev[name]) for name, _, _ in columns}
    print(" mean" + "".join(f"  {means[name]:>{width}}" for name, _, width in columns))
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
    from jaxplan.agents.config import ALGORITHMS, ALIASES, PRESETS, field_names, preset
    from jaxplan.env import PRESETS as MAPS
    from jaxplan.env import get_map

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


# --------------------------------------------------------------------------- pass-through commands


def run_compare(argv: list[str]) -> int:
    """Run ``experiments/compare.py`` (from the source tree) with ``argv``."""
    if not COMPARE_SCRIPT.is_file():
        raise CLIError(f"compare: {COMPARE_SCRIPT} not found; it ships with the source tree (use a git checkout)", 1)
    try:
        return subprocess.call([sys.executable, str(COMPARE_SCRIPT), *argv])
    except KeyboardInterrupt:
        return 130


def _module_main(module: str, attr: str, command: str):
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            raise CLIError(f"{command}: {module} is not available in this install", 1) from None
        raise CLIError(f"{command}: {module} needs a module that is not installed ({e.name})", 1) from None
    fn = getattr(mod, attr, None)
    if not callable(fn):
        raise CLIError(f"{command}: {module}.{attr} does not exist yet", 1)
    return fn


def _call_main(fn, argv: list[str]) -> int:
    try:
        rc = fn(argv)
    except SystemExit as e:
        rc = e.code
    except KeyboardInterrupt:
        return 130
    if rc is None:
        return 0
    return rc if isinstance(rc, int) else 1


def run_sweep(argv: list[str]) -> int:
    """``jaxplan.sweep.main(argv)``."""
    return _call_main(_module_main("jaxplan.sweep", "main", "sweep"), argv)


def run_render(argv: list[str]) -> int:
    """``jaxplan.render.main(argv)``."""
    return _call_main(_module_main("jaxplan.render", "main", "render"), argv)


def run_view(argv: list[str]) -> int:
    """``jaxplan.render.view_main(argv)``."""
    return _call_main(_module_main("jaxplan.render", "view_main", "view"), argv)


PASSTHROUGH = {
    "compare": (run_compare, "experiments/compare.py", "the paper comparison (DQN vs the improved DQN)"),
    "sweep": (run_sweep, "jaxplan.sweep.main", "a multi-seed sweep over algorithms x maps x settings"),
    "render": (run_render, "jaxplan.render.main", "PNG / GIF of a map, a greedy path and the learned Q"),
    "view": (run_view, "jaxplan.render.view_main", "a live Tk window animating a trained agent"),
}


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Grid-world path planning with DQN, Double DQN and Dueling DQN in JAX.",
        epilog=f"'{PROG} COMMAND --help' describes each command.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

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
    p.add_argument(
        "-c", "--config", metavar="FILE", help="JSON (or TOML) file of config fields, or a run's config.json"
    )
    p.add_argument("--seeds", type=_positive_int, help="independent seeds, vmapped (default 8)")
    p.add_argument("--seed", type=_int, help="base seed (default 0)")
    p.add_argument("-o", "--out", help="run folder (default runs/ALGORITHM-MAP-HASH)")
    p.add_argument(
        "--chunk-rows", type=_positive_int, help="metrics rows per chunk / checkpoint (default: about 8 chunks)"
    )
    p.add_argument("--resume", action="store_true", help="continue from the newest good checkpoint in OUT")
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

    for name, (_, target, text) in PASSTHROUGH.items():
        p = sub.add_parser(
            name,
            help=text,
            description=f"{text[0].upper()}{text[1:]}: runs {target} with every argument after '{name}'. "
            f"'{PROG} {name} -- --help' shows its own options.",
        )
        p.add_argument("args", nargs=argparse.REMAINDER, help=f"arguments for {target}")
    return parser


def _version() -> str:
    try:
        from jaxplan import __version__

        return __version__
    except ImportError:  # pragma: no cover
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in PASSTHROUGH and argv[1:] not in (["-h"], ["--help"]):
            rest = argv[1:]
            if rest[:1] == ["--"]:
                rest = rest[1:]
            return PASSTHROUGH[argv[0]][0](rest)
        args = build_parser().parse_args(argv)
        return args.func(args)
    except CLIError as e:
        print(f"{PROG}: error: {_one_line(str(e))}", file=sys.stderr)
        return e.code


if __name__ == "__main__":
    sys.exit(main())
