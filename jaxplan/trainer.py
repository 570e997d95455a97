"""The fused trainer: env steps, epsilon-greedy actor, replay, TD loss and target updates in
one ``jax.lax.scan``, vmapped over seeds.

Shape of a run (``Config`` fields in brackets)::

    init:  network, optimizer, empty buffer, env reset, V* by value iteration
    prefill scan: [learning_starts] env steps, no learning
    rows scan [num_rows]:                       -> one ``Metrics`` row each
        the row's randomness in one PRNG call (``CycleNoise``)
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
from jaxplan.agents.networks import NUM_ACTIONS, make_network
from jaxplan.agents.noise import uniform_index, unit_uniform
from jaxplan.agents.policy import epsilon_greedy_uniform, linear_epsilon
from jaxplan.agents.replay import Replay, Transition, replay_add, replay_gather, replay_init, sample_slots
from jaxplan.env import GridWorld, make_params, observation_shape, observe
from jaxplan.env.random_maps import MapDistribution, RandomMapGridWorld, make_distribution
from jaxplan.env.types import EnvParams, EnvState

EVAL_MAPS_SEED = 20_240_601  # validation maps of random-map runs: the same for every seed

Q_RUNNING_DECAY = 0.99  # the tutorial's running Q estimate: q = 0.99 q + 0.01 max_a Q(s_t, a)


@struct.dataclass
class TrainState:
    """The whole carry of a run: everything needed to continue it bitwise."""

    params: Any  # online network parameters
    target_params: Any  # target network parameters
    opt_state: Any  # optimizer state (learning rate applied outside, see ``_learn``)
    buffer: Replay
    env_state: EnvState  # (a RandomMapState on random maps)
    obs: chex.Array  # (*obs_shape,) current observation
    key: chex.PRNGKey  # typed key
    env_steps: chex.Array  # () int32, env steps taken (prefill included)
    learn_steps: chex.Array  # () int32, gradient updates taken
    ep_return: chex.Array  # () float32, return of the episode in progress
    ep_length: chex.Array  # () int32, length of the episode in progress
    q_running: chex.Array  # () float32, running average of max_a Q(s_t, a)
    v_running: chex.Array  # () float32, the same running average of V*(s_t)
    hparams: HyperParams
    env_params: EnvParams  # (a MapDistribution on random maps)
    v_star: chex.Array  # (H, W) float32, exact optimal values; (M, H, W) on random maps' eval maps
    eval_maps: Any = None  # random maps only: (M, ...) EnvParams of the validation maps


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
    slots: chex.Array  # (batch_size,) int32 replay slots of the cycle's update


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
    """What ``train`` returns."""

    state: TrainState  # the final carry (resumable)
    metrics: Metrics  # (num_rows,) per field
    evaluation: planning.Evaluation  # greedy policy at the end, from the start and every cell
    q_table: chex.Array  # (H, W, 4) learned Q at every cell at the end


def as_typed_key(key) -> chex.PRNGKey:
    """A typed key from a typed key, a legacy uint32 (2,) key, or an integer seed."""
    key = jnp.asarray(key)
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    if key.dtype == jnp.uint32 and key.shape == (2,):
        return jax.random.wrap_key_data(key)
    return jax.random.key(key)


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
        self.random = config.random_maps
        self.map_shape = config.map_shape
        if self.random:
            # A pool of maps drawn together once per metrics row: an episode lasts at least one
            # step, so log_every // 4 maps cover every row whose episodes average >= 4 steps
            # (``Metrics.fresh_maps`` reports the rate actually reached).
            self.pool_size = max(1, config.log_every // 4)
            self.env = RandomMapGridWorld(self.map_shape, config.obs_mode, split="train", pool_size=self.pool_size)
        else:
            self.env = GridWorld(obs_mode=config.obs_mode)
        self.obs_shape = observation_shape(config.obs_mode, self.map_shape)
        self.network = make_network(config.network, config.hidden, config.dueling, config.init, len(self.obs_shape))
        self.tx = _optimizer(config)

    # ------------------------------------------------------------------ defaults

    def default_env_params(self) -> EnvParams | MapDistribution:
        """The config's map (or map distribution) with its time limit and the paper's rewards."""
        c = self.config
        if self.random:
            return make_distribution(c.wall_density, c.hazard_density, c.max_steps)
        return make_params(c.map, c.max_steps)

    def eval_maps(self, env_params: MapDistribution) -> EnvParams:
        """Random maps only: the validation maps scored every row, (M, ...) from the test split."""
        env = RandomMapGridWorld(self.map_shape, self.config.obs_mode, split="test")
        keys = jax.random.split(jax.random.key(EVAL_MAPS_SEED), self.config.num_eval_maps)
        return jax.vmap(lambda k: env.sample_layout(k, env_params))(keys)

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

    def _act(self, state: TrainState, u: chex.Array) -> tuple[TrainState, StepInfo]:
        """One epsilon-greedy env step from the uniforms ``u`` (2 + NUM_ACTIONS,), stored in the buffer."""
        hp, env_params = state.hparams, state.env_params
        eps = linear_epsilon(state.env_steps, hp.eps_start, hp.eps_end, hp.eps_decay_steps)
        q = self.network.apply(state.params, state.obs)
        action = epsilon_greedy_uniform(u, q, eps)
        # Neither env draws randomness in step (a fixed map resets to its start; random maps come
        # from the pool refilled per row), so ``state.key`` is passed for the contract only.
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            state.key, state.env_state, action, env_params
        )
        buffer = replay_add(state.buffer, Transition(state.obs, action, reward, info["final_observation"], terminated))
        done = terminated | truncated
        ep_return = state.ep_return + reward
        ep_length = state.ep_length + 1
        pos = state.env_state.pos
        # V*(s_t) is known on a fixed map; random maps change every episode (nan).
        v_here = jnp.nan if self.random else state.v_star[pos[0], pos[1]]
        q_max = jnp.max(q)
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

    def _learn(self, state: TrainState, slots: chex.Array | None = None) -> tuple[TrainState, chex.Array]:
        """One gradient update on the batch at replay ``slots`` (batch_size,), then the (periodic,
        maybe soft) target update. Without ``slots``, a uniform batch is drawn with a key split
        from ``state.key``.
        """
        hp = state.hparams
        if slots is None:
            new_key, key = jax.random.split(state.key)
            state = state.replace(key=new_key)
            slots = sample_slots(key, state.buffer.size, (self.config.batch_size,))
        batch = replay_gather(state.buffer, slots)
        loss, grads = jax.value_and_grad(self.loss)(state.params, state.target_params, batch, hp)
        direction, opt_state = self.tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, jax.tree.map(lambda d: -hp.lr * d, direction))
        learn_steps = state.learn_steps + 1
        # Every target_period learn steps, move the target toward the online net by tau (optax's
        # Polyak step; tau = 1 is a hard copy). An explicit select rather than
        # optax.periodic_update's lax.cond, whose predicate differs per vmapped seed.
        due = learn_steps % hp.target_period == 0
        blended = optax.incremental_update(params, state.target_params, hp.tau)
        target_params = jax.tree.map(lambda new, old: jnp.where(due, new, old), blended, state.target_params)
        state = state.replace(params=params, target_params=target_params, opt_state=opt_state, learn_steps=learn_steps)
        return state, loss

    def _update_cycle(self, state: TrainState, noise: CycleNoise):
        """``train_freq`` env steps, then one update, with the cycle's pre-drawn ``noise``."""
        state, steps = jax.lax.scan(self._act, state, noise.act)
        state, loss = self._learn(state, noise.slots)
        return state, (steps, loss)

    def _row_noise(self, key: chex.PRNGKey, buffer: Replay) -> CycleNoise:
        """The noise of a row's ``updates_per_row`` cycles, leading axis (updates_per_row,).

        Every env step adds one transition, so the buffer's size at each cycle's update is
        known in advance and the replay slots can be drawn before the row runs.
        """
        c = self.config
        n_cycles = c.updates_per_row
        n_act = n_cycles * c.train_freq * (2 + NUM_ACTIONS)
        bits = jax.random.bits(key, (n_act + n_cycles * c.batch_size,))  # flat: compiles fastest
        act = unit_uniform(bits[:n_act]).reshape(n_cycles, c.train_freq, 2 + NUM_ACTIONS)
        size = jnp.minimum(buffer.size + c.train_freq * jnp.arange(1, n_cycles + 1), buffer.capacity)
        slots = uniform_index(bits[n_act:].reshape(n_cycles, c.batch_size), size[:, None])
        return CycleNoise(act=act, slots=slots)

    def _greedy_scores(self, params, maps: EnvParams, v_star: chex.Array):
        """Bias and greedy-walk scores on one map: (bias_mean, bias_start, q_start, success, optimal, length)."""
        q_all = self.q_values(params, maps)
        free = planning.nonterminal_mask(maps)
        gap = jnp.max(q_all, axis=-1) - v_star
        start = maps.start
        walk = planning.greedy_rollout(q_all, maps)
        bfs_len = planning.bfs_distances(maps)[start[0], start[1]]
        return (
            jnp.sum(jnp.where(free, gap, 0.0)) / jnp.maximum(free.sum(), 1),
            gap[start[0], start[1]],
            jnp.max(q_all[start[0], start[1]]),
            walk.reached_goal,
            walk.reached_goal & (walk.length == bfs_len),
            walk.length,
        )

    def _row(self, state: TrainState, _=None) -> tuple[TrainState, Metrics]:
        """``log_every`` env steps of training and one metrics row."""
        key, key_noise, key_pool = jax.random.split(state.key, 3)
        state = state.replace(key=key)
        if self.random:  # a fresh pool of training maps for this row's episodes
            state = state.replace(env_state=self.env.refill(key_pool, state.env_state, state.env_params))
        noise = self._row_noise(key_noise, state.buffer)
        state, (steps, losses) = jax.lax.scan(self._update_cycle, state, noise)
        hp = state.hparams
        if self.random:
            scores = jax.vmap(self._greedy_scores, in_axes=(None, 0, 0))(state.params, state.eval_maps, state.v_star)
            bias_mean, bias_start, q_start, success, optimal, length = (x.astype(jnp.float32).mean() for x in scores)
            started = state.env_state.pool_next
            fresh = jnp.minimum(started, self.pool_size) / jnp.maximum(started, 1)
        else:
            bias_mean, bias_start, q_start, success, optimal, length = self._greedy_scores(
                state.params, state.env_params, state.v_star
            )
            fresh = jnp.float32(jnp.nan)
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
            bias_mean=bias_mean,
            bias_start=bias_start,
            q_start=q_start,
            episodes=n_ep.astype(jnp.int32),
            episode_return=per_episode(steps.ep_return),
            episode_length=per_episode(steps.ep_length.astype(jnp.float32)),
            success_rate=per_episode(steps.success.astype(jnp.float32)),
            hazard_rate=per_episode(steps.hazard.astype(jnp.float32)),
            greedy_success=success,
            greedy_optimal=optimal,
            greedy_length=length,
            fresh_maps=jnp.asarray(fresh, jnp.float32),
        )
        return state, row

    # ------------------------------------------------------------------ public

    def init(
        self, key: chex.PRNGKey, hparams: HyperParams | None = None, env_params: EnvParams | None = None
    ) -> TrainState:
        """A fresh carry, after the prefill scan of ``learning_starts`` env steps."""
        hparams = self.default_hparams() if hparams is None else hparams
        env_params = self.default_env_params() if env_params is None else env_params
        key = as_typed_key(key)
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
            v_star=jnp.zeros(self.map_shape, jnp.float32),
        )
        if self.random:
            maps = self.eval_maps(env_params)
            v_star = jax.vmap(lambda m: planning.value_iteration(m, hparams.discount).v)(maps)
            state = state.replace(v_star=v_star, eval_maps=maps)
        else:
            state = state.replace(v_star=planning.value_iteration(env_params, hparams.discount).v)
        key, key_act = jax.random.split(state.key)
        bits = jax.random.bits(key_act, (self.config.learning_starts * (2 + NUM_ACTIONS),))  # flat, see _row_noise
        act = unit_uniform(bits).reshape(self.config.learning_starts, 2 + NUM_ACTIONS)
        state, _ = jax.lax.scan(self._act, state.replace(key=key), act)
        return state

    def run(self, state: TrainState, num_rows: int) -> tuple[TrainState, Metrics]:
        """Continue training for ``num_rows`` metrics rows (``num_rows * log_every`` env steps)."""
        return jax.lax.scan(self._row, state, None, length=num_rows)

    def evaluate(self, state: TrainState) -> tuple[planning.Evaluation, chex.Array]:
        """The greedy policy of ``state`` on its map: (Evaluation, Q table (H, W, 4)).

        On random maps: means over the validation maps (``length_ratio`` over the maps whose
        walk succeeds, nan if none), and Q of shape (M, H, W, 4).
        """
        if self.random:
            evaluation, q_all = self.evaluate_maps(state.params, state.eval_maps)
            mean = jax.tree.map(lambda x: jnp.mean(x.astype(jnp.float32)), evaluation)
            ok = evaluation.success
            ratio = jnp.sum(jnp.where(ok, evaluation.length_ratio, 0.0)) / jnp.maximum(ok.sum(), 1)
            return mean._replace(length_ratio=jnp.where(ok.any(), ratio, jnp.nan)), q_all
        q_all = self.q_values(state.params, state.env_params)
        return planning.evaluate_policy(q_all, state.env_params), q_all

    def evaluate_maps(self, params, maps: EnvParams) -> tuple[planning.Evaluation, chex.Array]:
        """Greedy policy of ``params`` on a batch of maps (M, ...): per-map Evaluation (M,) and Q (M, H, W, 4).

        Works for any agent whose observation can be computed on those maps (a fixed-map
        agent too: that is the baseline that cannot generalise).
        """

        def one(m):
            q_all = self.q_values(params, m)
            return planning.evaluate_policy(q_all, m), q_all

        return jax.vmap(one)(maps)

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


def compiled_train(config: Config, n_devices: int = 1):
    """The jitted, vmapped (and, with several devices, seed-sharded) train, cached by the
    config's static key: configs that differ only in traced fields share one program."""
    cache_key = (config.static_key(), n_devices)
    if cache_key not in _COMPILED:
        _COMPILED[cache_key] = _build(config, n_devices)
    return _COMPILED[cache_key]


def _build(config: Config, n_devices: int):
    return shard_seeds(jax.vmap(Trainer(config).train), n_devices, num_args=3)


def shard_seeds(batched_fn, n_devices: int, num_args: int):
    """``jax.jit`` of a function whose ``num_args`` arguments and outputs all lead with the seed
    axis; with ``n_devices > 1``, that axis is sharded over the local devices (``jax.shard_map``
    on a ``seeds`` mesh axis; the seed count must divide evenly)."""
    if n_devices == 1:
        return jax.jit(batched_fn)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.asarray(jax.local_devices()[:n_devices]), ("seeds",))
    spec = PartitionSpec("seeds")
    # Seeds are independent: no collectives, so the varying-axis check adds nothing (and its
    # loop-carry typing rejects the oracle's while loops over per-seed maps).
    sharded = jax.shard_map(batched_fn, mesh=mesh, in_specs=(spec,) * num_args, out_specs=spec, check_vma=False)
    return jax.jit(sharded)


def seed_keys(seed: int, n: int) -> chex.PRNGKey:
    """``n`` independent typed keys for seeds 0..n-1 of a run with base ``seed``."""
    return jax.random.split(jax.random.key(seed), n)


def batch_inputs(trainer: Trainer, seeds: int, hparams=None, env_params=None) -> tuple[HyperParams, Any]:
    """``(hparams, env_params)`` with the trainer's defaults filled in and a leading seed axis.

    Single values are broadcast to every seed; inputs already batched (a leading axis on
    ``hparams.lr`` / ``env_params.max_steps``) pass through unchanged.
    """
    hparams = trainer.default_hparams() if hparams is None else hparams
    env_params = trainer.default_env_params() if env_params is None else env_params

    def broadcast(tree):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds, *jnp.shape(x))), tree)

    if jnp.ndim(hparams.lr) == 0:
        hparams = broadcast(hparams)
    if jnp.ndim(env_params.max_steps) == 0:  # one map (or map distribution) for every seed
        env_params = broadcast(env_params)
    return hparams, env_params


def train(
    config: Config,
    seeds: int = 1,
    seed: int = 0,
    hparams: HyperParams | None = None,
    env_params: EnvParams | None = None,
    devices: int | None = None,
    keys: chex.PRNGKey | None = None,
) -> TrainResult:
    """Train ``seeds`` independent runs of ``config`` in one compiled program.

    Run ``i`` uses key ``seed_keys(seed, seeds)[i]`` unless ``keys`` (``seeds`` typed keys)
    are given, so a subset of runs can be reproduced (or shared out between hosts) exactly.

    ``hparams`` / ``env_params`` may be single (broadcast to every seed) or batched with a
    leading axis of size ``seeds``. With several visible devices the seed axis is sharded
    across them (``jax.shard_map`` on a ``seeds`` mesh axis); a seed count that does not
    divide evenly is padded with extra seeds whose results are dropped (those results then
    come back on the first local device). Returns a ``TrainResult`` whose fields have a
    leading seed axis.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds <= 0:
        raise ValueError(f"seeds: {seeds!r}; rule: a positive number of seeds")
    trainer_defaults = Trainer(config)
    if trainer_defaults.random and env_params is not None and hasattr(env_params, "cells"):
        raise ValueError("env_params: a random-map config takes a MapDistribution, not maps (EnvParams)")
    hparams, env_params = batch_inputs(trainer_defaults, seeds, hparams, env_params)
    keys = seed_keys(seed, seeds) if keys is None else keys
    if keys.shape != (seeds,):
        raise ValueError(f"keys: shape {keys.shape}; rule: one typed key per seed, shape ({seeds},)")
    n_devices = jax.local_device_count() if devices is None else int(devices)
    padded = -(-seeds // n_devices) * n_devices
    if padded != seeds:  # pad with copies of the first run; their results are dropped below

        def pad(x):
            return jnp.concatenate([x, jnp.repeat(x[:1], padded - seeds, axis=0)])

        keys, hparams, env_params = pad(keys), jax.tree.map(pad, hparams), jax.tree.map(pad, env_params)
    fn = compiled_train(config, n_devices)
    result = fn(keys, hparams, env_params)
    if padded != seeds:
        # Slicing a sharded array compiles a gather with collectives across the devices (on a
        # loaded CPU host their rendezvous can time out); copy the shards to one device (a
        # transfer, no program) and drop the padding there.
        result = jax.device_put(result, jax.local_devices()[0])
        result = jax.tree.map(lambda x: x[:seeds], result)
    return result


def evaluate(config: Config, result: TrainResult) -> planning.Evaluation:
    """Greedy evaluation of every seed's final network (leading seed axis)."""
    trainer = Trainer(config)
    return jax.jit(jax.vmap(lambda s: trainer.evaluate(s)[0]))(result.state)
