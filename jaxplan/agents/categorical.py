"""C51, the categorical (distributional) Q head's pieces (Bellemare et al., 2017): the support of
atoms, the projection of a shifted distribution back onto it, the per-transition loss and the
expected return a distribution stands for."""

import chex
import jax
import jax.numpy as jnp


def support(num_atoms: int, v_min: float, v_max: float) -> chex.Array:
    """The categorical head's atoms: ``num_atoms`` evenly spaced returns from ``v_min`` to ``v_max``, (N,) float32."""
    return jnp.linspace(v_min, v_max, num_atoms, dtype=jnp.float32)


def categorical_projection(z_t: chex.Array, p_t: chex.Array, z: chex.Array) -> chex.Array:
    """The categorical projection of Bellemare et al. (2017): the distribution with probabilities
    ``p_t`` (K,) at returns ``z_t`` (K,), put on the evenly spaced support ``z`` (N,) -> (N,).
    Each mass goes to its two neighbouring atoms in proportion to closeness, after clipping to
    ``[z[0], z[-1]]`` (the same as rlax's L2 projection on an even support)."""
    chex.assert_rank([z_t, p_t, z], 1)
    delta = (z[-1] - z[0]) / (z.shape[0] - 1)
    clipped = jnp.clip(z_t, z[0], z[-1])
    closeness = jnp.clip(1.0 - jnp.abs(clipped[None, :] - z[:, None]) / delta, 0.0, 1.0)  # (N, K)
    return closeness @ p_t


def shifted_projection(r: chex.Array, discount: chex.Array, p: chex.Array, z: chex.Array) -> chex.Array:
    """``categorical_projection(r + discount * z, p, z)`` without its N x N weights, as in
    Bellemare et al.'s Algorithm 1: r, discount () (discount >= 0), p (N,) on the evenly spaced
    support z (N,) -> (N,) (equal up to float rounding).

    In atom units a shifted atom is ``b_j = clip((r + discount z_j - z_0) / delta, 0, N - 1)``;
    it adds ``p_j (1 - f_j)`` to atom ``floor(b_j)`` and ``p_j f_j`` to the next one, ``f_j`` being
    ``b_j``'s fraction: two scatter-adds of N. (The ``paper`` preset's C51 trainer at 256 seeds
    spent most of its time in the N x N weights; measured in docs/results.)"""
    chex.assert_rank([r, discount, p, z], [0, 0, 1, 1])
    n = z.shape[0]
    b = jnp.clip((r + discount * z - z[0]) / ((z[-1] - z[0]) / (n - 1)), 0.0, n - 1.0)
    low = jnp.floor(b)
    frac = b - low
    index = low.astype(jnp.int32)
    return jnp.zeros((n + 1,), p.dtype).at[index].add(p * (1.0 - frac)).at[index + 1].add(p * frac)[:n]


def categorical_q_td(
    logits_tm1: chex.Array,
    a_tm1: chex.Array,
    r_t: chex.Array,
    discount_t: chex.Array,
    logits_t: chex.Array,
    q_t_selector: chex.Array,
    z: chex.Array,
) -> chex.Array:
    """C51's loss of one transition, () float32: the cross-entropy between the projected target
    ``r_t + discount_t * z`` under the target net's distribution at ``argmax q_t_selector``
    and the online distribution at ``a_tm1``. ``logits_*`` are (A, N) over the support ``z``
    (N,); the selector (A,) is the target net's own Q for C51, the online net's for Double."""
    chex.assert_rank([logits_tm1, a_tm1, r_t, discount_t, logits_t, q_t_selector, z], [2, 0, 0, 0, 2, 1, 1])
    p_t = jax.nn.softmax(logits_t[jnp.argmax(q_t_selector)])
    target = jax.lax.stop_gradient(shifted_projection(r_t, discount_t, p_t, z))
    return -jnp.sum(target * jax.nn.log_softmax(logits_tm1[a_tm1]))


def categorical_mean(logits: chex.Array, z: chex.Array) -> chex.Array:
    """The expected return of categorical logits (..., N) on the support ``z`` (N,) -> (...)."""
    return jnp.sum(jax.nn.softmax(logits, axis=-1) * z, axis=-1)
