"""The jittable random map generator: every map is valid and solvable, densities and variety."""

import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference_env as ref

from jaxplan.env import GridMap, get_map, random_params
from jaxplan.env.maps import layout_problems

SHAPES = ((7, 10), (1, 6))  # few shapes: each costs a compile of the generator
DENSITIES = ((0.0, 0.0), (0.1, 0.05), (0.3, 0.1), (0.6, 0.1), (0.8, 0.15))  # (wall, hazard)


BATCH = 128  # every call uses this batch size, so each shape compiles once


@functools.cache
def batch_fn(shape):
    """jit(vmap) of ``random_params`` over keys, densities and settings, for one static shape."""

    def one(key, wall, hazard, max_steps, reward_step):
        return random_params(key, shape, wall, hazard, max_steps=max_steps, reward_step=reward_step)

    return jax.jit(jax.vmap(one))


def generate_params(shape, wall, hazard, seed=0, max_steps=100, reward_step=0.0):
    """``BATCH`` maps as a batched ``EnvParams``; ``wall``/``hazard`` are scalars or per-map arrays."""
    keys = jax.random.split(jax.random.key(seed), BATCH)
    wall, hazard = (jnp.broadcast_to(jnp.asarray(x, jnp.float32), (BATCH,)) for x in (wall, hazard))
    max_steps = jnp.full(BATCH, max_steps, jnp.int32)
    reward_step = jnp.full(BATCH, reward_step, jnp.float32)
    return batch_fn(shape)(keys, wall, hazard, max_steps, reward_step)


def generate(shape, n, wall, hazard, seed=0):
    """``n`` (a multiple of ``BATCH``) maps as numpy (cells, starts, goals)."""
    batches = [generate_params(shape, wall, hazard, seed * 1000 + i) for i in range(n // BATCH)]
    return tuple(np.concatenate([np.asarray(getattr(b, f)) for b in batches]) for f in ("cells", "start", "goal"))


def check_valid(cells, starts, goals):
    """Every map has codes 0..3, an empty start, exactly one goal (at ``goal``) and a path."""
    for c, s, g in zip(cells, starts, goals, strict=True):
        s, g = tuple(s), tuple(g)
        assert s != g
        assert c[s] == ref.EMPTY
        assert c[g] == ref.GOAL and (c == ref.GOAL).sum() == 1
        assert set(np.unique(c)) <= {ref.EMPTY, ref.WALL, ref.HAZARD, ref.GOAL}
        assert ref.path_exists(c, s, g), ref.to_ascii(c, s)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("wall, hazard", DENSITIES)
def test_random_params__every_map_has_a_path_from_start_to_goal(shape, wall, hazard):
    cells, starts, goals = generate(shape, 128, wall, hazard, seed=int(wall * 100 + hazard * 1000))
    assert cells.shape == (128, *shape) and cells.dtype == np.int8
    assert starts.dtype == np.int32 and goals.dtype == np.int32
    check_valid(cells, starts, goals)


def test_random_params__carve_fallback_keeps_the_map_solvable_when_no_candidate_is():
    # At 90% walls a candidate is almost never solvable, so nearly every map here is carved.
    cells, starts, goals = generate((7, 10), 128, 0.9, 0.05, seed=5)
    check_valid(cells, starts, goals)
    # The carve opens only an L-shaped corridor: the rest of the dense layout survives.
    assert (cells == ref.WALL).mean() > 0.6
    carved = 0
    for c, s, g in zip(cells, starts, goals, strict=True):
        lo, hi = sorted((s[1], g[1]))
        row = c[s[0], lo : hi + 1]
        lo, hi = sorted((s[0], g[0]))
        col = c[lo : hi + 1, g[1]]
        carved += bool(np.isin(row, [ref.EMPTY, ref.GOAL]).all() and np.isin(col, [ref.EMPTY, ref.GOAL]).all())
    assert carved >= 120  # the start's row then the goal's column is open (the rest: lucky candidates)


def test_random_params__maps_pass_the_plain_python_validator():
    cells, starts, goals = generate((7, 10), 128, 0.3, 0.1, seed=9)
    for c, s, g in zip(cells, starts, goals, strict=True):
        assert layout_problems(c, s, g) == []
        get_map(GridMap(c, tuple(s.tolist()), tuple(g.tolist())))


def test_random_params__low_densities_are_roughly_respected():
    wall, hazard = 0.1, 0.05
    cells, _, _ = generate((7, 10), 512, wall, hazard, seed=1)
    # Start and goal are never walls or hazards (2 of 70 cells), and rejecting unsolvable maps
    # biases densities a little low; at low density both effects are small.
    assert (cells == ref.WALL).mean() == pytest.approx(wall, abs=0.015)
    assert (cells == ref.HAZARD).mean() == pytest.approx(hazard, abs=0.01)
    empty, _, _ = generate((7, 10), 128, 0.0, 0.0)
    assert ((empty == ref.EMPTY).sum(axis=(1, 2)) == 69).all()


def test_random_params__distinct_keys_give_varied_maps_and_equal_keys_the_same_map():
    cells, starts, goals = generate((7, 10), 256, 0.2, 0.1, seed=2)
    layouts = {(c.tobytes(), tuple(s), tuple(g)) for c, s, g in zip(cells, starts, goals, strict=True)}
    assert len(layouts) == 256
    assert len({tuple(s) for s in starts}) > 40 and len({tuple(g) for g in goals}) > 40
    again, starts2, goals2 = generate((7, 10), 256, 0.2, 0.1, seed=2)
    np.testing.assert_array_equal(again, cells)
    np.testing.assert_array_equal(starts2, starts)
    np.testing.assert_array_equal(goals2, goals)


def test_random_params__jits_and_vmaps_over_densities_and_passes_settings_through():
    walls = jnp.tile(jnp.array([0.0, 0.5]), BATCH // 2)
    batch = generate_params((7, 10), walls, 0.0, seed=4, max_steps=9, reward_step=-0.1)
    assert batch.cells.shape == (BATCH, 7, 10)
    assert (np.asarray(batch.max_steps) == 9).all() and batch.max_steps.dtype == jnp.int32
    np.testing.assert_allclose(batch.reward_step, -0.1)
    np.testing.assert_allclose(batch.reward_goal, 1.0)
    n_walls = (np.asarray(batch.cells) == ref.WALL).sum(axis=(1, 2))
    assert (n_walls[0::2] == 0).all() and n_walls[1::2].mean() > 20
    check_valid(np.asarray(batch.cells), np.asarray(batch.start), np.asarray(batch.goal))


def test_random_params__rejects_a_shape_without_room_for_start_and_goal():
    with pytest.raises(ValueError, match="shape"):
        random_params(jax.random.key(0), (1, 1))


# sha256 of the cells, starts and goals of jit(vmap(random_params)) over split(key(123), 64),
# recorded before mixed sizes (``min_shape``) existed: the plain draws must never change.
PLAIN_DIGESTS = {
    ((5, 5), "all"): "e2f968104c1081ee00cbe000b655a85df162ba996971b19b69f3c587fe13cacf",
    ((5, 5), "train"): "e8d11f2cc1282a49d9d484e0e0584e058f482ee404673ddcef69791c58815d91",
    ((5, 5), "test"): "954bf2d79becfc03a7ba7f82ce4a621087df96e8cd749e33a470962b804ee1e1",
    ((8, 8), "all"): "150e26edcde205f28c3273aa0f498dc61492a7d0e5d586434c7d9ec1cafe662b",
    ((8, 8), "train"): "7b627cdb543ae2bdeb2753b68775d74c6eee41353807b808cafc1b2fa4b82850",
    ((8, 8), "test"): "fda31b76fc3f72687100da7eb6a367159c3baf7bf6ecbe8f602b0da8eacd63c6",
}


def plain_digest(shape, split, **kwargs):
    """sha256 hex of (cells, start, goal) of 64 maps drawn from ``split(key(123), 64)``."""
    keys = jax.random.split(jax.random.key(123), 64)
    maps = jax.jit(jax.vmap(lambda k: random_params(k, shape, split=split, **kwargs)))(keys)
    digest = hashlib.sha256()
    for field in ("cells", "start", "goal"):
        digest.update(np.asarray(getattr(maps, field)).tobytes())
    return digest.hexdigest()


@pytest.mark.parametrize("shape, split", PLAIN_DIGESTS)
def test_random_params__plain_draws_are_bitwise_those_recorded(shape, split):
    assert plain_digest(shape, split) == PLAIN_DIGESTS[shape, split]


def test_random_params__a_window_of_the_whole_frame_draws_the_recorded_maps():
    assert plain_digest((5, 5), "test", min_shape=(5, 5)) == PLAIN_DIGESTS[(5, 5), "test"]
