"""The Bellman steps of a value iteration network, as a ``lax.scan`` in channels-first layout.

``value_iteration(from_r, weights, iterations)`` computes, for ``t = 1 .. iterations - 1``::

    v_{t-1}[n, h, w] = max_c q_{t-1}[n, h, w, c]                      (q_0 = from_r)
    q_t[n, h, w, c]  = from_r[n, h, w, c] + sum_k weights[k, c] * v_{t-1}[n, h + di_k, w + dj_k]

with ``(di_k, dj_k) = divmod(k, 3) - (1, 1)`` (the 3x3 neighbourhood in row-major order, zero
outside the map): ``networks.neighbourhoods(v) @ weights`` iterated, equal to it up to float
rounding, with the same gradient (ties of the max share it equally, as ``jnp.max``'s does).

Why it is written out, measured on XLA:CPU (8x8 maps, 20 steps, 2-core CPU): iterated in (N, H,
W, C) layout the value map (N, H, W, 1) has a length-1 innermost axis and every step is a
neighbourhood concatenation, a 9-term dot and a max handed to YNNPACK, each its own kernel,
unrolled ``iterations`` times. Here a step is one ``scan`` body in (N, C, H, W) layout (the
map's width innermost): the max is an elementwise chain over the channels and the transition a
fused loop of multiply-adds. The backward pass is written out too (``custom_vjp``): JAX's own
transpose of the scan ran nine reductions and nine pads per step for the weight gradient and no
faster than the unrolled version; here the weight gradient is one contraction over all steps.
Measured in the trainer (``make bench``'s ``random-8x8/generalize-dqn`` rows): 1.9-2.0x the env
steps/s of the plain steps, ``networks.reference_value_iteration``.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp

NEIGHBOURS = 9  # the 3x3 neighbourhood, row-major: k = 3 * (di + 1) + (dj + 1)


def _channel_sum(x: chex.Array) -> chex.Array:
    """x (N, C, H, W) -> sum over C (N, H, W), in channel order (elementwise adds, no reduction)."""
    total = x[:, 0]
    for c in range(1, x.shape[1]):
        total = total + x[:, c]
    return total


def channel_max(q: chex.Array) -> chex.Array:
    """q (N, C, H, W) -> max over C (N, H, W), as a chain of elementwise maxima (no reduction kernel)."""
    v = q[:, 0]
    for c in range(1, q.shape[1]):
        v = jnp.maximum(v, q[:, c])
    return v


def _shifted(v: chex.Array) -> list[chex.Array]:
    """v (..., H, W) -> the 9 maps ``v[..., h + di_k, w + dj_k]`` (zero outside), each (..., H, W)."""
    h, w = v.shape[-2:]
    p = jnp.pad(v, [(0, 0)] * (v.ndim - 2) + [(1, 1), (1, 1)])
    return [p[..., i : i + h, j : j + w] for i in range(3) for j in range(3)]


def _step(from_r: chex.Array, weights: chex.Array, v: chex.Array) -> chex.Array:
    """One Bellman step in channels-first layout from v = max_c q (N, H, W) to q (N, C, H, W), a
    fused loop of multiply-adds ``from_r + sum_k weights[k, c] * shifted_k(v)``."""
    shifted = _shifted(v)
    total = weights[0][:, None, None] * shifted[0][:, None]
    for k in range(1, NEIGHBOURS):
        total = total + weights[k][:, None, None] * shifted[k][:, None]
    return from_r + total


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _iterate(from_r: chex.Array, weights: chex.Array, steps: int) -> chex.Array:
    """``steps`` Bellman steps from ``q_0 = from_r`` (N, C, H, W)."""
    q, _ = jax.lax.scan(lambda q, _: (_step(from_r, weights, channel_max(q)), None), from_r, None, length=steps)
    return q


def _iterate_fwd(from_r, weights, steps):
    def body(q, _):
        v = channel_max(q)
        at_max = (q == v[:, None]).astype(q.dtype)
        share = at_max / _channel_sum(at_max)[:, None]  # jnp.max's gradient: ties share equally
        return _step(from_r, weights, v), (v, share)

    q, (vs, shares) = jax.lax.scan(body, from_r, None, length=steps)  # of q_0 .. q_{steps - 1}
    return q, (weights, vs, shares)


def _iterate_bwd(steps, residuals, g):
    """Back through the steps, last first: ``g = dL/dq_t`` to ``dL/dq_{t-1}`` through the
    transition and the max; ``dL/dfrom_r`` is the sum of every ``g``, ``dL/dweights`` one
    contraction over all steps after the scan."""
    weights, vs, shares = residuals
    h, w = g.shape[-2:]

    def body(carry, share):
        g, d_from_r = carry
        per_k = jnp.pad(jnp.einsum("kc,nchw->knhw", weights, g), ((0, 0), (0, 0), (1, 1), (1, 1)))
        d_v = per_k[0, :, 2 : 2 + h, 2 : 2 + w]  # sum_k (sum_c weights[k, c] g) at the offset -(di_k, dj_k)
        for k in range(1, NEIGHBOURS):
            i, j = divmod(k, 3)
            d_v = d_v + per_k[k, :, 2 - i : 2 - i + h, 2 - j : 2 - j + w]
        return (d_v[:, None] * share, d_from_r + g), g

    (g_0, d_from_r), gs = jax.lax.scan(body, (g, jnp.zeros_like(g)), shares, reverse=True)
    d_weights = jnp.einsum("tnchw,ktnhw->kc", gs, jnp.stack(_shifted(vs)))
    return d_from_r + g_0, d_weights


_iterate.defvjp(_iterate_fwd, _iterate_bwd)


def value_iteration(from_r: chex.Array, weights: chex.Array, iterations: int) -> chex.Array:
    """``iterations`` Bellman steps (see the module docstring) from ``q_0 = from_r``.

    from_r (N, H, W, C): each cell's reward term per channel; weights (9, C): the neighbours'
    transition weights. Returns q (N, H, W, C) after ``iterations - 1`` updates (the first step
    is ``q_0`` itself, as ``v = 0`` before it); ``iterations >= 1``.
    """
    chex.assert_rank(from_r, 4)
    chex.assert_shape(weights, (NEIGHBOURS, from_r.shape[-1]))
    if iterations < 1:
        raise ValueError(f"iterations: {iterations}; rule: at least 1 (the first step is q_0 = from_r)")
    if iterations == 1:
        return from_r
    return _iterate(from_r.transpose(0, 3, 1, 2), weights, iterations - 1).transpose(0, 2, 3, 1)
