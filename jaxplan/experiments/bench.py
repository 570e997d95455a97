"""Benchmark the fused trainer against the machine's ceiling and a per-step Python loop.

    python experiments/bench.py [--steps N] [--repeats R] [--out results/bench] [--only NAME ...]

Every workload runs in its own subprocess (so peak resident memory is its own) and prints
compile time, median run time over ``--repeats``, aggregate env steps/s, gradient updates/s
and peak RSS. Figures are also given as ratios to the per-step baseline of the same run:
these machines are shared and noisy, so quote the ratios.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax

from jaxplan.config import preset
from jaxplan.env import GridWorld
from jaxplan.training import loop
from jaxplan.training.driver import loop_program, resolve_devices, shard_seeds
from jaxplan.training.files import atomic_write
from jaxplan.training.runtime import use_cpu_devices

THREEFRY = "threefry2x32"  # JAX's default PRNG implementation
WORKLOADS = (
    # name, kind, preset, map, seeds, CPU devices (1: JAX's default; 2: one XLA device per core)
    # [, PRNG implementation (``jax_default_prng_impl``; default THREEFRY)]
    *[(f"paper-5x5/paper/{n}", "train", "paper", "paper-5x5", n, 1) for n in (1, 16, 64, 256, 1024)],
    *[(f"paper-5x5/paper/{n}/2dev", "train", "paper", "paper-5x5", n, 2) for n in (256, 1024)],
    ("paper-5x5/paper/256/4dev", "train", "paper", "paper-5x5", 256, 4),
    *[(f"paper-5x5/paper/256/{impl}", "train", "paper", "paper-5x5", 256, 1, impl) for impl in ("rbg", "unsafe_rbg")],
    *[(f"paper-5x5/default/{n}", "train", "default", "paper-5x5", n, 1) for n in (1, 64)],
    *[(f"rooms-16x16/default/{n}", "train", "default", "rooms-16x16", n, 1) for n in (1, 64)],
    *[(f"env-only/{n}", "env", "paper", "paper-5x5", n, 1) for n in (1, 64, 256, 1024)],
    *[(f"env-only/{n}/2dev", "env", "paper", "paper-5x5", n, 2) for n in (256, 1024)],
    ("baseline/python-loop/1", "loop", "paper", "paper-5x5", 1, 1),
    ("buffer/paper/64/x1", "buffer1", "paper", "paper-5x5", 64, 1),
    ("buffer/paper/64/x4", "buffer4", "paper", "paper-5x5", 64, 1),
)


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_one(
    kind: str, preset_name: str, map_name: str, seeds: int, steps: int, repeats: int, devices: int, prng: str = THREEFRY
) -> dict:
    """Time one workload in this process (called in a subprocess)."""
    use_cpu_devices(devices)  # before any JAX work
    jax.config.update("jax_default_prng_impl", prng)  # every key below (seed_keys) uses it

    overrides = {}
    base = preset("dqn", preset_name, map=map_name)
    learn = max(base.log_every, (steps - base.learning_starts) // base.log_every * base.log_every)
    overrides["total_steps"] = base.learning_starts + learn
    if kind == "buffer4":
        overrides["buffer_size"] = base.buffer_size * 4
    config = preset("dqn", preset_name, map=map_name, **overrides)
    total = config.total_steps
    mesh = resolve_devices(devices)

    if kind == "loop":  # the tutorials' way: jitted pieces driven by Python, one step at a time

        def act_one(state):  # one env step with its own key, as a per-step loop would do it
            key, key_step = jax.random.split(state.key)
            return loop.act(config, state.replace(key=key), jax.random.uniform(key_step, (loop.NOISE_PER_STEP,)))

        act = jax.jit(act_one)
        learn_fn = jax.jit(functools.partial(loop.learn, config))
        init = jax.jit(functools.partial(loop.init, config))
        t0 = time.perf_counter()
        state = jax.block_until_ready(init(jax.random.key(0)))
        state, _ = act(state)
        state, _ = learn_fn(state)
        jax.block_until_ready(state)
        compile_s = time.perf_counter() - t0
        n = min(total, 5_000)  # enough to time a per-step loop
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for i in range(n):
                state, _ = act(state)
                if (i + 1) % config.train_freq == 0:
                    state, _ = learn_fn(state)
            jax.block_until_ready(state)
            times.append(time.perf_counter() - t0)
        run_s = statistics.median(times)
        return dict(compile_s=compile_s, run_s=run_s, env_steps=n, updates=n // config.train_freq)

    if kind == "env":  # the ceiling: the env alone with random actions, no learner
        env = GridWorld(obs_mode=config.obs_mode)

        def rollout(key, params):
            obs, state = env.reset(key, params)

            def step(carry, _):
                state, key = carry
                key, key_a, key_s = jax.random.split(key, 3)
                action = jax.random.randint(key_a, (), 0, 4)
                obs, state, reward, term, trunc, _ = env.step(key_s, state, action, params)
                return (state, key), reward

            (_, _), rewards = jax.lax.scan(step, (state, key), None, length=total)
            return rewards.sum()

        fn = shard_seeds(jax.vmap(rollout), mesh, num_args=2)
        _, env_batch = loop.batch_inputs(config, seeds)
        keys = loop.seed_keys(0, seeds)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(keys, env_batch))
        compile_s = time.perf_counter() - t0
        times = []
        for r in range(repeats):
            keys = loop.seed_keys(r + 1, seeds)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(keys, env_batch))
            times.append(time.perf_counter() - t0)
        return dict(compile_s=compile_s, run_s=statistics.median(times), env_steps=seeds * total, updates=0)

    fn = loop_program(config, "train", mesh)  # the driver's one-shot program
    hp, ep = loop.batch_inputs(config, seeds)
    keys = loop.seed_keys(0, seeds)
    t0 = time.perf_counter()
    compiled = fn.lower(keys, hp, ep).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        keys = loop.seed_keys(r + 1, seeds)
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(keys, hp, ep))
        times.append(time.perf_counter() - t0)
    updates = seeds * config.num_rows * config.updates_per_row
    return dict(compile_s=compile_s, run_s=statistics.median(times), env_steps=seeds * total, updates=updates)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_200, help="env steps per seed (default 20200)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    parser.add_argument("--out", default="results/bench", help="folder for bench.json")
    parser.add_argument("--only", nargs="*", default=None, help="workload name prefixes to run")
    parser.add_argument("--worker", nargs=6, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.steps <= 0 or args.repeats <= 0:
        parser.error("--steps and --repeats must be positive")

    if args.worker:  # inside the subprocess
        kind, preset_name, map_name, seeds, devices, prng = args.worker
        out = run_one(kind, preset_name, map_name, int(seeds), args.steps, args.repeats, int(devices), prng)
        out["peak_rss_mb"] = _peak_rss_mb()
        print(json.dumps(out))
        return 0

    chosen = [w for w in WORKLOADS if not args.only or any(w[0].startswith(p) for p in args.only)]
    if not chosen:
        parser.error(f"--only {args.only} matches no workload; names: {', '.join(w[0] for w in WORKLOADS)}")
    rows = []
    for name, kind, preset_name, map_name, seeds, devices, *rest in chosen:
        prng = rest[0] if rest else THREEFRY
        cmd = [
            sys.executable,
            "-m",
            "jaxplan.experiments.bench",
            "--steps",
            str(args.steps),
            "--repeats",
            str(args.repeats),
        ]
        cmd += ["--worker", kind, preset_name, map_name, str(seeds), str(devices), prng]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{name}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            return 1
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row.update(name=name, kind=kind, seeds=seeds, devices=devices, prng=prng)
        row["steps_per_s"] = row["env_steps"] / row["run_s"]
        row["updates_per_s"] = row["updates"] / row["run_s"]
        rows.append(row)
        print(f"  {name:26s} {row['steps_per_s']:>14,.0f} steps/s", flush=True)

    base = next((r for r in rows if r["kind"] == "loop"), None)
    env_ceiling = {(r["seeds"], r["devices"]): r["steps_per_s"] for r in rows if r["kind"] == "env"}
    for r in rows:
        r["x_baseline"] = r["steps_per_s"] / base["steps_per_s"] if base else None
        ceiling = env_ceiling.get((r["seeds"], min(r["devices"], 2)))  # 4dev: against the 2-device ceiling
        r["frac_env_ceiling"] = r["steps_per_s"] / ceiling if ceiling and r["kind"] == "train" else None
    buf = {r["kind"]: r for r in rows if r["kind"].startswith("buffer")}
    buffer_check = None
    if len(buf) == 2:
        ratio = buf["buffer4"]["run_s"] / buf["buffer1"]["run_s"]
        buffer_check = {"time_ratio_4x_capacity": ratio, "ok": ratio < 1.5}

    meta = {
        "device": str(jax.devices()[0]),
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "steps": args.steps,
        "repeats": args.repeats,
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    header = f"{'workload':26s} {'compile s':>9s} {'run s':>8s} {'steps/s':>13s} {'updates/s':>11s}"
    header += f" {'RSS MB':>8s} {'x loop':>8s} {'of env':>7s}"
    print(header)
    for r in rows:
        xb = f"{r['x_baseline']:8.1f}" if r["x_baseline"] else f"{'':8s}"
        fe = f"{100 * r['frac_env_ceiling']:6.1f}%" if r["frac_env_ceiling"] else f"{'':7s}"
        print(
            f"{r['name']:26s} {r['compile_s']:9.2f} {r['run_s']:8.3f} {r['steps_per_s']:13,.0f}"
            f" {r['updates_per_s']:11,.0f} {r['peak_rss_mb']:8.0f} {xb} {fe}"
        )
    if buffer_check:
        verdict = "ok" if buffer_check["ok"] else "GROWS with capacity"
        print(f"buffer 4x capacity: {buffer_check['time_ratio_4x_capacity']:.2f}x the time ({verdict}; rule < 1.5x)")
    print(f"device {meta['device']} x{meta['device_count']}, jax {meta['jax']}, {meta['cpu_count']} cpus")

    out = Path(args.out)
    atomic_write(
        out / "bench.json", json.dumps({"meta": meta, "workloads": rows, "buffer_check": buffer_check}, indent=2)
    )
    print(f"wrote {out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
