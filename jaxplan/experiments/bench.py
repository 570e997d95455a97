"""Benchmark the fused trainer against the machine's ceiling and two per-step loops.

    python experiments/bench.py [--steps N] [--repeats R] [--out results/bench] [--only NAME ...]

Every workload runs in its own subprocess (so peak resident memory is its own) and prints
compile time (split into trace + lowering and XLA; ``cache-warm`` rows compile again from a
persistent cache filled by a first process), median run time over ``--repeats``, aggregate env
steps/s, gradient updates/s and peak RSS. Figures are also given as ratios to two baselines of
the same run, quote those (these machines are shared and noisy): the per-step loop of jitted
jaxplan pieces driven by Python (``x loop``) and a plain NumPy per-step DQN like the
tutorial's (``x numpy``, ``numpy_dqn``). ``gemm`` rows measure the machine's fp32 matrix
multiply rate; rows of MLP configs carry the useful FLOPs per env step (``useful_flops``) and
the fraction of that rate they reach.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from jaxplan.agents.networks import PLAIN_DUELING_ENV, VIN_REFERENCE_ENV
from jaxplan.config import Config
from jaxplan.env import GridWorld, observation_shape
from jaxplan.env.random_maps import random_map_shape
from jaxplan.experiments.generalize_setup import Settings, training_config
from jaxplan.presets import PRESETS, preset
from jaxplan.training import lanes, loop
from jaxplan.training.driver import loop_program
from jaxplan.training.exported import NO_EXECUTABLES_ENV, PACKAGE
from jaxplan.training.files import atomic_write
from jaxplan.training.runtime import default_device_count, use_compilation_cache, use_cpu_devices
from jaxplan.training.xla import XLA_DEFAULTS_ENV, compile_events, compiler_options

THREEFRY = "threefry2x32"  # JAX's default PRNG implementation
AUTO = 0  # the device count of the entry points' default (``runtime.default_device_count()``)
H64 = "paper-h64"  # the paper preset with the default preset's 64x64 hidden layers
DUELING = "paper-dueling"  # the paper preset's Dueling DQN (the comparison's improved head)
IMPROVED = "default-improved"  # the default preset's Double + Dueling DQN (the CLI's default algorithm)
GENERALIZE = "generalize-dqn"  # ``make generalize``'s DQN on random 8x8 maps (max-propagation network)
VIN = "generalize-vin"  # the same cell with the value iteration network (``--network vin``)
PQN_PAPER, PQN_REJAX = "pqn-paper", "pqn-offset"  # PQN with the paper preset's learner; on offset features
WORKLOADS = (
    # name, kind, preset, map, seeds, CPU devices (1: JAX's default; 2: one XLA device per core;
    # AUTO: the CLI's default) [, PRNG implementation (``jax_default_prng_impl``; default THREEFRY)]
    # kinds: train (the driver's one-shot program), pure (``jax.jit(jax.vmap(make_train(c)))``),
    # cached (train, compiled from a warm persistent cache), stored (cached, and traced programs
    # and their executables kept too: ``training.exported``, what the entry points do), traced
    # (stored without executables: ``$JAXPLAN_NO_EXECUTABLES``), stored-edit-edge / -core (stored,
    # with a file of a copy of the package edited between the two processes: ``EDITED``),
    # reference (train with the value iteration network's plain steps: ``$JAXPLAN_VIN_REFERENCE``),
    # plain-dueling (train with the dueling head's ``jnp.mean`` and autodiff:
    # ``$JAXPLAN_PLAIN_DUELING``), xla-defaults (train compiled with XLA's default options:
    # ``$JAXPLAN_XLA_DEFAULTS``), a component's (train with ``COMPONENT_KINDS``' fields), env,
    # loop, numpy, gemm, buffer1/4
    *[(f"paper-5x5/paper/{n}", "train", "paper", "paper-5x5", n, 1) for n in (1, 16, 64, 256, 1024)],
    ("paper-5x5/paper/256/pure", "pure", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/xla-defaults", "xla-defaults", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/cache-warm", "cached", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/cache-warm-stored", "stored", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/cache-warm-traced", "traced", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/cache-warm-stored-edit-edge", "stored-edit-edge", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/cache-warm-stored-edit-core", "stored-edit-core", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/paper/256/auto", "train", "paper", "paper-5x5", 256, AUTO),
    *[(f"paper-5x5/paper/{n}/2dev", "train", "paper", "paper-5x5", n, 2) for n in (256, 1024)],
    ("paper-5x5/paper/256/4dev", "train", "paper", "paper-5x5", 256, 4),
    *[(f"paper-5x5/paper/256/{impl}", "train", "paper", "paper-5x5", 256, 1, impl) for impl in ("rbg", "unsafe_rbg")],
    *[(f"paper-5x5/default/{n}", "train", "default", "paper-5x5", n, 1) for n in (1, 64)],
    ("paper-5x5/default/64/auto", "train", "default", "paper-5x5", 64, AUTO),
    (f"paper-5x5/{IMPROVED}/64", "train", IMPROVED, "paper-5x5", 64, 1),
    *[(f"rooms-16x16/default/{n}", "train", "default", "rooms-16x16", n, 1) for n in (1, 64)],
    (f"paper-5x5/{DUELING}/256", "train", DUELING, "paper-5x5", 256, 1),
    (f"paper-5x5/{DUELING}/256/plain-dueling", "plain-dueling", DUELING, "paper-5x5", 256, 1),
    (f"paper-5x5/{H64}/64", "train", H64, "paper-5x5", 64, 1),
    (f"paper-5x5/{H64}/64/auto", "train", H64, "paper-5x5", 64, AUTO),
    # make generalize's default cell (2 seeds on one device; one metrics row of its default length)
    (f"random-8x8/{GENERALIZE}/2", "train", GENERALIZE, "random-8x8", 2, 1),
    (f"random-8x8/{VIN}/2", "train", VIN, "random-8x8", 2, 1),
    (f"random-8x8/{VIN}/2/reference", "reference", VIN, "random-8x8", 2, 1),
    ("gemm/fp32/1", "gemm", "paper", "paper-5x5", 1, 1),
    *[(f"env-only/{n}", "env", "paper", "paper-5x5", n, 1) for n in (1, 64, 256, 1024)],
    *[(f"env-only/{n}/2dev", "env", "paper", "paper-5x5", n, 2) for n in (256, 1024)],
    ("baseline/python-loop/1", "loop", "paper", "paper-5x5", 1, 1),
    ("baseline/numpy-loop/1", "numpy", "paper", "paper-5x5", 1, 1),
    # components (issue: which improvement helps): each on, beside its off row above
    ("paper-5x5/paper/256/n-step-3", "n-step-3", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/default/64/n-step-3", "n-step-3", "default", "paper-5x5", 64, 1),
    ("paper-5x5/paper/256/prioritized", "prioritized", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/default/64/prioritized", "prioritized", "default", "paper-5x5", 64, 1),
    ("paper-5x5/paper/256/c51", "c51", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/default/64/c51", "c51", "default", "paper-5x5", 64, 1),
    ("paper-5x5/paper/256/noisy", "noisy", "paper", "paper-5x5", 256, 1),
    ("paper-5x5/default/64/noisy", "noisy", "default", "paper-5x5", 64, 1),
    ("paper-5x5/default/64/rainbow", "rainbow", "default", "paper-5x5", 64, 1),
    # PQN: the preset, the paper's learner (beside paper/256), rejax's PQN beside its workload in jaxplan
    *[(f"paper-5x5/pqn/{n}", "train", "pqn", "paper-5x5", n, 1) for n in (64, 256)],
    (f"paper-5x5/{PQN_PAPER}/256", "train", PQN_PAPER, "paper-5x5", 256, 1),
    (f"paper-5x5/{PQN_REJAX}/256", "train", PQN_REJAX, "paper-5x5", 256, 1),
    (f"paper-5x5/{PQN_REJAX}/256/rejax", "rejax", PQN_REJAX, "paper-5x5", 256, 1),
    ("buffer/paper/64/x1", "buffer1", "paper", "paper-5x5", 64, 1),
    ("buffer/paper/64/x4", "buffer4", "paper", "paper-5x5", 64, 1),
)


# stored-edit-*: the file of the package edited (a comment appended) after the first process:
# one no trainer runs (the store keeps its entries) and one every trainer runs (they miss).
EDITED = {"stored-edit-edge": "report/plotting.py", "stored-edit-core": "training/loop.py"}
# Kinds that train with a component on: the config fields they set (the off rows are ``train``).
COMPONENT_KINDS = {
    "n-step-3": {"n_step": 3},
    "prioritized": {"prioritized": True},
    "c51": {"distributional": True},
    "noisy": {"noisy": True},
    "rainbow": {"n_step": 3, "prioritized": True, "distributional": True, "noisy": True},  # the preset's
}
WARM_KINDS = ("cached", "stored", "traced", *EDITED)  # a first process fills a fresh cache; the second is timed

NAME_WIDTH = max(len(w[0]) for w in WORKLOADS)  # characters of the workload column


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def useful_flops_per_step(config: Config) -> float | None:
    """Multiply-add FLOPs (2 per weight per sample) an MLP config needs per env step, None for
    other networks: the acting forward pass on one observation, and per update (one every
    ``train_freq`` steps) the forward pass on the batch, its backward pass (twice the forward:
    input and weight gradients), the target network on the next observations and, for the
    Double target, the online network on them too."""
    if config.network != "mlp" or config.pqn:  # PQN's updates are counted differently
        return None
    sizes = (math.prod(observation_shape(config.obs_mode, config.map_shape)), *config.hidden, 4)
    forward = sum(2 * i * o for i, o in zip(sizes[:-1], sizes[1:], strict=True))  # per sample
    if config.dueling:
        forward += 2 * sizes[-2] * 1  # the value head beside the advantage head
    per_update = config.batch_size * forward * (1 + 2 + 1 + int(config.double))
    return forward + per_update / config.train_freq


def median_seconds(make: Callable[[int], Callable[[], object]], repeats: int) -> float:
    """Median wall time of ``make(r)()`` over repeats ``r = 0..repeats-1``; ``make(r)`` (inputs,
    keys) runs outside the timing, the call inside it up to ``jax.block_until_ready``."""
    times = []
    for r in range(repeats):
        thunk = make(r)
        t0 = time.perf_counter()
        jax.block_until_ready(thunk())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def gemm_rate(size: int = 512, repeats: int = 5) -> dict:
    """fp32 GEMM rate of one XLA CPU device (``jnp.dot`` of two size x size matrices) and of NumPy."""
    a = jax.random.normal(jax.random.key(0), (size, size), jax.numpy.float32)
    dot = jax.jit(jax.numpy.dot)
    jax.block_until_ready(dot(a, a))
    an = np.asarray(a)
    flops = 2 * size**3
    jax_s = median_seconds(lambda _: lambda: dot(a, a), repeats)
    numpy_s = median_seconds(lambda _: lambda: an @ an, repeats)
    return dict(jax_gflops=flops / jax_s / 1e9, numpy_gflops=flops / numpy_s / 1e9)


def bench_config(preset_name: str, map_name: str, **overrides) -> Config:
    if preset_name == H64:
        return preset("dqn", "paper", map=map_name, hidden=(64, 64), **overrides)
    if preset_name == DUELING:
        return preset("dueling", "paper", map=map_name, **overrides)
    if preset_name == IMPROVED:
        return preset("double_dueling", "default", map=map_name, **overrides)
    if preset_name in (GENERALIZE, VIN):
        settings = Settings(network="vin") if preset_name == VIN else Settings()
        return dataclasses.replace(training_config("dqn", random_map_shape(map_name), settings), **overrides)
    if preset_name == PQN_PAPER:
        learner = ("obs_mode", "hidden", "init", "loss", "optimizer", "lr", "discount", "eps_start", "eps_end")
        paper = {k: PRESETS["paper"][k] for k in (*learner, "eps_decay_steps", "max_grad_norm")}
        return preset("dqn", "pqn", map=map_name, **(paper | overrides))
    if preset_name == PQN_REJAX:
        return preset("dqn", "pqn", map=map_name, **({"obs_mode": "offset", "exploring_starts": False} | overrides))
    return preset("dqn", preset_name, map=map_name, **overrides)


def run_one(
    kind: str, preset_name: str, map_name: str, seeds: int, steps: int, repeats: int, devices: int, prng: str = THREEFRY
) -> dict:
    """Time one workload in this process (called in a subprocess)."""
    devices = devices or default_device_count()
    use_cpu_devices(devices)  # before any JAX work
    if kind == "reference":  # read when the network is made, below
        os.environ[VIN_REFERENCE_ENV] = "1"
        kind = "train"
    if kind == "plain-dueling":  # read when the network is traced, below
        os.environ[PLAIN_DUELING_ENV] = "1"
        kind = "train"
    if kind == "xla-defaults":  # read when the program is made, below
        os.environ[XLA_DEFAULTS_ENV] = "1"
        kind = "train"
    if kind == "traced":  # read when a program is stored and loaded, below
        os.environ[NO_EXECUTABLES_ENV] = "1"
        kind = "stored"
    if kind in EDITED:  # the package's copy was edited between the processes (``main``)
        kind = "stored"
    if kind == "stored":  # the entry points' settings: the persistent cache and the store beside it
        use_compilation_cache(os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_default_prng_impl", prng)  # every key below (seed_keys) uses it

    overrides = {}
    base = bench_config(preset_name, map_name)
    prefill = 0 if base.pqn else base.learning_starts  # PQN has no prefill
    learn = max(base.log_every, (steps - prefill) // base.log_every * base.log_every)
    overrides["total_steps"] = prefill + learn
    if kind == "buffer4":
        overrides["buffer_size"] = base.buffer_size * 4
    if kind in COMPONENT_KINDS:
        overrides.update(COMPONENT_KINDS[kind])
        kind = "train"
    config = bench_config(preset_name, map_name, **overrides)
    total = config.total_steps
    mesh = lanes.resolve_devices(devices)

    if kind == "gemm":
        rate = gemm_rate()
        return dict(compile_s=0.0, run_s=1.0, env_steps=0, updates=0, **rate)

    if kind == "numpy":  # the tutorial's way: NumPy and Python, one env step at a time
        from jaxplan.experiments.numpy_dqn import NumpyDQN

        n = min(total, 20_000)
        run_s = median_seconds(lambda r: functools.partial(NumpyDQN(config, seed=r).run, n), repeats)
        updates = (n - config.learning_starts) // config.train_freq
        return dict(compile_s=0.0, run_s=run_s, env_steps=n, updates=updates)

    if kind == "loop":  # jitted jaxplan pieces driven by Python, one env step at a time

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
        carry = [state]  # each repeat continues from the last

        def steps():
            state = carry[0]
            for i in range(n):
                state, _ = act(state)
                if (i + 1) % config.train_freq == 0:
                    state, _ = learn_fn(state)
            carry[0] = state
            return state

        run_s = median_seconds(lambda _: steps, repeats)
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

        fn = lanes.shard_seeds(jax.vmap(rollout), mesh, num_args=2)
        _, env_batch = lanes.batch_inputs(config, seeds)
        keys = lanes.seed_keys(0, seeds)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(keys, env_batch))
        compile_s = time.perf_counter() - t0
        run_s = median_seconds(lambda r: functools.partial(fn, lanes.seed_keys(r + 1, seeds), env_batch), repeats)
        return dict(compile_s=compile_s, run_s=run_s, env_steps=seeds * total, updates=0)

    if kind == "rejax":  # rejax's PQN on the same workload
        from jaxplan.experiments.rejax_pqn import bench_rejax

        return bench_rejax(config, seeds, lambda run: median_seconds(run, repeats))

    hp, ep = lanes.batch_inputs(config, seeds)
    if kind == "pure":  # the README's way to reuse the trainer: defaults closed over, keys only
        fn = jax.jit(jax.vmap(loop.make_train(config)), compiler_options=compiler_options(config))
        args = ()
    else:
        fn = loop_program(config, "train", mesh)  # the driver's one-shot program
        args = (hp, ep)
    keys = lanes.seed_keys(0, seeds)
    t_start = time.perf_counter()
    with compile_events() as events:
        lowered = fn.lower(keys, *args)
        t_lowered = time.perf_counter()
        compiled = lowered.compile()
        t_compiled = time.perf_counter()
    entry = getattr(lowered, "entry", None)  # training.exported's, with the store on
    hits = sum(e["kind"] == "cache_hit" for e in events)
    run_s = median_seconds(lambda r: functools.partial(compiled, lanes.seed_keys(r + 1, seeds), *args), repeats)
    updates = seeds * config.num_rows * config.updates_per_row
    return dict(
        compile_s=t_compiled - t_start,
        trace_s=t_lowered - t_start,
        xla_s=t_compiled - t_lowered,
        run_s=run_s,
        env_steps=seeds * total,
        updates=updates,
        useful_flops=useful_flops_per_step(config),
        devices_used=len(mesh),
        # Where the program came from (a stored executable or traced entry, else traced here)
        # and what XLA did: programs compiled, and loaded from its persistent cache (a lookup
        # that hits is a "compile" event too).
        origin=entry.origin if entry is not None else "traced",
        xla_compiles=sum(e["kind"] == "compile" for e in events) - hits,
        xla_cache_hits=hits,
    )


def _matches(name: str, pattern: str) -> bool:
    """``--only``: a prefix of the workload's name, or with a trailing ``$`` the whole name."""
    return name == pattern[:-1] if pattern.endswith("$") else name.startswith(pattern)


def chosen_workloads(only: list[str] | None) -> list[tuple]:
    """The ``WORKLOADS`` that ``--only`` names (all of them for ``None`` or an empty list)."""
    return [w for w in WORKLOADS if not only or any(_matches(w[0], p) for p in only)]


def build_parser() -> argparse.ArgumentParser:
    """``make bench``'s flags."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_200, help="env steps per seed (default 20200)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the median is reported")
    parser.add_argument("--out", default="results/bench", help="folder for bench.json")
    parser.add_argument(
        "--only", nargs="*", default=None, help="workload name prefixes to run (a name ending in $: that workload only)"
    )
    parser.add_argument("--worker", nargs=6, help=argparse.SUPPRESS)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.steps <= 0 or args.repeats <= 0:
        parser.error("--steps and --repeats must be positive")

    if args.worker:  # inside the subprocess
        kind, preset_name, map_name, seeds, devices, prng = args.worker
        out = run_one(kind, preset_name, map_name, int(seeds), args.steps, args.repeats, int(devices), prng)
        out["peak_rss_mb"] = _peak_rss_mb()
        print(json.dumps(out))
        return 0

    chosen = chosen_workloads(args.only)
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
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
        with tempfile.TemporaryDirectory() as cache:
            cwd = None
            if kind in EDITED:  # both processes import a copy of the package, edited between them
                cwd = Path(cache) / "src"
                shutil.copytree(PACKAGE, cwd / PACKAGE.name, ignore=shutil.ignore_patterns("__pycache__"))
            if kind in WARM_KINDS:
                env |= {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
                subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd)
            if kind in EDITED:
                with open(cwd / PACKAGE.name / EDITED[kind], "a") as f:
                    f.write("\n# an edit: a comment, which changes no program\n")
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd)
        if proc.returncode != 0:
            print(f"{name}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            return 1
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row.update(name=name, kind=kind, seeds=seeds, devices=row.get("devices_used", devices), prng=prng)
        row["steps_per_s"] = row["env_steps"] / row["run_s"]
        row["updates_per_s"] = row["updates"] / row["run_s"]
        rows.append(row)
        if kind == "gemm":
            rate = f"{row['jax_gflops']:>14,.1f} GFLOP/s (numpy {row['numpy_gflops']:.1f})"
            print(f"  {name:{NAME_WIDTH}s} {rate}", flush=True)
        else:
            print(f"  {name:{NAME_WIDTH}s} {row['steps_per_s']:>14,.0f} steps/s", flush=True)

    base = next((r for r in rows if r["kind"] == "loop"), None)
    numpy_base = next((r for r in rows if r["kind"] == "numpy"), None)
    gemm = next((r for r in rows if r["kind"] == "gemm"), None)
    env_ceiling = {(r["seeds"], r["devices"]): r["steps_per_s"] for r in rows if r["kind"] == "env"}
    for r in rows:
        timed = r["kind"] != "gemm"
        r["x_baseline"] = r["steps_per_s"] / base["steps_per_s"] if base and timed else None
        r["x_numpy"] = r["steps_per_s"] / numpy_base["steps_per_s"] if numpy_base and timed else None
        ceiling = env_ceiling.get((r["seeds"], min(r["devices"], 2)))  # 4dev: against the 2-device ceiling
        trainer = r["kind"] in (
            "train",
            "pure",
            *WARM_KINDS,
            *COMPONENT_KINDS,
            "reference",
            "xla-defaults",
            "plain-dueling",
        )
        r["frac_env_ceiling"] = r["steps_per_s"] / ceiling if ceiling and trainer else None
        if r.get("useful_flops"):
            r["useful_gflops"] = r["useful_flops"] * r["steps_per_s"] / 1e9
            r["frac_gemm"] = r["useful_gflops"] / gemm["jax_gflops"] if gemm else None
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
    header = f"{'workload':{NAME_WIDTH}s} {'compile s':>9s} {'trace s':>7s} {'run s':>8s}"
    header += f" {'steps/s':>13s} {'updates/s':>11s}"
    header += f" {'RSS MB':>8s} {'x loop':>8s} {'x numpy':>8s} {'of env':>7s} {'GFLOP/s':>8s} {'of gemm':>7s}"
    print(header)

    def cell(value, fmt: str, width: int) -> str:
        return format(value, fmt) if value is not None else " " * width

    for r in rows:
        if r["kind"] == "gemm":
            print(f"{r['name']:{NAME_WIDTH}s} {'':>9s} {'':>7s} {'':>8s} {'':>13s} {'':>11s} {r['peak_rss_mb']:8.0f}"
                  f" {'':>8s} {'':>8s} {'':>7s} {r['jax_gflops']:8.1f}")  # fmt: skip
            continue
        frac_env = r["frac_env_ceiling"] and 100 * r["frac_env_ceiling"]
        frac_gemm = r.get("frac_gemm") and 100 * r["frac_gemm"]
        print(
            f"{r['name']:{NAME_WIDTH}s} {r['compile_s']:9.2f} {cell(r.get('trace_s'), '7.2f', 7)} {r['run_s']:8.3f}"
            f" {r['steps_per_s']:13,.0f} {r['updates_per_s']:11,.0f} {r['peak_rss_mb']:8.0f}"
            f" {cell(r['x_baseline'], '8.1f', 8)} {cell(r['x_numpy'], '8.1f', 8)} {cell(frac_env, '6.1f', 6)}"
            f"{'%' if frac_env else ' '} {cell(r.get('useful_gflops'), '8.2f', 8)}"
            f" {cell(frac_gemm, '6.1f', 6)}{'%' if frac_gemm else ' '}"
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
