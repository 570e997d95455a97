"""experiments/bench.py end to end on a few short workloads: every kind runs and the table's
ratios are computed against the same run's baseline and ceiling."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from jaxplan.training.runtime import default_device_count

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments" / "bench.py"


@pytest.mark.slow
def test_bench_runs_the_loop_baseline_the_ceiling_and_a_trainer_workload(tmp_path):
    # The 64-wide row at one device for the GEMM fraction; the entry points' device count on the
    # paper network (a second 64-wide program would cost ~9 s of XLA for the same check).
    only = [
        "baseline/",
        "env-only/1$",
        "paper-5x5/paper/1$",
        "gemm/",
        "paper-5x5/paper-h64/64$",
        "paper-5x5/paper/256/auto$",
    ]
    cmd = [sys.executable, str(SCRIPT), "--steps", "1200", "--repeats", "1", "--out", str(tmp_path), "--only", *only]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "bench.json").read_text())
    rows = {r["name"]: r for r in report["workloads"]}
    names = {"baseline/python-loop/1", "baseline/numpy-loop/1", "env-only/1", "paper-5x5/paper/1", "gemm/fp32/1"}
    assert set(rows) == names | {"paper-5x5/paper-h64/64", "paper-5x5/paper/256/auto"}  # what --only chose
    loop_rate, numpy_rate = (rows[f"baseline/{k}-loop/1"]["steps_per_s"] for k in ("python", "numpy"))
    for r in rows.values():
        assert r["peak_rss_mb"] > 0
        if r["kind"] == "gemm":
            assert r["jax_gflops"] > 0 and r["numpy_gflops"] > 0
            continue
        assert r["steps_per_s"] > 0
        assert r["x_baseline"] == pytest.approx(r["steps_per_s"] / loop_rate)
        assert r["x_numpy"] == pytest.approx(r["steps_per_s"] / numpy_rate)
    train = rows["paper-5x5/paper/1"]
    assert train["frac_env_ceiling"] == pytest.approx(train["steps_per_s"] / rows["env-only/1"]["steps_per_s"])
    assert train["updates"] == (1200 - 200) // 5  # prefill 200 steps, then one update per 5 steps
    assert train["compile_s"] == pytest.approx(train["trace_s"] + train["xla_s"])
    h64 = rows["paper-5x5/paper-h64/64"]
    assert h64["frac_gemm"] == pytest.approx(
        h64["useful_flops"] * h64["steps_per_s"] / 1e9 / rows["gemm/fp32/1"]["jax_gflops"]
    )
    assert rows["baseline/numpy-loop/1"]["updates"] == (1200 - 200) // 5
    assert rows["paper-5x5/paper/256/auto"]["devices_used"] == default_device_count()  # the entry points'
    assert list(tmp_path.iterdir()) == [tmp_path / "bench.json"]  # no temporary left behind


def test_only_takes_prefixes_or_whole_names():
    """``--only``: a prefix chooses every workload it starts (``env-only/1`` also ``env-only/1024``),
    a trailing ``$`` the one workload named (``paper/1``, not ``paper/16`` or ``paper/1024``)."""
    from jaxplan.experiments import bench

    def names(*only):
        return [w[0] for w in bench.chosen_workloads(list(only))]

    assert names("env-only/1") == ["env-only/1", "env-only/1024", "env-only/1024/2dev"]
    assert names("env-only/1$", "paper-5x5/paper/1$") == ["paper-5x5/paper/1", "env-only/1"]  # the table's order
    assert names() == names(*[]) == [w[0] for w in bench.WORKLOADS]
    assert names("no-such-row") == []


@pytest.mark.slow
def test_bench_pure_path_and_warm_cache_workloads(tmp_path):
    """The README's pure ``make_train`` path and a compile from a warm persistent cache run: the
    warm compile loads XLA's executable from the cache, the store's traced program skips the
    trace, and its stored executable (what the entry points do) skips the lowering and XLA.
    Read from what each process did (``origin``, XLA's compiles and cache hits), not timed."""
    names = ["pure", "cache-warm", "cache-warm-stored", "cache-warm-traced"]
    only = [f"paper-5x5/paper/256/{n}$" for n in names]
    cmd = [sys.executable, str(SCRIPT), "--steps", "600", "--repeats", "1", "--out", str(tmp_path), "--only", *only]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {r["name"].rsplit("/", 1)[1]: r for r in json.loads((tmp_path / "bench.json").read_text())["workloads"]}
    assert sorted(rows) == sorted(names)
    assert rows["pure"]["steps_per_s"] > 0
    seen = {n: (r["origin"], r["xla_compiles"] > 0, r["xla_cache_hits"] > 0) for n, r in rows.items()}
    assert seen == {
        "pure": ("traced", True, False),  # no persistent cache: traced and compiled
        "cache-warm": ("traced", False, True),  # traced again, XLA's executable from the cache
        "cache-warm-traced": ("entry", False, True),  # the stored trace, XLA's executable from the cache
        "cache-warm-stored": ("executable", False, False),  # the stored executable: neither
    }


# --------------------------------------------------------------------------- the NumPy baseline


@pytest.mark.parametrize("map_name", ["tutorial-4x4", "paper-5x5", "maze-10x10"])
def test_numpy_baseline_env_steps_like_gridworld(map_name):
    """The NumPy loop's env gives GridWorld's observation, reward, termination and truncation on
    random action sequences (walls, hazards, the border and the time limit included)."""
    import jax
    import numpy as np

    from jaxplan.env import GridWorld, make_params
    from jaxplan.experiments.numpy_dqn import GridNP
    from jaxplan.presets import preset

    config = preset("dqn", "paper", map=map_name, max_steps=30)
    params = make_params(map_name, 30)
    env, ref = GridNP(config), GridWorld(obs_mode="offset")
    step = jax.jit(ref.step)
    rng = np.random.default_rng(0)
    obs_np = env.reset()
    obs, state = ref.reset(jax.random.key(0), params)
    ends = 0
    for _ in range(300):
        a = int(rng.integers(4))
        next_np, r_np, term_np, trunc_np = env.step(a)
        obs, state, r, term, trunc, info = step(jax.random.key(0), state, a, params)
        np.testing.assert_array_equal(next_np, np.asarray(info["final_observation"]))
        assert (r_np, term_np, trunc_np) == (float(r), bool(term), bool(trunc))
        if term_np or trunc_np:
            ends += 1
            obs_np = env.reset()
        else:
            obs_np = next_np
        np.testing.assert_array_equal(obs_np, np.asarray(obs))
    assert ends > 0


@pytest.mark.parametrize("algorithm", ["dqn", "double"])
def test_numpy_baseline_gradient_is_jax_grad_of_the_trainers_loss(algorithm):
    """Same weights, same batch: the NumPy loss and its hand-written backward pass equal
    ``jax.value_and_grad(loop.loss)`` (the fused trainer's) for the DQN and Double targets."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxplan.agents.replay import Transition
    from jaxplan.experiments.numpy_dqn import NumpyDQN
    from jaxplan.presets import preset
    from jaxplan.training import loop

    config = preset(algorithm, "paper", map="paper-5x5")
    agent = NumpyDQN(config, seed=3)
    agent.target = [(w + 0.05, b - 0.02) for w, b in agent.params]  # online and target differ
    rng = np.random.default_rng(1)
    n = config.batch_size
    batch = Transition(
        obs=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        action=rng.integers(0, 4, n),
        reward=rng.choice([-1.0, 0.0, 1.0], n).astype(np.float32),
        next_obs=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        terminated=rng.random(n) < 0.3,
    )

    def flax(layers):
        return {"params": {"Dense_0": {"kernel": layers[0][0], "bias": layers[0][1]},
                           "q": {"kernel": layers[1][0], "bias": layers[1][1]}}}  # fmt: skip

    value, grads = agent.loss_and_grads(batch.obs, batch.action, batch.reward, batch.next_obs, batch.terminated)
    jbatch = jax.tree.map(jnp.asarray, batch)
    jvalue, jgrads = jax.value_and_grad(
        lambda p: loop.loss(config, p, flax(agent.target), jbatch, config.hyperparams())
    )(flax(agent.params))
    assert value == pytest.approx(float(jvalue), rel=1e-5)
    for got, want in zip(jax.tree.leaves(flax(grads)), jax.tree.leaves(jgrads), strict=True):
        np.testing.assert_allclose(got, np.asarray(want), rtol=1e-4, atol=1e-6)


def test_numpy_baseline_learns_the_tutorial_maze():
    """The baseline is a working DQN: with the default preset's 64x64 network and epsilon
    annealed from 1, half the seeds or more find the tutorial maze's 4-move path within 6k env
    steps (an untrained network's greedy walk almost never does). Which seeds do depends on
    the CPU's float rounding: seeds 0-3 gave 3 of 4 on the CPU this was written on, 2 of 4
    on an AVX2 AMD EPYC (2026-12-17), where seeds 0-7 gave 5 of 8."""
    from jaxplan.experiments.numpy_dqn import NumpyDQN
    from jaxplan.presets import preset

    config = preset(
        "dqn", "paper", map="tutorial-4x4", hidden=(64, 64), init="default", eps_start=1.0, eps_end=0.05,
        eps_decay_steps=3000, lr=1e-3,
    )  # fmt: skip
    lengths = []
    for seed in range(8):
        agent = NumpyDQN(config, seed=seed)
        agent.run(6000)
        lengths.append(agent.greedy_path_length())
    assert sum(length == 4 for length in lengths) >= 4, lengths


def test_numpy_baseline_refuses_what_it_does_not_implement():
    from jaxplan.experiments.numpy_dqn import NumpyDQN
    from jaxplan.presets import preset

    with pytest.raises(ValueError, match="dueling"):
        NumpyDQN(preset("dueling", "paper", map="paper-5x5"))
    with pytest.raises(ValueError, match="rmsprop"):
        NumpyDQN(preset("dqn", "paper", map="paper-5x5", optimizer="adam"))


def test_useful_flops_counted_by_hand():
    """2 FLOPs per weight per sample. paper (2 -> 10 -> 4): forward 2 * (2*10 + 10*4) = 120; an
    update every 5 steps on 32 samples: forward, backward (2x) and target = 4 passes, 15,360
    FLOPs, 3,072 per step; plus acting: 3,192. Double adds the online pass on s'."""
    from jaxplan.experiments.bench import useful_flops_per_step
    from jaxplan.presets import preset

    assert useful_flops_per_step(preset("dqn", "paper", map="paper-5x5")) == 3192
    assert useful_flops_per_step(preset("double", "paper", map="paper-5x5")) == 120 + 32 * 120 * 5 / 5
    h64 = preset("dqn", "paper", map="paper-5x5", hidden=(64, 64))
    forward = 2 * (2 * 64 + 64 * 64 + 64 * 4)
    assert useful_flops_per_step(h64) == forward + 32 * forward * 4 / 5
    onehot = preset("dqn", "default", map="paper-5x5")  # 25 one-hot inputs -> 64 -> 64 -> 4
    forward = 2 * (25 * 64 + 64 * 64 + 64 * 4)
    passes = 4 + int(onehot.double)
    assert useful_flops_per_step(onehot) == forward + onehot.batch_size * forward * passes / onehot.train_freq
    assert useful_flops_per_step(preset("dqn", "default", map="paper-5x5", network="cnn", obs_mode="grid")) is None


def test_the_generalize_workloads_are_make_generalizes_default_cell():
    import dataclasses

    from jaxplan.config import PLAN_OPTIONS
    from jaxplan.experiments.bench import GENERALIZE, VIN, WORKLOADS, bench_config
    from jaxplan.experiments.generalize_setup import Settings, training_config

    want = training_config("dqn", (8, 8), Settings())
    assert want.network == "mvprop" and bench_config(GENERALIZE, "random-8x8") == want
    assert want.plan_scale_free and want.plan_fixed_point  # the plan options, on in make generalize
    off = {field: False for field in PLAN_OPTIONS}  # mvprop's options: none with the VIN
    assert bench_config(VIN, "random-8x8") == dataclasses.replace(want, network="vin", **off)
    one_row = want.learning_starts + want.log_every  # what the bench runs: one row of the default length
    assert bench_config(GENERALIZE, "random-8x8", total_steps=one_row) == dataclasses.replace(want, total_steps=one_row)
    assert {w[1] for w in WORKLOADS if w[2] == GENERALIZE} == {"train"}
    kinds = {w[1] for w in WORKLOADS if w[2] == VIN}
    assert kinds == {"train", "reference"}  # the fused Bellman steps, and the plain ones they replace


def test_the_improved_workload_is_the_default_preset_of_the_default_algorithm():
    from jaxplan.experiments.bench import IMPROVED, bench_config
    from jaxplan.presets import preset

    got = bench_config(IMPROVED, "paper-5x5", total_steps=5000)
    assert got == preset(name="default", map="paper-5x5", total_steps=5000)  # preset()'s default algorithm
    assert got.double and got.dueling and got.hidden == (64, 64)
