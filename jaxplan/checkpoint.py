"""Checkpoints, resume and saved models.

``train_chunked`` is ``jaxplan.trainer.train`` run in chunks of the compiled scan: it jits
``vmap(Trainer.init)`` once and ``vmap(lambda s: Trainer.run(s, chunk_rows))`` once (plus one
program for a shorter last chunk, if ``chunk_rows`` does not divide the rows), and after each
chunk writes the whole batched ``TrainState`` and the metrics so far to ``OUT/checkpoints``.
The result has the fields of ``TrainResult`` and, measured on CPU, equals the one-shot
``train`` bitwise (the scan bodies are the same programs); a resumed run equals an
uninterrupted one bitwise.

Layout of a run folder::

    OUT/config.json                  the run: config, seeds, seed, hash, versions (+ the model's checksum)
    OUT/checkpoints/ckpt_000004.msgpack   state + metrics after 4 rows (flax msgpack)
    OUT/checkpoints/ckpt_000004.json      sidecar: rows, config hash, versions, payload sha256
    OUT/model.msgpack                final state + metrics, loaded by ``load_model``

Every file is written atomically (temporary file in the same folder, flush, fsync,
``os.replace``); the payload goes first and its sidecar last, so a sidecar names a complete
payload. On resume the newest checkpoint whose sidecar parses and whose payload matches its
size and sha256 is used; a damaged newer one is skipped with a warning. A resume whose
config, seeds or seed differ from the run's is refused (``CheckpointError`` naming the fields).

Typed PRNG keys cannot be written by ``flax.serialization``: they are stored as
``jax.random.key_data`` and restored with ``jax.random.wrap_key_data`` into a template state
from ``jax.eval_shape`` of the vmapped init, so the tree structure, shapes and dtypes are exact.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import platform
import re
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxplan import planning
from jaxplan.agents.config import Config, HyperParams
from jaxplan.env.types import EnvParams
from jaxplan.trainer import Metrics, Trainer, TrainResult, TrainState, batch_inputs, seed_keys

FORMAT = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.msgpack"
CHECKPOINT_DIR = "checkpoints"
KEEP = 2
_CKPT_RE = re.compile(r"^ckpt_(\d+)\.json$")


class CheckpointError(ValueError):
    """A checkpoint or model cannot be used; the message is one line, ``field: problem; fix``."""


class CheckpointWarning(UserWarning):
    """A damaged checkpoint was skipped, or versions differ from the ones that wrote it."""


class Progress(NamedTuple):
    """What ``train_chunked`` passes its callback after each chunk."""

    rows_done: int  # metrics rows done so far
    num_rows: int  # rows of the whole run
    path: Path | None  # the checkpoint just written (None without ``out_dir``)
    metrics: Metrics  # the chunk's rows, (seeds, rows) per field, numpy
    resumed_from: int  # rows loaded from a checkpoint at the start (0 for a fresh run)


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
    for leaf in jax.tree.leaves(_keys_to_data(tree)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def run_spec(
    config: Config,
    seeds: int,
    seed: int = 0,
    hparams: HyperParams | None = None,
    env_params: EnvParams | None = None,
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


def _keys_to_data(tree):
    """Typed keys replaced by their raw ``key_data`` (uint32)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _host_state(state: TrainState):
    """A numpy copy of the state with keys as key data."""
    return jax.tree.map(np.asarray, _keys_to_data(state))


def _metrics_dict(metrics: Metrics) -> dict:
    return {name: np.asarray(value) for name, value in metrics._asdict().items()}


def _serialize(state: TrainState, metrics: Metrics, rows_done: int) -> bytes:
    payload = {
        "format": FORMAT,
        "rows_done": int(rows_done),
        "state": serialization.to_state_dict(_host_state(state)),
        "metrics": _metrics_dict(metrics),
    }
    return serialization.msgpack_serialize(payload)


def _deserialize(data: bytes, template: TrainState, key_impl: str, seeds: int) -> tuple[TrainState, Metrics, int]:
    """Restore a payload into ``template`` (a ``jax.eval_shape`` state); checks every leaf's
    shape and dtype. Raises ``CheckpointError`` on any mismatch."""
    raw = serialization.msgpack_restore(data)
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"format: {raw.get('format') if isinstance(raw, dict) else None!r}; rule: {FORMAT}")
    template_data = jax.eval_shape(_keys_to_data, template)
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


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform / filesystem opens folders
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write(path: str | os.PathLike, data: bytes | str) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, flush,
    fsync, ``os.replace``, fsync of the folder. Readers see the old file or the new one."""
    path = Path(path)
    data = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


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


def _checkpoint_stem(rows_done: int) -> str:
    return f"ckpt_{rows_done:06d}"


def save_checkpoint(
    directory: str | os.PathLike,
    state: TrainState,
    metrics: Metrics,
    rows_done: int,
    spec: dict,
    *,
    num_rows: int,
    chunk_rows: int,
    key_impl: str,
    keep: int = KEEP,
) -> Path:
    """Write one checkpoint (payload, then sidecar) and keep only the newest ``keep``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    stem = _checkpoint_stem(rows_done)
    payload = _serialize(state, metrics, rows_done)
    payload_path = directory / f"{stem}.msgpack"
    atomic_write(payload_path, payload)
    config = spec["config"]
    sidecar = {
        "format": FORMAT,
        "rows_done": int(rows_done),
        "num_rows": int(num_rows),
        "chunk_rows": int(chunk_rows),
        "env_steps": int(config["learning_starts"] + rows_done * config["log_every"]),
        "config_hash": spec_hash(spec),
        "spec": spec,
        "key_impl": key_impl,
        "versions": versions(),
        "payload": payload_path.name,
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    _write_json(directory / f"{stem}.json", sidecar)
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
            state, metrics, rows_done = _deserialize(data, template, sidecar["key_impl"], spec["seeds"])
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


# --------------------------------------------------------------------------- compiled programs

_PROGRAMS: dict[tuple, Any] = {}


def _program(config: Config, map_shape: tuple[int, int], what: str, rows: int = 0):
    """Jitted, vmapped ``init`` / ``run(rows)`` / ``evaluate``, cached by the config's static key
    (configs that differ only in traced fields share them)."""
    cache_key = (config.static_key(map_shape), what, rows)
    if cache_key not in _PROGRAMS:
        trainer = Trainer(config)
        if what == "init":
            fn = jax.vmap(trainer.init)
        elif what == "run":
            fn = jax.vmap(lambda s: trainer.run(s, rows))
        elif what == "evaluate":
            fn = jax.vmap(trainer.evaluate)
        else:  # "evaluate_on": the greedy policy of (params, one fixed map) per seed

            def evaluate_on(params, env_params):
                q_all = trainer.q_values(params, env_params)
                return planning.evaluate_policy(q_all, env_params), q_all

            fn = jax.vmap(evaluate_on)
        _PROGRAMS[cache_key] = jax.jit(fn)
    return _PROGRAMS[cache_key]


def _batched_inputs(trainer: Trainer, seeds: int, seed: int, hparams, env_params):
    return (seed_keys(seed, seeds), *batch_inputs(trainer, seeds, hparams, env_params))


def template_state(config: Config, seeds: int, seed: int = 0) -> TrainState:
    """The batched ``TrainState`` of ``config`` as shapes and dtypes (``jax.eval_shape``)."""
    trainer = Trainer(config)
    keys, hparams, env_params = _batched_inputs(trainer, seeds, seed, None, None)
    return jax.eval_shape(_program(config, trainer.map_shape, "init"), keys, hparams, env_params)


def default_chunk_rows(num_rows: int, chunks: int = 8) -> int:
    """About ``chunks`` chunks; a divisor of ``num_rows`` when one is close (one compile)."""
    target = max(1, math.ceil(num_rows / chunks))
    for d in range(target, 2 * target + 1):
        if num_rows % d == 0:
            return d
    return target


def _concat_metrics(parts: list[Metrics]) -> Metrics:
    parts = [jax.tree.map(np.asarray, p) for p in parts]
    return Metrics(*(np.concatenate(fields, axis=1) for fields in zip(*parts, strict=True)))


# --------------------------------------------------------------------------- the driver


def train_chunked(
    config: Config,
    seeds: int = 1,
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
    chunk_rows: int | None = None,
    resume: bool = False,
    *,
    keep: int = KEEP,
    hparams: HyperParams | None = None,
    env_params: EnvParams | None = None,
    callback: Callable[[Progress], None] | None = None,
) -> TrainResult:
    """``jaxplan.trainer.train(config, seeds, seed)`` in chunks of ``chunk_rows`` metrics rows,
    checkpointed into ``out_dir`` after every chunk (the newest ``keep`` are kept), with the
    final model in ``out_dir/model.msgpack``.

    ``resume=True`` continues from the newest checkpoint that verifies (bitwise identical to
    an uninterrupted run), or starts fresh when there is none; a different config, seed count
    or seed raises ``CheckpointError``. Without ``resume`` an ``out_dir`` that already holds
    checkpoints is refused. ``callback(Progress)`` runs after each chunk. One device: seeds
    are vmapped, not sharded. Returns a ``TrainResult`` (leading seed axis) like ``train``.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds <= 0:
        raise ValueError(f"seeds: {seeds!r}; rule: a positive number of seeds")
    num_rows = config.num_rows
    chunk_rows = default_chunk_rows(num_rows) if chunk_rows is None else chunk_rows
    if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, int) or chunk_rows <= 0:
        raise ValueError(f"chunk_rows: {chunk_rows!r}; rule: a positive number of metrics rows")
    chunk_rows = min(chunk_rows, num_rows)
    trainer = Trainer(config)
    spec = run_spec(config, seeds, seed, hparams, env_params)
    keys, hparams_b, env_params_b = _batched_inputs(trainer, seeds, seed, hparams, env_params)
    key_impl = str(jax.random.key_impl(keys))
    init_fn = _program(config, trainer.map_shape, "init")

    out = Path(out_dir) if out_dir is not None else None
    ckpt_dir = out / CHECKPOINT_DIR if out is not None else None
    state = metrics = None
    rows_done = 0
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for stale in list(out.glob(".*.tmp-*")) + list(ckpt_dir.glob(".*.tmp-*") if ckpt_dir.is_dir() else []):
            with contextlib.suppress(OSError):  # leftovers of a writer that was killed mid-write
                stale.unlink()
        check_out_dir(out, spec, resume)
        if resume:
            template = jax.eval_shape(init_fn, keys, hparams_b, env_params_b)
            found = load_checkpoint(ckpt_dir, template, spec)
            if found is not None:
                state, metrics, rows_done, _ = found
            elif checkpoint_paths(ckpt_dir):
                warnings.warn(
                    f"checkpoint: no checkpoint in {ckpt_dir} verifies; starting from scratch", CheckpointWarning, 2
                )
        _write_json(out / CONFIG_FILE, _run_info(spec, config, seeds, seed, num_rows, key_impl))

    resumed_from = rows_done
    if state is None:
        state = init_fn(keys, hparams_b, env_params_b)
    parts = [metrics] if metrics is not None else []
    while rows_done < num_rows:
        rows = min(chunk_rows, num_rows - rows_done)
        state, chunk = _program(config, trainer.map_shape, "run", rows)(state)
        parts.append(chunk)
        rows_done += rows
        path = None
        if ckpt_dir is not None:
            path = save_checkpoint(
                ckpt_dir,
                state,
                _concat_metrics(parts),
                rows_done,
                spec,
                num_rows=num_rows,
                chunk_rows=chunk_rows,
                key_impl=key_impl,
                keep=keep,
            )
        if callback is not None:
            callback(Progress(rows_done, num_rows, path, jax.tree.map(np.asarray, chunk), resumed_from))

    metrics = _concat_metrics(parts)
    evaluation, q_table = _program(config, trainer.map_shape, "evaluate")(state)
    if out is not None:
        save_model(out, config, state, metrics, spec=spec, key_impl=key_impl)
    return TrainResult(state=state, metrics=jax.tree.map(jnp.asarray, metrics), evaluation=evaluation, q_table=q_table)


def check_out_dir(out_dir: str | os.PathLike, spec: dict, resume: bool) -> None:
    """Refuse (``CheckpointError``) a resume of another run, or a fresh run into a used folder.

    Cheap (reads JSON only): callers may check before compiling anything."""
    out = Path(out_dir)
    info_path = out / CONFIG_FILE
    if resume:
        want = spec_hash(spec)
        try:
            info = _read_json(info_path)
        except (OSError, ValueError):
            info = None
        if info is not None and info.get("config_hash") != want:
            raise _refuse(info_path, info.get("spec", {}), spec)
        for _, _, sidecar_path in checkpoint_paths(out / CHECKPOINT_DIR):
            try:
                sidecar = _read_json(sidecar_path)
            except (OSError, ValueError):
                continue  # damaged: load_checkpoint warns and skips it
            if sidecar.get("config_hash") != want:
                raise _refuse(sidecar_path, sidecar.get("spec", {}), spec)
    elif checkpoint_paths(out / CHECKPOINT_DIR) or (out / MODEL_FILE).exists():
        raise CheckpointError(
            f"out: {out} already holds a run; fix: pass resume=True (--resume) to continue it, or choose"
            " another out folder"
        )


def _run_info(spec: dict, config: Config, seeds: int, seed: int, num_rows: int, key_impl: str) -> dict:
    return {
        "format": FORMAT,
        "config": config.to_dict(),
        "seeds": int(seeds),
        "seed": int(seed),
        "num_rows": int(num_rows),
        "config_hash": spec_hash(spec),
        "spec": spec,
        "key_impl": key_impl,
        "versions": versions(),
    }


# --------------------------------------------------------------------------- models


def save_model(
    out_dir: str | os.PathLike,
    config: Config,
    state: TrainState,
    metrics: Metrics,
    *,
    seed: int = 0,
    spec: dict | None = None,
    key_impl: str | None = None,
) -> Path:
    """Write ``model.msgpack`` (final batched state + metrics) and ``config.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if np.ndim(state.env_steps) != 1:
        raise CheckpointError("state: save_model wants a batched state (a leading seed axis)")
    spec = run_spec(config, int(np.shape(state.env_steps)[0]), seed) if spec is None else spec
    key_impl = str(jax.random.key_impl(state.key)) if key_impl is None else key_impl
    rows = int(np.shape(metrics.loss)[-1])
    payload = _serialize(state, metrics, rows)
    atomic_write(out / MODEL_FILE, payload)
    info = _run_info(spec, config, spec["seeds"], spec["seed"], config.num_rows, key_impl)
    info["model"] = {
        "file": MODEL_FILE,
        "rows": rows,
        "bytes": len(payload),
        "sha256": hashlib.sha256(payload).hexdigest(),
    }
    _write_json(out / CONFIG_FILE, info)
    return out / MODEL_FILE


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
    seeds, seed = int(info["seeds"]), int(info["seed"])
    template = template_state(config, seeds, seed)
    state, metrics, _ = _deserialize(data, template, info["key_impl"], seeds)
    return SavedRun(config=config, state=state, metrics=metrics, info=info)


def load_model(path: str | os.PathLike) -> tuple[Config, TrainState]:
    """``(config, state)`` of a saved model (state batched over seeds), for evaluate and render."""
    run = load_run(path)
    return run.config, run.state


def evaluate_model(config: Config, state: TrainState, env_params: EnvParams | None = None):
    """Greedy evaluation of every seed of a (batched) state: ``(Evaluation, q_table)`` with a
    seed axis, as ``Trainer.evaluate`` gives it (on random-map configs: means over the
    validation maps). ``env_params`` (one map, or one per seed) evaluates on another map of
    the same shape instead."""
    trainer = Trainer(config)
    if env_params is None:
        return _program(config, trainer.map_shape, "evaluate")(state)
    shape = tuple(env_params.cells.shape[-2:])
    if shape != tuple(trainer.map_shape):
        raise CheckpointError(
            f"map: shape {shape} differs from the model's {tuple(trainer.map_shape)}; rule: evaluate on a map of"
            " the same shape"
        )
    seeds = int(np.shape(state.env_steps)[0])
    if env_params.cells.ndim == 2:
        env_params = jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds, *jnp.shape(x))), env_params)
    return _program(config, trainer.map_shape, "evaluate_on")(state.params, env_params)


__all__ = [
    "CheckpointError",
    "CheckpointWarning",
    "Progress",
    "SavedRun",
    "atomic_write",
    "check_out_dir",
    "checkpoint_paths",
    "default_chunk_rows",
    "evaluate_model",
    "load_checkpoint",
    "load_model",
    "load_run",
    "run_spec",
    "save_checkpoint",
    "save_model",
    "spec_differences",
    "spec_hash",
    "template_state",
    "train_chunked",
    "versions",
]
