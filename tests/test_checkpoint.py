"""Checkpoints and resume: a run killed after its second checkpoint and resumed ends bitwise
equal to an uninterrupted run; a damaged newest checkpoint is skipped; a changed config is
refused; models load back.

One tiny static config (tutorial-4x4, the paper preset, 6 metrics rows of 200 env steps,
3 seeds, chunks of 2 rows) so every test shares the same compiled programs.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from helpers import TINY_PAPER, assert_bitwise, assert_same_result, subprocess_env

from jaxplan import train
from jaxplan.config import Config
from jaxplan.training import checkpoint, driver, evaluation
from jaxplan.training.checkpoint import CheckpointError, CheckpointWarning
from jaxplan.training.files import atomic_write

pytestmark = pytest.mark.xdist_group("checkpoint")

CFG = TINY_PAPER  # 6 rows of 200 env steps
SEEDS = 3
CHUNK = 2
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted chunked run with checkpoints: (result, run folder)."""
    out = tmp_path_factory.mktemp("reference")
    return train(CFG, SEEDS, out_dir=out, chunk_rows=CHUNK), out


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# --------------------------------------------------------------------------- the kill test


KILL_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    import jaxplan
    from jaxplan.config import Config

    config = Config(**json.loads(sys.argv[2]))

    def hold(chunk):
        if chunk.rows_done >= 4:  # a long third chunk: the test kills the process here
            time.sleep(600)

    jaxplan.train(config, int(sys.argv[3]), out_dir=sys.argv[1], chunk_rows=int(sys.argv[4]), loggers=[hold])
    """
)


def test_resume_after_kill_is_bitwise_equal_to_uninterrupted_run(tmp_path, request):
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(out), json.dumps(CFG.to_dict()), str(SEEDS), str(CHUNK)],
        cwd=REPO,
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        reference_result, _ = request.getfixturevalue("reference")  # compiles while the child runs
        second = out / "checkpoints" / "ckpt_000004.json"
        deadline = time.monotonic() + 240
        while not second.exists():
            if proc.poll() is not None:
                pytest.fail(f"the training subprocess exited early ({proc.returncode}): {proc.stderr.read().decode()}")
            if time.monotonic() > deadline:
                pytest.fail("no second checkpoint within 240 s")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / checkpoint.MODEL_FILE).exists()
    assert [rows for rows, _, _ in checkpoint.checkpoint_paths(out / "checkpoints")] == [4, 2]

    seen = []
    resumed = train(CFG, SEEDS, out_dir=out, chunk_rows=CHUNK, resume=True, loggers=[seen.append])
    assert [p.resumed_from for p in seen] == [4] and seen[-1].rows_done == 6
    assert_same_result(resumed, reference_result)
    run = checkpoint.load_run(out)
    config, state = run.config, run.state
    assert config == CFG
    assert_bitwise(state, reference_result.state)


# --------------------------------------------------------------------------- damaged checkpoints


def test_keeps_the_last_two_checkpoints(reference):
    _, out = reference
    ckpts = checkpoint.checkpoint_paths(out / "checkpoints")
    assert [rows for rows, _, _ in ckpts] == [6, 4]
    side = json.loads(ckpts[0][2].read_text())
    assert side["rows_done"] == 6 and side["env_steps"] == CFG.total_steps
    assert side["config_hash"] == checkpoint.spec_hash(checkpoint.run_spec(CFG, SEEDS, 0))
    assert {"jax", "flax", "numpy"} <= set(side["versions"])
    assert not list(out.rglob("*.tmp-*"))


@pytest.mark.parametrize("damage", ["truncate", "flip", "sidecar"])
def test_damaged_newest_checkpoint_is_skipped(reference, tmp_path, damage):
    reference_result, src = reference
    out = _copy_run(src, tmp_path / "run")
    payload = out / "checkpoints" / "ckpt_000006.msgpack"
    if damage == "truncate":
        data = payload.read_bytes()
        payload.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        data = bytearray(payload.read_bytes())
        data[len(data) // 3] ^= 0x01
        payload.write_bytes(bytes(data))
    else:
        (out / "checkpoints" / "ckpt_000006.json").write_text('{"rows_done": 6, "config_ha')
    seen = []
    with pytest.warns(CheckpointWarning, match="ckpt_000006"):
        resumed = train(CFG, SEEDS, out_dir=out, chunk_rows=CHUNK, resume=True, loggers=[seen.append])
    assert [p.resumed_from for p in seen] == [4]
    assert_same_result(resumed, reference_result)


def test_every_checkpoint_damaged_starts_fresh_with_a_warning(reference, tmp_path):
    reference_result, src = reference
    out = _copy_run(src, tmp_path / "run")
    for _, payload, _ in checkpoint.checkpoint_paths(out / "checkpoints"):
        payload.write_bytes(b"")
    with pytest.warns(CheckpointWarning) as record:
        resumed = train(CFG, SEEDS, out_dir=out, chunk_rows=CHUNK, resume=True)
    messages = [str(w.message) for w in record]
    assert len(messages) == 3
    assert "ckpt_000006" in messages[0] and "ckpt_000004" in messages[1] and "starting from scratch" in messages[2]
    assert_same_result(resumed, reference_result)


def test_payload_of_another_config_is_rejected_by_shape(reference):
    _, out = reference
    data = (out / checkpoint.MODEL_FILE).read_bytes()
    template = checkpoint.template_state(CFG.replace(hidden=(12,)), SEEDS)
    with pytest.raises(CheckpointError, match="expected"):
        checkpoint.deserialize(data, template, "threefry2x32", SEEDS)


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(config=CFG.replace(lr=2e-3)), r"lr: 0\.001 -> 0\.002"),
        (dict(config=CFG.replace(algorithm="double")), r"algorithm: 'dqn' -> 'double'"),
        (dict(seeds=SEEDS + 1), r"seeds: 3 -> 4"),
        (dict(seed=7), r"seed: 0 -> 7"),
    ],
)
def test_resume_with_a_changed_run_is_refused(reference, tmp_path, kwargs, message):
    _, src = reference
    out = _copy_run(src, tmp_path / "run")
    args = dict(config=CFG, seeds=SEEDS, seed=0) | kwargs
    with pytest.raises(CheckpointError, match=message) as info:
        train(**args, out_dir=out, chunk_rows=CHUNK, resume=True)
    assert "\n" not in str(info.value) and "different run" in str(info.value)
    (out / checkpoint.CONFIG_FILE).unlink()  # the checkpoints' sidecars refuse it too
    with pytest.raises(CheckpointError, match=message):
        train(**args, out_dir=out, chunk_rows=CHUNK, resume=True)


def test_training_into_a_used_folder_without_resume_is_refused(reference):
    _, out = reference
    with pytest.raises(CheckpointError, match="already holds a run"):
        train(CFG, SEEDS, out_dir=out, chunk_rows=CHUNK)


def test_bad_arguments():
    with pytest.raises(ValueError, match="seeds"):
        train(CFG, 0)
    with pytest.raises(ValueError, match="chunk_rows"):
        train(CFG, 1, chunk_rows=0)


# --------------------------------------------------------------------------- models and files


def test_model_loads_back_and_evaluates(reference, tmp_path):
    reference_result, src = reference
    run = checkpoint.load_run(src)
    config, state = run.config, run.state
    assert isinstance(config, Config) and config == CFG
    assert_bitwise(state, reference_result.state)
    run = checkpoint.load_run(src / checkpoint.MODEL_FILE)
    assert_bitwise(run.metrics, reference_result.metrics)
    evaluation_, q_table = evaluation.evaluate_seeds(config, state)
    assert_bitwise(evaluation_, reference_result.evaluation)
    assert_bitwise(q_table, reference_result.q_table)

    out = _copy_run(src, tmp_path / "run")
    model = out / checkpoint.MODEL_FILE
    model.write_bytes(model.read_bytes()[:-10])
    with pytest.raises(CheckpointError, match="checksum"):
        checkpoint.load_run(out)
    with pytest.raises(CheckpointError, match="config.json"):
        checkpoint.load_run(tmp_path)


def test_atomic_write_keeps_the_old_file_when_a_write_fails(tmp_path, monkeypatch):
    target = tmp_path / "f.bin"
    atomic_write(target, b"old")

    def broken_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


def test_default_chunk_rows():
    assert driver.default_chunk_rows(24) == 3
    assert driver.default_chunk_rows(100) == 20
    assert driver.default_chunk_rows(1) == 1
    assert driver.default_chunk_rows(97) == 13


@pytest.mark.slow
def test_chunk_size_does_not_change_the_result(reference):
    """Measured: the scan bodies are the same programs, so any chunking (here 4 + a 2-row
    remainder, and no folder) gives the same bits."""
    reference_result, _ = reference
    assert_same_result(train(CFG, SEEDS, chunk_rows=4), reference_result)


@pytest.mark.slow
def test_chunked_equals_one_shot_train(reference):
    """The driver's one-shot program and its chunked programs agree bitwise on CPU (on a fixed
    map; see ``jaxplan.training.driver``)."""
    reference_result, _ = reference
    assert_same_result(train(CFG, SEEDS), reference_result)
