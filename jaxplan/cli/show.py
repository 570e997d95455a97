"""``jaxplan presets``, ``render`` and ``view``: list the maps and presets; draw a policy's
greedy walk on its map as a PNG or GIF, or animate it in a Tk window."""

from __future__ import annotations

import argparse

from jaxplan.cli.common import PROG, CLIError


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


def add_scene_args(p: argparse.ArgumentParser) -> None:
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
