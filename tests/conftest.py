"""Fixtures shared by the test modules (the constants and helpers behind them: ``helpers.py``)."""

import os

import jax
import pytest
from helpers import TEST_PROCESS_ENV, TINY_PAPER, subprocess_env

import jaxplan
from jaxplan.env import make_params
from jaxplan.training import seed_keys

for _name, _value in TEST_PROCESS_ENV.items():  # before any entry point runs in a test process
    os.environ.setdefault(_name, _value)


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
