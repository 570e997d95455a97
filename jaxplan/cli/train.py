"""``jaxplan train`` and ``jaxplan evaluate``: train seeds of one config (checkpointed,
resumable) and print their summary; evaluate a saved run's greedy policies per seed."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from jaxplan.cli.common import PROG, CLIError, build_config, map_label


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
    from jaxplan.training.loggers import ProgressLogger, folder_loggers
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
    out = args.out or str(Path("runs") / f"{config.algorithm}-{map_label(config)}-{checkpoint.spec_hash(spec)[:8]}")
    try:
        checkpoint.prepare_out_dir(out, spec, args.resume)  # refuse a used or different run before compiling
    except checkpoint.CheckpointError as e:
        raise CLIError(str(e)) from None
    steps = config.prefill + config.num_rows * config.log_every
    if not args.quiet:
        print(
            f"{PROG} train: {config.algorithm} on {map_label(config)}, {seeds} seeds x {steps} env steps"
            f" ({config.num_rows} rows) -> {out}",
            file=sys.stderr,
        )
    loggers = [] if args.quiet else [ProgressLogger("  train")]
    if args.logdir:
        loggers += folder_loggers(args.logdir)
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
    head = f"{config.algorithm} on {map_label(config)} ({seeds} seeds, {steps} env steps"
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
        ev, _ = evaluation.evaluate_seeds(config, state, env_params)
    except ValueError as e:
        raise CLIError(str(e)) from None
    label = map_label(config) if args.map is None else (args.map if "\n" not in args.map else "custom")
    ev = {k: np.asarray(v) for k, v in ev._asdict().items()}
    seeds = ev["success"].shape[0]
    steps = int(np.asarray(state.env_steps)[0])
    if args.json:
        print(json.dumps({k: v.tolist() for k, v in ev.items()}, allow_nan=True))
        return 0
    print(f"model {args.model}: {config.algorithm} trained on {map_label(config)}, {seeds} seeds, {steps} env steps")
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
