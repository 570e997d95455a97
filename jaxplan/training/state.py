"""The named pytrees of a run: the carry, what a step and a row report, and the result.

Shapes are per seed; the driver adds a leading seed axis to every field.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import chex
from flax import struct

from jaxplan import planning
from jaxplan.agents.replay import Replay
from jaxplan.config import HyperParams
from jaxplan.env.random_maps import MapDistribution, RandomMapState
from jaxplan.env.types import EnvParams, EnvState


@struct.dataclass
class Best:
    """The best metrics row's policy so far (``Config.keep_best``): its online parameters, its
    score (``loop.row_score``: greedy success and optimality from the start plus the optimal
    rate from every free cell, in [0, 3]) and the env steps at the end of that row."""

    params: Any  # online network parameters at the end of that row
    score: chex.Array  # () float32; -inf before the first row
    env_steps: chex.Array  # () int32; 0 before the first row


@struct.dataclass
class TrainState:
    """The whole carry of a run: everything needed to continue it bitwise."""

    params: Any  # online network parameters
    target_params: Any  # target network parameters (None with PQN, which has none)
    opt_state: Any  # optimizer state (learning rate applied outside, see ``loop.learn``)
    buffer: Replay  # the replay buffer (None with PQN, ``pqn.init``); with PQN the env fields lead with (num_envs,)
    env_state: EnvState | RandomMapState  # a RandomMapState on random maps
    obs: chex.Array  # (*obs_shape,) current observation ((num_envs, *obs_shape) with PQN)
    key: chex.PRNGKey  # typed key
    env_steps: chex.Array  # () int32, env steps taken (prefill included)
    learn_steps: chex.Array  # () int32, gradient updates taken
    ep_return: chex.Array  # () float32, return of the episode in progress
    ep_length: chex.Array  # () int32, length of the episode in progress
    q_running: chex.Array  # () float32, running average of max_a Q(s_t, a)
    v_running: chex.Array  # () float32, the same running average of V*(s_t)
    hparams: HyperParams
    env_params: EnvParams | MapDistribution  # a MapDistribution on random maps
    v_star: chex.Array  # (H, W) float32, exact optimal values; (M, H, W) on random maps' eval maps
    eval_maps: Any = None  # random maps only: (M, ...) EnvParams of the validation maps
    best: Best | None = None  # ``Config.keep_best`` only: the best row's policy (else no leaves)

    if TYPE_CHECKING:  # flax.struct adds ``replace``; declared for the type checker

        def replace(self, **changes: Any) -> TrainState: ...


class StepInfo(NamedTuple):
    """What one env step reports (stacked by the scans)."""

    q_max: chex.Array  # () max_a Q(s_t, a) of the online network
    v_star: chex.Array  # () V*(s_t)
    done: chex.Array  # () bool, an episode ended at this step
    ep_return: chex.Array  # () return of the episode that ended (0 otherwise)
    ep_length: chex.Array  # () int32 length of the episode that ended (0 otherwise)
    success: chex.Array  # () bool, the goal was reached at this step
    hazard: chex.Array  # () bool, a hazard was hit at this step


class CycleNoise(NamedTuple):
    """The randomness of update cycles, drawn for a whole metrics row in one PRNG call.

    On XLA:CPU every PRNG call is a loop of its own in the compiled program (see
    ``jaxplan.agents.noise``): drawing per row instead of per step replaced ~10 calls per
    update cycle by one per row. Leading axis (updates_per_row,) in a row.
    """

    act: chex.Array  # (train_freq, 2 + NUM_ACTIONS) float32 uniforms, one row per env step
    slots: chex.Array | None  # (batch_size,) int32 replay slots of the cycle's update (uniform replay)
    # (batch_size,) float32 uniforms in [0, 1) that prioritized replay turns into slots at the
    # update (the priorities change within a row); None with uniform replay
    slot_uniforms: chex.Array | None = None


class Scores(NamedTuple):
    """The greedy policy's scores at the end of a row (means over validation maps on random maps)."""

    bias_mean: chex.Array  # mean over empty cells of max_a Q(s, a) - V*(s)
    bias_start: chex.Array  # max_a Q(start, a) - V*(start)
    q_start: chex.Array  # max_a Q(start, a)
    success: chex.Array  # the greedy walk from the start reaches the goal
    optimal: chex.Array  # ... in the BFS-shortest number of moves
    length: chex.Array  # moves of the greedy walk
    optimal_all: chex.Array  # fraction of free cells walked optimally (``planning.optimal_walks``)


class Metrics(NamedTuple):
    """One row per ``log_every`` env steps; every field has shape (num_rows,) (plus seeds)."""

    env_steps: chex.Array  # int32, env steps at the end of the row
    loss: chex.Array  # mean TD loss of the row's updates
    epsilon: chex.Array  # exploration rate at the end of the row
    q_running: chex.Array  # tutorial's running Q estimate at the end of the row
    v_running: chex.Array  # the same running average of V*(s_t)
    q_visited: chex.Array  # mean max_a Q(s_t, a) over the row's visited states
    v_visited: chex.Array  # mean V*(s_t) over the row's visited states
    bias_mean: chex.Array  # mean over empty cells of max_a Q(s, a) - V*(s) at the end of the row
    bias_start: chex.Array  # max_a Q(start, a) - V*(start)
    q_start: chex.Array  # max_a Q(start, a)
    episodes: chex.Array  # int32, episodes finished in the row
    episode_return: chex.Array  # mean undiscounted return of those episodes (nan if none)
    episode_length: chex.Array  # mean length of those episodes (nan if none)
    success_rate: chex.Array  # fraction of those episodes reaching the goal (nan if none)
    hazard_rate: chex.Array  # fraction hitting a hazard (nan if none)
    greedy_success: chex.Array  # the greedy walk from the start reaches the goal (bool; on random maps
    #                             the fraction of validation maps, float32)
    greedy_optimal: chex.Array  # ... in the BFS-shortest number of moves (same types)
    greedy_length: chex.Array  # moves of the greedy walk (int32, H*W if it never ends; on random
    #                            maps the mean over validation maps, float32)
    fresh_maps: chex.Array  # random maps: fraction of the row's episodes that got an unused map (nan on fixed maps)


class TrainResult(NamedTuple):
    """What a run returns."""

    state: TrainState  # the final carry (resumable)
    metrics: Metrics  # (num_rows,) per field
    evaluation: planning.Evaluation  # greedy policy at the end (keep_best: the best row's), start and every cell
    q_table: chex.Array  # (H, W, 4) learned Q at every cell of that policy
