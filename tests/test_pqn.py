"""PQN (``jaxplan.training.pqn``): lambda-returns against rlax and a hand-worked table, a
rollout's Q(lambda) targets worked out step by step (terminal steps, truncation, chains cut at
episode ends), LayerNorm in the network, the config's refusals, and learning on the corridor:
Q* at the start within a tenth, the chunked (checkpointed) run bitwise the one-shot run."""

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
        (dict(log_every=900, total_steps=9_000), "log_every: 900 is not a multiple of the rollout's 200"),
        (dict(total_steps=8_100), "total_steps: 8100; rule: with pqn a positive multiple of log_every (800)"),
        (dict(q_lambda=1.5), "q_lambda: 1.5; rule: 0 <= q_lambda <= 1"),
        (dict(pqn=False, num_envs=4), "num_envs: 4 without pqn"),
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
