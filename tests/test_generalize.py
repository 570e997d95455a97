"""jaxplan.experiments.generalize: the training map stream, the held-out maps, learning that transfers to them,
and experiments/generalize.py end to end."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan import planning, train
from jaxplan.env import constants as C
from jaxplan.env import make_params, observe
from jaxplan.env.maps import parse
from jaxplan.env.mapset import MapSet
from jaxplan.experiments import generalize as G
from jaxplan.experiments import generalize_setup as S
from jaxplan.experiments import heldout as H
from jaxplan.report import generalize as R
from jaxplan.training import evaluation, loop
from jaxplan.training.sources import map_source

REPO = Path(__file__).resolve().parents[1]
SHAPE = (5, 5)
SETTINGS = S.Settings(steps=6_000, rows=5)  # rows of 1000 steps: a pool of 250 maps per row


def _reserved_numpy(shape, start, goal, buckets=10):
    """The held-out pair rule recomputed in plain numpy (not through jaxplan)."""
    h, w = shape
    pair = (np.asarray(start)[:, 0] * w + np.asarray(start)[:, 1]) * (h * w) + (
        np.asarray(goal)[:, 0] * w + np.asarray(goal)[:, 1]
    )
    mixed = (pair.astype(np.uint64) * np.uint64(2654435761)) % np.uint64(2**32)
    return (mixed >> np.uint64(16)) % np.uint64(buckets) == 0


def _keys(cells, start, goal):
    cells, start, goal = np.asarray(cells, np.int8), np.asarray(start, np.int32), np.asarray(goal, np.int32)
    return [cells[i].tobytes() + start[i].tobytes() + goal[i].tobytes() for i in range(len(cells))]


# --------------------------------------------------------------------------- the map stream


def test_training_stream_is_reachable_and_varied():
    """Episodes of the trainer's own random-map env (pooled maps, refilled every metrics row as
    the trainer does), driven by random actions: every episode's map is reachable, from the
    training split, and (almost) every episode gets a map no other episode had."""
    cfg = S.training_config("dqn", SHAPE, SETTINGS)
    env = map_source(cfg).env
    dist = S.training_distribution(cfg)
    assert env.split == "train" and env.pool_size == cfg.log_every // 4

    @jax.jit
    def row(state, key):
        key_pool, key_steps = jax.random.split(key)
        state = env.refill(key_pool, state, dist)

        def body(state, k):
            k_act, k_env = jax.random.split(k)
            action = jax.random.randint(k_act, (), 0, 4)
            _, new, _, terminated, truncated, _ = env.step(k_env, state, action, dist)
            layout = state.layout
            return new, (terminated | truncated, layout.cells, layout.start, layout.goal)

        return jax.lax.scan(body, state, jax.random.split(key_steps, cfg.log_every))

    _, state = env.reset(jax.random.key(0), dist)
    parts = []
    for k in jax.random.split(jax.random.key(1), 3):
        state, out = row(state, k)
        parts.append(jax.device_get(out))
    done, cells, start, goal = (np.concatenate([p[i] for p in parts]) for i in range(4))
    first = np.concatenate([[True], done[:-1]])  # the steps where an episode begins
    cells, start, goal = cells[first], start[first], goal[first]
    episodes = int(first.sum())
    assert episodes >= 150
    keys = _keys(cells, start, goal)
    distinct = len(set(keys))
    assert distinct >= 0.97 * episodes, (distinct, episodes)
    assert all(a != b for a, b in zip(keys, keys[1:], strict=False))  # a new map at every reset
    maps = jax.vmap(lambda c, s, g: make_params_like(c, s, g))(cells, start, goal)
    dist_to_goal = np.asarray(jax.vmap(lambda m: planning.bfs_distances(m)[m.start[0], m.start[1]])(maps))
    assert (dist_to_goal >= 1).all()  # every map is solvable
    assert not _reserved_numpy(SHAPE, start, goal).any()  # never a held-out (start, goal) pair
    assert len({s.tobytes() + g.tobytes() for s, g in zip(start, goal, strict=True)}) > 100  # varied pairs
    walls = (cells == 1).mean()
    assert 0.1 < walls < 0.25  # about the configured density (start, goal and carving clear some)


def make_params_like(cells, start, goal):
    from jaxplan.env.types import make_env_params

    return make_env_params(cells, start, goal)


# --------------------------------------------------------------------------- the held-out maps


def _leak_report(cfg, train_maps, ts):
    """``heldout.leak_check``'s figures for training maps the test drew itself (leak_check's own
    draw is the same generator program; it runs end to end in the quick generalize run)."""
    validation = MapSet.from_params(H.validation_maps(cfg, S.training_distribution(cfg)))
    return H.leak_report(MapSet.from_params(train_maps), validation, ts)


@pytest.mark.parametrize(
    "shape", [(5, 5), (8, 8), *(pytest.param(s, marks=pytest.mark.slow) for s in ((16, 16), (24, 24)))]
)
def test_heldout_maps_never_appear_in_training(shape):
    """The held-out set is seeded; its maps use only reserved (start, goal) pairs, training maps
    (the trainer's own generator) never do, and none of 20,000 training maps is a held-out map.
    Also at the larger sizes that ``--eval-sizes`` scores (and that a 16x16 run trains on), with
    4,000 training maps there: the reserved pairs already make the sets disjoint, the count
    only samples it, and drawing 24x24 maps is most of this test's time."""
    ts = H.make_test_set(shape, 1000, S.DEFAULT_WALLS, S.DEFAULT_HAZARDS)
    again = H.make_test_set(shape, 1000, S.DEFAULT_WALLS, S.DEFAULT_HAZARDS)
    other = H.make_test_set(shape, 1000, S.DEFAULT_WALLS, S.DEFAULT_HAZARDS, seed=H.TEST_SEED + 1)
    for a in ("cells", "start", "goal", "bfs"):
        np.testing.assert_array_equal(getattr(ts, a), getattr(again, a))
    assert not np.array_equal(ts.cells, other.cells)
    assert len(set(_keys(ts.cells, ts.start, ts.goal))) >= 990
    assert (ts.bfs >= 1).all()

    cfg = S.training_config("dqn", shape, S.Settings(sizes=(shape,), steps=6_000, rows=5))
    drawn = 20_000 if max(shape) <= 8 else 4_000
    train_maps = H.draw_training_maps(cfg, S.training_distribution(cfg), drawn, seed=3)
    tr_cells, tr_start, tr_goal = (np.asarray(x) for x in (train_maps.cells, train_maps.start, train_maps.goal))
    assert _reserved_numpy(shape, ts.start, ts.goal).all()
    assert not _reserved_numpy(shape, tr_start, tr_goal).any()
    test_keys = set(_keys(ts.cells, ts.start, ts.goal))
    assert not any(k in test_keys for k in _keys(tr_cells, tr_start, tr_goal))
    # Same distribution otherwise: wall shares agree.
    assert abs((ts.cells == 1).mean() - (tr_cells == 1).mean()) < 0.02

    leak = _leak_report(cfg, train_maps, ts)
    assert leak["coinciding_maps"] == 0 and leak["train_maps_drawn"] == drawn
    assert leak["test_pairs_reserved"] == 1.0 and leak["train_pairs_reserved"] == 0.0


def test_heldout_maps_never_appear_in_a_training_stream_of_mixed_sizes():
    """``--mix-from 4x4`` on 8x8: the training stream holds maps of many sizes in the 8x8 frame
    (walls around), none of them a held-out 8x8 map, none on a reserved (start, goal) pair."""
    shape = (8, 8)
    ts = H.make_test_set(shape, 1000, S.DEFAULT_WALLS, S.DEFAULT_HAZARDS)
    cfg = S.training_config("dqn", shape, S.Settings(sizes=(shape,), mix_from=(4, 4), steps=6_000, rows=5))
    assert cfg.map == "random-4x4-8x8"
    train_maps = H.draw_training_maps(cfg, S.training_distribution(cfg), 5_000, seed=3)
    cells, start, goal = (np.asarray(x) for x in (train_maps.cells, train_maps.start, train_maps.goal))
    assert not _reserved_numpy(shape, start, goal).any()
    test_keys = set(_keys(ts.cells, ts.start, ts.goal))
    assert not any(k in test_keys for k in _keys(cells, start, goal))
    # Many sizes: the rows and columns holding any non-wall cell span 4..8 (at most the window).
    rows = (cells != C.WALL).any(axis=2).sum(axis=1)
    cols = (cells != C.WALL).any(axis=1).sum(axis=1)
    assert rows.max() == 8 and cols.max() == 8 and (rows <= 5).mean() > 0.2 and (cols <= 5).mean() > 0.2
    leak = _leak_report(cfg, train_maps, ts)
    assert leak["coinciding_maps"] == 0 and leak["train_pairs_reserved"] == 0.0


def test_test_set_files_round_trip(tmp_path):
    ts = H.make_test_set((4, 6), 40, 0.25, 0.05)
    npz, txt = H.save_maps(tmp_path, ts)
    back = H.load_maps(npz)
    assert back.shape == (4, 6) and back.info["seed"] == H.TEST_SEED and back.info["walls"] == 0.25
    for a in ("cells", "start", "goal", "bfs"):
        np.testing.assert_array_equal(getattr(back, a), getattr(ts, a))
    blocks = txt.read_text().strip().split("\n\n")[1:]  # after the header
    assert len(blocks) == 40
    for i, block in enumerate(blocks):
        grid = parse("\n".join(line for line in block.splitlines() if not line.startswith(";")))
        np.testing.assert_array_equal(grid.cells, ts.cells[i])
        assert grid.start == tuple(ts.start[i]) and grid.goal == tuple(ts.goal[i])
    bfs = np.asarray(jax.vmap(lambda m: planning.bfs_distances(m)[m.start[0], m.start[1]])(back.params()))
    np.testing.assert_array_equal(bfs, ts.bfs)


def test_maps_drawn_in_chunks_are_those_of_one_call(monkeypatch):
    """``draw_in_chunks``: 70 maps in chunks of 32 (the last padded) are the maps of one call on
    all 70 keys, and every call gets a whole chunk (one compiled program for every count)."""
    from jaxplan.env.generator import random_params

    monkeypatch.setattr(H, "MAP_CHUNK", 32)
    one = jax.jit(jax.vmap(lambda k: random_params(k, (4, 6), 0.25, 0.05, split="test")))
    sizes = []

    def generate(keys):
        sizes.append(keys.shape[0])
        return one(keys)

    keys = jax.random.split(jax.random.key(7), 70)
    got, want = H.draw_in_chunks(generate, keys), one(keys)
    assert sizes == [32, 32, 32]
    with pytest.raises(ValueError, match="at least one map"):
        H.draw_in_chunks(generate, keys[:0])
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert g.shape == w.shape and g.dtype == w.dtype
        np.testing.assert_array_equal(g, w)


# --------------------------------------------------------------------------- scoring


def test_rates_and_difficulty_buckets():
    bfs = np.array([1, 2, 3, 4, 8, 8])
    success = np.array([[1, 1, 1, 0, 1, 0], [1, 0, 0, 0, 0, 0]], bool)
    hazard = np.array([[0, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0]], bool)
    length = np.array([[1, 2, 5, 36, 8, 36], [3, 1, 36, 36, 36, 36]])
    r = H.per_seed_rates(success, hazard, length, bfs)
    np.testing.assert_allclose(r["success"], [4 / 6, 1 / 6])
    np.testing.assert_allclose(r["hazard"], [1 / 6, 1 / 6])
    np.testing.assert_allclose(r["optimal"], [3 / 6, 0.0])
    np.testing.assert_allclose(r["length_ratio"], [(1 + 1 + 5 / 3 + 1) / 4, 3.0])
    s = H.summarize(success, hazard, length, bfs)
    assert s["success"]["value"] == pytest.approx(5 / 12)
    assert s["success"]["lo"] <= s["success"]["value"] <= s["success"]["hi"]
    got = {b["bucket"]: (b["maps"], b["success"]["value"]) for b in s["buckets"]}
    assert got == {"1-2": (2, pytest.approx(0.75)), "3-4": (2, pytest.approx(0.25)), "7-9": (2, pytest.approx(0.25))}


def test_rates_with_per_seed_maps():
    """Seeds scored on their own maps: (S, M) BFS lengths; each seed's rate is over its own M maps."""
    success = np.array([[1, 1, 0, 0], [1, 1, 1, 1]], bool)
    bfs = np.array([[1, 2, 3, 4], [2, 2, 2, 2]])
    length = np.array([[1, 4, 16, 16], [2, 2, 2, 3]])
    r = H.per_seed_rates(success, np.zeros_like(success), length, bfs)
    np.testing.assert_allclose(r["success"], [0.5, 1.0])
    np.testing.assert_allclose(r["optimal"], [0.25, 0.75])
    np.testing.assert_allclose(r["length_ratio"], [1.5, (1 + 1 + 1 + 1.5) / 4])


def test_chunked_evaluation_matches_the_trainer(monkeypatch):
    """``evaluate_params`` scores maps in fixed-size chunks (padding the last): same results as
    ``loop.evaluate_params_on_maps`` on all maps at once, per seed."""
    monkeypatch.setattr(evaluation, "EVAL_CHUNK", 64)
    settings = S.Settings(steps=6_000, rows=5, network="mlp", hidden=(16,))
    cfg = S.training_config("dqn", SHAPE, settings)
    ts = H.make_test_set(SHAPE, 150, S.DEFAULT_WALLS, S.DEFAULT_HAZARDS)
    maps = ts.params()
    obs = jnp.zeros(loop.parts(cfg).obs_shape)
    params = jax.jit(jax.vmap(lambda k: loop.parts(cfg).network.init(k, obs)))(jax.random.split(jax.random.key(0), 2))
    got = evaluation.score_seeds_on_maps(cfg, params, maps, gallery=[3, 7])
    want, q = jax.vmap(lambda p: loop.evaluate_params_on_maps(cfg, p, maps))(params)
    np.testing.assert_array_equal(got["success"], np.asarray(want.success))
    np.testing.assert_array_equal(got["hazard"], np.asarray(want.hit_hazard))
    np.testing.assert_array_equal(got["length"], np.asarray(want.length))
    assert len(got["paths"]) == 2 and len(got["paths"][0]) == 2
    for s in range(2):
        for g, m in enumerate([3, 7]):
            walk = planning.greedy_rollout(q[s, m], jax.tree.map(lambda x, m=m: x[m], maps))
            assert got["paths"][s][g] == np.asarray(walk.path[: int(walk.length) + 1]).tolist()


def test_size_generalization_scores_the_saved_parameters_on_other_sizes(tmp_path, monkeypatch):
    """A random cell's parameters go through its msgpack file and are scored on the held-out maps of
    another size: the same outcomes as scoring the in-memory parameters (the network plans over
    the larger grid, H+W+4 steps of it); a second pass reads the cached file and scores nothing."""
    from flax import serialization

    from jaxplan.agents.networks import vin_iterations
    from jaxplan.experiments.runner import CellStore, Progress
    from jaxplan.training.files import atomic_write

    # Without the plan options: the fixed point (scoring to convergence) would hide the depth.
    cfg = S.training_config("dqn", SHAPE, S.Settings(steps=6_000, rows=5, hidden=(16,), plan=()))
    parts = loop.parts(cfg)
    obs = jnp.zeros(parts.obs_shape)
    params = jax.jit(jax.vmap(lambda k: parts.network.init(k, obs)))(jax.random.split(jax.random.key(3), 2))
    test_sets = {ts.name: ts for ts in (H.make_test_set(s, 40, 0.2, 0.1) for s in (SHAPE, (8, 8)))}
    cell = G.Cell("random", "dqn", "5x5", cfg, {}, "c0ffee")
    store = CellStore(tmp_path)
    atomic_write(G.params_file(store, cell), serialization.msgpack_serialize(jax.device_get(params)))
    jobs = G.cross_plan([cell, G.Cell("paper", "dqn", "paper-5x5", cfg, {}, "beef")], test_sets)
    assert [j.on for j in jobs] == ["8x8"]  # random cells only, other sizes only
    got = G.run_cross_scores(jobs, test_sets, store, Progress("t", [], enabled=False))[jobs[0]]
    success, hazard, length = H.decode(got["evaluation"])
    want, q = jax.vmap(lambda p: loop.evaluate_params_on_maps(cfg, p, test_sets["8x8"].params()))(params)
    np.testing.assert_array_equal(success, np.asarray(want.success))
    np.testing.assert_array_equal(hazard, np.asarray(want.hit_hazard))
    np.testing.assert_array_equal(length, np.asarray(want.length))
    assert success.shape == (2, 40)
    one = jax.tree.map(lambda x: x[0], params)
    grid = jax.tree.map(lambda x: x[0], test_sets["8x8"].params())
    plan_obs = observe(cfg.obs_mode, jnp.zeros((2,), jnp.int32), grid)
    planned = {n: jax.jit(parts.network.clone(every_cell=True, iterations=n).apply)(one, plan_obs) for n in (9, 20)}
    assert vin_iterations((8, 8)) == 20 and vin_iterations(SHAPE) == 14
    # the 8x8 grid's own depth (up to float rounding: vmapped over seeds there, not here)
    np.testing.assert_allclose(np.asarray(q[0, 0]), np.asarray(planned[20]), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(planned[9]), np.asarray(planned[20]))
    monkeypatch.setattr(evaluation, "score_seeds_on_maps", lambda *a, **k: pytest.fail("scored again"))
    again = G.run_cross_scores(G.cross_plan([cell], test_sets), test_sets, store, Progress("t", [], enabled=False))
    assert list(again.values())[0]["evaluation"] == got["evaluation"]


def test_random_walks_on_a_corridor():
    one = make_params("corridor-1x4", max_steps=100)
    maps = jax.tree.map(lambda x: jnp.broadcast_to(x, (3, *jnp.shape(x))), one)
    long = evaluation.random_walks(maps, 16, 200)
    assert long["success"].mean() > 0.99 and not long["hazard"].any()
    assert (long["length"][long["success"]] >= 3).all()
    short = evaluation.random_walks(maps, 16, 2)  # the goal is 3 moves away
    assert not short["success"].any() and (short["length"] == 2).all()


# --------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_short_training_on_random_maps_beats_a_random_policy():
    """A short run (2 seeds) on 5x5 random maps plans on held-out maps clearly better than a
    uniform random policy given the env's full time limit (4x the greedy walk's H*W moves)."""
    settings = S.Settings(seeds=2, steps=SHORT_STEPS, rows=4)
    cfg = S.training_config("dqn", SHAPE, settings)
    result = train(cfg, seeds=2, seed=0, env_params=S.training_distribution(cfg))
    ts = H.make_test_set(SHAPE, 300, S.DEFAULT_WALLS, S.DEFAULT_HAZARDS)
    ev = evaluation.score_seeds_on_maps(cfg, result.state.params, ts.params())
    agent = ev["success"].mean(axis=1)  # per seed
    walk = evaluation.random_walks(ts.params(), 8, S.max_steps_for(SHAPE))["success"].mean()
    assert agent.min() > walk + SHORT_MARGIN, (agent, walk)
    ok = ev["success"]
    assert (ev["length"][ok] / ts.bfs[np.nonzero(ok)[1]]).mean() < 1.2  # near-shortest when it arrives


SHORT_STEPS = 61_000
SHORT_MARGIN = 0.10


# --------------------------------------------------------------------------- the command line


@pytest.mark.parametrize(
    "argv",
    [
        ["--sizes", "5by5"],
        ["--sizes", "0x5"],
        ["--sizes", "5x5,5x5"],
        ["--eval-sizes", "16by16"],
        ["--eval-sizes", "5x5,8x8"],  # 5x5 is trained on (the default sizes)
        ["--eval-sizes", "16x16", "--network", "mlp"],  # its parameters fit one size
        ["--algorithms", "dqn,foo"],
        ["--algorithms", "tabular"],
        ["--seeds", "0"],
        ["--steps", "many"],
        ["--walls", "1.5"],
        ["--walls", "0.6", "--hazards", "0.5"],
        ["--hidden", "a,b"],
        ["--lr", "0"],
        ["--lr", "fast"],
        ["--lr", "nan"],
        ["--lr-decay-to", "1.5"],
        ["--lr-decay-to", "-0.1"],
        ["--network", "transformer"],
        ["--mix-from", "9x9", "--sizes", "8x8"],  # larger than the trained size
        ["--mix-from", "4x4,5x5"],
        ["--mix-from", "1x1"],  # no room for a start and a goal
        ["--mix-from", "four"],
        ["--plan", "scale_free,telepathy"],
        ["--plan", "scale_free", "--network", "vin"],  # options of mvprop
        ["--imitation-updates", "-1"],
        ["--imitation-updates", "10", "--network", "mlp"],  # planning networks only
        ["--bogus"],
    ],
)
def test_bad_flags_are_one_line_errors(argv, capsys):
    assert G.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("generalize.py: error:") and "\n" not in err, err


def test_out_must_be_a_folder(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert G.main(["--out", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_settings_defaults_and_quick():
    s = S.parse_args([])
    assert s.algorithms == S.ALGORITHMS and s.sizes == ((8, 8),) and s.test_maps == 1000
    assert s.network == "mvprop" and s.seeds == 4
    assert s.eval_sizes == ((5, 5), (12, 12), (16, 16), (24, 24), (32, 32), (64, 64))
    # The default scoring sizes leave out trained ones; "none" and networks of one size have none.
    assert S.parse_args(["--sizes", "16x16"]).eval_sizes == ((5, 5), (12, 12), (24, 24), (32, 32), (64, 64))
    assert S.parse_args(["--eval-sizes", "none"]).eval_sizes == ()
    assert S.parse_args(["--network", "mlp"]).eval_sizes == () and S.parse_args(["--quick"]).eval_sizes == ()
    assert S.parse_args(["--network", "vin", "--eval-sizes", "12x12"]).eval_sizes == ((12, 12),)
    q = S.parse_args(["--quick", "--algorithms", "improved"])
    assert q.algorithms == ("double_dueling",) and q.sizes == ((5, 5),) and q.seeds == 2
    cfg = S.training_config("dueling", (8, 8), s)
    assert cfg.map == "random-8x8" and cfg.obs_mode == "grid" and cfg.dueling
    assert abs(cfg.total_steps - S.default_steps((8, 8))) <= cfg.log_every / 2 and abs(cfg.num_rows - S.ROWS) <= 4
    assert cfg.eps_decay_steps == cfg.total_steps  # epsilon anneals over the whole run
    assert cfg.lr == S.RECIPE["lr"] and S.training_config("dueling", (8, 8), S.parse_args(["--lr", "5e-4"])).lr == 5e-4
    assert cfg.lr_decay_to == 1.0 and not cfg.keep_best  # the recipe: a constant rate, the last row's network
    # The value propagation network's options, all on by default; --plan picks, "none" drops them.
    assert s.plan == S.PLAN and cfg.plan_scale_free and cfg.plan_goal_gate and cfg.plan_wall_gate
    assert cfg.plan_fixed_point and S.parse_args(["--plan", "none"]).plan == ()
    some = S.training_config("dqn", (8, 8), S.parse_args(["--plan", "scale_free,fixed_point"]))
    assert some.plan_scale_free and some.plan_fixed_point and not (some.plan_goal_gate or some.plan_wall_gate)
    assert S.parse_args(["--network", "vin"]).plan == () and S.parse_args(["--network", "mlp"]).imitation_updates == 0
    assert (
        s.imitation_updates == S.IMITATION_UPDATES and S.parse_args(["--imitation-updates", "0"]).imitation_updates == 0
    )
    tuned = S.training_config("dqn", (8, 8), S.parse_args(["--lr-decay-to", "0.1", "--keep-best"]))
    assert tuned.lr_decay_to == 0.1 and tuned.keep_best
    # --mix-from: each trained size on a mix from that size up to it (the size itself: plain maps).
    mixed = S.parse_args(["--sizes", "4x4,8x8", "--mix-from", "4x4"])
    assert mixed.mix_from == (4, 4) and mixed.to_dict()["mix_from"] == "4x4" and s.mix_from is None
    assert S.training_config("dqn", (8, 8), mixed).map == "random-4x4-8x8"
    assert S.training_config("dqn", (4, 4), mixed).map == "random-4x4"
    # The report names what such agents saw.
    assert R.trained_label({"settings": mixed.to_dict()}, "8x8") == "4x4..8x8 mix"
    assert R.trained_label({"settings": mixed.to_dict()}, "4x4") == "4x4"
    assert R.trained_label({"settings": s.to_dict()}, "8x8") == "8x8"


# The end-to-end run's algorithms: two that share one compiled program per kind of cell (the
# random-map agent, the fixed-map baseline), so the run compiles each kind once.
E2E_ALGORITHMS = ("dqn", "double")


@pytest.mark.slow
def test_quick_end_to_end_writes_the_files_and_resumes(tmp_path, capsys):
    out = tmp_path / "gen"
    args = ["--quick", "--out", str(out), "--eval-sizes", "8x8", "--algorithms", ",".join(E2E_ALGORITHMS)]
    args += ["--lr", "2e-3", "--keep-best"]
    assert G.main(args) == 0  # in this process: its programs are this worker's
    stderr = capsys.readouterr().err
    names = {p.name for p in out.iterdir()}
    figures = {"curves.png", "difficulty.png", "heldout.png", "gallery.png", "size_generalization.png", "by_length.png"}
    assert {"results.json", "summary.md", *figures} <= names
    assert {p.name for p in (out / "test_maps").iterdir()} == {"5x5.npz", "5x5.txt", "8x8.npz", "8x8.txt"}
    cells = sorted((out / "cells").glob("[!c]*.json"))
    # The random-map runs, the fixed-map baselines and the imitation baseline (scored on 8x8 too).
    assert len(cells) == 2 * len(E2E_ALGORITHMS) + 1
    assert len(list((out / "cells").glob("cross-5x5-*-on-8x8-*.json"))) == len(E2E_ALGORITHMS) + 1
    assert len(list((out / "cells").glob("random-5x5-*.params.msgpack"))) == len(E2E_ALGORITHMS)
    assert len(list((out / "cells").glob("imitation-5x5-imitation-*.params.msgpack"))) == 1
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    doc = json.loads((out / "results.json").read_text())
    e = doc["sizes"]["5x5"]
    assert set(e["algorithms"]) == set(E2E_ALGORITHMS)
    assert set(e["baselines"]["paper_fixed_map"]) == set(E2E_ALGORITHMS)
    assert e["leak_check"]["coinciding_maps"] == 0 and e["test_set"]["maps"] == 100
    for a in e["algorithms"].values():
        assert len(a["curves"]["greedy_success"]) == 2 and 0.0 <= a["success"]["value"] <= 1.0
        assert [b["maps"] for b in a["buckets"]] and sum(b["maps"] for b in a["buckets"]) == 100
    assert doc["target"]["reached"] is None  # 8x8 not run in --quick
    assert set(doc["sizes"]) == {"5x5"} and set(doc["eval_sizes"]) == {"8x8"}  # 8x8 scored, never trained on
    assert doc["eval_sizes"]["8x8"]["leak_check"]["coinciding_maps"] == 0
    imitation = e["baselines"]["imitation"]
    assert imitation["updates"] == S.QUICK["imitation_updates"] and 0.0 <= imitation["success"]["value"] <= 1.0
    assert set(doc["size_generalization"]["5x5"]) == {*E2E_ALGORITHMS, "imitation"}
    for alg, row in doc["size_generalization"]["5x5"].items():
        assert set(row) == {"5x5", "8x8"} and row["5x5"]["trained_on"] and not row["8x8"]["trained_on"]
        own = imitation if alg == "imitation" else e["algorithms"][alg]
        assert row["5x5"]["success"] == own["success"]  # the cell's own score, unchanged
        assert len(row["8x8"]["per_seed_success"]) == 2 and 0.0 <= row["8x8"]["success"]["value"] <= 1.0
        assert sum(b["maps"] for b in row["8x8"]["by_length"]) == 100
    summary = (out / "summary.md").read_text()
    assert "**Target**" in summary and "What limited it" in summary and "## Size generalization" in summary
    assert "Tamar et al., 2016" in summary and "| this run: " in summary and "imitation of BFS actions" in summary
    assert "Success by BFS length from the start" in summary
    assert doc["recipe"]["lr"] == 2e-3 and "Adam lr 0.002," in summary  # --lr, as trained
    for a in e["algorithms"].values():  # keep_best: each seed's kept row, the last row's score beside it
        k = a["kept_policy"]
        assert len(k["env_steps"]) == 2 and set(k["env_steps"]) <= set(a["curves"]["env_steps"])
        assert len(k["last_row_per_seed"]) == 2 and all(0.0 <= v <= 3.0 for v in k["validation_score"])
    assert "Policy kept (`keep_best`)" in summary
    assert e["leak_check"]["validation_maps"] == 100 and 0 <= e["leak_check"]["validation_coinciding"] <= 100
    trained = [json.loads(c.read_text())["identity"]["config"] for c in (out / "cells").glob("random-*.json")]
    assert len(trained) == len(E2E_ALGORITHMS) and all(c["lr"] == 2e-3 for c in trained)
    assert "generalize: [" in stderr  # the progress lines
    # Resume: every cell is loaded, nothing trains again.
    assert G.main(args) == 0
    again_stderr = capsys.readouterr().err
    doc2 = json.loads((out / "results.json").read_text())
    assert doc2["timing"]["trained_cells"] == 0 and doc2["timing"]["skipped_cells"] == 2 * len(E2E_ALGORITHMS) + 1
    assert doc2["sizes"]["5x5"]["algorithms"]["dqn"]["success"] == e["algorithms"]["dqn"]["success"]
    assert doc2["size_generalization"] == doc["size_generalization"] and "on held-out 8x8" not in again_stderr
