"""The entry points' process settings (``training.runtime``): one CPU device per core and the
persistent compilation cache by default, a flag or variable to change each, and nothing applied
once JAX runs or by the library itself."""

import os
import subprocess
import sys
import textwrap

import jax
import pytest
from helpers import REPO

from jaxplan import cli
from jaxplan.experiments import sweep_spec
from jaxplan.training import runtime


def test_default_device_count_is_one_per_core_unless_the_variable_says(monkeypatch):
    monkeypatch.delenv(runtime.ENV_VAR, raising=False)
    assert runtime.default_device_count() == (os.cpu_count() or 1)
    monkeypatch.setenv(runtime.ENV_VAR, "3")
    assert runtime.default_device_count() == 3
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv(runtime.ENV_VAR, bad)
        with pytest.raises(ValueError, match=f"{runtime.ENV_VAR}: '{bad}'; rule: a positive integer"):
            runtime.default_device_count()


def test_cache_dir_follows_jaxplan_then_jax_then_home(monkeypatch, tmp_path):
    monkeypatch.delenv(runtime.CACHE_ENV_VAR, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert runtime.default_cache_dir() == os.path.join(os.path.expanduser("~"), ".cache", "jaxplan", "xla")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert runtime.default_cache_dir() == str(tmp_path / "jax")
    monkeypatch.setenv(runtime.CACHE_ENV_VAR, str(tmp_path / "ours"))
    assert runtime.default_cache_dir() == str(tmp_path / "ours")


def test_setup_jax_keeps_a_running_jax_as_it_is(tmp_path):
    jax.numpy.zeros(1).block_until_ready()  # JAX runs in this process
    before = (jax.device_count(), jax.config.jax_compilation_cache_dir)
    devices = runtime.setup_jax(4, str(tmp_path / "cache"))
    assert (jax.device_count(), jax.config.jax_compilation_cache_dir) == before
    assert devices == jax.devices()[:4]


FRESH = """
    import jax, os
    from jaxplan.training import exported, runtime
    devices = runtime.setup_jax()
    print(len(devices), jax.device_count(), jax.config.jax_compilation_cache_dir,
          jax.config.jax_persistent_cache_min_compile_time_secs, exported.store())
"""


def test_setup_jax_in_a_fresh_process_splits_the_cpu_and_turns_the_cache_on(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in (runtime.ENV_VAR, "JAX_COMPILATION_CACHE_DIR", "XLA_FLAGS")}
    env[runtime.CACHE_ENV_VAR] = str(tmp_path / "cache")
    cmd = [sys.executable, "-c", textwrap.dedent(FRESH)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    n = os.cpu_count() or 1
    assert proc.stdout.split() == [str(n), str(n), str(tmp_path / "cache"), "0.0", str(tmp_path / "cache" / "exported")]


def test_cli_train_reports_a_bad_device_variable_before_any_work(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv(runtime.ENV_VAR, "many")
    out = tmp_path / "run"
    assert cli.main(["train", "-p", "paper", "-m", "tutorial-4x4", "--out", str(out), "-q"]) == 2
    assert f"{runtime.ENV_VAR}: 'many'; rule: a positive integer" in capsys.readouterr().err
    assert not out.exists()


def test_cli_train_takes_cache_flags():
    args = cli.build_parser().parse_args(["train", "--no-cache", "--cache-dir", "/tmp/x", "--devices", "2"])
    assert (args.no_cache, args.cache_dir, args.devices) == (True, "/tmp/x", 2)
    args = cli.build_parser().parse_args(["train"])
    assert (args.no_cache, args.cache_dir, args.devices) == (False, None, None)


def test_sweep_takes_device_and_cache_flags_that_do_not_define_the_sweep():
    spec = sweep_spec.parse_args(["--workers", "3", "--no-cache", "--cache-dir", "/tmp/x"])
    assert (spec.workers, spec.cache, spec.cache_dir) == (3, False, "/tmp/x")
    default = sweep_spec.parse_args([])
    assert default.workers == runtime.default_device_count() and default.cache
    assert spec.to_dict() == default.to_dict()  # how it runs is not what it is: same cells, same hashes
