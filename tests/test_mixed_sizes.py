"""Random maps of a mix of sizes in one frame (``map="random-hxw-HxW"``): each map lies in a
window of h..H by w..W cells at a random place in the HxW frame, walls all around."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxplan.config import Config
from jaxplan.env import constants as C
from jaxplan.env import observation_shape, random_params
from jaxplan.env.bfs import bfs_distances_host
from jaxplan.env.generator import (
    HELD_OUT_BUCKETS,
    SPLITS,
    _allowed_window,
    _draw_window,
    _partner_counts,
    held_out_pair,
    random_params_and_window,
)
from jaxplan.env.random_maps import (
    RandomMapGridWorld,
    distribution_problems,
    make_distribution,
    random_map_min_shape,
    random_map_shape,
)
from jaxplan.presets import preset
from jaxplan.training.sources import map_source

FRAME, LOW = (8, 8), (2, 3)  # the main case: windows of 2..8 rows and 3..8 cols in an 8x8 frame
# (frame, smallest window): few cases, each costs a compile per split
CASES = ((FRAME, LOW), ((5, 7), (1, 2)), ((6, 4), (6, 1)))
BATCH = 128  # every draw uses this batch size, so each case and split compiles once


@functools.cache
def draw_fn(shape, min_shape, split):
    """jit(vmap) of ``random_params_and_window`` over keys, densities broadcast."""

    def one(key, wall, hazard):
        return random_params_and_window(key, shape, wall, hazard, max_tries=4, split=split, min_shape=min_shape)

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def draw(shape, min_shape, split, seed=0, batches=1, wall=0.2, hazard=0.1):
    """``batches * BATCH`` maps as numpy (cells, start, goal, corner, size)."""
    out = []
    for b in range(batches):
        keys = jax.random.split(jax.random.key(seed * 1000 + b), BATCH)
        params, corner, size = draw_fn(shape, min_shape, split)(keys, wall, hazard)
        out.append((params.cells, params.start, params.goal, corner, size))
    return tuple(np.concatenate([np.asarray(part[i]) for part in out]) for i in range(5))


def open_box(cells):
    """(corner (2,), size (2,)) of the bounding box of a map's non-wall cells."""
    rows, cols = np.nonzero(cells != C.WALL)
    return np.array([rows.min(), cols.min()]), np.array([rows.max() - rows.min() + 1, cols.max() - cols.min() + 1])


def reserved(shape, start, goal):
    """(M,) bool: whether each (start, goal) pair (M, 2) is reserved, by frame-flat index."""
    h, w = shape
    return np.asarray(held_out_pair(jnp.asarray(start @ [w, 1]), jnp.asarray(goal @ [w, 1]), h * w))


def check_maps(shape, min_shape, split, cells, start, goal, corner, size):
    """Every map: a window of allowed size inside the frame, walls outside it, start and goal
    inside, one goal reachable from an empty start, and a pair the split allows."""
    h, w = shape
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    assert cells.shape[1:] == shape and cells.dtype == np.int8
    assert (size >= min_shape).all() and (size <= shape).all()
    assert (corner >= 0).all() and (corner + size <= shape).all()
    for c, s, g, lo, n in zip(cells, start, goal, corner, size, strict=True):
        inside = (rr >= lo[0]) & (rr < lo[0] + n[0]) & (cc >= lo[1]) & (cc < lo[1] + n[1])
        assert (c[~inside] == C.WALL).all()
        assert inside[tuple(s)] and inside[tuple(g)] and tuple(s) != tuple(g)
        assert c[tuple(s)] == C.EMPTY and c[tuple(g)] == C.GOAL and (c == C.GOAL).sum() == 1
        assert bfs_distances_host(c, g)[tuple(s)] > 0
    if split != "all":
        assert (reserved(shape, start, goal) == (split == "test")).all()


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**20), case=st.sampled_from(CASES), split=st.sampled_from(SPLITS))
def test_every_map_lies_in_a_window_of_allowed_size_with_walls_around_and_a_path(seed, case, split):
    shape, min_shape = case
    check_maps(shape, min_shape, split, *draw(shape, min_shape, split, seed=seed))


@pytest.mark.parametrize("split", SPLITS)
def test_the_main_case_in_every_split(split):
    check_maps(FRAME, LOW, split, *draw(FRAME, LOW, split, seed=1, batches=2))


def test_without_walls_or_hazards_the_open_cells_are_exactly_the_window():
    # No random walls: the non-wall cells are the window itself, seen without the helper's word.
    cells, _, _, corner, size = draw(FRAME, LOW, "train", seed=2, wall=0.0, hazard=0.0)
    for c, lo, n in zip(cells, corner, size, strict=True):
        box_corner, box_size = open_box(c)
        np.testing.assert_array_equal(box_corner, lo)
        np.testing.assert_array_equal(box_size, n)
        assert (c != C.WALL).sum() == n[0] * n[1]


def test_random_params_is_the_map_of_random_params_and_window():
    for key in jax.random.split(jax.random.key(3), 1):
        params, _, _ = random_params_and_window(key, (5, 7), max_tries=2, split="test", min_shape=(1, 2))
        alone = random_params(key, (5, 7), max_tries=2, split="test", min_shape=(1, 2))
        for field in ("cells", "start", "goal"):
            np.testing.assert_array_equal(getattr(alone, field), getattr(params, field))


def test_every_size_and_offset_appears_about_uniformly():
    _, _, _, corner, size = draw(FRAME, LOW, "train", seed=4, batches=4)  # 512 maps
    n = len(size)
    for axis, lo in ((0, LOW[0]), (1, LOW[1])):
        counts = np.bincount(size[:, axis], minlength=FRAME[axis] + 1)
        assert (counts[:lo] == 0).all()
        sides = FRAME[axis] - lo + 1
        expected = n / sides
        assert counts[lo:].min() > 0.6 * expected and counts[lo:].max() < 1.4 * expected, counts
        # Offsets 0..frame-side reached for the smallest side, 0 only for the frame's side.
        assert set(corner[size[:, axis] == lo, axis]) == set(range(FRAME[axis] - lo + 1))
        assert (corner[size[:, axis] == FRAME[axis], axis] == 0).all()
    # Rows and cols drawn independently: square and flat windows both appear.
    assert ((size[:, 0] == 2) & (size[:, 1] == 8)).any() and ((size[:, 0] == 8) & (size[:, 1] == 3)).any()


def test_train_and_test_maps_never_share_a_start_goal_pair():
    _, s_train, g_train, _, _ = draw(FRAME, LOW, "train", seed=5, batches=2)
    _, s_test, g_test, _, _ = draw(FRAME, LOW, "test", seed=5, batches=2)
    assert not reserved(FRAME, s_train, g_train).any()
    assert reserved(FRAME, s_test, g_test).all()
    train = set(map(tuple, np.concatenate([s_train, g_train], axis=1).tolist()))
    test = set(map(tuple, np.concatenate([s_test, g_test], axis=1).tolist()))
    assert len(train) > 100 and len(test) > 30  # varied pairs, and still none in common
    assert not train & test


def brute_partner_counts(corner, size, shape, split):
    """(N,) the goals inside the window that ``split`` allows with each start (0 outside)."""
    h, w = shape
    cells = np.arange(h * w)
    rows, cols = cells // w, cells % w
    inside = (rows >= corner[0]) & (rows < corner[0] + size[0]) & (cols >= corner[1]) & (cols < corner[1] + size[1])
    held = np.asarray(held_out_pair(jnp.asarray(cells[:, None]), jnp.asarray(cells[None, :]), h * w))
    rule = {"all": np.ones_like(held), "train": ~held, "test": held}[split]
    allowed = rule & inside[None, :] & inside[:, None] & (cells[:, None] != cells[None, :])
    return allowed.sum(1)


@settings(max_examples=30, deadline=None)
@given(data=st.data(), shape=st.sampled_from(((5, 7), (8, 8), (3, 2))), split=st.sampled_from(SPLITS))
def test_partner_counts_match_a_brute_force_count(data, shape, split):
    size = np.array([data.draw(st.integers(1, shape[0])), data.draw(st.integers(1, shape[1]))])
    corner = np.array([data.draw(st.integers(0, shape[0] - size[0])), data.draw(st.integers(0, shape[1] - size[1]))])
    counts = _partner_counts(jnp.asarray(corner), jnp.asarray(size), shape, split)
    np.testing.assert_array_equal(counts, brute_partner_counts(corner, size, shape, split))


def one_by_two_windows(shape, want_reserved: bool):
    """Corners of 1x2 windows in ``shape`` with (True) or without (False) a reserved pair."""
    h, w = shape
    out = []
    for r in range(h):
        for c in range(w - 1):
            a, b = r * w + c, r * w + c + 1
            held = np.asarray(held_out_pair(jnp.array([a, b]), jnp.array([b, a]), h * w))
            if held.any() == want_reserved:
                out.append((r, c))
    return out


def test_a_test_window_without_a_reserved_pair_falls_back_to_the_frame():
    size = jnp.array([1, 2])
    empty, holding = one_by_two_windows(FRAME, False), one_by_two_windows(FRAME, True)
    assert empty and holding  # both kinds exist in an 8x8 frame
    corner, new_size, counts = _allowed_window(jnp.array(empty[0]), size, FRAME, "test")
    np.testing.assert_array_equal(corner, [0, 0])
    np.testing.assert_array_equal(new_size, FRAME)
    assert (np.asarray(counts) > 0).sum() > 50  # most frame cells have a reserved partner
    corner, new_size, _ = _allowed_window(jnp.array(holding[0]), size, FRAME, "test")
    np.testing.assert_array_equal(corner, holding[0])
    np.testing.assert_array_equal(new_size, size)
    corner, new_size, _ = _allowed_window(jnp.array(empty[0]), size, FRAME, "train")  # both pairs allowed
    np.testing.assert_array_equal(corner, empty[0])


def held_out_pair_numpy(start, goal, num_cells):
    """``generator.held_out_pair`` in numpy (Knuth's multiplicative hash mod 2**32)."""
    pair = (np.asarray(start, np.uint64) * num_cells + np.asarray(goal, np.uint64)) % 2**32
    return ((pair * 2654435761) % 2**32 >> 16) % HELD_OUT_BUCKETS == 0


def test_the_frame_fallback_always_has_a_pair_in_both_splits():
    cells = np.arange(64)
    np.testing.assert_array_equal(
        held_out_pair_numpy(cells[:, None], cells[None, :], 64),
        held_out_pair(jnp.asarray(cells[:, None]), jnp.asarray(cells[None, :]), 64),
    )
    # A mixed frame has >= 3 cells (its smallest window has 2 and is smaller than the frame).
    for h in range(1, 17):
        for w in range(1, 17):
            n = h * w
            if n < 3:
                continue
            s, g = np.arange(n)[:, None], np.arange(n)[None, :]
            held, other = held_out_pair_numpy(s, g, n), s != g
            assert (held & other).any(), (h, w)  # a test pair
            assert (~held & other).any(axis=1).all(), (h, w)  # a train goal for every start


def test_tiny_windows_under_test_fall_back_to_the_frame_exactly_when_they_hold_no_reserved_pair():
    shape, min_shape = (5, 7), (1, 2)
    cells, start, goal, corner, size = draw(shape, min_shape, "test", seed=6)
    check_maps(shape, min_shape, "test", cells, start, goal, corner, size)
    # The window drawn before the fallback, from the same split of each key as the generator's.
    keys = jax.random.split(jax.random.key(6000), BATCH)
    drawn = jax.vmap(lambda k: _draw_window(jax.random.split(k)[0], shape, min_shape))(keys)
    fell_back = 0
    for c0, s0, c1, s1 in zip(*map(np.asarray, drawn), corner, size, strict=True):
        if brute_partner_counts(c0, s0, shape, "test").any():
            np.testing.assert_array_equal((c1, s1), (c0, s0))
        else:
            np.testing.assert_array_equal((c1, s1), ((0, 0), shape))
            fell_back += 1
    assert 0 < fell_back < BATCH // 4  # 1x2, 1x3, 2x2 ... windows without a reserved pair: a few


def test_a_window_of_the_frame_is_the_plain_map_bitwise():
    key = jax.random.key(7)
    for split in SPLITS:
        plain = random_params(key, (5, 5), max_tries=3, split=split)
        same = random_params(key, (5, 5), max_tries=3, split=split, min_shape=(5, 5))
        for field in ("cells", "start", "goal"):
            np.testing.assert_array_equal(getattr(plain, field), getattr(same, field))


@pytest.mark.parametrize(
    ("min_shape", "message"), [((9, 2), "min_shape"), ((0, 3), "min_shape"), ((1, 1), "fewer than 2 cells")]
)
def test_the_generator_and_env_refuse_a_window_that_cannot_fit(min_shape, message):
    with pytest.raises(ValueError, match=message):
        random_params(jax.random.key(0), FRAME, min_shape=min_shape)
    with pytest.raises(ValueError, match=message):
        RandomMapGridWorld(FRAME, "grid", min_shape=min_shape)


# --------------------------------------------------------------------------- the env


def test_env_with_mixed_sizes_resets_and_steps_in_the_frame_shape():
    env = RandomMapGridWorld(FRAME, "grid", split="train", pool_size=16, min_shape=LOW)
    assert env.name == "RandomMapGridWorld-2x3-8x8-grid"
    assert RandomMapGridWorld(FRAME, "grid", min_shape=FRAME).name == RandomMapGridWorld(FRAME, "grid").name
    params = make_distribution(wall_density=0.0, hazard_density=0.0, max_steps=6)
    obs, state = jax.jit(env.reset)(jax.random.key(0), params)
    assert obs.shape == observation_shape("grid", FRAME) == env.observation_space(params).shape
    boxes = np.array([open_box(c)[1] for c in np.asarray(state.pool.cells)])  # no walls: the windows
    assert (boxes >= LOW).all() and (boxes <= FRAME).all()
    assert len({tuple(b) for b in boxes}) > 4  # many sizes in one pool
    step = jax.jit(env.step)
    dones = 0
    for i in range(40):
        key = jax.random.key(100 + i)
        obs, state, reward, terminated, truncated, _ = step(key, state, jax.random.randint(key, (), 0, 4), params)
        assert obs.shape == observation_shape("grid", FRAME)
        dones += int(terminated | truncated)
        layout = np.asarray(state.layout.cells)
        assert layout[tuple(np.asarray(state.pos))] != C.WALL  # the agent stays on its map
    assert dones >= 5  # episodes of at most 6 steps: the env went through several maps


# --------------------------------------------------------------------------- names and the config


@pytest.mark.parametrize(
    ("name", "shape", "min_shape"),
    [
        ("random-8x8", (8, 8), (8, 8)),
        ("random-4x4-8x8", (8, 8), (4, 4)),
        ("random-2x3-5x7", (5, 7), (2, 3)),
        ("random-9x9-8x8", (8, 8), (9, 9)),  # parsed; validation refuses it
        ("random-4x4-8x8-8x8", None, None),
        ("random-4x4_8x8", None, None),
        ("random-4x4-8x8\n", None, None),
        ("random-4x4-", None, None),
        ("Random-8x8", None, None),
        ("paper-5x5", None, None),
        (None, None, None),
    ],
)
def test_random_map_names_parse_strictly(name, shape, min_shape):
    assert random_map_shape(name) == shape
    assert random_map_min_shape(name) == min_shape


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("random-0x4-8x8", "map: minimum size 0x4 does not fit the frame 8x8; rule: each minimum side is 1..the frame"),
        ("random-9x4-8x8", "fix: e.g. 'random-8x4-8x8'"),
        ("random-1x1-8x8", "map: minimum size 1x1 has fewer than 2 cells; rule: room for a start and a goal"),
        ("random-1x1-8x1", "fix: e.g. 'random-2x1-8x1'"),
        ("random-4x4-65x8", "map: frame size 65x8 is out of range; rule: 1..64 per side"),
        ("random-4x4x8x8", "is not of the form 'random-HxW' (e.g. 'random-8x8') or 'random-hxw-HxW'"),
    ],
)
def test_distribution_problems_explain_bad_mixed_names(name, message):
    problems = distribution_problems(name, 0.2, 0.1)
    assert len(problems) == 1 and message in problems[0], problems


def test_distribution_problems_accept_good_mixed_names():
    for name in ("random-4x4-8x8", "random-1x2-8x8", "random-8x8-8x8", "random-64x1-64x64"):
        assert distribution_problems(name, 0.2, 0.1) == [], name


def test_config_takes_a_mixed_name_and_keys_its_programs_apart():
    config = Config(map="random-4x4-8x8", network="mvprop", obs_mode="grid", exploring_starts=False)
    assert config.random_maps and config.map_shape == (8, 8) and config.map_min_shape == (4, 4)
    plain = config.replace(map="random-8x8")
    assert plain.random_maps and plain.map_min_shape == (8, 8) and Config().map_min_shape == (5, 5)
    assert config.static_key() != plain.static_key()  # another generator, another program
    assert plain.static_key() == config.replace(map="random-8x8-8x8").static_key()
    assert config.static_key() == config.replace(map="random-4x4-8x8", wall_density=0.3).static_key()
    mixed = preset("dqn", "default", map="random-4x4-8x8", obs_mode="grid", network="mvprop")
    assert not mixed.exploring_starts and not mixed.keep_best
    for name, message in (("random-1x1-8x8", "fewer than 2 cells"), ("random-9x4-8x8", "does not fit")):
        with pytest.raises(ValueError, match=f"map: minimum size .*{message}"):
            config.replace(map=name)


def test_the_config_source_trains_and_validates_on_the_mixed_distribution():
    config = Config(
        map="random-4x4-8x8",
        network="mvprop",
        obs_mode="grid",
        exploring_starts=False,
        wall_density=0.0,
        hazard_density=0.0,
        num_eval_maps=64,
    )
    source = map_source(config)
    assert source.env.min_shape == (4, 4) and source.env.split == "train"
    dist = source.default_params()
    maps = jax.jit(source.eval_maps)(dist)
    sizes = np.array([open_box(c)[1] for c in np.asarray(maps.cells)])  # no walls: the windows
    assert (sizes >= 4).all() and (sizes <= 8).all() and len({tuple(s) for s in sizes}) > 8
    assert reserved(FRAME, np.asarray(maps.start), np.asarray(maps.goal)).all()  # the test split
    pool = np.asarray(source.env.sample_pool(jax.random.key(0), dist).cells)
    assert len({tuple(open_box(c)[1]) for c in pool}) > 8


def test_training_maps_of_held_out_runs_follow_the_mixed_name_after_plain_ones():
    from jaxplan.experiments.heldout import draw_training_maps

    mixed = Config(map="random-4x4-8x8", obs_mode="grid", network="mvprop", exploring_starts=False)
    plain = mixed.replace(map="random-8x8")
    dist = make_distribution(wall_density=0.0, hazard_density=0.0)
    plain_maps = np.asarray(draw_training_maps(plain, dist, 32).cells)
    mixed_maps = np.asarray(draw_training_maps(mixed, dist, 32).cells)  # not the plain program again
    assert (plain_maps != C.WALL).all()
    sizes = np.array([open_box(c)[1] for c in mixed_maps])
    assert (sizes >= 4).all() and (sizes < 8).any()


@pytest.mark.slow
def test_a_run_on_mixed_sizes_trains_one_program_on_maps_of_many_sizes():
    import chex

    import jaxplan

    config = preset(
        "dqn",
        "default",
        map="random-2x3-5x5",
        obs_mode="grid",
        network="mlp",
        hidden=(16,),
        total_steps=1400,
        log_every=200,
        num_eval_maps=8,
        wall_density=0.0,
        hazard_density=0.0,
    )
    result = jax.block_until_ready(jaxplan.train(config, seeds=2, devices=1))
    chex.assert_tree_all_finite((result.state.params, result.q_table, result.metrics.loss))
    eval_maps = np.asarray(result.state.eval_maps.cells)  # (seeds, M, 5, 5): the validation maps
    assert eval_maps.shape == (2, 8, 5, 5)
    sizes = {tuple(open_box(c)[1]) for c in eval_maps.reshape(-1, 5, 5)}
    pool = np.asarray(result.state.env_state.pool.cells).reshape(-1, 5, 5)  # the last row's training maps
    sizes |= {tuple(open_box(c)[1]) for c in pool}
    assert len(sizes) > 4 and all(2 <= r <= 5 and 3 <= c <= 5 for r, c in sizes)
