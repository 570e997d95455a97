"""The imitation baseline (``training.imitation``): the optimal moves and the loss by hand, the
refusals, and a short training run that learns (the quick generalization run's program)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.env import constants as C
from jaxplan.env import make_params
from jaxplan.experiments import generalize_setup as S
from jaxplan.presets import preset
from jaxplan.training import imitation


def test_optimal_actions_by_hand():
    # 2x3, the goal top right, a wall in the middle of the bottom row:
    #   S . G      distances 2 1 0     from (0, 0) and (0, 1) only right is optimal; from (1, 0)
    #   . # .                3 - 1     only up (then right); from (1, 2) only up; the goal is no target.
    params = make_params("S.G\n.#.")
    optimal, targets = imitation.optimal_actions(params)
    want = np.zeros((2, 3, 4), bool)
    want[0, 0, C.RIGHT] = want[0, 1, C.RIGHT] = want[1, 0, C.UP] = want[1, 2, C.UP] = True
    np.testing.assert_array_equal(np.asarray(optimal), want)
    np.testing.assert_array_equal(np.asarray(targets), [[True, True, False], [True, False, True]])


def test_two_optimal_moves_both_count():
    # The goal diagonal from the start: down and right both start a shortest path.
    params = make_params("S.\n.G")
    optimal, targets = imitation.optimal_actions(params)
    np.testing.assert_array_equal(np.asarray(optimal)[0, 0], [False, True, False, True])
    q = jnp.zeros((2, 2, 4)).at[0, 0].set(jnp.array([0.0, 1.0, 0.0, 1.0]))
    loss, accuracy = imitation.imitation_loss(q[None], optimal[None], targets[None])
    # Cell (0, 0): -log(2e / (2e + 2)); cells (0, 1) and (1, 0): -log(1/4) (one optimal move of 4).
    want = (-np.log(2 * np.e / (2 * np.e + 2)) + 2 * np.log(4)) / 3
    np.testing.assert_allclose(float(loss), want, rtol=1e-6)
    # Greedy actions: at (0, 0) down (optimal); at the others up (ties go to action 0), not optimal.
    np.testing.assert_allclose(float(accuracy), 1 / 3, rtol=1e-6)


def test_bad_settings_are_refused_before_compiling():
    with pytest.raises(ValueError, match="network: 'mlp'.*rule: imitation trains a planning network"):
        imitation.check(preset("dqn", "default"), 10, 4)
    cfg = S.training_config("dqn", (5, 5), S.parse_args(["--quick"]))
    with pytest.raises(ValueError, match="updates: 0; rule: a positive integer"):
        imitation.check(cfg, 0, 4)
    with pytest.raises(ValueError, match="maps_per_update: 2.5"):
        imitation.check(cfg, 10, 2.5)


@pytest.mark.slow
def test_imitation_learns_the_optimal_moves():
    # The quick generalization run's imitation program (the same config and counts: one compile
    # for both in a session), at more updates the loss falls and the greedy moves turn optimal.
    settings = S.parse_args(["--quick"])
    cfg = S.training_config("dqn", (5, 5), settings)
    result = imitation.train_imitation(cfg, S.training_distribution(cfg), 300, 2)
    loss, accuracy = np.asarray(result.loss), np.asarray(result.accuracy)
    assert loss.shape == accuracy.shape == (2, 300)
    assert (loss[:, -20:].mean(1) < 0.5 * loss[:, :20].mean(1)).all()
    assert (accuracy[:, -20:].mean(1) > 0.9).all()
