"""Learning on tiny maps with known answers (slow: whole training runs, 8-16 seeds each).

- On the 1x4 corridor every algorithm's learned Q at the start is within 0.1 of Q*
  (value iteration), for every action and every seed.
- With the ``default`` preset, at least 90% of 16 seeds of each DQN algorithm end with a greedy
  policy that walks the BFS-shortest path from the start, on ``tutorial-4x4`` and ``paper-5x5``
  (two algorithms per call, each run ending once solved or at the preset's budget).
- No NaN or inf in any output (beyond the documented per-episode NaNs and the length ratio
  of failed walks, checked to occur exactly where designed).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_outputs_finite

import jaxplan
from jaxplan import planning
from jaxplan.env import make_params
from jaxplan.presets import preset
from jaxplan.training import SolvedStop

pytestmark = pytest.mark.slow

DQN_ALGORITHMS = ("dqn", "double", "dueling", "double_dueling")
CORRIDOR_SEEDS = 8
GOAL_SEEDS = 16
MIN_OPTIMAL_RATE = 0.9
STOP_ROWS = 3  # the default preset's runs end once every seed's walk is optimal this many rows running


def _group(algorithm: str, map_name: str) -> str:
    """Tests that share a compiled program (dqn/double, dueling/double_dueling) share a worker."""
    kind = "tabular" if algorithm == "tabular" else ("dueling" if "dueling" in algorithm else "plain")
    return f"learning-{map_name}-{kind}"


def _corridor_config(algorithm: str):
    """A small, fast run on the corridor (the default preset, shortened)."""
    if algorithm == "tabular":
        return preset("tabular", "default", map="corridor-1x4", total_steps=8_001, eps_decay_steps=4_000)
    return preset(
        algorithm,
        "default",
        map="corridor-1x4",
        total_steps=3_200,
        learning_starts=200,
        log_every=200,
        buffer_size=2_000,
        batch_size=32,
        eps_decay_steps=1_000,
    )


@pytest.mark.parametrize(
    "algorithm",
    [pytest.param(a, marks=pytest.mark.xdist_group(_group(a, "corridor"))) for a in (*DQN_ALGORITHMS, "tabular")],
)
def test_corridor_q_at_start_is_within_a_tenth_of_q_star(algorithm):
    config = _corridor_config(algorithm)
    q_star = np.asarray(planning.value_iteration(make_params("corridor-1x4"), config.discount).q[0, 0])
    # Bumping (up, down, left) stays at the start: 0.9 * 0.81; right: 0.9 * 0.9.
    np.testing.assert_allclose(q_star, [0.729, 0.729, 0.729, 0.81], rtol=1e-5)
    result = jaxplan.train(config, seeds=CORRIDOR_SEEDS)
    assert_outputs_finite(result)
    q_start = np.asarray(result.q_table[:, 0, 0, :])  # (seeds, 4)
    error = np.abs(q_start - q_star)
    print(f"corridor {algorithm}: max |Q - Q*| at the start per seed", " ".join(f"{e:.3f}" for e in error.max(-1)))
    assert error.max() < 0.1, f"{algorithm}: max |Q - Q*| at the start per seed: {error.max(-1).round(3)}"
    assert np.all(result.evaluation.optimal)


@pytest.mark.parametrize(
    "components",
    [
        pytest.param({"n_step": 3}, marks=pytest.mark.xdist_group("corridor-n-step"), id="n-step"),
        pytest.param(
            {"n_step": 3, "prioritized": True}, marks=pytest.mark.xdist_group("corridor-per"), id="n-step-prioritized"
        ),
        pytest.param({"distributional": True}, marks=pytest.mark.xdist_group("corridor-c51"), id="c51"),
        pytest.param(
            {"n_step": 3, "prioritized": True, "distributional": True, "noisy": True, "total_steps": 9_200},
            marks=pytest.mark.xdist_group("corridor-rainbow"),
            id="n-step-prioritized-c51-noisy",
        ),
    ],
)
def test_corridor_components_learn_q_star(components):
    """Three-step returns (``n_step=3``), alone and with prioritized replay, the C51 head alone,
    and all four with noisy layers, on the corridor: DQN and Double DQN (one program) reach Q* at
    the start within a tenth, as the one-step targets do, and walk the optimal path (C51's Q is
    its distribution's mean; the greedy policy of noisy layers is their mean weights'). Noisy
    layers get 9,200 env steps: at 3,200 their Q of the rarely taken bumps was still 0.11-0.21
    off (their noise scales still large), at 9,200 at most 0.06."""
    config = _corridor_config("dqn").replace(**components)
    q_star = np.asarray(planning.value_iteration(make_params("corridor-1x4"), config.discount).q[0, 0])
    hp = config.hyperparams()
    double = jnp.repeat(jnp.asarray([False, True]), CORRIDOR_SEEDS)
    hparams = jax.tree.map(lambda x: jnp.broadcast_to(x, (2 * CORRIDOR_SEEDS, *jnp.shape(x))), hp)
    result = jaxplan.train(config, seeds=2 * CORRIDOR_SEEDS, hparams=hparams.replace(double=double))
    assert_outputs_finite(result)
    error = np.abs(np.asarray(result.q_table[:, 0, 0, :]) - q_star)
    assert error.max() < 0.1, f"max |Q - Q*| at the start per seed: {error.max(-1).round(3)}"
    assert np.all(result.evaluation.optimal)


@functools.cache
def _default_run(map_name: str, dueling: bool):
    """The default preset's two algorithms of one head (DQN and Double DQN, or Dueling and Double +
    Dueling) on ``map_name``, ``GOAL_SEEDS`` seeds each, in one call: the double flag is traced, so
    they are one program (``GOAL_SEEDS`` lanes of each). The run ends once every seed's greedy walk
    from the start has been optimal for ``STOP_ROWS`` rows running (or at the preset's budget);
    ``keep_best`` hands over each seed's best row. Returns {algorithm: its lanes of the result}."""
    algorithms = ("dueling", "double_dueling") if dueling else ("dqn", "double")
    config = preset(algorithms[0], "default", map=map_name)
    hp = config.hyperparams()
    double = jnp.repeat(jnp.asarray([False, True]), GOAL_SEEDS)
    hparams = jax.tree.map(lambda x: jnp.broadcast_to(x, (2 * GOAL_SEEDS, *jnp.shape(x))), hp).replace(double=double)
    result = jaxplan.train(config, seeds=2 * GOAL_SEEDS, hparams=hparams, stop=SolvedStop(STOP_ROWS))
    lanes = {a: slice(i * GOAL_SEEDS, (i + 1) * GOAL_SEEDS) for i, a in enumerate(algorithms)}
    return config, {a: jax.tree.map(lambda x, sl=sl: x[sl], result) for a, sl in lanes.items()}


@pytest.mark.parametrize(
    ("algorithm", "map_name"),
    [
        pytest.param(a, m, marks=pytest.mark.xdist_group(_group(a, m)), id=f"{m}-{a}")
        for m in ("tutorial-4x4", "paper-5x5")
        for a in DQN_ALGORITHMS
    ],
)
def test_default_preset_finds_the_shortest_path_for_most_seeds(algorithm, map_name):
    config, runs = _default_run(map_name, "dueling" in algorithm)
    result = runs[algorithm]
    assert_outputs_finite(result)
    optimal = np.asarray(result.evaluation.optimal)
    rate = optimal.mean()
    reached = int(np.asarray(result.evaluation.success).sum())
    print(f"{map_name} {algorithm}: {int(optimal.sum())}/{GOAL_SEEDS} optimal, {reached}/{GOAL_SEEDS} reach the goal")
    assert rate >= MIN_OPTIMAL_RATE, (
        f"{algorithm} on {map_name}: {int(optimal.sum())}/{GOAL_SEEDS} seeds walk the BFS-shortest path"
        f" (lengths {np.asarray(result.evaluation.length).tolist()})"
    )
    # A shortest walk is never a hazard walk, and the learned values are sane at the start.
    assert not np.any(np.asarray(result.evaluation.hit_hazard)[optimal])
    v_start = float(planning.value_iteration(make_params(map_name), config.discount).v[0, 0])
    q_start = np.asarray(result.q_table[:, 0, 0, :]).max(-1)
    assert np.median(np.abs(q_start - v_start)) < 0.2, (q_start.round(3), v_start)
