"""``jaxplan.carry.batched_like``: the identity in value, a scan carry batched from the start
under ``vmap`` (one batching pass per scan)."""

from __future__ import annotations

import collections
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_PAPER

from jaxplan.carry import batched_like
from jaxplan.presets import preset
from jaxplan.training import loop

batching = pytest.importorskip("jax._src.interpreters.batching")  # counts the scan rule's passes
SCAN_RULE = "_scan_batching_rule"  # jax._src.lax.control_flow.loops


def _walk(key, use_batched_like: bool):
    """A scan inside a scan whose carries start as shared zeros and pick up per-lane values."""
    step = jax.random.uniform(key, ())

    def inner(c, _):
        return c + step, c

    def outer(c, _):
        total, count = c
        start = jnp.zeros(())
        if use_batched_like:
            start = batched_like(start, step)
        last, ys = jax.lax.scan(inner, start, None, length=3)
        return (total + last, count + 1), ys.sum()

    init = (jnp.zeros(()), jnp.zeros((), jnp.int32))
    if use_batched_like:
        init = batched_like(init, step)
    return jax.lax.scan(outer, init, None, length=4)


def _batching_masks(monkeypatch, fn, *args) -> dict[int, set]:
    """{id of a scan body: the set of batched-input masks JAX's scan batching rule batched it
    with} while tracing ``fn`` (other rules, e.g. the while loops of the BFS oracle, not counted)."""
    seen: dict[int, set] = collections.defaultdict(set)
    kept = []  # every body recorded stays alive, so no later object reuses its id (a flaky merge of two scans)
    original = batching.batch_jaxpr

    def recording(closed_jaxpr, axis_data, in_batched, instantiate):
        if sys._getframe(1).f_code.co_name == SCAN_RULE:
            kept.append(closed_jaxpr)
            seen[id(closed_jaxpr)].add(tuple(in_batched))
        return original(closed_jaxpr, axis_data, in_batched, instantiate)

    monkeypatch.setattr(batching, "batch_jaxpr", recording)
    jax.make_jaxpr(fn)(*args)
    return seen


def test_identity_outside_vmap():
    tree = {"a": jnp.arange(3.0), "b": (jnp.int32(7), True)}
    out = batched_like(tree, jnp.ones(2))
    assert jax.tree.structure(out) == jax.tree.structure(tree)
    for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(got, want)
        assert jnp.asarray(got).dtype == jnp.asarray(want).dtype


def test_broadcasts_under_vmap_only_where_like_varies():
    x = jnp.array([1.0, 2.0])
    varying = jax.vmap(lambda k: batched_like(x, k))(jnp.arange(3.0))
    np.testing.assert_array_equal(varying, np.tile(x, (3, 1)))
    # A lane-invariant ``like``: nothing to broadcast, the value comes out unbatched (out_axes=None works).
    shared = jax.vmap(lambda k: batched_like(x, jnp.ones(1)), out_axes=None)(jnp.arange(3.0))
    np.testing.assert_array_equal(shared, x)


def test_nested_vmap_broadcasts_along_each_axis_like_varies():
    x = jnp.float32(5.0)
    # like varies along the outer axis only, then along the inner only
    outer = jax.vmap(lambda a: jax.vmap(lambda b: batched_like(x, a), out_axes=None)(jnp.arange(2.0)))(jnp.arange(3.0))
    assert outer.shape == (3,)
    inner = jax.vmap(lambda a: jax.vmap(lambda b: batched_like(x, b))(jnp.arange(2.0)), out_axes=None)(jnp.arange(3.0))
    assert inner.shape == (2,)
    np.testing.assert_array_equal(inner, [5.0, 5.0])


def test_values_bitwise_unchanged_and_one_pass_per_scan(monkeypatch):
    keys = jax.random.split(jax.random.key(0), 5)
    plain = jax.jit(jax.vmap(lambda k: _walk(k, False)))(keys)
    fast = jax.jit(jax.vmap(lambda k: _walk(k, True)))(keys)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(fast), strict=True):
        np.testing.assert_array_equal(a, b)
    # Without it the zero carries enter unbatched and come out batched: the bodies are batched again.
    assert any(len(m) > 1 for m in _batching_masks(monkeypatch, jax.vmap(lambda k: _walk(k, False)), keys).values())
    assert all(len(m) == 1 for m in _batching_masks(monkeypatch, jax.vmap(lambda k: _walk(k, True)), keys).values())


@pytest.mark.parametrize(
    "config",
    [
        TINY_PAPER,
        preset("double_dueling", "default", map="tutorial-4x4", total_steps=1400, log_every=200),
        preset("dqn", "paper", map="random-5x5", total_steps=1400, log_every=200),
    ],
    ids=["paper", "default-adam-keep-best", "random-maps"],
)
def test_trainer_scans_are_batched_in_one_pass(monkeypatch, config):
    """Every scan of the vmapped trainer (prefill, rows, update cycles, env steps, greedy walks) is
    batched with one mask: no carry leaf enters shared and leaves per seed."""
    keys = loop.seed_keys(0, 3)
    masks = _batching_masks(monkeypatch, jax.vmap(loop.make_train(config)), keys)
    assert masks  # the trainer's scans went through the recorder
    assert all(len(m) == 1 for m in masks.values()), [len(m) for m in masks.values()]
