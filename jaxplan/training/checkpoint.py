"""Save and restore a driver's run: checkpoints after each chunk, resume, saved models.

Layout of a run folder (``jaxplan.training.driver.train(..., out_dir=OUT)``)::

    OUT/config.json                  the run: config, seeds, seed, hash, versions (+ the model's checksum)
    OUT/checkpoints/ckpt_000004.msgpack   state + metrics after 4 rows (flax msgpack)
    OUT/checkpoints/ckpt_000004.json      sidecar: rows, config hash, versions, payload sha256
    OUT/model.msgpack                final state + metrics, loaded by ``load_run``
    OUT/metrics.csv                  every metrics row of every seed (``loggers.CSVLogger``)

Every file is written atomically (``jaxplan.training.files``); the payload goes first and its sidecar
last, so a sidecar names a complete payload. On resume the newest checkpoint whose sidecar
parses and whose payload matches its size and sha256 is used; a damaged newer one is skipped
with a warning. A resume whose config, seeds, seed or custom inputs differ from the run's is
refused (``CheckpointError`` naming the fields).

States are stored for the run's seeds only (never the driver's padding lanes), with typed PRNG
keys as ``jax.random.key_data`` (``flax.serialization`` cannot write typed keys), restored
with ``jax.random.wrap_key_data`` into a ``jax.eval_shape`` template, so the tree structure,
shapes and dtypes are exact. Why not orbax-checkpoint: see ``README.md`` (measured).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import re
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxplan.config import Config, HyperParams, prefill_steps
from jaxplan.training import loop
from jaxplan.training.files import atomic_write, is_temporary
from jaxplan.training.lanes import batch_inputs, seed_keys
from jaxplan.training.state import Metrics, TrainState

FORMAT = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.msgpack"
METRICS_FILE = "metrics.csv"
CHECKPOINT_DIR = "checkpoints"
KEEP = 2
_CKPT_RE = re.compile(r"^ckpt_(\d+)\.json$")


class CheckpointError(ValueError):
    """A checkpoint or model cannot be used; the message is one line, ``field: problem; fix``."""


class CheckpointWarning(UserWarning):
    """A damaged checkpoint was skipped, or versions differ from the ones that wrote it."""


class SavedRun(NamedTuple):
    """What ``load_run`` gives back."""

    config: Config
    state: TrainState  # batched over seeds (leading axis)
    metrics: Metrics  # (seeds, rows) per field, numpy
    info: dict  # the run's config.json


# --------------------------------------------------------------------------- run identity


def _tree_digest(tree) -> str | None:
    """sha256 over the dtypes, shapes and bytes of a pytree's leaves (None for None)."""
    if tree is None:
        return None
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(keys_to_data(tree)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def run_spec(
    config: Config,
    seeds: int,
    seed: int = 0,
    hparams: HyperParams | None = None,
    env_params: Any = None,
) -> dict:
    """What identifies a run: the config, the seeds and, when given, digests of custom
    ``hparams`` / ``env_params``. A resume must match it exactly."""
    return {
        "config": config.to_dict(),
        "seeds": int(seeds),
        "seed": int(seed),
        "hparams": _tree_digest(hparams),
        "env_params": _tree_digest(env_params),
    }


def spec_hash(spec: dict) -> str:
    """sha256 of the spec's canonical JSON."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def spec_differences(old: dict, new: dict) -> list[str]:
    """``'field: old -> new'`` for every difference between two specs (config fields by name)."""
    out = []
    old_cfg, new_cfg = old.get("config", {}), new.get("config", {})
    for name in sorted(set(old_cfg) | set(new_cfg)):
        if old_cfg.get(name) != new_cfg.get(name):
            out.append(f"{name}: {_short(old_cfg.get(name))} -> {_short(new_cfg.get(name))}")
    for name in ("seeds", "seed", "hparams", "env_params"):
        if old.get(name) != new.get(name):
            if name in ("hparams", "env_params"):
                out.append(f"{name}: custom values differ")
            else:
                out.append(f"{name}: {old.get(name)!r} -> {new.get(name)!r}")
    return out


def _short(value, limit: int = 40) -> str:
    text = repr(value).replace("\n", "\\n")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def versions() -> dict[str, str]:
    """Versions that bear on bitwise reproducibility."""
    import flax
    import optax

    import jaxplan

    out = {
        "jaxplan": jaxplan.__version__,
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
    }
    with contextlib.suppress(Exception):
        import jaxlib

        out["jaxlib"] = jaxlib.__version__
    return out


# --------------------------------------------------------------------------- (de)serialization


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def keys_to_data(tree):
    """Typed keys replaced by their raw ``key_data`` (uint32)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def host_state(state: TrainState, seeds: int | None = None):
    """A numpy copy of a (batched) state with keys as key data; the first ``seeds`` lanes only
    when given (shards are copied to the host, never sliced on the devices)."""
    return jax.tree.map(lambda x: np.asarray(x)[:seeds], keys_to_data(state))


def _metrics_dict(metrics: Metrics) -> dict:
    return {name: np.asarray(value) for name, value in metrics._asdict().items()}


def _serialize(state: TrainState, metrics: Metrics, rows_done: int) -> bytes:
    payload = {
        "format": FORMAT,
        "rows_done": int(rows_done),
        "state": serialization.to_state_dict(host_state(state)),
        "metrics": _metrics_dict(metrics),
    }
    return serialization.msgpack_serialize(payload)


def deserialize(data: bytes, template: TrainState, key_impl: str, seeds: int) -> tuple[TrainState, Metrics, int]:
    """Restore a payload into ``template`` (a ``jax.eval_shape`` state); checks every leaf's
    shape and dtype. Raises ``CheckpointError`` on any mismatch."""
    raw = serialization.msgpack_restore(data)
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"format: {raw.get('format') if isinstance(raw, dict) else None!r}; rule: {FORMAT}")
    template_data = jax.eval_shape(keys_to_data, template)
    try:
        restored = serialization.from_state_dict(template_data, raw["state"])
    except (KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"state: does not match this config's TrainState ({e})") from None
    want, got = jax.tree.leaves(template_data), jax.tree.leaves(restored)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(template_data)[0]]
    if len(want) != len(got):
        raise CheckpointError(f"state: {len(got)} leaves, expected {len(want)}")
    for path, w, g in zip(paths, want, got, strict=True):
        g = np.asarray(g)
        if g.shape != w.shape or g.dtype != w.dtype:
            raise CheckpointError(f"state{path}: {g.dtype}{list(g.shape)}, expected {w.dtype}{list(w.shape)}")
    restored = jax.tree.map(lambda x: jnp.asarray(x), restored)
    keys = [l for l in jax.tree.leaves(template) if _is_key(l)]
    if keys:  # put the typed keys back where the template has them
        flat_t, treedef = jax.tree.flatten(template)
        flat_r = jax.tree.leaves(restored)
        flat = [
            jax.random.wrap_key_data(r, impl=key_impl) if _is_key(t) else r for t, r in zip(flat_t, flat_r, strict=True)
        ]
        restored = jax.tree.unflatten(treedef, flat)
    rows_done = int(raw["rows_done"])
    metrics_raw = raw["metrics"]
    if sorted(metrics_raw) != sorted(Metrics._fields):
        raise CheckpointError("metrics: fields differ from this version's Metrics")
    metrics = Metrics(**{name: np.asarray(metrics_raw[name]) for name in Metrics._fields})
    for name, value in metrics._asdict().items():
        if value.shape != (seeds, rows_done):
            raise CheckpointError(f"metrics.{name}: shape {list(value.shape)}, expected {[seeds, rows_done]}")
    return restored, metrics, rows_done


# --------------------------------------------------------------------------- atomic files


def _write_json(path: Path, obj: dict) -> None:
    atomic_write(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def _read_json(path: Path) -> dict:
    with open(path) as f:
        obj = json.load(f)
    if not isinstance(obj, dict):
        raise ValueError("not a JSON object")
    return obj


# --------------------------------------------------------------------------- checkpoints


def checkpoint_paths(directory: str | os.PathLike) -> list[tuple[int, Path, Path]]:
    """``(rows_done, payload, sidecar)`` of every checkpoint sidecar in ``directory``, newest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for p in directory.iterdir():
        m = _CKPT_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p.with_suffix(".msgpack"), p))
    return sorted(found, reverse=True)


def save_checkpoint(
    out_dir: str | os.PathLike,
    state: TrainState,
    metrics: Metrics,
    rows_done: int,
    spec: dict,
    key_impl: str,
    keep: int = KEEP,
) -> Path:
    """Write one checkpoint into ``OUT/checkpoints`` (payload, then sidecar) and keep only the
    newest ``keep``. ``state`` and ``metrics`` hold the run's seeds (host arrays)."""
    directory = Path(out_dir) / CHECKPOINT_DIR
    directory.mkdir(parents=True, exist_ok=True)
    payload = _serialize(state, metrics, rows_done)
    payload_path = directory / f"ckpt_{rows_done:06d}.msgpack"
    atomic_write(payload_path, payload)
    config = spec["config"]
    sidecar = {
        "format": FORMAT,
        "rows_done": int(rows_done),
        "env_steps": int(
            prefill_steps(config.get("pqn", False), config["learning_starts"]) + rows_done * config["log_every"]
        ),
        "config_hash": spec_hash(spec),
        "spec": spec,
        "key_impl": key_impl,
        "versions": versions(),
        "payload": payload_path.name,
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    _write_json(payload_path.with_suffix(".json"), sidecar)
    for _, old_payload, old_sidecar in checkpoint_paths(directory)[max(keep, 1) :]:
        for p in (old_sidecar, old_payload):  # sidecar first: a payload without one is ignored
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    return payload_path


def _refuse(where: Path, old_spec: dict, spec: dict) -> CheckpointError:
    diffs = spec_differences(old_spec, spec) or ["the config hash differs"]
    return CheckpointError(
        f"config: {where} was written by a different run ({'; '.join(diffs)}); fix: resume with the same"
        " config, seeds and seed, or train into another --out"
    )


def load_checkpoint(
    directory: str | os.PathLike, template: TrainState, spec: dict
) -> tuple[TrainState, Metrics, int, Path] | None:
    """The newest checkpoint in ``directory`` that verifies: ``(state, metrics, rows_done, path)``,
    or None if there is none. Damaged ones are skipped with a ``CheckpointWarning``; one from
    a different run raises ``CheckpointError``."""
    want_hash = spec_hash(spec)
    for rows, payload_path, sidecar_path in checkpoint_paths(directory):
        try:
            sidecar = _read_json(sidecar_path)
        except (OSError, ValueError) as e:
            warnings.warn(f"checkpoint: skipping {sidecar_path.name}: unreadable sidecar ({e})", CheckpointWarning, 2)
            continue
        if sidecar.get("config_hash") != want_hash:
            raise _refuse(sidecar_path, sidecar.get("spec", {}), spec)
        try:
            data = payload_path.read_bytes()
        except OSError as e:
            warnings.warn(f"checkpoint: skipping {payload_path.name}: {e}", CheckpointWarning, 2)
            continue
        if len(data) != sidecar.get("payload_bytes") or hashlib.sha256(data).hexdigest() != sidecar.get(
            "payload_sha256"
        ):
            warnings.warn(
                f"checkpoint: skipping {payload_path.name}: {len(data)} bytes, checksum does not match its sidecar"
                " (truncated or corrupt); trying an older one",
                CheckpointWarning,
                2,
            )
            continue
        try:
            state, metrics, rows_done = deserialize(data, template, sidecar["key_impl"], spec["seeds"])
        except Exception as e:  # a verified payload that still does not restore: skip it too
            warnings.warn(f"checkpoint: skipping {payload_path.name}: {e}", CheckpointWarning, 2)
            continue
        if rows_done != rows:
            warnings.warn(f"checkpoint: skipping {payload_path.name}: holds {rows_done} rows", CheckpointWarning, 2)
            continue
        _warn_versions(sidecar.get("versions", {}), payload_path.name)
        return state, metrics, rows_done, payload_path
    return None


def _warn_versions(saved: dict, name: str) -> None:
    now = versions()
    names = ("jax", "jaxlib", "flax", "optax", "backend")
    diffs = [f"{k} {saved.get(k)} -> {now.get(k)}" for k in names if saved.get(k) != now.get(k)]
    if diffs:
        warnings.warn(
            f"checkpoint: {name} was written with other versions ({', '.join(diffs)}); the continuation may not be"
            " bitwise identical",
            CheckpointWarning,
            3,
        )


# --------------------------------------------------------------------------- run folders


def prepare_out_dir(out_dir: str | os.PathLike, spec: dict, resume: bool) -> None:
    """Create the run folder, drop leftovers of a writer killed mid-write, and refuse
    (``CheckpointError``) a resume of a folder without checkpoints (nothing is created), a resume
    of another run, or a fresh run into a used folder. Reads JSON only: the driver calls it
    before compiling anything."""
    out = Path(out_dir)
    ckpt_dir = out / CHECKPOINT_DIR
    if resume and not checkpoint_paths(ckpt_dir):  # a mistyped folder must not start a new run
        what = "does not exist" if not out.exists() else "holds no checkpoint"
        raise CheckpointError(
            f"out: {out} {what}; rule: resume continues a run folder that holds checkpoints/ckpt_*; fix:"
            " check the folder's name, or drop --resume (resume=False) to start a new run there"
        )
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.iterdir(), *(ckpt_dir.iterdir() if ckpt_dir.is_dir() else [])]:
        if is_temporary(stale):
            with contextlib.suppress(OSError):
                stale.unlink()
    if resume:
        want = spec_hash(spec)
        try:
            info = _read_json(out / CONFIG_FILE)
        except (OSError, ValueError):
            info = None
        if info is not None and info.get("config_hash") != want:
            raise _refuse(out / CONFIG_FILE, info.get("spec", {}), spec)
        for _, _, sidecar_path in checkpoint_paths(ckpt_dir):
            try:
                sidecar = _read_json(sidecar_path)
            except (OSError, ValueError):
                continue  # damaged: load_checkpoint warns and skips it
            if sidecar.get("config_hash") != want:
                raise _refuse(sidecar_path, sidecar.get("spec", {}), spec)
    elif checkpoint_paths(ckpt_dir) or (out / MODEL_FILE).exists():
        raise CheckpointError(
            f"out: {out} already holds a run; fix: pass resume=True (--resume) to continue it, or choose"
            " another out folder"
        )


def restore_run(out_dir: str | os.PathLike, spec: dict, template: TrainState):
    """``(state, metrics, rows_done)`` of the newest checkpoint of ``out_dir`` that verifies, or
    ``None`` (with a warning when checkpoints exist but none verifies: the run starts afresh)."""
    ckpt_dir = Path(out_dir) / CHECKPOINT_DIR
    found = load_checkpoint(ckpt_dir, template, spec)
    if found is None:
        if checkpoint_paths(ckpt_dir):
            warnings.warn(
                f"checkpoint: no checkpoint in {ckpt_dir} verifies; starting from scratch", CheckpointWarning, 3
            )
        return None
    return found[:3]


def _run_info(spec: dict, key_impl: str) -> dict:
    c = spec["config"]
    return {
        "format": FORMAT,
        "config": c,
        "seeds": spec["seeds"],
        "seed": spec["seed"],
        "num_rows": (c["total_steps"] - prefill_steps(c.get("pqn", False), c["learning_starts"])) // c["log_every"],
        "config_hash": spec_hash(spec),
        "spec": spec,
        "key_impl": key_impl,
        "versions": versions(),
    }


def write_run_info(out_dir: str | os.PathLike, spec: dict, key_impl: str) -> None:
    """``OUT/config.json``: what the run is (read back by ``jaxplan train --resume``)."""
    _write_json(Path(out_dir) / CONFIG_FILE, _run_info(spec, key_impl))


# --------------------------------------------------------------------------- models


def save_model(out_dir: str | os.PathLike, state: TrainState, metrics: Metrics, spec: dict, key_impl: str) -> Path:
    """Write ``model.msgpack`` (final batched state + metrics, host arrays) and ``config.json``."""
    out = Path(out_dir)
    rows = int(np.shape(metrics.loss)[-1])
    payload = _serialize(state, metrics, rows)
    atomic_write(out / MODEL_FILE, payload)
    info = _run_info(spec, key_impl)
    info["model"] = {
        "file": MODEL_FILE,
        "rows": rows,
        "bytes": len(payload),
        "sha256": hashlib.sha256(payload).hexdigest(),
    }
    _write_json(out / CONFIG_FILE, info)
    return out / MODEL_FILE


def template_state(config: Config, seeds: int) -> TrainState:
    """The batched ``TrainState`` of ``config`` as shapes and dtypes (``jax.eval_shape``, no compile)."""
    hp, ep = batch_inputs(config, seeds)
    return jax.eval_shape(jax.vmap(functools.partial(loop.init, config)), seed_keys(0, seeds), hp, ep)


def load_run(path: str | os.PathLike) -> SavedRun:
    """Load a saved model: ``path`` is a run folder (or its ``model.msgpack``)."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    info_path, model_path = folder / CONFIG_FILE, folder / MODEL_FILE
    if not folder.is_dir():
        raise CheckpointError(f"model: {str(path)!r} is not a folder; fix: pass the --out folder of a train run")
    try:
        info = _read_json(info_path)
    except FileNotFoundError:
        raise CheckpointError(
            f"model: no {CONFIG_FILE} in {folder}; fix: pass the --out folder of a train run"
        ) from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"model: {info_path} is unreadable ({e})") from None
    model = info.get("model")
    if not model or not model_path.exists():
        raise CheckpointError(
            f"model: no finished model in {folder} (training did not complete); fix: `jaxplan train --resume --out"
            f" {folder}` with the same config"
        )
    data = model_path.read_bytes()
    if len(data) != model.get("bytes") or hashlib.sha256(data).hexdigest() != model.get("sha256"):
        raise CheckpointError(
            f"model: {model_path} does not match the checksum in {CONFIG_FILE} (truncated or corrupt)"
        )
    try:
        config = Config(**info["config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"config: {info_path} holds an invalid config ({str(e).splitlines()[0]})") from None
    seeds = int(info["seeds"])
    state, metrics, _ = deserialize(data, template_state(config, seeds), info["key_impl"], seeds)
    return SavedRun(config=config, state=state, metrics=metrics, info=info)
