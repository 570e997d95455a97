"""The checks of a training config that read several fields: the replay schedule's counts
against each other, PQN's, and PQN against the fields it has no use for. ``Config.problems``
calls them after the per-field rule table; each problem is one "field: value; rule; fix" line."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

# The largest count a run may have (env steps, buffer slots, widths, ...): the compiled program
# counts in int32.
MAX_COUNT = 2**31 - 1

# Fields PQN leaves unused (no buffer, no target network, no prefill): set, they are refused.
REPLAY_FIELDS = (
    "buffer_size",
    "batch_size",
    "learning_starts",
    "train_freq",
    "target_period",
    "tau",
    "n_step",
    "prioritized",
    "priority_alpha",
    "priority_beta",
)
# PQN's own fields: set without pqn, they are refused.
PQN_FIELDS = ("num_envs", "rollout_steps", "epochs", "minibatches", "q_lambda")


def is_count(value) -> bool:
    """A positive int (not a bool) that int32 holds."""
    return not isinstance(value, bool) and isinstance(value, int) and 0 < value <= MAX_COUNT


def _defaults(c: Any) -> dict[str, Any]:
    """The config class's defaults (the suggested fixes' values)."""
    return {f.name: f.default for f in dataclasses.fields(c)}


def schedule_problems(c: Any) -> list[str]:
    """The counts against each other (all of them valid on their own)."""
    p = []
    if c.batch_size > c.buffer_size:
        p.append(
            f"batch_size: {c.batch_size} > buffer_size {c.buffer_size}; rule: a batch fits in"
            f" the buffer; fix: batch_size={c.buffer_size} (or a larger buffer_size)"
        )
    if c.learning_starts < c.batch_size:
        room = c.batch_size + c.log_every <= MAX_COUNT  # a prefill of one batch leaves room for a row in int32
        fix = f"learning_starts={c.batch_size}" if room else f"batch_size={_defaults(c)['batch_size']}"
        p.append(
            f"learning_starts: {c.learning_starts} < batch_size {c.batch_size}; rule: the buffer"
            f" holds a batch before the first update; fix: {fix}"
        )
    if is_count(c.n_step) and c.n_step > c.buffer_size:
        p.append(
            f"n_step: {c.n_step} > buffer_size {c.buffer_size}; rule: an n-step return fits in the buffer;"
            f" fix: n_step={min(c.buffer_size, 3)}"
        )
    if c.log_every % c.train_freq:
        whole = -(-c.log_every // c.train_freq) * c.train_freq
        fix = f"log_every={whole}" if whole <= MAX_COUNT // 2 else f"train_freq={math.gcd(c.log_every, c.train_freq)}"
        p.append(
            f"log_every: {c.log_every} is not a multiple of train_freq {c.train_freq};"
            f" rule: a metrics row covers whole update cycles; fix: {fix}"
        )
    learn = c.total_steps - c.learning_starts
    if c.learning_starts + c.log_every > MAX_COUNT:  # no total_steps can hold both
        over = "log_every" if c.log_every > MAX_COUNT // 2 else "learning_starts"
        p.append(
            f"{over}: learning_starts {c.learning_starts} + log_every {c.log_every} > {MAX_COUNT};"
            f" rule: the prefill and one metrics row fit int32; fix: {over}={_defaults(c)[over]}"
        )
    elif learn < c.log_every or learn % c.log_every:
        rows = max(1, round(learn / c.log_every))
        rows = min(rows, (MAX_COUNT - c.learning_starts) // c.log_every)  # fits int32
        p.append(
            f"total_steps: {c.total_steps} - learning_starts {c.learning_starts} = {learn};"
            f" rule: a positive multiple of log_every ({c.log_every});"
            f" fix: total_steps={c.learning_starts + rows * c.log_every}"
        )
    return p


def pqn_schedule_problems(c: Any) -> list[str]:
    """PQN's counts against each other: a rollout splits into equal minibatches, a metrics row
    holds whole rollouts, the run whole rows (all of them valid on their own)."""
    p = []
    size = c.rollout_size
    if size > MAX_COUNT:
        return [
            f"num_envs: {c.num_envs} x rollout_steps {c.rollout_steps} > {MAX_COUNT}; rule: a rollout fits int32;"
            f" fix: num_envs={max(1, MAX_COUNT // c.rollout_steps)}"
        ]
    if size % c.minibatches:
        p.append(
            f"minibatches: {c.minibatches} does not divide the rollout's {size} transitions (num_envs {c.num_envs}"
            f" x rollout_steps {c.rollout_steps}); rule: equal minibatches;"
            f" fix: minibatches={math.gcd(size, c.minibatches)}"
        )
    if c.log_every % size:
        whole = -(-c.log_every // size) * size
        rows = max(1, round(c.total_steps / whole))
        p.append(
            f"log_every: {c.log_every} is not a multiple of the rollout's {size} env steps (num_envs {c.num_envs} x"
            f" rollout_steps {c.rollout_steps}); rule: a metrics row covers whole rollouts;"
            f" fix: log_every={whole} total_steps={min(rows, MAX_COUNT // whole) * whole}"
        )
    elif c.total_steps < c.log_every or c.total_steps % c.log_every:
        rows = max(1, round(c.total_steps / c.log_every))
        p.append(
            f"total_steps: {c.total_steps}; rule: with pqn a positive multiple of log_every ({c.log_every}), there is"
            f" no prefill; fix: total_steps={min(rows, MAX_COUNT // c.log_every) * c.log_every}"
        )
    elif c.num_rows * c.updates_per_row > MAX_COUNT:  # the learn-step counter is int32
        per_rollout = c.epochs * c.minibatches
        fit = max(1, MAX_COUNT // (c.total_steps // size))
        p.append(
            f"epochs: {c.epochs} x minibatches {c.minibatches} per rollout of {size} env steps make"
            f" {c.num_rows * c.updates_per_row} updates in {c.total_steps} env steps; rule: at most {MAX_COUNT}"
            f" (int32); fix: epochs={max(1, fit // c.minibatches)} (or larger rollouts)"
            if per_rollout > 1
            else f"total_steps: {c.total_steps}; rule: at most {MAX_COUNT} updates (int32); fix: larger rollouts"
        )
    return p


def pqn_problems(c: Any) -> list[str]:
    """PQN against the fields it has no use for or cannot combine with yet, and several envs
    per seed without PQN."""
    defaults = _defaults(c)
    if c.pqn is not True:  # PQN's own fields stay at their (unused) defaults
        return [
            f"{f}: {getattr(c, f)!r} without pqn; rule: {f} is PQN's (the replay learners step one env per"
            f" seed and have no rollouts); fix: {f}={defaults[f]} (or pqn=true)"
            for f in PQN_FIELDS
            if getattr(c, f) != defaults[f]
        ]
    p = [
        f"{f}: {getattr(c, f)!r} with pqn; rule: PQN keeps no replay buffer, target network or prefill, so"
        f" {f} stays at its (unused) default; fix: {f}={defaults[f]}"
        for f in REPLAY_FIELDS
        if getattr(c, f) != defaults[f]
    ]
    if c.double:
        p.append(
            f"algorithm: {c.algorithm!r} with pqn; rule: the Double target picks the action with the online net"
            " and values it with the target net, and PQN has none; fix: algorithm="
            f"{'dueling' if c.algorithm in ('dueling', 'double_dueling') else 'dqn'}"
        )
    if c.algorithm == "tabular":
        p.append("algorithm: 'tabular' with pqn; rule: PQN trains a network, not a Q table; fix: pqn=false")
    if c.distributional is True:
        p.append(
            "distributional: true with pqn; rule: PQN's Q(lambda) returns are for Q values, not C51's"
            " distributions; fix: distributional=false"
        )
    if c.random_maps:
        p.append(
            f"map: {c.map!r} with pqn; rule: PQN trains on one fixed map (a map pool per env is not built yet);"
            " fix: a fixed map, e.g. map=paper-5x5"
        )
    return p
