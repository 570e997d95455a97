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
unrolled ``iterations`` times. Here a step is one ``scan`` body in (C, N, H, W) layout (the
map's width innermost, each channel one contiguous block): the max is an elementwise chain over
the channels and the transition a fused loop of multiply-adds. The backward pass is written out
too (``custom_vjp``), as a reverse scan:

- it carries ``dL/dv`` (N, H, W), not ``dL/dq``: XLA fused the 9-term sum that makes ``dL/dv``
  into its product with the tie shares, once per channel (the largest kernel of the gradient);
- both of its contractions are plain dots, with no transpose in (C, N, H, W) layout: the 9
  neighbours' ``sum_c weights[k, c] dL/dq_c``, and the step's term of the weight gradient
  (JAX's own transpose of the scan ran nine reductions and nine pads per step);
- the forward pass keeps, per step, the value before it and the max's tie mask as booleans.

Measured on this CPU (jit of vmap over 2 seeds, 32 maps of 8x8 each, 20 steps, medians of 15
calls, alternated): the gradient in 9-10 ms against 13.5-15 ms for the first fused version
((N, C, H, W), the 9-term sum fused per channel, one weight contraction after the scan), the
forward pass unchanged at 2.5-3 ms; in the trainer see ``make bench``'s ``random-8x8/generalize-dqn``
rows (the plain steps, ``networks.reference_value_iteration``, behind ``JAXPLAN_VIN_REFERENCE``).
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp

NEIGHBOURS = 9  # the 3x3 neighbourhood, row-major: k = 3 * (di + 1) + (dj + 1)


def _channel_sum(x: chex.Array) -> chex.Array:
    """x (C, ...) -> sum over C (...), in channel order (elementwise adds, no reduction)."""
    total = x[0]
    for c in range(1, x.shape[0]):
        total = total + x[c]
    return total


def channel_max(q: chex.Array) -> chex.Array:
    """q (C, ...) -> max over C (...), as a chain of elementwise maxima (no reduction kernel)."""
    v = q[0]
    for c in range(1, q.shape[0]):
        v = jnp.maximum(v, q[c])
    return v


def _shifted(v: chex.Array) -> list[chex.Array]:
    """v (..., H, W) -> the 9 maps ``v[..., h + di_k, w + dj_k]`` (zero outside), each (..., H, W)."""
    h, w = v.shape[-2:]
    p = jnp.pad(v, [(0, 0)] * (v.ndim - 2) + [(1, 1), (1, 1)])
    return [p[..., i : i + h, j : j + w] for i in range(3) for j in range(3)]


def _step(from_r: chex.Array, weights: chex.Array, v: chex.Array) -> chex.Array:
    """One Bellman step from v = max_c q (N, H, W) to q (C, N, H, W), a fused loop of
    multiply-adds ``from_r + sum_k weights[k, c] * shifted_k(v)``."""
    shifted = _shifted(v)
    total = weights[0][:, None, None, None] * shifted[0][None]
    for k in range(1, NEIGHBOURS):
        total = total + weights[k][:, None, None, None] * shifted[k][None]
    return from_r + total


def _to_value(weights: chex.Array, g: chex.Array) -> chex.Array:
    """The step's transpose: ``g = dL/dq_t`` (C, N, H, W) -> ``dL/dv_{t-1}`` (N, H, W), the
    sum over neighbours k of ``sum_c weights[k, c] g_c`` moved back by the offset k."""
    h, w = g.shape[-2:]
    per_k = jnp.einsum("kc,cx->kx", weights, g.reshape(g.shape[0], -1)).reshape(NEIGHBOURS, *g.shape[1:])
    per_k = jnp.pad(per_k, ((0, 0), (0, 0), (1, 1), (1, 1)))
    d_v = per_k[0, :, 2 : 2 + h, 2 : 2 + w]
    for k in range(1, NEIGHBOURS):
        i, j = divmod(k, 3)
        d_v = d_v + per_k[k, :, 2 - i : 2 - i + h, 2 - j : 2 - j + w]
    return d_v


def _weight_term(g: chex.Array, v_before: chex.Array) -> chex.Array:
    """A step's share of ``dL/dweights`` (9, C): ``sum_{n,h,w} g[c] * shifted_k(v_before)``."""
    shifted = jnp.stack(_shifted(v_before)).reshape(NEIGHBOURS, -1)
    return jnp.einsum("cx,kx->kc", g.reshape(g.shape[0], -1), shifted)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _iterate(from_r: chex.Array, weights: chex.Array, steps: int) -> chex.Array:
    """``steps`` Bellman steps from ``q_0 = from_r`` (C, N, H, W)."""
    q, _ = jax.lax.scan(lambda q, _: (_step(from_r, weights, channel_max(q)), None), from_r, None, length=steps)
    return q


def _iterate_fwd(from_r, weights, steps):
    def body(carry, _):
        q, v_before = carry
        v = channel_max(q)
        return (_step(from_r, weights, v), v), (v_before, q == v[None])

    v_none = jnp.zeros_like(from_r[0])  # "v_{-1}": q_0 = from_r is a step from v = 0
    (q, v_last), (vs_before, at_max) = jax.lax.scan(body, (from_r, v_none), None, length=steps)
    return q, (weights, v_last, vs_before, at_max)  # per step i < steps: v_{i-1}, q_i == v_i


def _iterate_bwd(steps, residuals, g):
    """Back through the steps, last first. ``g = dL/dq_steps`` gives the last step's terms; then
    for i = steps - 1 .. 0, ``dL/dq_i = dL/dv_i * share_i`` (the max's tie shares), which adds to
    ``dL/dfrom_r`` (every ``q_i`` adds ``from_r``), to ``dL/dweights`` and gives ``dL/dv_{i-1}``
    (the step from ``v_{-1} = 0`` adds nothing)."""
    weights, v_last, vs_before, at_max = residuals

    def body(carry, xs):
        d_v, d_from_r, d_weights = carry
        v_before, ties = xs
        share = ties.astype(d_v.dtype)
        g = d_v[None] * (share / _channel_sum(share)[None])  # jnp.max's gradient: ties share equally
        return (_to_value(weights, g), d_from_r + g, d_weights + _weight_term(g, v_before)), None

    carry = (_to_value(weights, g), g, _weight_term(g, v_last))
    (_, d_from_r, d_weights), _ = jax.lax.scan(body, carry, (vs_before, at_max), reverse=True)
    return d_from_r, d_weights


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
    return _iterate(from_r.transpose(3, 0, 1, 2), weights, iterations - 1).transpose(1, 2, 3, 0)
