"""Seeds across processes and hosts with JAX's own multi-process runtime.

Each process trains its contiguous share of the seeds (with exactly the keys a single
process would use for them), then the shares are gathered with
``jax.experimental.multihost_utils.process_allgather`` so that every process holds the
whole result; process 0 writes it to one file.

Coordinator settings come from the usual variables (``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``); with none set, everything runs in this process.
Two processes on one machine::

    JAX_COORDINATOR_ADDRESS=localhost:12355 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \\
        python -m jaxplan.training.distributed --seeds 64 --out results/multihost &
    JAX_COORDINATOR_ADDRESS=localhost:12355 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \\
        python -m jaxplan.training.distributed --seeds 64 --out results/multihost
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxplan.config import Config
from jaxplan.presets import preset
from jaxplan.training.checkpoint import keys_to_data
from jaxplan.training.driver import train
from jaxplan.training.files import atomic_path, atomic_write
from jaxplan.training.lanes import seed_keys
from jaxplan.training.state import TrainResult

ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def maybe_initialize() -> bool:
    """``jax.distributed.initialize()`` when the coordinator variables are set; True if it ran."""
    present = [v for v in ENV_VARS if os.environ.get(v)]
    if not present:
        return False
    missing = [v for v in ENV_VARS if not os.environ.get(v)]
    if missing:
        raise ValueError(f"{missing[0]}: unset while {present[0]} is set; rule: set all of {', '.join(ENV_VARS)}")
    jax.distributed.initialize(
        coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
        num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
        process_id=int(os.environ["JAX_PROCESS_ID"]),
    )
    return True


def process_share(seeds: int, process_id: int, num_processes: int) -> tuple[int, int]:
    """The half-open range of seed indices that process ``process_id`` trains.

    Shares are ceil(seeds / num_processes) long (the last ones shorter or empty).
    """
    per = -(-seeds // num_processes)
    start = min(seeds, process_id * per)
    return start, min(seeds, start + per)


def train_multiprocess(config: Config, seeds: int, seed: int = 0) -> TrainResult:
    """Train ``seeds`` runs shared out over ``jax.process_count()`` processes; every process
    returns the whole gathered result (leading axis ``seeds``), equal to a one-process run's
    integer trajectories (floats may differ in the last bits: vmap batch sizes differ)."""
    n_proc, pid = jax.process_count(), jax.process_index()
    keys = seed_keys(seed, seeds)
    if n_proc == 1:
        return train(config, seeds=seeds, keys=keys)
    per = -(-seeds // n_proc)
    start, _ = process_share(seeds, pid, n_proc)
    local = np.arange(start, start + per) % seeds  # pad a short share with repeats; dropped below
    result = train(config, seeds=per, keys=keys[local])
    from jax.experimental import multihost_utils

    host = jax.tree.map(np.asarray, keys_to_data(result))  # typed keys as key data: gatherable, savable
    gathered = multihost_utils.process_allgather(host, tiled=True)
    return jax.tree.map(lambda x: np.asarray(x)[:seeds], gathered)


def save_result(result: TrainResult, path: Path) -> None:
    """Write the metrics and the final evaluation to one ``.npz`` (atomically)."""
    arrays: dict[str, Any] = {f"metrics.{k}": np.asarray(v) for k, v in result.metrics._asdict().items()}
    arrays.update({f"evaluation.{k}": np.asarray(v) for k, v in result.evaluation._asdict().items()})
    arrays["q_table"] = np.asarray(result.q_table)
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m jaxplan.training.distributed`` flags."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algorithm", default="double_dueling")
    parser.add_argument("--preset", default="paper", choices=["paper", "default"])
    parser.add_argument("--map", default="paper-5x5")
    parser.add_argument("--seeds", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="override total_steps")
    parser.add_argument("--out", default="results/multihost")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        maybe_initialize()  # before anything touches the XLA backend
        overrides = {"map": args.map} | ({"total_steps": args.steps} if args.steps else {})
        config = preset(args.algorithm, args.preset, **overrides)
        if args.seeds <= 0:
            raise ValueError(f"seeds: {args.seeds}; rule: a positive number of seeds")
    except ValueError as err:
        print(f"jaxplan.distributed: error: {err}".splitlines()[0], file=sys.stderr)
        return 2
    result = train_multiprocess(config, args.seeds, args.seed)
    if jax.process_index() == 0:
        out = Path(args.out)
        save_result(result, out / "result.npz")
        summary = {
            "processes": jax.process_count(),
            "seeds": args.seeds,
            "success": float(np.mean(result.evaluation.success)),
            "optimal": float(np.mean(result.evaluation.optimal)),
            "config": config.to_dict(),
        }
        atomic_write(out / "summary.json", json.dumps(summary, indent=2))
        print(json.dumps({k: summary[k] for k in ("processes", "seeds", "success", "optimal")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
