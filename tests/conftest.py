"""Fixtures shared by the test modules (the constants and helpers behind them: ``helpers.py``)."""

import os

import jax
import pytest
from helpers import TEST_CACHE, TEST_CACHE_MIN_COMPILE_S, TEST_PROCESS_ENV, TINY_PAPER, subprocess_env

import jaxplan
from jaxplan.env import make_params
from jaxplan.training import seed_keys

for _name, _value in TEST_PROCESS_ENV.items():  # before any entry point runs in a test process
    os.environ.setdefault(_name, _value)
# The session's persistent compilation cache, in the test processes too (``helpers.TEST_CACHE``).
jax.config.update("jax_compilation_cache_dir", str(TEST_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", TEST_CACHE_MIN_COMPILE_S)


def pytest_configure(config):
    """With ``$JAXPLAN_COMPILE_PROBE`` set, each test's compiles and tracing are written down
    (``compile_probe.py``)."""
    from compile_probe import PROBE_ENV, Probe

    if os.environ.get(PROBE_ENV):
        config.pluginmanager.register(Probe(os.environ[PROBE_ENV]), "jaxplan-compile-probe")


@pytest.fixture
def no_xla_cache():
    """This test compiles every program itself: the session's persistent cache is off while it
    runs (for tests that count compiles or store only what their process compiled)."""
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()
    yield
    jax.config.update("jax_enable_compilation_cache", True)
    compilation_cache.reset_cache()


@pytest.fixture(scope="session")
def tiny_paper():
    """The tiny paper-preset config (``helpers.TINY_PAPER``)."""
    return TINY_PAPER


@pytest.fixture(scope="session")
def tiny_paper_run():
    """``jaxplan.train(TINY_PAPER, seeds=3, devices=1)``, trained once per session and worker."""
    return jax.block_until_ready(jaxplan.train(TINY_PAPER, seeds=3, devices=1))


@pytest.fixture
def keys():
    """``keys(n, seed=0)``: n typed keys, as the driver derives them."""
    return lambda n, seed=0: seed_keys(seed, n)


@pytest.fixture(scope="session")
def maps():
    """``maps(name, max_steps=100)``: a preset map as ``EnvParams``."""
    return lambda name, max_steps=100: make_params(name, max_steps)


@pytest.fixture
def child_env():
    """The environment for child processes (``helpers.subprocess_env``)."""
    return subprocess_env
