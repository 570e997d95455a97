"""The fused loop (``jaxplan.training.loop``) and the driver: target updates, the TD target in
the loop, determinism, seed independence, one compile per static config, the batch driver,
finiteness and truncation vs termination.

Compiles are the cost here (seconds each), so every test shares a few module-scoped programs
built from one tiny static config.
"""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PER_EPISODE, assert_outputs_finite, bitwise_equal

import jaxplan
from jaxplan.agents.replay import Transition
from jaxplan.env import make_env_params, make_params, observe
from jaxplan.presets import preset
from jaxplan.training import loop, make_train, programs, seed_keys

pytestmark = pytest.mark.xdist_group("trainer")

CFG = preset(
    "dqn",
    "default",
    map="corridor-1x4",
    total_steps=1200,
    learning_starts=200,
    log_every=200,
    buffer_size=500,
    batch_size=32,
    eps_decay_steps=500,
    exploring_starts=False,  # episodes restart at the map's start: the reset tests below check it
)
CFG_DOUBLE = CFG.replace(algorithm="double")
LEARN_STEPS = 12


def _take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


# --------------------------------------------------------------------------- pieces of one run


@pytest.fixture(scope="module")
def init_fn():
    """jit(loop.init), always called with (key, hparams, env_params) so it traces once."""
    return jax.jit(functools.partial(loop.init, CFG))


@pytest.fixture(scope="module")
def learn_loop():
    """LEARN_STEPS calls of loop.learn; returns the params and target params after each."""

    def learn_steps(state):
        def body(s, _):
            s, loss = loop.learn(CFG, s)
            return s, (s.params, s.target_params, loss, s.learn_steps)

        return jax.lax.scan(body, state, None, length=LEARN_STEPS)

    return jax.jit(learn_steps)


def _start(init_fn, seed=0, **hp_changes):
    base = CFG.hyperparams()
    hp = base.replace(**{k: jnp.asarray(v, getattr(base, k).dtype) for k, v in hp_changes.items()})
    return init_fn(jax.random.key(seed), hp, make_env_params(*_corridor(), max_steps=CFG.max_steps))


def _corridor():
    grid = jaxplan.env.get_map("corridor-1x4")
    return grid.cells, grid.start, grid.goal


@functools.lru_cache
def _observe(col: int) -> np.ndarray:
    """The config's observation of the agent at (0, col) on the corridor."""
    params = make_env_params(*_corridor())
    return np.asarray(observe(CFG.obs_mode, jnp.array([0, col], jnp.int32), params))


def test_init_prefills_without_learning(init_fn):
    state = _start(init_fn)
    assert int(state.env_steps) == CFG.learning_starts
    assert int(state.learn_steps) == 0
    assert int(state.buffer.size) == CFG.learning_starts and int(state.buffer.ptr) == CFG.learning_starts
    assert bitwise_equal(state.params, state.target_params)
    np.testing.assert_allclose(state.v_star, [[0.81, 0.9, 1.0, 0.0]], rtol=1e-6)
    # Another seed: another initial network and another prefill trajectory.
    other = _start(init_fn, seed=1)
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(other.params), strict=True):
        assert not np.array_equal(a, b) or not np.any(a)  # zero-initialized biases may agree
    assert not np.array_equal(state.buffer.data.action, other.buffer.data.action)


@pytest.mark.parametrize("period", [1, 3, 5])
def test_hard_target_changes_exactly_every_period_learn_steps(init_fn, learn_loop, period):
    state = _start(init_fn, target_period=period, tau=1.0)
    _, (params, targets, losses, steps) = learn_loop(state)
    np.testing.assert_array_equal(steps, np.arange(1, LEARN_STEPS + 1))
    chex.assert_tree_all_finite(losses)
    previous_target, last_copied = state.target_params, state.params
    for k in range(1, LEARN_STEPS + 1):
        online, target = _take(params, k - 1), _take(targets, k - 1)
        if k % period == 0:
            last_copied = online
        # Bitwise the online params of the last multiple of the period (the initial ones before).
        assert bitwise_equal(target, last_copied), k
        # It changes at those steps and only there.
        assert bitwise_equal(target, previous_target) == (k % period != 0), k
        previous_target = target
    # The online network itself moves at every step.
    for k in range(1, LEARN_STEPS):
        assert not bitwise_equal(_take(params, k - 1), _take(params, k))


@pytest.mark.parametrize(("period", "tau"), [(1, 0.25), (4, 0.05)])
def test_soft_target_moves_by_tau_at_update_steps_only(init_fn, learn_loop, period, tau):
    state = _start(init_fn, target_period=period, tau=tau)
    _, (params, targets, _, _) = learn_loop(state)
    old = state.target_params
    for k in range(1, LEARN_STEPS + 1):
        online, target = _take(params, k - 1), _take(targets, k - 1)
        if k % period == 0:
            expected = jax.tree.map(lambda p, t: tau * np.asarray(p) + (1 - tau) * np.asarray(t), online, old)
            jax.tree.map(lambda e, t: np.testing.assert_allclose(t, e, rtol=1e-5, atol=1e-7), expected, target)
            assert not bitwise_equal(target, online)  # not a hard copy
        else:
            assert bitwise_equal(target, old), k
        old = target


def test_learning_rate_is_traced_and_scales_the_first_update(init_fn, learn_loop):
    # The learning rate multiplies the optimizer's direction (for Adam, about sign(g) at the
    # first step), so doubling it doubles the first parameter change: it is traced, not baked in.
    s1 = _start(init_fn, lr=1e-3)
    s2 = _start(init_fn, lr=2e-3)
    (_, (p1, _, _, _)), (_, (p2, _, _, _)) = learn_loop(s1), learn_loop(s2)
    d1 = jax.tree.map(lambda a, b: np.asarray(a[0]) - np.asarray(b), p1, s1.params)
    d2 = jax.tree.map(lambda a, b: np.asarray(a[0]) - np.asarray(b), p2, s2.params)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(y, 2 * x, rtol=1e-3, atol=1e-8), d1, d2)


@pytest.mark.parametrize("double", [False, True])
def test_loss_bootstraps_only_non_terminated_transitions(init_fn, double):
    state = _start(init_fn)
    params = state.params
    target = jax.tree.map(lambda x: x * 1.5 + 0.01, params)  # a different target network
    batch = Transition(
        obs=jnp.stack([_observe(c) for c in (0, 1, 2, 2, 1, 0)]),
        action=jnp.array([0, 1, 2, 3, 3, 1], jnp.int32),
        reward=jnp.array([0.0, 1.0, -1.0, 0.0, 1.0, 0.5], jnp.float32),
        next_obs=jnp.stack([_observe(c) for c in (0, 3, 1, 3, 2, 0)]),
        terminated=jnp.array([False, True, True, False, False, True]),
    )
    hp = CFG.hyperparams().replace(discount=jnp.float32(0.8), double=jnp.array(double))
    loss = jax.jit(functools.partial(loop.loss, CFG))(params, target, batch, hp)

    apply = loop.parts(CFG).network.apply
    q = np.asarray(apply(params, batch.obs))
    q_next_target = np.asarray(apply(target, batch.next_obs))
    q_next_online = np.asarray(apply(params, batch.next_obs))
    a = np.asarray(batch.action)
    # Double: the online net picks the action, the target net scores it.
    bootstrap = q_next_target[np.arange(6), q_next_online.argmax(-1)] if double else q_next_target.max(-1)
    y = np.asarray(batch.reward) + 0.8 * np.where(np.asarray(batch.terminated), 0.0, bootstrap)
    td = y - q[np.arange(6), a]
    per_example = {"mse": td**2, "huber": np.where(np.abs(td) <= 1, 0.5 * td**2, np.abs(td) - 0.5)}[CFG.loss]
    assert float(loss) == pytest.approx(float(per_example.mean()), rel=1e-5)


def _corridor_reference(actions, max_steps):
    """Plain-Python corridor 1x4 (start col 0, goal col 3): per step (obs col, next col, term, trunc)."""
    col, t, rows = 0, 0, []
    for a in actions:
        nxt = {0: col, 1: col, 2: max(col - 1, 0), 3: col + 1}[int(a)]
        t += 1
        terminated = nxt == 3
        truncated = (t >= max_steps) and not terminated
        rows.append((col, nxt, terminated, truncated))
        col, t = (0, 0) if terminated or truncated else (nxt, t)
    return rows


def test_buffer_bootstraps_through_truncation_not_termination(init_fn):
    # A 6-step time limit on the corridor: random prefill episodes end both ways.
    max_steps = 6
    env_params = make_env_params(*_corridor(), max_steps=max_steps)
    n = CFG.learning_starts
    n_term = n_trunc = n_trunc_moved = 0
    for seed in range(4):
        state = init_fn(jax.random.key(seed), CFG.hyperparams(), env_params)
        data = jax.tree.map(np.asarray, state.buffer.data)
        rows = _corridor_reference(data.action[:n], max_steps)
        for i, (col, nxt, terminated, truncated) in enumerate(rows):
            np.testing.assert_allclose(data.obs[i], _observe(col), err_msg=str(i))
            # next_obs is the observation before the auto-reset, at terminations and truncations.
            np.testing.assert_allclose(data.next_obs[i], _observe(nxt), err_msg=str(i))
            assert bool(data.terminated[i]) == terminated, i
            if truncated:
                assert not data.terminated[i]  # the target bootstraps through a time limit
                n_trunc += 1
                if i + 1 < n:
                    np.testing.assert_allclose(data.obs[i + 1], _observe(0))  # the env did reset ...
                    n_trunc_moved += nxt != 0  # ... yet next_obs is the final cell, not the start
            n_term += terminated
        # Unfilled slots are untouched.
        assert not data.terminated[n:].any() and not data.action[n:].any()
    # Both kinds of episode end were exercised (about 4 terminations and 30 truncations a seed).
    assert n_term >= 3 and n_trunc >= 40 and n_trunc_moved >= 10, (n_term, n_trunc, n_trunc_moved)


# --------------------------------------------------------------------------- whole runs


@pytest.fixture(scope="module")
def vmapped_runs():
    """The user's spelling, jax.jit(jax.vmap(make_train(config)))(keys), with a trace counter:
    the same keys twice, then other keys."""
    train_fn, traces = make_train(CFG), []

    def counted(key):
        traces.append(1)
        return train_fn(key)

    fn = jax.jit(jax.vmap(counted))
    first = jax.block_until_ready(fn(seed_keys(0, 2)))
    second = jax.block_until_ready(fn(seed_keys(0, 2)))
    other = jax.block_until_ready(fn(seed_keys(7, 2)))
    return first, second, other, traces


def _hp_batch(lrs, discounts, **extra):
    base = CFG.hyperparams()
    n = len(lrs)
    hp = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), base)
    return hp.replace(lr=jnp.asarray(lrs, jnp.float32), discount=jnp.asarray(discounts, jnp.float32), **extra)


@pytest.fixture(scope="module")
def driver_runs():
    """jaxplan.train on a fresh compile cache, counting traces of the train function."""
    traces = []
    original = loop.train_one

    def counting(config, key, hparams=None, env_params=None):
        traces.append(config.algorithm)
        return original(config, key, hparams, env_params)

    with pytest.MonkeyPatch.context() as mp:
        programs.clear()  # a fresh compile cache
        mp.setattr(loop, "train_one", counting)
        runs = {}
        runs["dqn"] = jaxplan.train(CFG, seeds=3)
        runs["double"] = jaxplan.train(CFG_DOUBLE, seeds=3)
        runs["dqn_again"] = jaxplan.train(CFG, seeds=3)
        runs["hp_a"] = jaxplan.train(CFG, seeds=3, seed=1, hparams=_hp_batch([1e-3, 3e-3, 1e-2], [0.9, 0.8, 0.99]))
        runs["hp_b"] = jaxplan.train(CFG, seeds=3, seed=2, hparams=_hp_batch([5e-4, 5e-4, 2e-3], [0.5, 0.95, 0.9]))
        # A goal-less corridor with a huge time limit: no episode ever ends (same shapes, same program).
        cells = np.zeros((1, 4), np.int8)
        runs["no_episodes"] = jaxplan.train(CFG, seeds=3, env_params=make_env_params(cells, (0, 0), (0, 3), 10**6))
        compiled = [key for key in programs.cached_keys() if key[1] == "train"]
    jax.block_until_ready(runs)
    return runs, traces, compiled


def test_jit_vmap_make_train_works_with_leading_seed_axis(vmapped_runs):
    result = vmapped_runs[0]
    assert result.metrics.loss.shape == (2, CFG.num_rows)
    np.testing.assert_array_equal(result.metrics.env_steps[0], np.arange(400, 1201, 200))
    assert result.q_table.shape == (2, 1, 4, 4)
    assert result.evaluation.success.shape == (2,)
    np.testing.assert_array_equal(result.state.learn_steps, CFG.num_rows * CFG.updates_per_row)


def test_make_train_traces_once_for_new_batches_of_seeds(vmapped_runs):
    first, _, other, traces = vmapped_runs
    assert len(traces) == 1, "a new batch of seeds retraced make_train"
    assert not bitwise_equal(first.state.params, other.state.params)


def test_pure_make_train_path_equals_the_driver_bitwise():
    """``jax.jit(jax.vmap(make_train(config)))(keys)`` (defaults closed over as constants) gives
    the driver's run bitwise, for both targets: the constant ``double`` is not folded into
    another program (that fold made the pure path 1.6x slower, see ``loop.loss``)."""
    for config in (CFG, CFG_DOUBLE):
        pure = jax.jit(jax.vmap(make_train(config)))(seed_keys(0, 3))
        run = jaxplan.train(config, seeds=3, devices=1)
        # bias_mean, a mean over the map's cells of Q - V*, is reduced in another order when the
        # map is a constant: equal up to float rounding. Everything else is equal bitwise.
        np.testing.assert_allclose(pure.metrics.bias_mean, run.metrics.bias_mean, rtol=1e-6, atol=1e-7)
        same = lambda r: r._replace(metrics=r.metrics._replace(bias_mean=None))  # noqa: E731
        assert bitwise_equal(same(pure), same(run))


def test_same_seed_gives_bitwise_identical_results(vmapped_runs, driver_runs):
    first, second, _, _ = vmapped_runs
    assert bitwise_equal(first.state.params, second.state.params)
    assert bitwise_equal(first.metrics, second.metrics)
    assert bitwise_equal(first, second)  # everything: final carry, metrics, evaluation, Q table
    runs, _, _ = driver_runs
    assert bitwise_equal(runs["dqn"].state.params, runs["dqn_again"].state.params)
    assert bitwise_equal(runs["dqn"].metrics, runs["dqn_again"].metrics)
    assert bitwise_equal(runs["dqn"], runs["dqn_again"])


def test_different_seeds_give_different_params_and_trajectories(vmapped_runs, driver_runs):
    result = vmapped_runs[0]
    results = [(result, 2), (driver_runs[0]["dqn"], 3)]
    for res, n in results:
        for i in range(n):
            for j in range(i + 1, n):
                a, b = _take(res, i), _take(res, j)
                for pa, pb in zip(jax.tree.leaves(a.state.params), jax.tree.leaves(b.state.params), strict=True):
                    assert not np.array_equal(pa, pb)
                assert not np.array_equal(a.metrics.loss, b.metrics.loss)
                assert not np.array_equal(a.metrics.q_visited, b.metrics.q_visited)
                assert not np.array_equal(a.state.buffer.data.action, b.state.buffer.data.action)


def test_train_returns_leading_seed_axis(driver_runs):
    runs, _, _ = driver_runs
    result = runs["dqn"]
    for leaf in jax.tree.leaves(result.metrics) + jax.tree.leaves(result.evaluation) + [result.q_table]:
        assert leaf.shape[0] == 3
    assert result.metrics.loss.shape == (3, CFG.num_rows)
    assert result.state.buffer.data.obs.shape == (3, CFG.buffer_size, *loop.parts(CFG).obs_shape)


def test_dqn_and_double_share_one_compiled_program(driver_runs):
    runs, traces, compiled = driver_runs
    assert len(compiled) == 1, list(compiled)
    # One trace served dqn, double, new seeds, batches of traced hyperparameters and another map.
    assert traces == ["dqn"], traces
    # The shared program still honours the traced double flag: same seeds, different learners.
    dqn_q, double_q = runs["dqn"].state.params["params"]["q"], runs["double"].state.params["params"]["q"]
    assert not np.array_equal(dqn_q["kernel"], double_q["kernel"])
    assert not bool(runs["dqn"].state.hparams.double[0]) and bool(runs["double"].state.hparams.double[0])


def test_batched_hyperparameters_reach_each_seed(driver_runs):
    runs, _, _ = driver_runs
    hp = runs["hp_a"].state.hparams
    np.testing.assert_allclose(hp.lr, [1e-3, 3e-3, 1e-2], rtol=1e-6)
    np.testing.assert_allclose(hp.discount, [0.9, 0.8, 0.99], rtol=1e-6)
    # V* is computed with each seed's own discount: V*(start) = discount**2 on the corridor.
    np.testing.assert_allclose(runs["hp_a"].state.v_star[:, 0, 0], np.array([0.9, 0.8, 0.99]) ** 2, rtol=1e-5)


def test_no_nan_or_inf_in_outputs(vmapped_runs, driver_runs):
    result = vmapped_runs[0]
    assert_outputs_finite(result)
    runs, _, _ = driver_runs
    for res in runs.values():
        assert_outputs_finite(res)
    # In the ordinary runs episodes do finish: the per-episode metrics are numbers.
    assert np.all(np.asarray(runs["dqn"].metrics.episodes) > 0)


def test_rows_without_finished_episodes_report_nan_per_episode_metrics(driver_runs):
    result = driver_runs[0]["no_episodes"]
    np.testing.assert_array_equal(result.metrics.episodes, 0)
    for name in PER_EPISODE:
        assert np.all(np.isnan(getattr(result.metrics, name))), name
    chex.assert_tree_all_finite((result.metrics.loss, result.metrics.q_running, result.state.params))
    assert not np.any(result.evaluation.success)
    assert np.all(np.isinf(result.evaluation.length_ratio))


def test_train_rejects_bad_seed_counts():
    for seeds in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="seeds"):
            jaxplan.train(CFG, seeds=seeds)


def test_evaluate_matches_the_result_evaluation(driver_runs):
    result = driver_runs[0]["dqn"]
    evaluation = jaxplan.evaluate(CFG, result)
    assert bitwise_equal(evaluation, result.evaluation)


def test_train_accepts_int_seeds_and_typed_keys():
    fn = make_train(CFG)
    for key in (0, jax.random.key(0)):
        out = jax.eval_shape(fn, key)  # traces the whole run, compiles nothing
        assert out.metrics.loss.shape == (CFG.num_rows,)


def test_train_accepts_legacy_uint32_keys():
    out = jax.eval_shape(make_train(CFG), jax.random.PRNGKey(0))
    assert out.metrics.loss.shape == (CFG.num_rows,)


def test_row_noise_slots_lie_in_the_filled_part_of_the_buffer_at_every_update():
    # A buffer still filling during the row (8 slots after the prefill, 4 more per cycle, capacity
    # 30): each cycle's slots must be below that cycle's size and reach up to it.
    cfg = CFG.replace(buffer_size=30, batch_size=8, learning_starts=8, train_freq=4, log_every=40, total_steps=48)
    state = jax.jit(functools.partial(loop.init, cfg))(jax.random.key(0))
    assert int(state.buffer.size) == 8

    def cycles(state, key):
        noise = loop.row_noise(cfg, key, state.buffer)

        def body(s, n):
            s, _ = jax.lax.scan(functools.partial(loop.act, cfg), s, n.act)
            return loop.learn(cfg, s, n.slots)[0], (s.buffer.size, n.slots.max())

        return jax.lax.scan(body, state, noise)[1]

    sizes, max_slots = jax.jit(jax.vmap(cycles, in_axes=(None, 0)))(state, jax.random.split(jax.random.key(1), 200))
    expected = np.minimum(8 + 4 * np.arange(1, cfg.updates_per_row + 1), 30)
    np.testing.assert_array_equal(np.asarray(sizes)[0], expected)  # the size the noise assumed
    assert np.all(np.asarray(max_slots) < expected)
    np.testing.assert_array_equal(np.asarray(max_slots).max(axis=0), expected - 1)


def test_driver_refuses_bad_inputs_before_compiling():
    """Every check runs in plain Python: the one-line message names the input and the rule."""
    from jaxplan.env.random_maps import make_distribution
    from jaxplan.training import driver

    before = programs.cached_keys()
    hp = CFG.hyperparams()
    env = make_env_params(*_corridor(), max_steps=CFG.max_steps)
    cases = [
        (dict(hparams=hp.replace(lr=jnp.zeros(2))), r"hparams\.lr: shape \(2,\); rule: \(\) for every seed, or \(3,"),
        (dict(env_params=make_params("paper-5x5")), r"env_params\.cells: shape \(5, 5\); rule: \(1, 4\)"),
        (dict(env_params=make_distribution()), "env_params: a MapDistribution; rule: EnvParams for this config"),
        (dict(keys=seed_keys(0, 2)), r"keys: shape \(2,\); rule: one typed key per seed"),
        (dict(chunk_rows=0), "chunk_rows: 0; rule: a positive integer"),
        (dict(devices=0), "devices: 0; rule: 1 <= devices"),
        (dict(devices=[]), "devices: an empty list"),
        (dict(resume=True), "resume: True without out_dir"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            jaxplan.train(CFG, seeds=3, **kwargs)
    with pytest.raises(ValueError, match="a random-map config takes a MapDistribution"):
        driver.train(preset("dqn", "default", map="random-5x5", obs_mode="grid", network="cnn"), 2, env_params=env)
    assert programs.cached_keys() == before  # nothing was built, let alone compiled


def test_program_cache_is_bounded_and_drops_the_least_recently_used(monkeypatch):
    monkeypatch.setattr(programs, "CACHE_SIZE", 3)
    monkeypatch.setattr(programs, "_PROGRAMS", type(programs._PROGRAMS)())
    built = []
    for name in ("a", "b", "c"):
        programs.program((name,), lambda name=name: built.append(name) or name)
    assert programs.program(("a",), lambda: "again") == "a"  # cached, and now the most recent
    programs.program(("d",), lambda: built.append("d") or "d")
    assert programs.cached_keys() == [("c",), ("a",), ("d",)] and built == ["a", "b", "c", "d"]


# --------------------------------------------------------------------------- exploring starts


def test_free_cell_picks_the_kth_empty_cell_in_row_major_order(maps):
    from jaxplan.training.loop import free_cell

    params = maps("tutorial-4x4")  # 14 empty cells (S included; one hazard, the goal)
    cells = np.asarray(params.cells)
    empty = [(r, c) for r in range(4) for c in range(4) if cells[r, c] == 0]
    assert len(empty) == 14
    for k, u in ((0, 0.0), (0, 0.07), (1, 1 / 14 + 1e-6), (13, 0.9999), (13, 1.0)):
        assert tuple(np.asarray(free_cell(params, jnp.float32(u)))) == empty[k], (k, u)


def test_exploring_starts_reach_cells_that_no_walk_from_the_start_can(keys):
    # (0, 4) is empty but walled off: only an exploring start puts the agent there.
    walled = "S.G#."
    base = preset("dqn", "paper", map=walled, obs_mode="onehot", total_steps=1200, log_every=200, max_steps=5)
    seen = {}
    for flag in (False, True):
        result = jaxplan.train(base.replace(exploring_starts=flag), 2, devices=1)
        obs = np.asarray(result.state.buffer.data.obs)  # (seeds, capacity, 5) one-hot cells
        seen[flag] = int(obs[..., 4].sum())  # transitions from (0, 4)
    assert seen[False] == 0 < seen[True], seen


def test_exploring_starts_are_for_fixed_maps_only():
    with pytest.raises(ValueError, match="exploring_starts: true on random maps"):
        preset("dqn", "default", map="random-5x5", obs_mode="grid", network="cnn", exploring_starts=True)


def test_every_stored_transition_has_its_next_obs_on_its_obs_map():
    """What ``networks.q_pair`` relies on (one plan per transition): on random maps, where every
    episode has a new map, each transition's next observation (before the auto-reset) shows the
    same walls, hazards and goal as its observation, while episodes change maps between them."""
    config = preset(
        "dqn", "default", map="random-5x5", obs_mode="grid", network="vin", hidden=(8,), max_steps=6
    ).replace(learning_starts=300, batch_size=32, total_steps=300 + 100, log_every=100, train_freq=4)
    state = jax.jit(functools.partial(loop.init, config))(jax.random.key(3))
    data = jax.tree.map(np.asarray, state.buffer.data)
    obs, next_obs = data.obs[: config.learning_starts], data.next_obs[: config.learning_starts]
    np.testing.assert_array_equal(obs[..., :3], next_obs[..., :3])
    moved = np.any(obs[..., 3] != next_obs[..., 3], axis=(1, 2)).mean()
    new_map = np.any(obs[1:, ..., :3] != obs[:-1, ..., :3], axis=(1, 2, 3)).sum()
    assert moved > 0.3 and new_map >= 20, (moved, new_map)  # agents moved, and episodes changed maps


def test_lr_decay_scales_each_update_by_a_cosine_worked_out_by_hand():
    """``lr_decay_to``: update k moves the parameters by lr * (a + (1 - a) (1 + cos(pi k / n)) / 2)
    times the direction (SGD: the gradient), n the run's updates; a = 1 is the constant rate."""
    base = CFG.replace(optimizer="sgd", max_grad_norm=0.0, lr=1.0)  # steps far above the float rounding
    decayed = base.replace(lr_decay_to=0.25)
    n = (base.total_steps - base.learning_starts) // base.train_freq
    state = jax.jit(functools.partial(loop.init, base))(jax.random.key(0))
    slots = jnp.arange(base.batch_size)
    for k, by_hand in ((0, 1.0), (n // 2, 0.625), (n, 0.25), (n + 7, 0.25)):
        at_k = state.replace(learn_steps=jnp.int32(k))
        steps = [jax.tree.map(jnp.subtract, loop.learn(c, at_k, slots)[0].params, at_k.params) for c in (base, decayed)]
        for plain, scaled in zip(jax.tree.leaves(steps[0]), jax.tree.leaves(steps[1]), strict=True):
            np.testing.assert_allclose(scaled, by_hand * plain, rtol=1e-3, atol=3e-7)
        assert float(loop.lr_scale(decayed, jnp.int32(k))) == pytest.approx(by_hand, rel=1e-5)
