"""Seeds -> keys, the seed axis's inputs, pad / trim, devices: what turns ``seeds`` runs of a config
into the lanes of one vmapped (and sharded) program, and back.

A *lane* is one entry of the leading seed axis. The driver asks for ``seeds`` runs on
``devices``: ``seed_keys`` gives one typed key per seed, ``batch_inputs`` one ``HyperParams`` and
one env params per seed, ``pad_lanes`` adds copies of the first lane up to a multiple of the
device count (``shard_seeds`` splits the axis evenly over the devices), and ``trim_lanes`` drops
them again. Nothing here changes a lane's values: a run's results depend on its key and inputs
only, whatever the padding and the devices (but for the last float bits across device counts,
see ``driver.train``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.config import Config, HyperParams
from jaxplan.training.sources import map_source


class LaneInputs(NamedTuple):
    """What each lane of a run's programs starts from (``loop.init``'s arguments after the config),
    with a leading lane axis (seeds, or seeds padded to whole lanes per device)."""

    keys: chex.PRNGKey  # (lanes,) typed keys
    hparams: HyperParams  # (lanes,) per leaf
    env_params: Any  # EnvParams or MapDistribution, (lanes, ...) per leaf


# --------------------------------------------------------------------------- keys


def as_typed_key(key) -> chex.PRNGKey:
    """A typed key from a typed key, a legacy uint32 (2,) key, or an integer seed."""
    key = jnp.asarray(key)
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    if key.dtype == jnp.uint32 and key.shape == (2,):
        return jax.random.wrap_key_data(key)
    return jax.random.key(key)


def seed_keys(seed: int, n: int) -> chex.PRNGKey:
    """``n`` independent typed keys for seeds 0..n-1 of a run with base ``seed``: shape (n,)."""
    return jax.random.split(jax.random.key(seed), n)


# --------------------------------------------------------------------------- inputs per seed


def default_env_params(config: Config):
    """The config's map (``EnvParams``) or map distribution (``MapDistribution``), unbatched."""
    return map_source(config).default_params()


def batch_inputs(config: Config, seeds: int, hparams=None, env_params=None) -> tuple[HyperParams, Any]:
    """``(hparams, env_params)`` with the config's defaults filled in and a leading seed axis.

    Leaf by leaf: a single value (the shape of the default's leaf) is broadcast to every seed;
    a leaf already batched (``(seeds, *shape)``) passes through. Anything else, or params of
    the wrong kind, raises a ``ValueError`` naming the leaf.
    """
    out = []
    for name, given, default in (
        ("hparams", hparams, config.hyperparams()),
        ("env_params", env_params, default_env_params(config)),
    ):
        if given is None:
            given = default
        elif jax.tree.structure(given) != jax.tree.structure(default):  # type: ignore[operator]
            raise ValueError(
                f"{name}: a {type(given).__name__}; rule: {type(default).__name__} for this config"
                + (" (a random-map config takes a MapDistribution, not maps)" if config.random_maps else "")
            )
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(default)[0]]

        def batch(path, x, d, name=name):
            shape, want = jnp.shape(x), jnp.shape(d)
            if shape == want:
                return jnp.broadcast_to(x, (seeds, *want))
            if shape != (seeds, *want):
                raise ValueError(
                    f"{name}{path}: shape {shape}; rule: {want} for every seed, or ({seeds}, *{want}) batched"
                )
            return x

        leaves = [
            batch(p, x, d) for p, x, d in zip(paths, jax.tree.leaves(given), jax.tree.leaves(default), strict=True)
        ]
        out.append(jax.tree.unflatten(jax.tree.structure(default), leaves))
    return out[0], out[1]


# --------------------------------------------------------------------------- devices


def resolve_devices(devices: int | Sequence | None = None) -> list:
    """``None``: every local device; ``n``: the first ``n``; or a sequence of devices."""
    local = jax.local_devices()
    if devices is None:
        return local
    if isinstance(devices, bool):
        raise ValueError(f"devices: {devices!r}; rule: a device count or a list of devices")
    if isinstance(devices, int):
        if not 1 <= devices <= len(local):
            raise ValueError(f"devices: {devices}; rule: 1 <= devices <= {len(local)} (the local devices)")
        return local[:devices]
    devices = list(devices)
    if not devices:
        raise ValueError("devices: an empty list; rule: at least one device")
    return devices


def run_devices(seeds: int, devices: int | Sequence | None = None) -> list:
    """The devices ``seeds`` runs use: as ``resolve_devices`` reads ``devices``, but by default
    (``None``) at most one local device per seed."""
    return resolve_devices(devices)[:seeds] if devices is None else resolve_devices(devices)


def padded_lanes(seeds: int, devices: Sequence) -> int:
    """``seeds`` rounded up to a whole number of lanes per device."""
    return -(-seeds // len(devices)) * len(devices)


def shard_seeds(batched_fn: Callable, devices: Sequence, num_args: int) -> Callable:
    """``jax.jit`` of a function whose ``num_args`` arguments and outputs all lead with the seed
    axis; with several devices that axis is sharded over them (``jax.shard_map`` on a ``seeds``
    mesh axis; the seed count must divide evenly)."""
    if len(devices) == 1:
        return jax.jit(batched_fn)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("seeds",))
    spec = PartitionSpec("seeds")
    # Seeds are independent: no collectives, so the varying-axis check adds nothing (and its
    # loop-carry typing rejects the oracle's while loops over per-seed maps).
    sharded = jax.shard_map(batched_fn, mesh=mesh, in_specs=(spec,) * num_args, out_specs=spec, check_vma=False)
    return jax.jit(sharded)


# --------------------------------------------------------------------------- pad / trim


def pad_lanes(tree, padded: int):
    """Extra lanes at the end, copies of the first (their results are dropped): every leaf
    (n, ...) -> (padded, ...)."""
    if jax.tree.leaves(tree)[0].shape[0] == padded:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], padded - x.shape[0], axis=0)]), tree)


def trim_lanes(tree, seeds: int, devices: Sequence):
    """The first ``seeds`` lanes: every leaf (padded, ...) -> (seeds, ...). Slicing a sharded
    array compiles a gather with collectives (on a loaded CPU host their rendezvous can time
    out), so the shards are first copied to one device (a transfer, no program)."""
    if len(devices) > 1:
        tree = jax.device_put(tree, devices[0])
    if jax.tree.leaves(tree)[0].shape[0] == seeds:
        return tree
    return jax.tree.map(lambda x: x[:seeds], tree)
