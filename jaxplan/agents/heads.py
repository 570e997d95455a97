"""The Q-networks' layers and heads: dense layers whose small kernels run as multiply-adds
(``small_kernels``), factorised noisy layers (``NoisyDense``), the initialisers of the two init
schemes, and the Q head with its optional dueling form ``Q = V + (A - mean_a A)`` (Wang et al.,
2016) written as adds, its optional categorical (C51) output."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

NUM_ACTIONS = 4
NOISE_RNG = "noise"  # the flax RNG stream of the noisy layers' draws; without it they use their means
# Set (to anything but 0) for the dueling head's reference: ``jnp.mean`` and autodiff in place of
# ``_dueling_combine``'s adds; read when a network is traced, so set it before the process trains.
PLAIN_DUELING_ENV = "JAXPLAN_PLAIN_DUELING"
# Set (to anything but 0) for LayerNorm's reference, flax's ``nn.LayerNorm``, in place of
# ``_small_layer_norm``'s adds; read when a network is traced, as ``PLAIN_DUELING_ENV``.
PLAIN_LAYER_NORM_ENV = "JAXPLAN_PLAIN_LAYER_NORM"
LAYER_NORM_EPSILON = 1e-6  # added to the variance; flax's nn.LayerNorm default


def switch_on(name: str) -> bool:
    """Whether the environment variable ``name`` (a reference or debugging switch such as
    ``PLAIN_DUELING_ENV``) is set to anything but "" or "0"."""
    return os.environ.get(name, "") not in ("", "0")


# Dense kernels of at most SMALL_KERNEL_ENTRIES entries (in x out) take ``_small_matmul``. Under
# ``vmap`` XLA:CPU runs a dot as one small matmul call per seed and hands reductions to YNNPACK,
# both slow at these sizes, so ``_small_matmul`` runs each contraction of at most UNROLL_MAX
# terms as that many multiply-adds: no dot, no reduce. Longer contractions stay a matmul (forward,
# ``dx``) or a broadcast product summed over the batch (``dW``), except a one-column kernel's
# ``dW``, which takes a dot (an (N, I, 1) reduce is slow there). Measured: docs/performance.md.
SMALL_KERNEL_ENTRIES = 256
UNROLL_MAX = 32


def _matmul(a: chex.Array, b: chex.Array) -> chex.Array:
    """a (..., K) @ b (K, O): for K <= UNROLL_MAX the K multiply-adds ``sum_k a[..., k, None] * b[k]``."""
    if b.shape[0] > UNROLL_MAX:
        return a @ b
    out = a[..., 0, None] * b[0]
    for k in range(1, b.shape[0]):
        out = out + a[..., k, None] * b[k]
    return out


@jax.custom_vjp
def _small_matmul(x: chex.Array, kernel: chex.Array) -> chex.Array:
    """x (..., I) @ kernel (I, O) for a small kernel, with ``dx = g @ kernel.T`` and ``dW = x.T @ g``
    (over the flattened batch) each unrolled where short enough (see ``UNROLL_MAX``)."""
    return _matmul(x, kernel)


def _small_matmul_fwd(x, kernel):
    return _matmul(x, kernel), (x, kernel)


def _small_matmul_bwd(res, g):
    x, kernel = res
    x_rows, g_rows = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])  # (N, I), (N, O)
    if x_rows.shape[0] <= UNROLL_MAX:
        d_kernel = _matmul(x_rows.T, g_rows)
    elif g_rows.shape[-1] == 1:  # one output column: a dot (see UNROLL_MAX)
        d_kernel = jax.lax.dot_general(x_rows, g_rows, (((0,), (0,)), ((), ())))  # (I, 1)
    else:
        d_kernel = jnp.sum(x_rows[:, :, None] * g_rows[:, None, :], axis=0)  # (I, O)
    return _matmul(g, kernel.T), d_kernel


_small_matmul.defvjp(_small_matmul_fwd, _small_matmul_bwd)


def _dense_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``lax.dot_general`` for ``nn.Dense``, except that kernels of at most
    ``SMALL_KERNEL_ENTRIES`` entries take ``_small_matmul`` (the same values and gradients, up to
    float rounding)."""
    plain = dimension_numbers == (((lhs.ndim - 1,), (0,)), ((), ()))
    if rhs.ndim == 2 and rhs.size <= SMALL_KERNEL_ENTRIES and plain:
        return _small_matmul(lhs, rhs)
    return jax.lax.dot_general(
        lhs, rhs, dimension_numbers, precision=precision, preferred_element_type=preferred_element_type
    )


def dense(features: int, kernel_init, bias_init, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, kernel_init=kernel_init, bias_init=bias_init, dot_general=_dense_dot_general, name=name)


def _flat_uniform(bound: float):
    """U(-bound, bound), drawn flat and reshaped (see ``initializers``)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, (math.prod(shape),), dtype, -bound, bound).reshape(shape)

    return init


def _signed_sqrt(x: chex.Array) -> chex.Array:
    return jnp.sign(x) * jnp.sqrt(jnp.abs(x))


class NoisyDense(nn.Module):
    """A factorised Gaussian noisy linear layer (Fortunato et al., 2018): x (..., I) -> (..., O),
    ``y = x @ (mu_W + sigma_W * f(e_in) f(e_out)^T) + mu_b + sigma_b * f(e_out)`` with
    ``f(e) = sign(e) sqrt(|e|)`` and e_in (I,), e_out (O,) standard normal, one draw per call from
    the ``NOISE_RNG`` stream; without that stream (the greedy policy, evaluation) ``y = x @ mu_W +
    mu_b``. Init as in the paper: mu ~ U(-1/sqrt(I), 1/sqrt(I)), sigma = ``sigma0`` / sqrt(I)."""

    features: int
    sigma0: float = 0.5

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        fan_in = x.shape[-1]
        scale = 1.0 / math.sqrt(fan_in)
        kernel = self.param("kernel", _flat_uniform(scale), (fan_in, self.features))
        bias = self.param("bias", _flat_uniform(scale), (self.features,))
        sigma_kernel = self.param(
            "sigma_kernel", nn.initializers.constant(self.sigma0 * scale), (fan_in, self.features)
        )
        sigma_bias = self.param("sigma_bias", nn.initializers.constant(self.sigma0 * scale), (self.features,))
        if self.has_rng(NOISE_RNG):
            e = _signed_sqrt(jax.random.normal(self.make_rng(NOISE_RNG), (fan_in + self.features,)))
            e_in, e_out = e[:fan_in], e[fan_in:]
            kernel = kernel + sigma_kernel * (e_in[:, None] * e_out[None, :])
            bias = bias + sigma_bias * e_out
        return _dense_dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ()))) + bias


def noisy_sample(params, key: chex.PRNGKey):
    """``params`` (a network's, flax's nested dicts) with every ``NoisyDense`` layer's kernel and
    bias replaced by one draw of its noisy weights, ``mu_W + sigma_W * f(e_in) f(e_out)^T`` and
    ``mu_b + sigma_b * f(e_out)`` (its sigmas kept): applied without the ``NOISE_RNG`` stream,
    the network computes what it computes with that stream for these e, and every call shares
    the draw. All layers' e come from one flat ``jax.random.normal``: the layers in ``jax.tree``'s
    (sorted-name) order, each layer's e_in then e_out, where the stream draws per layer and per
    call. Gradients reach mu and sigma as through the layer. Without noisy layers: ``params``."""
    starts: dict[tuple, int] = {}  # each noisy layer's path -> its first entry of e
    total = 0

    def find(tree, path):
        nonlocal total
        if "sigma_kernel" in tree:
            starts[path] = total
            total += sum(tree["kernel"].shape)
            return
        for name in sorted(tree):
            if isinstance(tree[name], Mapping):
                find(tree[name], (*path, name))

    find(params, ())
    if not starts:
        return params
    e = _signed_sqrt(jax.random.normal(key, (total,)))

    def rebuild(tree, path):
        if path in starts:
            fan_in, features = tree["kernel"].shape
            e_in = e[starts[path] : starts[path] + fan_in]
            e_out = e[starts[path] + fan_in : starts[path] + fan_in + features]
            kernel = tree["kernel"] + tree["sigma_kernel"] * (e_in[:, None] * e_out[None, :])
            return {**tree, "kernel": kernel, "bias": tree["bias"] + tree["sigma_bias"] * e_out}
        return {name: rebuild(v, (*path, name)) if isinstance(v, Mapping) else v for name, v in tree.items()}

    return rebuild(params, ())


def small_kernels(params) -> bool:
    """Whether every weight of ``params`` (a pytree of arrays or ``jax.ShapeDtypeStruct``) is a
    vector or a matrix of at most ``SMALL_KERNEL_ENTRIES`` entries: a network of small layers
    only, like the ``paper`` preset's MLP (every dense layer taking ``_small_matmul``) or a Q table
    of at most 64 cells. False for the ``default`` 64x64 MLP, convolutions and the value
    iteration network."""
    shapes = [tuple(x.shape) for x in jax.tree.leaves(params)]
    return all(len(s) <= 1 or (len(s) == 2 and math.prod(s) <= SMALL_KERNEL_ENTRIES) for s in shapes)


LECUN_TRUNCATION = 2.0  # lecun_normal: a normal truncated at +-2 standard deviations
LECUN_STD_CORRECTION = 0.87962566103423978  # std of N(0, 1) truncated to [-2, 2]


def flat_normal(stddev: float):
    """``nn.initializers.normal(stddev)``, drawn flat and reshaped (the same values)."""

    def init(key, shape, dtype=jnp.float32):
        return (jax.random.normal(key, (math.prod(shape),), dtype) * stddev).reshape(shape)

    return init


def _flat_lecun_normal(key, shape, dtype=jnp.float32):
    """``nn.initializers.lecun_normal()`` (fan in = all axes but the last), drawn flat and
    reshaped (the same values)."""
    stddev = jnp.sqrt(jnp.array(1.0 / math.prod(shape[:-1]), dtype)) / jnp.array(LECUN_STD_CORRECTION, dtype)
    flat = jax.random.truncated_normal(key, -LECUN_TRUNCATION, LECUN_TRUNCATION, (math.prod(shape),), dtype)
    return (flat * stddev).reshape(shape)


def initializers(init: str):
    """(kernel_init, bias_init): ``"tutorial"`` is N(0, 0.3) weights and 0.1 biases, ``"default"``
    lecun normal weights and zero biases.

    Values equal flax's initializers; the draws are flat because under ``vmap`` a draw of a
    (seeds, in, out) block compiles to a threefry kernel that LLVM takes ~0.3 s over, against
    a few ms for (seeds, in * out) (measured on the ``paper`` preset at 256 seeds).
    """
    if init == "tutorial":
        return flat_normal(0.3), nn.initializers.constant(0.1)
    return _flat_lecun_normal, nn.initializers.zeros


def _sum_last(x: chex.Array) -> chex.Array:
    """``x.sum(-1, keepdims=True)`` as adds, no reduce: halves added pairwise while the length
    is even (4 actions: ``(x0 + x2) + (x1 + x3)``), then what is left in order."""
    while x.shape[-1] > 1 and x.shape[-1] % 2 == 0:
        half = x.shape[-1] // 2
        x = x[..., :half] + x[..., half:]
    total = x[..., :1]
    for k in range(1, x.shape[-1]):
        total = total + x[..., k : k + 1]
    return total


@jax.custom_vjp
def _dueling_combine(value: chex.Array, advantage: chex.Array) -> chex.Array:
    """``value + advantage - mean_a advantage``: value (..., 1), advantage (..., A) -> Q (..., A),
    with the mean and the backward pass's sums over the A actions as adds (``_sum_last``). With
    ``jnp.mean`` and autodiff, XLA:CPU runs three reductions over the 4 actions per call (the
    mean, its transpose, the value's broadcast transposed), which under ``vmap`` it hands to
    YNNPACK: the ``paper`` preset's Dueling trainer ran 7x slower than plain DQN's at 256 seeds
    (34.4 s against 4.9 s, ``make bench``'s ``paper-5x5/paper-dueling`` rows)."""
    return value + advantage - _sum_last(advantage) / advantage.shape[-1]


def _dueling_combine_fwd(value, advantage):
    return _dueling_combine(value, advantage), None


def _dueling_combine_bwd(_, g):
    total = _sum_last(g)  # (..., 1): dQ/dV summed over the actions
    return total, g - total / g.shape[-1]


_dueling_combine.defvjp(_dueling_combine_fwd, _dueling_combine_bwd)


def _dueling(value: chex.Array, advantage: chex.Array) -> chex.Array:
    """The dueling head's ``Q = V + (A - mean_a A)``: ``_dueling_combine`` for a short action axis,
    or ``jnp.mean`` and autodiff (the reference) with ``$JAXPLAN_PLAIN_DUELING`` set (to anything
    but 0) or more than ``UNROLL_MAX`` actions. The two agree up to float rounding."""
    plain = switch_on(PLAIN_DUELING_ENV)
    if plain or advantage.shape[-1] > UNROLL_MAX:
        return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)
    return _dueling_combine(value, advantage)


@jax.custom_vjp
def _small_layer_norm(x: chex.Array, scale: chex.Array, bias: chex.Array) -> chex.Array:
    """LayerNorm over a short last axis: x (..., F), scale and bias (F,) -> (..., F),
    ``(x - mean) / sqrt(var + LAYER_NORM_EPSILON) * scale + bias`` with the mean and the variance
    over F taken as adds (``_sum_last``), no reduce, and the backward pass's sums over F as adds
    too. Under ``vmap`` XLA:CPU hands each reduction over a few features to YNNPACK, one small
    call at a time: with ``nn.LayerNorm`` they took about a third of PQN's time on the ``paper``
    preset's 10-unit layer (measured: docs/results/2026-12-22-components.md)."""
    return _small_layer_norm_fwd(x, scale, bias)[0]


def _small_layer_norm_fwd(x, scale, bias):
    n = x.shape[-1]
    centred = x - _sum_last(x) / n
    inv_std = jax.lax.rsqrt(_sum_last(centred * centred) / n + LAYER_NORM_EPSILON)  # (..., 1)
    normed = centred * inv_std
    return normed * scale + bias, (normed, inv_std, scale)


def _small_layer_norm_bwd(res, g):
    normed, inv_std, scale = res
    n = g.shape[-1]
    g_rows, normed_rows = g.reshape(-1, n), normed.reshape(-1, n)
    d_normed = g * scale
    d_x = inv_std * (d_normed - _sum_last(d_normed) / n - normed * (_sum_last(d_normed * normed) / n))
    return d_x, jnp.sum(g_rows * normed_rows, axis=0), jnp.sum(g_rows, axis=0)


_small_layer_norm.defvjp(_small_layer_norm_fwd, _small_layer_norm_bwd)


class LayerNorm(nn.Module):
    """LayerNorm over a short last axis (F <= ``UNROLL_MAX``) by ``_small_layer_norm``: flax's
    ``nn.LayerNorm`` (its parameters ``scale`` and ``bias``, its epsilon, and so the same
    parameter tree under the same auto name) up to float rounding. ``norm_layer`` picks it."""

    @nn.compact
    def __call__(self, x: chex.Array) -> chex.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],))
        return _small_layer_norm(x, scale, bias)


def norm_layer(width: int, name: str | None = None) -> nn.Module:
    """The LayerNorm of a ``width``-unit layer: ``LayerNorm`` for ``width <= UNROLL_MAX``, else
    (or with ``$JAXPLAN_PLAIN_LAYER_NORM`` set to anything but 0: the reference) flax's
    ``nn.LayerNorm``; both with epsilon ``LAYER_NORM_EPSILON`` and parameters ``scale``, ``bias``."""
    plain = switch_on(PLAIN_LAYER_NORM_ENV)
    if plain or width > UNROLL_MAX:
        return nn.LayerNorm(epsilon=LAYER_NORM_EPSILON, name=name)
    return LayerNorm(name=name)


def q_heads(
    inputs: Sequence[chex.Array],
    hidden: Sequence[int],
    dueling: bool,
    num_actions: int,
    init: str,
    separate_value: bool = False,
    num_atoms: int = 1,
    noisy_sigma: float = 0.0,
    layer_norm: bool = False,
):
    """features (..., F) -> Q (..., num_actions) for each of ``inputs``, through one set of layers:
    ReLU ``hidden`` dense layers, then a plain Q layer ("q") or the dueling head ("value",
    "advantage"). With ``separate_value`` the dueling value stream has ReLU ``hidden`` layers of
    its own ("value_hidden_0", ...) in place of sharing the advantage's (Wang et al. 2016's two
    streams). With ``num_atoms`` > 1 each Q is C51's logits (..., num_actions, num_atoms) instead
    (dueling combines the logits, as in Rainbow); with ``noisy_sigma`` > 0 every layer is a
    ``NoisyDense`` of that sigma0; with ``layer_norm`` each hidden layer's output is normalised
    (``norm_layer``, PQN's network) before its ReLU. Called from a module's compact ``__call__``,
    so the layers are that module's submodules (Dense_0, ..., q)."""
    kernel_init, bias_init = initializers(init)

    def layer(width: int, name: str | None = None) -> nn.Module:
        if noisy_sigma > 0:
            return NoisyDense(width, noisy_sigma, name=name)
        return dense(width, kernel_init, bias_init, name=name)

    atoms = max(num_atoms, 1)

    def normed(width: int, name: str | None = None) -> Callable[[chex.Array], chex.Array]:
        dense_layer = layer(width, name=name)
        if not layer_norm:
            return dense_layer
        norm = norm_layer(width, name=None if name is None else f"{name}_norm")
        return lambda x: norm(dense_layer(x))

    layers = [normed(width) for width in hidden]
    value_layers = layers
    if dueling:
        if separate_value:
            value_layers = [normed(width, name=f"value_hidden_{i}") for i, width in enumerate(hidden)]
        value = layer(atoms, name="value")
        advantage = layer(num_actions * atoms, name="advantage")
    else:
        q = layer(num_actions * atoms, name="q")

    def stream(x, stream_layers):
        for stream_layer in stream_layers:
            x = nn.relu(stream_layer(x))
        return x

    def by_action(out):  # (..., A * N) -> (..., A, N) logits
        return out if num_atoms <= 1 else out.reshape((*out.shape[:-1], num_actions, num_atoms))

    def head(x):
        h = stream(x, layers)
        if not dueling:
            return by_action(q(h))
        a = advantage(h)
        h_value = stream(x, value_layers) if separate_value else h
        if num_atoms > 1:  # the logits' action axis is -2
            a = by_action(a)
            return value(h_value)[..., None, :] + a - jnp.mean(a, axis=-2, keepdims=True)
        return _dueling(value(h_value), a)

    return [head(x) for x in inputs]


def q_head(
    x: chex.Array,
    hidden: Sequence[int],
    dueling: bool,
    num_actions: int,
    init: str,
    separate_value: bool = False,
    num_atoms: int = 1,
    noisy_sigma: float = 0.0,
    layer_norm: bool = False,
) -> chex.Array:
    """features (..., F) -> Q (..., num_actions) (or C51's logits): ``q_heads`` of one input."""
    return q_heads([x], hidden, dueling, num_actions, init, separate_value, num_atoms, noisy_sigma, layer_norm)[0]
