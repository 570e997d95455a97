"""The learners: configuration, Q-networks, TD losses, replay and the epsilon-greedy actor."""

from jaxplan.agents.config import ALGORITHMS, PRESETS, Config, HyperParams, preset
from jaxplan.agents.losses import double_q_learning_td, q_learning_td, td_error
from jaxplan.agents.networks import QNetwork, QTable, make_network
from jaxplan.agents.policy import epsilon_greedy, linear_epsilon
from jaxplan.agents.replay import Replay, Transition, replay_add, replay_init, replay_sample

__all__ = [
    "ALGORITHMS",
    "PRESETS",
    "Config",
    "HyperParams",
    "QNetwork",
    "QTable",
    "Replay",
    "Transition",
    "double_q_learning_td",
    "epsilon_greedy",
    "linear_epsilon",
    "make_network",
    "preset",
    "q_learning_td",
    "replay_add",
    "replay_init",
    "replay_sample",
    "td_error",
]
