"""Seeds sharded across simulated CPU devices and across two processes on one machine."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxplan.training.distributed import process_share

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = "preset('dqn', 'paper', map='tutorial-4x4', total_steps=1400, log_every=200)"


def _run(code: str, env=None, timeout=400) -> subprocess.CompletedProcess:
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=full_env,
        timeout=timeout,
    )


def test_process_share__covers_every_seed_once():
    for seeds in (1, 5, 6, 64):
        for n in (1, 2, 3, 4):
            ranges = [process_share(seeds, p, n) for p in range(n)]
            covered = [i for a, b in ranges for i in range(a, b)]
            assert covered == list(range(seeds))


SHARDED = f"""
    import jax, numpy as np
    jax.config.update("jax_num_cpu_devices", 4)
    import jaxplan
    from jaxplan import preset
    config = {CONFIG}
    assert jax.device_count() == 4
    a = jaxplan.train(config, seeds=6)              # sharded over 4 devices, padded to 8
    b = jaxplan.train(config, seeds=6)              # the same again
    c = jaxplan.train(config, seeds=6, devices=1)   # one device
    ints = ("episodes", "greedy_length", "env_steps")
    for f in ints:
        assert np.array_equal(getattr(a.metrics, f), getattr(c.metrics, f)), f
        assert np.array_equal(getattr(a.metrics, f), getattr(b.metrics, f)), f
    pa, pb, pc = (jax.tree.leaves(r.state.params) for r in (a, b, c))
    assert all(np.array_equal(x, y) for x, y in zip(pa, pb)), "sharded run not bitwise reproducible"
    diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(pa, pc))
    assert diff < 1e-5, diff
    assert np.array_equal(jax.random.key_data(a.state.key), jax.random.key_data(c.state.key))
    print("ok", diff)
"""


@pytest.mark.slow
def test_train__four_simulated_devices_match_one_device_and_reproduce():
    proc = _run(SHARDED)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok")


RESUME_SHARDED = f"""
    import sys, jax
    jax.config.update("jax_num_cpu_devices", 4)
    import jaxplan
    from jaxplan import preset
    config = {CONFIG}

    def stop(chunk):
        if chunk.rows_done == 4:
            raise KeyboardInterrupt  # killed after its second checkpoint

    try:
        jaxplan.train(config, seeds=6, out_dir=sys.argv[1], chunk_rows=2, loggers=[stop])
    except KeyboardInterrupt:
        pass
    jaxplan.train(config, seeds=6, out_dir=sys.argv[1], chunk_rows=2, resume=True)
"""


@pytest.mark.slow
def test_cli_train_shards_over_four_devices_like_one_and_resumes_sharded(tmp_path):
    """``jaxplan train`` over 4 simulated CPU devices (6 seeds, padded to 8) gives the integers of
    the one-device run and its parameters within float noise (vmap batches differ); a sharded run
    interrupted after its second checkpoint and resumed ends bitwise where the uninterrupted
    sharded run does."""
    from helpers import TINY_PAPER_ARGS, assert_bitwise, subprocess_env

    from jaxplan.training.checkpoint import load_run

    four = subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    args = [sys.executable, "-m", "jaxplan.cli", "train", *TINY_PAPER_ARGS, "--seeds", "6", "--chunk-rows", "2", "-q"]
    runs = {"four": four, "one": subprocess_env()}
    for name, env in runs.items():
        proc = subprocess.run([*args, "--out", str(tmp_path / name)], cwd=ROOT, env=env, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr[-3000:]
    a, c = load_run(tmp_path / "four"), load_run(tmp_path / "one")
    for field in ("episodes", "greedy_length", "env_steps"):
        assert np.array_equal(getattr(a.metrics, field), getattr(c.metrics, field)), field
    pairs = zip(jax_leaves(a), jax_leaves(c), strict=True)
    diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in pairs)
    assert diff < 1e-5, diff
    proc = _run(RESUME_SHARDED.replace("sys.argv[1]", repr(str(tmp_path / "resumed"))))
    assert proc.returncode == 0, proc.stderr[-3000:]
    resumed = load_run(tmp_path / "resumed")
    assert_bitwise(resumed.state, a.state)
    assert_bitwise(resumed.metrics, a.metrics)


def jax_leaves(run):
    import jax

    return jax.tree.leaves(run.state.params)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes__complete_and_match_one_process(tmp_path):
    args = [
        "-m",
        "jaxplan.training.distributed",
        "--algorithm",
        "dqn",
        "--map",
        "tutorial-4x4",
        "--seeds",
        "5",
        "--steps",
        "1400",
    ]
    port = _free_port()
    procs = []
    for pid in (0, 1):
        env = {
            **os.environ,
            "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
            "JAX_NUM_PROCESSES": "2",
            "JAX_PROCESS_ID": str(pid),
        }
        procs.append(
            subprocess.Popen(
                [sys.executable, *args, "--out", str(tmp_path / "two")],
                cwd=ROOT,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    for p in procs:
        out, err = p.communicate(timeout=400)
        assert p.returncode == 0, err[-3000:]
    single_env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    one = subprocess.run(
        [sys.executable, *args, "--out", str(tmp_path / "one")],
        cwd=ROOT,
        env=single_env,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert one.returncode == 0, one.stderr[-3000:]
    two = np.load(tmp_path / "two" / "result.npz")
    ref = np.load(tmp_path / "one" / "result.npz")
    assert two["metrics.episodes"].shape[0] == 5
    for name in ("metrics.episodes", "metrics.greedy_length", "evaluation.length", "evaluation.success"):
        assert np.array_equal(two[name], ref[name]), name
    np.testing.assert_allclose(two["q_table"], ref["q_table"], atol=1e-5)
