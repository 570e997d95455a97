"""The fused trainer: env steps, epsilon-greedy actor, replay, TD loss and target updates in
one ``jax.lax.scan``, vmapped over seeds.

Shape of a run (``Config`` fields in brackets)::

    init:  network, optimizer, empty buffer, env reset, V* by value iteration
    prefill scan: [learning_starts] env steps, no learning
    rows scan [num_rows]:                       -> one ``Metrics`` row each
        updates scan [log_every / train_freq]:
            env steps scan [train_freq]; one gradient update; target update

Every step is unconditional (no ``lax.cond`` on batched predicates), so under ``vmap`` the
program does only the work it needs. ``make_train(config)`` gives a pure ``train(key)``;
``jaxplan.train(config, seeds=N)`` jits, vmaps and, with several devices, shards seeds.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxplan import planning
from jaxplan.agents.config import Config, HyperParams
from jaxplan.agents.losses import td_error, td_loss
from jaxplan.agents.networks import make_network
from jaxplan.agents.policy import epsilon_greedy, linear_epsilon
from jaxplan.agents.replay import Replay, Transition, replay_add, replay_init, replay_sample
from jaxplan.env import GridWorld, get_map, make_params, observation_shape, observe
from jaxplan.env.types import EnvParams, EnvState

Q_RUNNING_DECAY = 0.99  # the tutorial's running Q estimate: q = 0.99 q + 0.01 max_a Q(s_t, a)


@struct.dataclass
class TrainState:
    """The whole carry of a run: everything needed to continue it bitwise."""

    params: Any  # online network parameters
    target_params: Any  # target network parameters
    opt_state: Any  # optimizer state (learning rate applied outside, see ``_learn``)
    buffer: Replay
    env_state: EnvState
    obs: chex.Array  # (*obs_shape,) current observation
    key: chex.PRNGKey  # typed key
    env_steps: chex.Array  # () int32, env steps taken (prefill included)
    learn_steps: chex.Array  # () int32, gradient updates taken
    ep_return: chex.Array  # () float32, return of the episode in progress
    ep_length: chex.Array  # () int32, length of the episode in progress
    q_running: chex.Array  # () float32, running average of max_a Q(s_t, a)
    v_running: chex.Array  # () float32, the same running average of V*(s_t)
    hparams: HyperParams
    env_params: EnvParams
    v_star: chex.Array  # (H, W) float32, exact optimal values (value iteration)


class StepInfo(NamedTuple):
    """What one env step reports (stacked by the scans)."""

    q_max: chex.Array  # () max_a Q(s_t, a) of the online network
    v_star: chex.Array  # () V*(s_t)
    done: chex.Array  # () bool, an episode ended at this step
    ep_return: chex.Array  # () return of the episode that ended (0 otherwise)
    ep_length: chex.Array  # () int32 length of the episode that ended (0 otherwise)
    success: chex.Array  # () bool, the goal was reached at this step
    hazard: chex.Array  # () bool, a hazard was hit at this step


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
    greedy_success: chex.Array  # bool, the greedy walk from the start reaches the goal
    greedy_optimal: chex.Array  # bool, ... in the BFS-shortest number of moves
    greedy_length: chex.Array  # int32, moves of the greedy walk (H*W if it never ends)


class TrainResult(NamedTuple):
    """What ``train`` returns."""

    state: TrainState  # the final carry (resumable)
    metrics: Metrics  # (num_rows,) per field
    evaluation: planning.Evaluation  # greedy policy at the end, from the start and every cell
    q_table: chex.Array  # (H, W, 4) learned Q at every cell at the end


def _optimizer(config: Config) -> optax.GradientTransformation:
    """The update direction; the (traced) learning rate multiplies it in ``_learn``."""
    direction = {
        "adam": optax.scale_by_adam(),
        "rmsprop": optax.scale_by_rms(decay=0.9, eps=1e-8),
        "sgd": optax.identity(),
    }[config.optimizer]
    if config.max_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), direction)
    return direction


class Trainer:
    """The compiled-program builder for one static configuration.

    All methods are pure and jittable; ``hparams`` and ``env_params`` are traced, so one
    compile serves batches of hyperparameters and of maps with the same shape.
    """

    def __init__(self, config: Config):
        self.config = config
        self.env = GridWorld(obs_mode=config.obs_mode)
        self.map_shape = get_map(config.map).shape
        self.obs_shape = observation_shape(config.obs_mode, self.map_shape)
        self.network = make_network(config.network, config.hidden, config.dueling, config.init, len(self.obs_shape))
        self.tx = _optimizer(config)

    # ------------------------------------------------------------------ defaults

    def default_env_params(self) -> EnvParams:
        """The config's map with its time limit and the paper's rewards."""
        return make_params(self.config.map, self.config.max_steps)

    def default_hparams(self) -> HyperParams:
        """The config's traced hyperparameters."""
        return self.config.hyperparams()

    # ------------------------------------------------------------------ pieces

    def q_values(self, params, env_params: EnvParams) -> chex.Array:
        """Q at every cell: (H, W, 4)."""
        h, w = env_params.cells.shape
        rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.int32), jnp.arange(w, dtype=jnp.int32), indexing="ij")
        pos = jnp.stack([rr.ravel(), cc.ravel()], axis=-1)
        obs = jax.vmap(lambda p: observe(self.config.obs_mode, p, env_params))(pos)
        return self.network.apply(params, obs).reshape(h, w, -1)

    def _act(self, state: TrainState, _=None) -> tuple[TrainState, StepInfo]:
        """One epsilon-greedy env step, stored in the buffer."""
        hp, env_params = state.hparams, state.env_params
        key, key_act, key_env = jax.random.split(state.key, 3)
        eps = linear_epsilon(state.env_steps, hp.eps_start, hp.eps_end, hp.eps_decay_steps)
        q = self.network.apply(state.params, state.obs)
        action = epsilon_greedy(key_act, q, eps)
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key_env, state.env_state, action, env_params
        )
        buffer = replay_add(state.buffer, Transition(state.obs, action, reward, info["final_observation"], terminated))
        done = terminated | truncated
        ep_return = state.ep_return + reward
        ep_length = state.ep_length + 1
        pos = state.env_state.pos
        q_max, v_here = jnp.max(q), state.v_star[pos[0], pos[1]]
        step = StepInfo(
            q_max=q_max,
            v_star=v_here,
            done=done,
            ep_return=jnp.where(done, ep_return, 0.0),
            ep_length=jnp.where(done, ep_length, 0),
            success=info["reached_goal"],
            hazard=info["hit_hazard"],
        )
        state = state.replace(
            buffer=buffer,
            env_state=env_state,
            obs=obs,
            key=key,
            env_steps=state.env_steps + 1,
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_length=jnp.where(done, 0, ep_length),
            q_running=Q_RUNNING_DECAY * state.q_running + (1 - Q_RUNNING_DECAY) * q_max,
            v_running=Q_RUNNING_DECAY * state.v_running + (1 - Q_RUNNING_DECAY) * v_here,
        )
        return state, step

    def loss(self, params, target_params, batch: Transition, hparams: HyperParams) -> chex.Array:
        """Mean TD loss of a batch (B leading) under the DQN or Double DQN target."""
        q_tm1 = self.network.apply(params, batch.obs)  # (B, 4)
        q_t_target = self.network.apply(target_params, batch.next_obs)  # (B, 4)
        q_t_online = jax.lax.stop_gradient(self.network.apply(params, batch.next_obs))  # (B, 4)
        discount_t = hparams.discount * (1.0 - batch.terminated.astype(jnp.float32))
        td = jax.vmap(td_error, in_axes=(0, 0, 0, 0, 0, 0, None))(
            q_tm1, batch.action, batch.reward, discount_t, q_t_target, q_t_online, hparams.double
        )
        return td_loss(td, self.config.loss)

    def _learn(self, state: TrainState) -> tuple[TrainState, chex.Array]:
        """One gradient update on a uniform batch, then the (periodic, maybe soft) target update."""
        hp = state.hparams
        key, key_sample = jax.random.split(state.key)
        batch = replay_sample(state.buffer, key_sample, self.config.batch_size)
        loss, grads = jax.value_and_grad(self.loss)(state.params, state.target_params, batch, hp)
        direction, opt_state = self.tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, jax.tree.map(lambda d: -hp.lr * d, direction))
        learn_steps = state.learn_steps + 1
        target_params = optax.periodic_update(
            optax.incremental_update(params, state.target_params, hp.tau),
            state.target_params,
            learn_steps,
            hp.target_period,
        )
        state = state.replace(
            params=params, target_params=target_params, opt_state=opt_state, key=key, learn_steps=learn_steps
        )
        return state, loss

    def _update_cycle(self, state: TrainState, _=None):
        """``train_freq`` env steps, then one update."""
        state, steps = jax.lax.scan(self._act, state, None, length=self.config.train_freq)
        state, loss = self._learn(state)
        return state, (steps, loss)

    def _row(self, state: TrainState, _=None) -> tuple[TrainState, Metrics]:
        """``log_every`` env steps of training and one metrics row."""
        state, (steps, losses) = jax.lax.scan(self._update_cycle, state, None, length=self.config.updates_per_row)
        env_params, hp = state.env_params, state.hparams
        q_all = self.q_values(state.params, env_params)
        free = planning.nonterminal_mask(env_params)
        gap = jnp.max(q_all, axis=-1) - state.v_star
        start = env_params.start
        walk = planning.greedy_rollout(q_all, env_params)
        bfs_len = planning.bfs_distances(env_params)[start[0], start[1]]
        n_ep = steps.done.sum()

        def per_episode(x):
            return jnp.where(n_ep > 0, x.sum() / jnp.maximum(n_ep, 1), jnp.nan)

        row = Metrics(
            env_steps=state.env_steps,
            loss=losses.mean(),
            epsilon=linear_epsilon(state.env_steps, hp.eps_start, hp.eps_end, hp.eps_decay_steps),
            q_running=state.q_running,
            v_running=state.v_running,
            q_visited=steps.q_max.mean(),
            v_visited=steps.v_star.mean(),
            bias_mean=jnp.sum(jnp.where(free, gap, 0.0)) / jnp.maximum(free.sum(), 1),
            bias_start=gap[start[0], start[1]],
            q_start=jnp.max(q_all[start[0], start[1]]),
            episodes=n_ep.astype(jnp.int32),
            episode_return=per_episode(steps.ep_return),
            episode_length=per_episode(steps.ep_length.astype(jnp.float32)),
            success_rate=per_episode(steps.success.astype(jnp.float32)),
            hazard_rate=per_episode(steps.hazard.astype(jnp.float32)),
            greedy_success=walk.reached_goal,
            greedy_optimal=walk.reached_goal & (walk.length == bfs_len),
            greedy_length=walk.length,
        )
        return state, row

    # ------------------------------------------------------------------ public

    def init(
        self, key: chex.PRNGKey, hparams: HyperParams | None = None, env_params: EnvParams | None = None
    ) -> TrainState:
        """A fresh carry, after the prefill scan of ``learning_starts`` env steps."""
        hparams = self.default_hparams() if hparams is None else hparams
        env_params = self.default_env_params() if env_params is None else env_params
        key = jax.random.key(key) if jnp.issubdtype(jnp.asarray(key).dtype, jnp.integer) else key
        key_net, key_reset, key_run = jax.random.split(key, 3)
        obs, env_state = self.env.reset(key_reset, env_params)
        params = self.network.init(key_net, obs)
        state = TrainState(
            params=params,
            target_params=params,
            opt_state=self.tx.init(params),
            buffer=replay_init(self.config.buffer_size, self.obs_shape),
            env_state=env_state,
            obs=obs,
            key=key_run,
            env_steps=jnp.zeros((), jnp.int32),
            learn_steps=jnp.zeros((), jnp.int32),
            ep_return=jnp.zeros((), jnp.float32),
            ep_length=jnp.zeros((), jnp.int32),
            q_running=jnp.zeros((), jnp.float32),
            v_running=jnp.zeros((), jnp.float32),
            hparams=hparams,
            env_params=env_params,
            v_star=planning.value_iteration(env_params, hparams.discount).v,
        )
        state, _ = jax.lax.scan(self._act, state, None, length=self.config.learning_starts)
        return state

    def run(self, state: TrainState, num_rows: int) -> tuple[TrainState, Metrics]:
        """Continue training for ``num_rows`` metrics rows (``num_rows * log_every`` env steps)."""
        return jax.lax.scan(self._row, state, None, length=num_rows)

    def evaluate(self, state: TrainState) -> tuple[planning.Evaluation, chex.Array]:
        """The greedy policy of ``state`` on its map: (Evaluation, Q table (H, W, 4))."""
        q_all = self.q_values(state.params, state.env_params)
        return planning.evaluate_policy(q_all, state.env_params), q_all

    def train(
        self, key: chex.PRNGKey, hparams: HyperParams | None = None, env_params: EnvParams | None = None
    ) -> TrainResult:
        """A whole run: init (with prefill), every metrics row, and the final evaluation."""
        state = self.init(key, hparams, env_params)
        state, metrics = self.run(state, self.config.num_rows)
        evaluation, q_all = self.evaluate(state)
        return TrainResult(state=state, metrics=metrics, evaluation=evaluation, q_table=q_all)


def make_train(config: Config):
    """A pure ``train(key, hparams=None, env_params=None) -> TrainResult`` for ``config``.

    Use it as ``jax.jit(jax.vmap(make_train(config)))(keys)``.
    """
    return Trainer(config).train


# --------------------------------------------------------------------------- batch driver


_COMPILED: dict[tuple, Any] = {}


def _compiled(config: Config, map_shape: tuple[int, int], n_devices: int):
    """The jitted, vmapped (and, with several devices, seed-sharded) train, cached by the
    config's static key: configs that differ only in traced fields share one program."""
    cache_key = (config.static_key(map_shape), n_devices)
    if cache_key not in _COMPILED:
        _COMPILED[cache_key] = _build(config, n_devices)
    return _COMPILED[cache_key]


def _build(config: Config, n_devices: int):
    trainer = Trainer(config)
    batched = jax.vmap(trainer.train)
    if n_devices == 1:
        return jax.jit(batched)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.asarray(jax.devices()[:n_devices]), ("seeds",))
    spec = PartitionSpec("seeds")
    return jax.jit(jax.shard_map(batched, mesh=mesh, in_specs=(spec, spec, spec), out_specs=spec))


def seed_keys(seed: int, n: int) -> chex.PRNGKey:
    """``n`` independent typed keys for seeds 0..n-1 of a run with base ``seed``."""
    return jax.random.split(jax.random.key(seed), n)


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), tree)


def train(
    config: Config,
    seeds: int = 1,
    seed: int = 0,
    hparams: HyperParams | None = None,
    env_params: EnvParams | None = None,
    devices: int | None = None,
) -> TrainResult:
    """Train ``seeds`` independent runs of ``config`` in one compiled program.

    ``hparams`` / ``env_params`` may be single (broadcast to every seed) or batched with a
    leading axis of size ``seeds``. With several visible devices the seed axis is sharded
    across them (``jax.shard_map`` on a ``seeds`` mesh axis); a seed count that does not
    divide evenly is padded with extra seeds whose results are dropped. Returns a
    ``TrainResult`` whose fields have a leading seed axis.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds <= 0:
        raise ValueError(f"seeds: {seeds!r}; rule: a positive number of seeds")
    trainer_defaults = Trainer(config)
    hparams = trainer_defaults.default_hparams() if hparams is None else hparams
    env_params = trainer_defaults.default_env_params() if env_params is None else env_params
    if jnp.ndim(hparams.lr) == 0:
        hparams = _broadcast(hparams, seeds)
    if env_params.cells.ndim == 2:
        env_params = _broadcast(env_params, seeds)
    n_devices = jax.device_count() if devices is None else int(devices)
    padded = -(-seeds // n_devices) * n_devices
    keys = seed_keys(seed, padded)
    if padded != seeds:  # pad with copies of the first seed's settings; results dropped below
        pad = lambda x: jnp.concatenate([x, jnp.repeat(x[:1], padded - seeds, axis=0)])  # noqa: E731
        hparams, env_params = jax.tree.map(pad, hparams), jax.tree.map(pad, env_params)
    fn = _compiled(config, trainer_defaults.map_shape, n_devices)
    result = fn(keys, hparams, env_params)
    if padded != seeds:
        result = jax.tree.map(lambda x: x[:seeds], result)
    return result


def evaluate(config: Config, result: TrainResult) -> planning.Evaluation:
    """Greedy evaluation of every seed's final network (leading seed axis)."""
    trainer = Trainer(config)
    return jax.jit(jax.vmap(lambda s: trainer.evaluate(s)[0]))(result.state)
