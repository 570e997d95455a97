"""The baseline the paper's readers run: a plain NumPy DQN stepped one env step at a time.

The tutorial the paper's setup comes from trains a 2 -> 10 -> 4 network in a Python loop, one
env step, then every ``train_freq`` steps one minibatch update. ``NumpyDQN`` is that loop,
written here for the bench: the same workload as the fused trainer's ``paper`` preset (a fixed
map, the offset observation, ReLU MLP of ``config.hidden``, mean squared TD error with the DQN
or Double DQN target, RMSProp as ``optax.scale_by_rms(decay=0.9, eps=1e-8)``, a hard target
copy every ``target_period`` updates, uniform replay over the filled part of the buffer, a
fixed or linearly decaying epsilon). It is not jaxplan's trainer and shares no code with it
but the map; ``tests/test_bench.py`` checks its env steps against ``GridWorld`` and its
gradient against ``jax.grad`` of ``loop.loss``.

Shapes: observations (2,) float32, Q (4,), a batch (B, 2) -> (B, 4).
"""

from __future__ import annotations

import numpy as np

from jaxplan.config import Config
from jaxplan.env import constants as C
from jaxplan.env import make_params

RMS_DECAY, RMS_EPS = 0.9, 1e-8  # optax.scale_by_rms defaults used by the ``rmsprop`` optimizer
MOVES = C.MOVES.tolist()  # (d_row, d_col) per action, order up, down, left, right


class GridNP:
    """One fixed map's env in NumPy and plain Python: the rules of ``jaxplan.env.dynamics``."""

    def __init__(self, config: Config):
        p = make_params(config.map, config.max_steps)
        self.cells = np.asarray(p.cells)
        self.start, self.goal = tuple(int(x) for x in p.start), tuple(int(x) for x in p.goal)
        self.max_steps = int(p.max_steps)
        self.r_goal, self.r_hazard = float(p.reward_goal), float(p.reward_hazard)
        self.r_step, self.r_bump = float(p.reward_step), float(p.reward_bump)
        h, w = self.cells.shape
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        offset = np.stack([rows - self.goal[0], cols - self.goal[1]], axis=-1).astype(np.float32)
        # (H, W, 2): (agent - goal) / (H, W), as XLA computes it (times the float32 reciprocal)
        self.obs_table = offset * (np.float32(1) / np.array([h, w], np.float32))
        self.kind = self.cells.tolist()
        self.pos, self.time = self.start, 0

    def observe(self, pos: tuple[int, int]) -> np.ndarray:
        """The offset observation at ``pos``: (2,) float32."""
        return self.obs_table[pos]

    def reset(self) -> np.ndarray:
        self.pos, self.time = self.start, 0
        return self.observe(self.pos)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool]:
        """(next obs before any reset, reward, terminated, truncated)."""
        h, w = self.cells.shape
        dr, dc = MOVES[action]
        r, c = self.pos[0] + dr, self.pos[1] + dc
        bumped = not (0 <= r < h and 0 <= c < w) or self.kind[r][c] == C.WALL
        if not bumped:
            self.pos = (r, c)
        cell = self.kind[self.pos[0]][self.pos[1]]
        reward = self.r_step + (self.r_bump if bumped else 0.0)
        reward += self.r_goal if cell == C.GOAL else 0.0
        reward += self.r_hazard if cell == C.HAZARD else 0.0
        self.time += 1
        terminated = cell == C.GOAL or cell == C.HAZARD
        truncated = (not terminated) and self.time >= self.max_steps
        return self.observe(self.pos), reward, terminated, truncated


class NumpyDQN:
    """The per-step NumPy learner for a fixed-map MLP config (``config.hidden`` ReLU layers)."""

    def __init__(self, config: Config, seed: int = 0):
        if config.network != "mlp" or config.obs_mode != "offset" or config.random_maps or config.dueling:
            raise ValueError(
                f"config: network={config.network!r}, obs_mode={config.obs_mode!r}, dueling={config.dueling};"
                " rule: the NumPy baseline is the tutorial's plain MLP on the offset observation of a fixed map"
            )
        if config.optimizer != "rmsprop" or config.loss != "mse" or config.tau != 1.0 or config.max_grad_norm > 0:
            raise ValueError("config: the NumPy baseline runs rmsprop, mse, a hard target copy and no clipping")
        self.config, self.rng = config, np.random.default_rng(seed)
        sizes = (2, *config.hidden, C.NUM_ACTIONS)
        if config.init == "tutorial":
            self.params = [(self.rng.normal(0, 0.3, (i, o)).astype(np.float32), np.full(o, 0.1, np.float32))
                           for i, o in zip(sizes[:-1], sizes[1:], strict=True)]  # fmt: skip
        else:
            self.params = [(self.rng.normal(0, 1 / np.sqrt(i), (i, o)).astype(np.float32), np.zeros(o, np.float32))
                           for i, o in zip(sizes[:-1], sizes[1:], strict=True)]  # fmt: skip
        self.target = [(w.copy(), b.copy()) for w, b in self.params]
        self.nu = [(np.zeros_like(w), np.zeros_like(b)) for w, b in self.params]
        n = config.buffer_size
        self.obs, self.next_obs = np.zeros((n, 2), np.float32), np.zeros((n, 2), np.float32)
        self.action, self.reward = np.zeros(n, np.int64), np.zeros(n, np.float32)
        self.terminated = np.zeros(n, bool)
        self.ptr = self.size = self.env_steps = self.learn_steps = 0
        self.env = GridNP(config)
        self.state = self.env.reset()

    @staticmethod
    def forward(params, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Q (B, 4) of x (B, 2), and the activations every layer saw (for the backward pass)."""
        acts = [x]
        for w, b in params[:-1]:
            x = np.maximum(x @ w + b, 0.0)
            acts.append(x)
        w, b = params[-1]
        return x @ w + b, acts

    def loss_and_grads(self, obs, action, reward, next_obs, terminated) -> tuple[float, list]:
        """Mean squared TD error of a batch and its gradient with respect to ``self.params``."""
        c = self.config
        q, acts = self.forward(self.params, obs)
        q_next_target, _ = self.forward(self.target, next_obs)
        if c.double:
            q_next_online, _ = self.forward(self.params, next_obs)
            bootstrap = q_next_target[np.arange(len(action)), np.argmax(q_next_online, axis=1)]
        else:
            bootstrap = q_next_target.max(axis=1)
        target = reward + c.discount * (1.0 - terminated) * bootstrap
        rows = np.arange(len(action))
        td = target - q[rows, action]
        g = np.zeros_like(q)
        g[rows, action] = -2.0 * td / len(action)  # d mean(td^2) / d q
        grads = []
        for layer in range(len(self.params) - 1, -1, -1):
            w, _ = self.params[layer]
            grads.append((acts[layer].T @ g, g.sum(axis=0)))
            if layer:
                g = (g @ w.T) * (acts[layer] > 0)
        return float(np.mean(td**2)), grads[::-1]

    def learn(self) -> float:
        c = self.config
        idx = self.rng.integers(0, self.size, c.batch_size)
        value, grads = self.loss_and_grads(
            self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx]
        )
        for layer, ((w, b), (gw, gb), (nw, nb)) in enumerate(zip(self.params, grads, self.nu, strict=True)):
            nw, nb = RMS_DECAY * nw + (1 - RMS_DECAY) * gw**2, RMS_DECAY * nb + (1 - RMS_DECAY) * gb**2
            self.nu[layer] = (nw, nb)
            self.params[layer] = (w - c.lr * gw / np.sqrt(nw + RMS_EPS), b - c.lr * gb / np.sqrt(nb + RMS_EPS))
        self.learn_steps += 1
        if self.learn_steps % c.target_period == 0:
            self.target = [(w.copy(), b.copy()) for w, b in self.params]
        return value

    def epsilon(self) -> float:
        c = self.config
        frac = min(self.env_steps / max(c.eps_decay_steps, 1), 1.0)
        return c.eps_start + frac * (c.eps_end - c.eps_start)

    def step(self) -> None:
        """One epsilon-greedy env step into the buffer, then an update when one is due."""
        c = self.config
        if self.rng.random() < self.epsilon():
            action = int(self.rng.integers(C.NUM_ACTIONS))
        else:
            x = self.state
            for w, b in self.params[:-1]:
                x = np.maximum(x @ w + b, 0.0)
            w, b = self.params[-1]
            action = int(np.argmax(x @ w + b))
        next_obs, reward, terminated, truncated = self.env.step(action)
        i = self.ptr
        self.obs[i], self.action[i], self.reward[i] = self.state, action, reward
        self.next_obs[i], self.terminated[i] = next_obs, terminated
        self.ptr, self.size = (i + 1) % c.buffer_size, min(self.size + 1, c.buffer_size)
        self.state = self.env.reset() if terminated or truncated else next_obs
        self.env_steps += 1
        if self.env_steps > c.learning_starts and (self.env_steps - c.learning_starts) % c.train_freq == 0:
            self.learn()

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.step()

    def greedy_path_length(self) -> int | None:
        """Moves of the greedy walk from the start to the goal, None if it never gets there."""
        env = GridNP(self.config)
        obs = env.reset()
        for t in range(1, env.max_steps + 1):
            q, _ = self.forward(self.params, obs[None])
            obs, _, terminated, truncated = env.step(int(np.argmax(q[0])))
            if terminated or truncated:
                return t if env.pos == env.goal else None
        return None
