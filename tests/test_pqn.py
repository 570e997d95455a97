"""PQN (``jaxplan.training.pqn``): lambda-returns against rlax and a hand-worked table, a
rollout's Q(lambda) targets worked out step by step (terminal steps, truncation, chains cut at
episode ends), what ``act`` stores at episode ends, LayerNorm in the network, the config's
refusals, and learning on the corridor: Q* at the start within a tenth; a resumed chunked run
bitwise the uninterrupted one, and the one-shot run equal to float32 rounding."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax
from helpers import assert_outputs_finite, assert_same_result

import jaxplan
from jaxplan import planning
from jaxplan.agents.losses import lambda_returns
from jaxplan.agents.networks import make_network
from jaxplan.agents.replay import Transition
from jaxplan.env import make_params
from jaxplan.presets import preset
from jaxplan.training import pqn
from jaxplan.training.parts import parts


def test_lambda_returns_by_hand():
    """r = (1, 0, 2), discounts (0.9, 0.9, 0), v = (0.5, 1, 3), lambda 0.5: G_2 = 2 (terminal),
    G_1 = 0.9 (0.5 * 1 + 0.5 * 2) = 1.35, G_0 = 1 + 0.9 (0.5 * 0.5 + 0.5 * 1.35) = 1.8325."""
    g = lambda_returns(
        jnp.array([1.0, 0.0, 2.0]), jnp.array([0.9, 0.9, 0.0]), jnp.array([0.5, 1.0, 3.0]), jnp.full(3, 0.5)
    )
    np.testing.assert_allclose(np.asarray(g), [1.8325, 1.35, 2.0], rtol=1e-6)


def test_lambda_returns_match_rlax():
    """Random rewards, discounts with zeros, values and per-step lambdas with zeros (cut chains)."""
    rng = np.random.default_rng(7)
    t = 9
    r = rng.normal(size=t).astype(np.float32)
    discount = np.where(rng.random(t) < 0.3, 0.0, 0.9).astype(np.float32)
    v = rng.normal(size=t).astype(np.float32)
    lam = np.where(rng.random(t) < 0.3, 0.0, 0.65).astype(np.float32)
    expected = rlax.lambda_returns(r, discount, v, lam)
    np.testing.assert_allclose(np.asarray(lambda_returns(r, discount, v, lam)), np.asarray(expected), rtol=1e-5)


def _tiny(algorithm: str = "dqn", **overrides):
    """The PQN preset on the corridor, shortened: 8,000 env steps of 20 envs, 10 rows."""
    settings = dict(map="corridor-1x4", total_steps=8_000, log_every=800, eps_decay_steps=2_000)
    return preset(algorithm, "pqn", **(settings | overrides))


def test_targets_bootstrap_from_the_final_observation_and_stop_at_episode_ends():
    """Two envs, three steps, worked out from the network's own max Q: env 0 terminates at step 1
    (no bootstrap there; step 0's chain stops at it), env 1 is truncated at step 0 (it bootstraps
    from its pre-reset observation, the chain cut) and runs on; the last step bootstraps alone."""
    config = _tiny(num_envs=2, rollout_steps=3, minibatches=2, log_every=600, total_steps=6_000)
    state = pqn.init(config, jax.random.key(0))
    env_params = make_params("corridor-1x4")
    obs_at = jax.vmap(lambda c: jaxplan.env.observe(config.obs_mode, jnp.array([0, c]), env_params))
    cells = jnp.array([[0, 1], [1, 2], [2, 1]])  # (T, E) column of each observation
    rollout = Transition(
        obs=obs_at(cells.ravel()).reshape(3, 2, -1),
        action=jnp.zeros((3, 2), jnp.int32),
        reward=jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, -1.0]]),
        next_obs=obs_at(jnp.array([1, 2, 2, 1, 0, 2])).reshape(3, 2, -1),
        terminated=jnp.array([[False, False], [True, False], [False, False]]),
        done=jnp.array([[False, True], [True, False], [False, False]]),
    )
    g = np.asarray(pqn.targets(config, state, rollout))
    q_next = parts(config).network.apply(state.params, rollout.next_obs)
    v = np.asarray(jnp.max(q_next, axis=-1), np.float64)  # (T, E)
    gamma, lam = float(config.discount), config.q_lambda
    expected = np.zeros((3, 2))
    # env 0: step 2 is the last (bootstraps from v alone), step 1 terminal, step 0 cut there
    expected[2, 0] = 0.0 + gamma * v[2, 0]
    expected[1, 0] = 1.0
    expected[0, 0] = 0.0 + gamma * ((1 - lam) * v[0, 0] + lam * expected[1, 0])
    # env 1: step 2 the last, step 1 chains into it, step 0 truncated: its own v only
    expected[2, 1] = -1.0 + gamma * v[2, 1]
    expected[1, 1] = 0.0 + gamma * ((1 - lam) * v[1, 1] + lam * expected[2, 1])
    expected[0, 1] = 0.0 + gamma * v[0, 1]
    np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-6)


def test_layer_norm_normalises_each_hidden_layer_before_its_relu():
    network = make_network("mlp", (8, 8), False, "default", layer_norm=True)
    obs = jax.random.normal(jax.random.key(1), (5, 3))
    params = network.init(jax.random.key(0), obs)
    assert {"LayerNorm_0", "LayerNorm_1"} <= set(params["params"])
    _, state = network.apply(params, obs, capture_intermediates=True)
    for name in ("LayerNorm_0", "LayerNorm_1"):
        h = np.asarray(state["intermediates"][name]["__call__"][0])  # (5, 8), scale 1 and bias 0 at init
        np.testing.assert_allclose(h.mean(-1), 0.0, atol=1e-5)
        np.testing.assert_allclose(h.var(-1), 1.0, rtol=1e-3)
    # by hand: Dense_1 reads relu(LayerNorm_0(Dense_0(obs))), the ReLU after the norm
    p = params["params"]
    h0 = obs @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]
    mean, var = h0.mean(-1, keepdims=True), h0.var(-1, keepdims=True)
    normed = (h0 - mean) / jnp.sqrt(var + 1e-6) * p["LayerNorm_0"]["scale"] + p["LayerNorm_0"]["bias"]
    h1 = jnp.maximum(normed, 0.0) @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"]
    np.testing.assert_allclose(state["intermediates"]["Dense_1"]["__call__"][0], h1, rtol=1e-4, atol=1e-5)
    plain = make_network("mlp", (8, 8), False, "default").init(jax.random.key(0), obs)
    assert not any(k.startswith("LayerNorm") for k in plain["params"])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(buffer_size=500), "buffer_size: 500 with pqn; rule: PQN keeps no replay buffer"),
        (dict(n_step=3), "n_step: 3 with pqn"),
        (dict(prioritized=True), "prioritized: True with pqn"),
        (dict(target_period=10), "target_period: 10 with pqn"),
        (dict(algorithm="double"), "algorithm: 'double' with pqn; rule: the Double target"),
        (dict(distributional=True, v_min=-10.0, v_max=10.0), "distributional: true with pqn"),
        (dict(map="random-5x5"), "map: 'random-5x5' with pqn; rule: PQN trains on one fixed map"),
        (dict(minibatches=3), "minibatches: 3 does not divide the rollout's 200 transitions"),
        (dict(log_every=900, total_steps=9_000), "rollout's 200 env steps (num_envs 20 x rollout_steps 10); rule"),
        (dict(total_steps=8_100), "total_steps: 8100; rule: with pqn a positive multiple of log_every (800)"),
        (dict(q_lambda=1.5), "q_lambda: 1.5; rule: 0 <= q_lambda <= 1"),
        (dict(pqn=False, num_envs=4), "num_envs: 4 without pqn"),
        (dict(pqn=False, num_envs=1, rollout_steps=5), "rollout_steps: 5 without pqn; rule: rollout_steps is PQN's"),
        (
            dict(num_envs=1, rollout_steps=1, minibatches=1, epochs=400_000),
            "epochs: 400000 x minibatches 1 per rollout of 1 env steps make 3200000000 updates",
        ),
        (dict(num_envs=2**20, rollout_steps=2**12), "rule: a rollout fits int32; fix: num_envs=524287"),
        (dict(network="vin", obs_mode="grid"), "layer_norm: true with network 'vin'"),
    ],
)
def test_config_refuses_what_pqn_cannot_use(overrides, message):
    """Each refusal names the field, the value, the rule and a fix."""
    base = _tiny().to_dict()
    algorithm = overrides.pop("algorithm", "dqn")
    with pytest.raises(ValueError) as err:
        jaxplan.Config(**(base | {"algorithm": algorithm} | overrides))
    lines = [line for line in str(err.value).splitlines() if message in line]
    assert lines, str(err.value)
    assert "; fix: " in lines[0], lines[0]


@functools.cache
def _corridor_run():
    config = _tiny()
    return config, jaxplan.train(config, seeds=8)


@pytest.mark.slow
def test_pqn_learns_q_star_at_the_corridors_start():
    """8 seeds of the PQN preset (LayerNorm, 20 envs, Q(0.65)): every action's Q at the start
    within a tenth of Q* and every greedy walk optimal; the env steps and updates as configured."""
    config, result = _corridor_run()
    assert_outputs_finite(result)
    q_star = np.asarray(planning.value_iteration(make_params("corridor-1x4"), config.discount).q[0, 0])
    error = np.abs(np.asarray(result.q_table[:, 0, 0, :]) - q_star)
    assert error.max() < 0.1, f"max |Q - Q*| at the start per seed: {error.max(-1).round(3)}"
    assert np.all(result.evaluation.optimal)
    assert np.all(np.asarray(result.state.env_steps) == config.total_steps)
    assert np.all(np.asarray(result.state.learn_steps) == config.num_rows * config.updates_per_row)
    assert result.state.buffer is None and result.state.target_params is None


@pytest.mark.slow
def test_pqn_resumes_bitwise_and_its_chunks_agree_with_the_one_shot_run(tmp_path):
    """Two chunks of 5 rows with checkpoints; the newest checkpoint removed, the resumed run (from
    row 5: envs, rollout state and optimizer restored) is bitwise the uninterrupted one. The
    one-shot program rounds differently in the last bit (measured: |dQ| up to 2.4e-7), so the two
    paths are compared to float32 precision only."""
    config, one_shot = _corridor_run()
    out = tmp_path / "run"
    chunked = jaxplan.train(config, seeds=8, chunk_rows=5, out_dir=out)
    import json

    assert json.loads((out / "config.json").read_text())["num_rows"] == config.num_rows == 10
    assert json.loads((out / "checkpoints" / "ckpt_000010.json").read_text())["env_steps"] == 8_000  # no prefill
    for newest in (out / "checkpoints").glob("ckpt_000010.*"):
        newest.unlink()
    resumed = jaxplan.train(config, seeds=8, chunk_rows=5, out_dir=out, resume=True)
    assert_same_result(resumed, chunked)
    for a, b in zip(jax.tree.leaves(chunked.metrics), jax.tree.leaves(one_shot.metrics), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_pqn_composes_with_dueling_noisy_layers_and_exploring_starts():
    """Two seeds, two rows: it compiles and runs, finite, with every env step and update counted."""
    config = _tiny(algorithm="dueling", noisy=True, exploring_starts=True, total_steps=1_600)
    result = jaxplan.train(config, seeds=2)
    assert_outputs_finite(result)
    assert np.all(np.asarray(result.state.env_steps) == 1_600)
    assert np.all(np.asarray(result.state.learn_steps) == 2 * config.updates_per_row)


def test_the_memory_estimate_counts_the_rollout_not_a_buffer():
    """PQN's carry (shapes of ``loop.init``) fits in the estimate without its batch; the estimate
    holds a rollout (20 envs x 10 steps) in place of the buffer the config's unused
    ``buffer_size`` would size, and no target network."""
    from jaxplan.training import loop, memory

    config = _tiny()
    shapes = jax.eval_shape(functools.partial(loop.init, config), jax.random.key(0))
    exact = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes))
    parts_ = memory.bytes_per_seed(config)
    assert "replay" not in parts_
    assert exact <= parts_["rollout"] + parts_["params"] + parts_["maps"]
    dqn = config.replace(pqn=False, num_envs=1, total_steps=8_200)
    # adam, keep_best: online, 2 moments and the best row's copies, where DQN adds a target net's
    assert parts_["params"] * 5 == memory.bytes_per_seed(dqn)["params"] * 4
    assert parts_["rollout"] < memory.bytes_per_seed(dqn)["replay"]


def test_the_pqn_preset_defaults_to_the_dueling_head():
    """``jaxplan train -p pqn`` with no ``-a``: the improved DQN less the Double target, which
    PQN has no target network for; an explicit Double variant is refused with that fix."""
    from jaxplan.config_io import build

    config = build(None, "pqn", "paper-5x5")
    assert config.pqn and config.algorithm == "dueling"
    assert build("dqn", "pqn").algorithm == "dqn"
    with pytest.raises(ValueError, match="fix: algorithm=dueling"):
        build("double_dueling", "pqn")


def test_act_stores_each_envs_transition_with_the_pre_reset_observation():
    """Three envs on the corridor (S..G, time limit 4): env 0 always moves right (the goal at its
    third step: terminated), env 1 always left (into the wall, truncated at its fourth), env 2 at
    random. Each stored transition is what the env's own ``step`` gives for that env: the
    observation acted on, the action, the reward, the pre-reset next observation and the flags;
    the carry goes on from the post-reset observation."""
    from jaxplan.env import GridWorld
    from jaxplan.env.constants import LEFT, RIGHT

    settings = dict(num_envs=3, rollout_steps=4, minibatches=4, log_every=1_200, total_steps=12_000, max_steps=4)
    config = _tiny(exploring_starts=False, **settings)  # the next episode at the env's own start
    env, env_params = GridWorld(obs_mode=config.obs_mode), make_params("corridor-1x4", 4)
    state = pqn.init(config, jax.random.key(3))
    rng = np.random.default_rng(0)
    act = jax.jit(functools.partial(pqn.act, config))
    ends = {"terminated": [], "truncated": []}
    for t in range(8):
        u = rng.random((3, pqn.noise_per_step(config)), dtype=np.float32)
        u[:2, 0] = 0.0  # explore (epsilon is 1 at the start) ...
        u[0, 1], u[1, 1] = (RIGHT + 0.5) / 4, (LEFT + 0.5) / 4  # ... with these actions
        new, (tr, _) = act(state, jnp.asarray(u))
        for e in range(3):
            env_state = jax.tree.map(lambda x, e=e: x[e], state.env_state)
            obs, _, reward, term, trunc, info = env.step(jax.random.key(0), env_state, tr.action[e], env_params)
            np.testing.assert_array_equal(tr.obs[e], state.obs[e])
            np.testing.assert_array_equal(tr.next_obs[e], info["final_observation"])
            np.testing.assert_array_equal(new.obs[e], obs)
            assert float(tr.reward[e]) == float(reward)
            assert bool(tr.terminated[e]) == bool(term) and bool(tr.done[e]) == bool(term | trunc)
            if e < 2 and bool(term):
                ends["terminated"].append((e, t))
            if e < 2 and bool(trunc) and not bool(term):
                ends["truncated"].append((e, t))
        assert int(new.env_steps) == int(state.env_steps) + 3
        state = new
    assert ends == {"terminated": [(0, 2), (0, 5)], "truncated": [(1, 3), (1, 7)]}
    assert int(tr.action[0]) == RIGHT and int(tr.action[1]) == LEFT


def test_a_sweep_fits_pqn_steps_without_a_prefill():
    """``make sweep`` with the ``pqn`` preset and ``steps``: whole rows of log_every from env step
    0 (the replay learners' rows start after ``learning_starts``)."""
    from jaxplan.experiments.sweep import plan
    from jaxplan.experiments.sweep_spec import SweepSpec

    cells = plan(SweepSpec(algorithms=("dqn",), maps=("maze-10x10",), presets=("pqn",), seeds=2, steps=100_000))
    (cell,) = cells
    assert cell.config.pqn and cell.config.total_steps % cell.config.log_every == 0
    assert abs(cell.config.total_steps - 100_000) <= cell.config.log_every
