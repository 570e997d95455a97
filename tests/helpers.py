"""What several test modules share: the tiny configs they train, bitwise comparisons of pytrees,
the finiteness contract of a run's outputs and the environment of child processes.

Fixtures built from these live in ``conftest.py``; constants are here because parametrized
tests and module-level programs need them at import time.
"""

import functools
import hashlib
import math
import os
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.presets import preset
from jaxplan.training.checkpoint import keys_to_data

REPO = Path(__file__).resolve().parents[1]

# The tiny run the CLI, checkpoint, sharding and pinned-digest tests train (6 rows of 200 env
# steps after a 200-step prefill, the paper preset on the tutorial's 4x4 maze): one compiled
# program, shared through the persistent cache by their child processes.
TINY_PAPER = preset("dqn", "paper", map="tutorial-4x4", total_steps=1400, log_every=200)
TINY_PAPER_ARGS = ["-a", "dqn", "-p", "paper", "-m", "tutorial-4x4", "--set", "total_steps=1400", "log_every=200"]

PER_EPISODE = ("episode_return", "episode_length", "success_rate", "hazard_rate")
FIXED_MAP_NAN = ("fresh_maps",)  # random-map statistics, nan by design on a fixed map


# JAX's persistent compilation cache of the test session: the test processes (both xdist
# workers) and their child processes share it, so a program compiled once in the run is loaded
# wherever it comes again. It lives in the checkout (cold on a fresh clone, as in CI). Eager
# ops' tiny programs are kept too (TEST_CACHE_MIN_COMPILE_S 0): the two workers compile many of
# the same, and a lookup costs less than a compile (docs/decisions.md, "The test session's cache").
TEST_CACHE = REPO / ".pytest_cache" / "jaxplan-xla"
TEST_CACHE_MIN_COMPILE_S = 0
# The entry points' defaults (one CPU device per core, the persistent cache in ~/.cache) would
# make results depend on the machine's cores; the tests pin one device unless they ask for more
# (XLA_FLAGS, ``jax_num_cpu_devices``), and keep compiles in the cache above.
TEST_PROCESS_ENV = {"JAXPLAN_CPU_DEVICES": "1", "JAXPLAN_CACHE_DIR": str(TEST_CACHE)}


def flat_draw(draw, key, shape, *args):
    """``draw(key, *args, shape)`` (``jax.random.normal``, ``bernoulli``, ...) drawn flat and
    reshaped: the same values, without the steep compile of a threefry over a rank-3 or rank-4
    shape (``jaxplan.env.prng``)."""
    return draw(key, *args, (math.prod(shape),)).reshape(shape)


@functools.cache
def jitted(module):
    """``(jax.jit(module.init), jax.jit(module.apply))``, one pair per module (flax modules are
    hashable): a test calling a network compiles one program per input shape, not each of its
    ops one by one (dozens of small compiles per call), and shares it with the other tests."""
    return jax.jit(module.init), jax.jit(module.apply)


def subprocess_env(**extra: str) -> dict:
    """The environment of child processes: ``TEST_PROCESS_ENV`` and a persistent JAX compilation
    cache shared by the tests that compile the same tiny programs."""
    env = {
        "JAX_COMPILATION_CACHE_DIR": str(TEST_CACHE),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }
    return os.environ | TEST_PROCESS_ENV | env | extra


def leaves(tree) -> list[tuple[str, str, tuple, bytes]]:
    """(path, dtype, shape, bytes) of every leaf, typed keys as their key data: a bitwise fingerprint."""
    flat, _ = jax.tree_util.tree_flatten_with_path(keys_to_data(tree))
    out = []
    for path, leaf in flat:
        a = np.asarray(leaf)
        out.append((jax.tree_util.keystr(path), a.dtype.str, a.shape, np.ascontiguousarray(a).tobytes()))
    return out


def digest(tree) -> str:
    """A short sha256 of ``leaves(tree)``: equal digests mean bitwise equal pytrees."""
    h = hashlib.sha256()
    for path, dtype, shape, data in leaves(tree):
        h.update(f"{path}|{dtype}|{shape}|".encode())
        h.update(data)
    return h.hexdigest()[:24]


def bitwise_equal(a, b) -> bool:
    """Whether two pytrees are equal leaf by leaf, bit by bit (NaN equals NaN)."""
    return leaves(a) == leaves(b)


def assert_bitwise(a, b) -> None:
    """Two pytrees are equal leaf by leaf, bit by bit (NaN equals NaN)."""
    la, lb = leaves(a), leaves(b)
    assert [x[:3] for x in la] == [y[:3] for y in lb], "the trees differ in structure, dtypes or shapes"
    bad = [x[0] for x, y in zip(la, lb, strict=True) if x[3] != y[3]]
    assert not bad, f"{len(bad)} of {len(la)} leaves differ: {bad[:5]}"


def assert_same_result(a, b) -> None:
    """Two ``TrainResult``s are bitwise equal."""
    for field in ("state", "metrics", "evaluation", "q_table"):
        assert_bitwise(getattr(a, field), getattr(b, field))


def assert_outputs_finite(result) -> None:
    """No NaN/inf anywhere but the designed places: per-episode means of rows with no finished
    episode (NaN), random-map statistics on a fixed map (NaN) and the length ratio of walks
    that never reach the goal (inf)."""
    state = result.state
    chex.assert_tree_all_finite((state.params, state.target_params, state.opt_state, result.q_table))
    floats = [x for x in jax.tree.leaves(state.replace(key=jnp.zeros(()))) if jnp.issubdtype(x.dtype, jnp.floating)]
    chex.assert_tree_all_finite(floats)  # the whole carry
    metrics = result.metrics._asdict()
    for name, value in metrics.items():
        if name in FIXED_MAP_NAN:
            assert np.all(np.isnan(value)), name
        elif name not in PER_EPISODE:
            chex.assert_tree_all_finite(jnp.asarray(value, jnp.float32))
    no_episode = np.asarray(metrics["episodes"]) == 0
    for name in PER_EPISODE:
        value = np.asarray(metrics[name])
        assert not np.any(np.isinf(value)), name
        np.testing.assert_array_equal(np.isnan(value), no_episode, err_msg=name)  # NaN exactly where no episode ended
    ev = result.evaluation._asdict()
    for name, value in ev.items():
        if name != "length_ratio":
            chex.assert_tree_all_finite(jnp.asarray(value, jnp.float32))
    ratio, success = np.asarray(ev["length_ratio"]), np.asarray(ev["success"])
    assert np.all(np.isfinite(ratio[success])) and np.all(np.isinf(ratio[~success]))
