"""A plain-Python/numpy reference of the grid-world rules, for differential tests.

Written from the rules in the issue and the env's docstring, not from ``jaxplan.env.dynamics``
(nothing here imports jaxplan): cells are empty, wall (impassable, as is the border), hazard
(reward ``reward_hazard``, terminates) or goal (reward ``reward_goal``, terminates); every step
adds ``reward_step`` and a blocked move adds ``reward_bump``; ``max_steps`` truncates (never
terminates); the env resets itself after either.
"""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np

# The documented cell codes and action order, restated (a test checks they match the library's).
EMPTY, WALL, HAZARD, GOAL = 0, 1, 2, 3
DELTAS = ((-1, 0), (1, 0), (0, -1), (0, 1))  # up, down, left, right as (d_row, d_col)
CHARS = {".": EMPTY, "S": EMPTY, "#": WALL, "X": HAZARD, "G": GOAL}


def from_ascii(text: str) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """(cells, start, goal) from a well-formed ASCII map (no validation)."""
    rows = [line.strip() for line in text.strip().splitlines() if line.strip()]
    cells = np.array([[CHARS[ch] for ch in row] for row in rows], dtype=np.int8)
    start = next((i, row.index("S")) for i, row in enumerate(rows) if "S" in row)
    goal = next((i, row.index("G")) for i, row in enumerate(rows) if "G" in row)
    return cells, start, goal


def to_ascii(cells: np.ndarray, start) -> str:
    """The ASCII text of a layout."""
    inv = {v: k for k, v in CHARS.items() if k != "S"}
    rows = [[inv[int(v)] for v in row] for row in cells]
    rows[start[0]][start[1]] = "S"
    return "\n".join("".join(r) for r in rows)


def transition(cells: np.ndarray, pos: tuple[int, int], action: int):
    """One move: (new_pos, bumped, cell code entered)."""
    h, w = cells.shape
    dr, dc = DELTAS[action]
    r, c = pos[0] + dr, pos[1] + dc
    if not (0 <= r < h and 0 <= c < w) or cells[r, c] == WALL:
        return (int(pos[0]), int(pos[1])), True, int(cells[pos[0], pos[1]])
    return (r, c), False, int(cells[r, c])


@dataclasses.dataclass
class Step:
    """What one reference step returns (the env's outputs plus the state after it)."""

    obs: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    final_obs: np.ndarray
    final_pos: tuple[int, int]
    pos: tuple[int, int]
    time: int
    bumped: bool
    reached_goal: bool
    hit_hazard: bool


@dataclasses.dataclass
class RefEnv:
    """The grid world as a mutable plain-Python object."""

    cells: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    obs_mode: str = "offset"
    max_steps: int = 100
    reward_goal: float = 1.0
    reward_hazard: float = -1.0
    reward_step: float = 0.0
    reward_bump: float = 0.0

    def __post_init__(self):
        self.cells = np.asarray(self.cells, dtype=np.int8)
        self.start = (int(self.start[0]), int(self.start[1]))
        self.goal = (int(self.goal[0]), int(self.goal[1]))
        self.pos, self.time = self.start, 0

    def observe(self, pos) -> np.ndarray:
        """The observation of an agent at ``pos``."""
        h, w = self.cells.shape
        if self.obs_mode == "offset":
            return np.array([(pos[0] - self.goal[0]) / h, (pos[1] - self.goal[1]) / w], dtype=np.float32)
        if self.obs_mode == "onehot":
            out = np.zeros(h * w, dtype=np.float32)
            out[pos[0] * w + pos[1]] = 1.0
            return out
        if self.obs_mode == "grid":
            out = np.zeros((h, w, 4), dtype=np.float32)
            for channel, code in enumerate((WALL, HAZARD, GOAL)):
                out[..., channel] = self.cells == code
            out[pos[0], pos[1], 3] = 1.0
            return out
        raise ValueError(self.obs_mode)

    def reset(self) -> np.ndarray:
        """Back to the start; returns the observation."""
        self.pos, self.time = self.start, 0
        return self.observe(self.pos)

    def step(self, action: int) -> Step:
        """One step with auto-reset."""
        new_pos, bumped, cell = transition(self.cells, self.pos, int(action))
        reached_goal, hit_hazard = cell == GOAL, cell == HAZARD
        reward = self.reward_step
        if bumped:
            reward += self.reward_bump
        if reached_goal:
            reward += self.reward_goal
        if hit_hazard:
            reward += self.reward_hazard
        terminated = reached_goal or hit_hazard
        self.time += 1
        truncated = (not terminated) and self.time >= self.max_steps
        self.pos = new_pos
        final_obs = self.observe(new_pos)
        obs = self.reset() if (terminated or truncated) else final_obs
        return Step(
            obs=obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            final_pos=new_pos,
            pos=self.pos,
            time=self.time,
            bumped=bumped,
            reached_goal=reached_goal,
            hit_hazard=hit_hazard,
        )


# --------------------------------------------------------------------------- brute-force oracles


def reachable_from(cells: np.ndarray, start) -> np.ndarray:
    """(H, W) bool: cells a walk from ``start`` can enter (walls and hazards are never entered;
    the goal is entered but not left)."""
    h, w = cells.shape
    seen = np.zeros((h, w), dtype=bool)
    seen[start[0], start[1]] = True
    todo = [tuple(start)]
    while todo:
        r, c = todo.pop()
        if cells[r, c] == GOAL:
            continue
        for dr, dc in DELTAS:
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and not seen[nr, nc] and cells[nr, nc] in (EMPTY, GOAL):
                seen[nr, nc] = True
                todo.append((nr, nc))
    return seen


def path_exists(cells: np.ndarray, start, goal) -> bool:
    """Whether a walk from ``start`` reaches ``goal``."""
    return bool(reachable_from(cells, start)[goal[0], goal[1]])


def distances_to_goal(cells: np.ndarray, goal) -> np.ndarray:
    """(H, W) int: fewest moves from each cell to ``goal`` (-1 if none, and on walls and hazards)."""
    h, w = cells.shape
    dist = np.full((h, w), -1, dtype=np.int64)
    dist[goal[0], goal[1]] = 0
    queue = deque([tuple(goal)])
    while queue:
        r, c = queue.popleft()
        for dr, dc in DELTAS:
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and dist[nr, nc] < 0 and cells[nr, nc] == EMPTY:
                dist[nr, nc] = dist[r, c] + 1
                queue.append((nr, nc))
    return dist


def greedy_actions(dist: np.ndarray) -> np.ndarray:
    """(H, W) int32: for each cell, the first action (in order) that moves one step closer to the goal
    (action 0 where none does)."""
    h, w = dist.shape
    table = np.zeros((h, w), dtype=np.int32)
    for r in range(h):
        for c in range(w):
            if dist[r, c] <= 0:
                continue
            for a, (dr, dc) in enumerate(DELTAS):
                nr, nc = r + dr, c + dc
                if 0 <= nr < h and 0 <= nc < w and dist[nr, nc] == dist[r, c] - 1:
                    table[r, c] = a
                    break
    return table


def value_iteration(
    cells: np.ndarray,
    discount: float,
    reward_goal: float = 1.0,
    reward_hazard: float = -1.0,
    reward_step: float = 0.0,
    reward_bump: float = 0.0,
    tol: float = 1e-12,
    max_iters: int = 100_000,
) -> tuple[np.ndarray, np.ndarray]:
    """(Q*, V*) in float64 by plain value iteration; both 0 on cells the agent never acts on."""
    h, w = cells.shape
    table = {}
    for r in range(h):
        for c in range(w):
            if cells[r, c] != EMPTY:
                continue
            for a in range(4):
                nxt, bumped, cell = transition(cells, (r, c), a)
                reward = reward_step + (reward_bump if bumped else 0.0)
                reward += reward_goal if cell == GOAL else 0.0
                reward += reward_hazard if cell == HAZARD else 0.0
                table[r, c, a] = (nxt, reward, cell in (GOAL, HAZARD))
    v = np.zeros((h, w))
    q = np.zeros((h, w, 4))
    for _ in range(max_iters):
        for (r, c, a), (nxt, reward, term) in table.items():
            q[r, c, a] = reward + (0.0 if term else discount * v[nxt])
        new_v = np.where(cells == EMPTY, q.max(axis=-1), 0.0)
        change = np.abs(new_v - v).max()
        v = new_v
        if change < tol:
            break
    for (r, c, a), (nxt, reward, term) in table.items():
        q[r, c, a] = reward + (0.0 if term else discount * v[nxt])
    return q, v


def from_params(params, obs_mode: str = "offset") -> RefEnv:
    """A ``RefEnv`` with the layout and settings of an (unbatched) ``EnvParams``-like object."""
    return RefEnv(
        cells=np.asarray(params.cells),
        start=tuple(np.asarray(params.start).tolist()),
        goal=tuple(np.asarray(params.goal).tolist()),
        obs_mode=obs_mode,
        max_steps=int(params.max_steps),
        reward_goal=float(params.reward_goal),
        reward_hazard=float(params.reward_hazard),
        reward_step=float(params.reward_step),
        reward_bump=float(params.reward_bump),
    )


def run(env: RefEnv, actions, explore=None, greedy=None) -> dict[str, np.ndarray]:
    """Reset ``env`` and step it; returns each ``Step`` field (and ``action``) stacked over time.

    Step t takes ``actions[t]``, or ``greedy[pos]`` where ``explore[t]`` is False.
    """
    env.reset()
    taken, steps = [], []
    for t, a in enumerate(actions):
        if explore is not None and not explore[t]:
            a = greedy[env.pos[0], env.pos[1]]
        taken.append(int(a))
        steps.append(env.step(int(a)))
    out = {field.name: np.array([getattr(s, field.name) for s in steps]) for field in dataclasses.fields(Step)}
    out["action"] = np.array(taken)
    return out
