"""Keys and the seed axis (``training.lanes``), the XLA options' home (``training.xla``) and the run
folder the driver's chunked path writes through (``driver.RunFolder``); their names of 0.2.0
(``loop.seed_keys``, ``driver.pad_lanes``, ``programs.compile_events``, ...) are the same objects.
Nothing here compiles a training program."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_PAPER

from jaxplan.config import Config
from jaxplan.presets import preset
from jaxplan.training import checkpoint, driver, lanes, loop, programs, xla
from jaxplan.training.checkpoint import CheckpointError

OLD_PATHS = [
    (loop, lanes, ["as_typed_key", "seed_keys", "default_env_params", "batch_inputs"]),
    (driver, lanes, ["resolve_devices", "shard_seeds", "pad_lanes", "trim_lanes"]),
    (loop, xla, ["compiler_options"]),
    (programs, xla, ["cpu_options", "ELEMENTAL_EMITTERS", "QUICK_LLVM", "XLA_DEFAULTS_ENV", "compile_events"]),
]


@pytest.mark.parametrize("old, new, names", OLD_PATHS, ids=lambda x: getattr(x, "__name__", None))
def test_names_of_0_2_0_are_the_objects_at_their_new_home(old, new, names):
    for name in names:
        assert getattr(old, name) is getattr(new, name), name


@pytest.mark.parametrize(
    ("config", "small"),
    [
        (TINY_PAPER, True),
        (preset("dueling", "paper", map="paper-5x5"), True),
        (preset("dqn", "default", map="paper-5x5"), False),  # 64x64 hidden layers
        (preset("tabular", "paper", map="paper-5x5"), True),
        (Config(algorithm="dqn", map="random-5x5", obs_mode="grid", network="vin", hidden=(16,)), False),
    ],
)
def test_xla_reads_the_network_the_loop_builds(config, small):
    p = loop.parts(config)
    params = jax.eval_shape(p.network.init, jax.random.key(0), jnp.zeros(p.obs_shape))
    assert xla.small_network(config) == xla.small_kernels(params) == small
    assert (xla.compiler_options(config) is not None) == small


def test_pad_then_trim_gives_back_the_lanes():
    tree = lanes.LaneInputs(keys=lanes.seed_keys(0, 3), hparams=TINY_PAPER.hyperparams(), env_params=jnp.arange(3.0))
    tree = tree._replace(hparams=lanes.batch_inputs(TINY_PAPER, 3)[0])
    padded = lanes.pad_lanes(tree, 4)
    assert isinstance(padded, lanes.LaneInputs) and padded.env_params.tolist() == [0.0, 1.0, 2.0, 0.0]
    assert jax.random.key_data(padded.keys[3]).tolist() == jax.random.key_data(tree.keys[0]).tolist()
    back = lanes.trim_lanes(padded, 3, jax.local_devices()[:1])
    assert np.array_equal(jax.random.key_data(back.keys), jax.random.key_data(tree.keys))
    assert lanes.padded_lanes(3, [None, None]) == 4 and lanes.padded_lanes(4, [None, None]) == 4
    assert lanes.run_devices(1) == jax.local_devices()[:1]


def test_a_run_folder_holds_the_spec_and_refuses_what_prepare_refuses(tmp_path):
    spec = checkpoint.run_spec(TINY_PAPER, 2)
    keys = lanes.seed_keys(0, 2)
    folder = driver.RunFolder.open(tmp_path / "run", spec, keys, keep=3)
    assert (folder.path, folder.spec, folder.keep, folder.resume) == (tmp_path / "run", spec, 3, False)
    assert folder.key_impl == str(jax.random.key_impl(keys)) and folder.path.is_dir()
    with pytest.raises(dataclasses.FrozenInstanceError):
        folder.keep = 1  # type: ignore[misc]
    with pytest.raises(CheckpointError, match="holds no checkpoint"):
        driver.RunFolder.open(tmp_path / "run", spec, keys, resume=True)
