"""Per-example TD errors (the caller vmaps them and picks L2 or Huber).

Names carry time as in rlax: ``q_tm1`` are Q(s_{t-1}, .), ``a_tm1`` the action taken,
``r_t`` the reward, ``discount_t`` = gamma * (1 - terminated_t), ``q_t`` are Q(s_t, .).
"""

import chex
import jax
import jax.numpy as jnp
import optax


def action_value(q: chex.Array, a: chex.Array) -> chex.Array:
    """``q[..., a]``: Q (..., A) at the actions ``a`` (...) int, as a select over the actions and
    a sum (PQN's minibatch loss). The same values as indexing; its gradient is a select too, where
    an index's is a scatter-add, a loop on XLA:CPU (docs/results/2026-12-22-components.md)."""
    return jnp.sum(jnp.where(jnp.arange(q.shape[-1]) == a[..., None], q, 0.0), axis=-1)


def q_learning_td(q_tm1: chex.Array, a_tm1: chex.Array, r_t: chex.Array, discount_t: chex.Array, q_t: chex.Array):
    """DQN TD error ``r + discount * max_a q_t[a] - q_tm1[a_tm1]`` (Mnih et al., 2015)."""
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, q_t], [1, 0, 0, 0, 1])
    target = r_t + discount_t * jnp.max(q_t)
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def double_q_learning_td(
    q_tm1: chex.Array,
    a_tm1: chex.Array,
    r_t: chex.Array,
    discount_t: chex.Array,
    q_t_value: chex.Array,
    q_t_selector: chex.Array,
):
    """Double DQN TD error: the selector (online) picks argmax, the value (target) net scores it.

    van Hasselt et al., 2016, "Deep Reinforcement Learning with Double Q-learning".
    """
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, q_t_value, q_t_selector], [1, 0, 0, 0, 1, 1])
    target = r_t + discount_t * q_t_value[jnp.argmax(q_t_selector)]
    return jax.lax.stop_gradient(target) - q_tm1[a_tm1]


def td_error(q_tm1, a_tm1, r_t, discount_t, q_t_target, q_t_online, double: chex.Array):
    """The DQN error, or the Double DQN error where ``double`` is true (a traced flag)."""
    plain = q_learning_td(q_tm1, a_tm1, r_t, discount_t, q_t_target)
    dbl = double_q_learning_td(q_tm1, a_tm1, r_t, discount_t, q_t_target, q_t_online)
    return jnp.where(double, dbl, plain)


def td_loss(td: chex.Array, kind: str, weights: chex.Array | None = None) -> chex.Array:
    """Mean loss over a batch of TD errors (B,): ``"mse"`` is mean(td**2) (the tutorial's),
    ``"huber"`` is optax's Huber with delta 1 (0.5 td**2 near zero); with ``weights`` (B,) the
    mean of each example's loss times its weight (prioritized replay's importance weights)."""
    if kind == "mse":
        each = jnp.square(td)
    elif kind == "huber":
        each = optax.huber_loss(td, delta=1.0)
    else:
        raise ValueError(f"loss: {kind!r} is unknown; rule: 'mse' or 'huber'")
    return jnp.mean(each if weights is None else weights * each)


def lambda_returns(r_t: chex.Array, discount_t: chex.Array, v_t: chex.Array, lambda_t: chex.Array) -> chex.Array:
    """Lambda-returns along a trajectory's time axis (T,), as ``rlax.lambda_returns``:

        G_t = r_t + discount_t * ((1 - lambda_t) * v_t + lambda_t * G_{t+1}),  G_T = v_{T-1},

    so the last step bootstraps from ``v_{T-1}`` alone. ``v_t`` is the value of the state after
    step t (for PQN's Q(lambda), max_a Q(s_{t+1}, a)); ``lambda_t`` may differ per step (0 at an
    episode's end cuts the chain there). All (T,), float32; returns (T,)."""
    chex.assert_rank([r_t, discount_t, v_t, lambda_t], 1)
    chex.assert_equal_shape([r_t, discount_t, v_t, lambda_t])

    def back(g_next, x):
        r, discount, v, lam = x
        g = r + discount * ((1.0 - lam) * v + lam * g_next)
        return g, g

    _, g = jax.lax.scan(back, v_t[-1], (r_t, discount_t, v_t, lambda_t), reverse=True)
    return g
