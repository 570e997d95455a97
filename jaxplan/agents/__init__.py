"""The learner's parts: Q-networks (noisy layers, the C51 head), TD losses, replay, noise and the
epsilon-greedy actor."""

from jaxplan.agents.categorical import categorical_projection, categorical_q_td
from jaxplan.agents.heads import NoisyDense, noisy_sample
from jaxplan.agents.losses import double_q_learning_td, q_learning_td, td_error
from jaxplan.agents.networks import QNetwork, QTable, make_network
from jaxplan.agents.noise import permutation, uniform_index, unit_uniform
from jaxplan.agents.policy import epsilon_greedy, epsilon_greedy_uniform, linear_epsilon
from jaxplan.agents.replay import (
    Replay,
    Transition,
    replay_add,
    replay_gather,
    replay_init,
    replay_sample,
    sample_slots,
)

__all__ = [
    "NoisyDense",
    "QNetwork",
    "QTable",
    "Replay",
    "Transition",
    "categorical_projection",
    "categorical_q_td",
    "double_q_learning_td",
    "epsilon_greedy",
    "epsilon_greedy_uniform",
    "linear_epsilon",
    "make_network",
    "noisy_sample",
    "permutation",
    "q_learning_td",
    "replay_add",
    "replay_gather",
    "replay_init",
    "replay_sample",
    "sample_slots",
    "td_error",
    "uniform_index",
    "unit_uniform",
]


def __getattr__(name):  # names that moved out of this package since 0.1.0 (jaxplan.moved)
    from jaxplan import moved

    return moved.moved_name(__name__, name)
