"""The XLA options jaxplan compiles its programs with (``programs.cpu_options``,
``loop.compiler_options``): which configs get XLA:CPU's elemental emitters, the switch back to
XLA's defaults, the fallback when XLA does not know an option, and that the option changes no
result beyond the rounding of one mean."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_PAPER, assert_bitwise

import jaxplan
from jaxplan.agents.networks import SMALL_KERNEL_ENTRIES, small_kernels
from jaxplan.config import Config
from jaxplan.presets import preset
from jaxplan.training import loop, programs

ELEMENTAL = programs.ELEMENTAL_EMITTERS
QUICK = programs.ELEMENTAL_EMITTERS | programs.QUICK_LLVM  # small networks without a dueling head


def test_small_kernels_by_hand():
    s = jax.ShapeDtypeStruct
    paper = {
        "Dense_0": {"kernel": s((2, 10), jnp.float32), "bias": s((10,), jnp.float32)},
        "q": {"kernel": s((10, 4), jnp.float32)},
    }
    assert small_kernels(paper)
    assert small_kernels({"k": np.zeros((16, 16))})  # exactly SMALL_KERNEL_ENTRIES
    assert SMALL_KERNEL_ENTRIES == 16 * 16
    assert not small_kernels({"k": np.zeros((16, 17))})
    assert not small_kernels({"conv": np.zeros((3, 3, 1, 2))})  # 18 entries, but a convolution
    assert small_kernels({"bias": np.zeros((1000,))})  # vectors (biases) do not count


@pytest.mark.parametrize(
    "config, options",
    [
        (TINY_PAPER, QUICK),  # 2 -> 10 -> 4: every layer unrolled
        (preset("double", "paper", map="paper-5x5"), QUICK),
        (preset("double_dueling", "paper", map="paper-5x5"), ELEMENTAL),  # ran 0.7x as fast at -O1
        (preset("dueling", "paper", map="paper-5x5"), ELEMENTAL),
        (preset("tabular", "paper", map="paper-5x5"), QUICK),  # a 25 x 4 table
        (preset("dqn", "paper", map="random-8x8"), ELEMENTAL),  # rounded differently at -O1
        (preset("tabular", "default", map="rooms-16x16"), None),  # 256 cells x 4
        (preset("dqn", "default", map="paper-5x5"), None),  # 64 x 64
        (preset("dqn", "paper", map="paper-5x5", hidden=(64, 64)), None),
        (Config(algorithm="dqn", map="random-5x5", obs_mode="grid", network="vin", hidden=(16,)), None),
        (Config(algorithm="dqn", map="paper-5x5", obs_mode="grid", network="cnn", hidden=(8,)), None),
    ],
)
def test_compiler_options_choose_the_elemental_emitters_for_small_networks_only(config, options):
    assert loop.compiler_options(config) == options


def test_the_switch_and_an_unknown_option_give_xla_defaults(monkeypatch):
    assert programs.cpu_options(ELEMENTAL) == ELEMENTAL
    assert programs.cpu_options({}) is None
    assert programs.cpu_options({"xla_cpu_no_such_option_anywhere": True}) is None  # probed, not raised
    monkeypatch.setenv(programs.XLA_DEFAULTS_ENV, "1")
    assert programs.cpu_options(ELEMENTAL) is None
    assert loop.compiler_options(TINY_PAPER) is None
    monkeypatch.setenv(programs.XLA_DEFAULTS_ENV, "0")
    assert loop.compiler_options(TINY_PAPER) == QUICK


def test_programs_of_either_option_are_cached_apart(monkeypatch):
    jaxplan.train(TINY_PAPER, seeds=2, devices=1)
    monkeypatch.setenv(programs.XLA_DEFAULTS_ENV, "1")
    jaxplan.train(TINY_PAPER, seeds=2, devices=1)
    keys = [k for k in programs.cached_keys() if k[:2] == (TINY_PAPER.static_key(), "train")]
    assert sorted(k[-1] for k in keys) == sorted([repr(QUICK), repr(None)])


@pytest.mark.parametrize(
    "config",
    [
        TINY_PAPER,
        preset("tabular", "paper", map="tutorial-4x4", total_steps=1001),
        preset("double", "paper", map="paper-5x5", obs_mode="onehot", total_steps=1400, log_every=200),
    ],
    ids=["paper-dqn", "tabular", "double-onehot"],
)
def test_the_elemental_emitters_change_no_result(monkeypatch, config):
    """The same run compiled both ways (ours: the elemental emitters, and LLVM's -O1 without a
    dueling head): bitwise equal, except ``bias_mean`` (a mean over the map's cells, which the two
    code generators reduce in another order): equal to 1e-6."""
    assert loop.compiler_options(config) == QUICK
    ours = jaxplan.train(config, seeds=3, devices=1)
    monkeypatch.setenv(programs.XLA_DEFAULTS_ENV, "1")
    xla = jaxplan.train(config, seeds=3, devices=1)
    np.testing.assert_allclose(ours.metrics.bias_mean, xla.metrics.bias_mean, rtol=1e-6, atol=1e-7)
    same = lambda r: r._replace(metrics=r.metrics._replace(bias_mean=None))  # noqa: E731
    assert_bitwise(same(ours), same(xla))
