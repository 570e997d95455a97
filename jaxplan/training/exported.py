"""Traced programs kept on disk (``jax.export``), so that a later process skips tracing.

JAX's persistent compilation cache keeps XLA's executables, but every new process still traces
and lowers the Python program before it can look one up: for the ``paper`` preset at 256 seeds
that is about 4 s of a 5 s warm start (``make bench``, the ``cache-warm`` row). An
``ExportedProgram`` stores the lowered StableHLO of each (program, input signature) in the
store folder; a later process deserializes it (milliseconds), wraps it in ``jax.jit`` and
lowers that (a tenth of a second), and XLA compiles it or loads it from the persistent cache.
The result is the same program: bitwise the same outputs (``tests/test_exported.py``).

The store is off unless a folder is set (``use_store``): the library never writes to disk on
its own. The entry points (CLI, ``make`` targets, experiment scripts) set it beside the
persistent compilation cache (``runtime.use_compilation_cache``: ``<cache dir>/exported``)
and ``--no-cache`` turns both off.

An entry's file name is a sha256 of everything that fixes the traced program:

- the program's key (the config's static key, the program's kind, its rows, the devices);
- the input pytree's structure and every leaf's shape, dtype and weak type;
- ``fingerprint()``: JAX's and jaxlib's versions, the backend, the device kind, the digest of
  jaxplan's own source files (any edit is a miss), every ``JAXPLAN_*`` environment variable
  (``JAXPLAN_VIN_REFERENCE`` changes the network) and the JAX flags that change a trace.

An entry is one pickle of the serialized ``Exported``, the outputs' pytree structure (as a
skeleton with ``0`` leaves) and its key text; it is written atomically (``files.atomic_write``).
Like the XLA cache beside it, the store loads what is in it: keep it in a folder only you
write to. An entry that cannot be read is reported (a warning), traced again and replaced.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import threading
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxplan.training.files import atomic_write
from jaxplan.training.programs import program

ENTRY_SUFFIX = ".jaxexport"
FORMAT = 1  # bump when an entry's layout changes

# JAX settings that change what a function traces to (the rest change only logging, caching
# or compilation, which XLA's own cache key covers).
TRACE_FLAGS = (
    "jax_enable_x64",
    "jax_default_prng_impl",
    "jax_threefry_partitionable",
    "jax_default_matmul_precision",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
    "jax_enable_checks",
    "jax_debug_nans",
    "jax_debug_infs",
)

_STORE: Path | None = None


def use_store(directory: str | os.PathLike | None) -> Path | None:
    """Keep exported programs in ``directory`` (created on first write); ``None`` turns the
    store off. Returns the folder in use."""
    global _STORE
    _STORE = None if directory is None else Path(directory)
    return _STORE


def store() -> Path | None:
    """The folder exported programs are kept in, or ``None`` when the store is off."""
    return _STORE


@functools.cache
def source_digest() -> str:
    """A sha256 of every file of the ``jaxplan`` package (paths and contents, ``__pycache__`` aside)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def fingerprint() -> str:
    """What outside the program's key fixes its trace: versions, backend, jaxplan's source,
    ``JAXPLAN_*`` variables and trace-changing JAX flags (one line of text)."""
    import jaxlib

    device = jax.local_devices()[0]
    env = sorted((k, v) for k, v in os.environ.items() if k.startswith("JAXPLAN_"))
    flags = [(name, str(getattr(jax.config, name, None))) for name in TRACE_FLAGS]
    versions = (FORMAT, jax.__version__, jaxlib.__version__, device.platform, device.device_kind)
    return repr((*versions, source_digest(), env, flags))


def signature(leaves: Sequence[Any], in_tree) -> str:
    """The input pytree's structure and each leaf's shape, dtype and weak type (one line)."""
    avals = []
    for leaf in leaves:
        aval = jax.typeof(leaf)
        avals.append(f"{aval.dtype}{list(aval.shape)}{'~' if getattr(aval, 'weak_type', False) else ''}")
    return f"{in_tree} {' '.join(avals)}"


class _Entry(NamedTuple):
    call: Any  # jax.jit of the exported program: the flat leaves -> the flat output leaves
    out_tree: Any  # the outputs' PyTreeDef
    in_shardings: Sequence | None  # the shardings to put the leaves in first (several devices)

    def place(self, leaves: list) -> list:
        """The input leaves in the exported program's shardings (as they are on one device)."""
        return leaves if self.in_shardings is None else jax.device_put(leaves, list(self.in_shardings))


class _Lowered(NamedTuple):
    """``ExportedProgram.lower``'s result: ``compile()`` gives a callable of the program's pytrees."""

    lowered: Any  # jax.stages.Lowered
    entry: _Entry | None  # None: the program itself was lowered (store off)

    def compile(self) -> Callable:
        compiled = self.lowered.compile()
        entry = self.entry
        if entry is None:
            return compiled

        def call(*args):
            return jax.tree.unflatten(entry.out_tree, compiled(*entry.place(jax.tree.leaves(args))))

        return call


class ExportedProgram:
    """The program ``build()`` makes, called through the store when one is set, else directly.

    ``build`` is called only when the program must be traced: with the store off, or for an
    input signature the store does not hold yet; a warm start never makes the Python program.

    Args:
      key: the program's key in ``programs.program`` (a tuple whose ``repr`` is stable across
        processes: numbers, strings, tuples of them).
      build: makes the ``jax.jit`` program of array pytrees; with several ``devices`` every
        input and output leads with the seed axis, sharded over them.
      devices: the devices the program runs on.
      compiler_options: ``jax.jit``'s, for the program's compile (through the store or not);
        ``build``'s jit takes none (a nested jit cannot).
    """

    def __init__(
        self, key: tuple, build: Callable[[], Callable], devices: Sequence, compiler_options: dict | None = None
    ):
        self.key, self.build, self.devices = key, build, list(devices)
        self.compiler_options = compiler_options
        self._entries: dict[str, _Entry] = {}
        self._lock = threading.Lock()  # one thread traces or reads an entry; the others wait for it

    @functools.cached_property
    def fn(self) -> Any:
        """The jitted program (made on first use)."""
        return self.build()

    @functools.cached_property
    def top(self) -> Any:
        """``fn`` as called with the store off: with the ``compiler_options``, if any."""
        return self.fn if self.compiler_options is None else jax.jit(self.fn, compiler_options=self.compiler_options)

    def __call__(self, *args):
        folder = store()
        if folder is None:
            return self.top(*args)
        entry, leaves = self._entry(folder, args)
        return jax.tree.unflatten(entry.out_tree, entry.call(*leaves))

    def lower(self, *args) -> _Lowered:
        """Like ``jax.jit(...).lower``, through the store when one is set (for timing the
        trace and the XLA compile apart, as the bench does): ``.compile()`` gives a callable."""
        folder = store()
        if folder is None:
            return _Lowered(self.top.lower(*args), None)
        entry, leaves = self._entry(folder, args)
        return _Lowered(entry.call.lower(*leaves), entry)

    def _entry(self, folder: Path, args: tuple) -> tuple[_Entry, list]:
        """The entry for ``args`` (made or read on first use) and their leaves, placed."""
        leaves, in_tree = jax.tree.flatten(args)
        text = f"{self.key!r}\n{signature(leaves, in_tree)}\n{fingerprint()}"
        with self._lock:
            entry = self._entries.get(text)
            if entry is None:
                entry = self._entries[text] = self._load_or_export(folder, text, leaves, in_tree)
        return entry, entry.place(leaves)

    def _mesh(self):
        from jax.sharding import Mesh

        return Mesh(np.asarray(self.devices), ("seeds",))

    def _load_or_export(self, folder: Path, text: str, leaves: list, in_tree) -> _Entry:
        path = folder / (hashlib.sha256(text.encode()).hexdigest() + ENTRY_SUFFIX)
        exported, out_tree = None, None
        if path.exists():
            try:
                blob, skeleton, stored_text = pickle.loads(path.read_bytes())
                if stored_text != text:
                    raise ValueError("its key text differs from this program's (a hash collision?)")
                exported, out_tree = jax.export.deserialize(bytearray(blob)), jax.tree.structure(skeleton)
            except Exception as e:  # noqa: BLE001 -- any unreadable entry is traced again and replaced
                warnings.warn(f"exported program {path}: unreadable ({e}); tracing it again", stacklevel=3)
                exported = None
        if exported is None:
            exported, out_tree = self._export(leaves, in_tree)
            skeleton = jax.tree.unflatten(out_tree, [0] * out_tree.num_leaves)
            try:
                atomic_write(path, pickle.dumps((bytes(exported.serialize()), skeleton, text)))
            except OSError as e:  # a full disk or a folder not ours: train on, and say so
                message = f"exported program {path}: not stored ({e}); the next process traces it again"
                warnings.warn(message, stacklevel=3)
        in_shardings = exported.in_shardings_jax(self._mesh()) if len(self.devices) > 1 else None

        def call(*flat_leaves):
            return exported.call(*flat_leaves)

        call.__name__ = call.__qualname__ = exported.fun_name  # compile logs and accounting name the program
        return _Entry(jax.jit(call, compiler_options=self.compiler_options), out_tree, in_shardings)

    def _export(self, leaves: list, in_tree):
        """Trace and lower ``fn`` on flat leaves: the ``Exported`` and the outputs' structure."""
        out_trees = []

        def flat(*flat_args):
            outputs = self.fn(*jax.tree.unflatten(in_tree, flat_args))
            out_leaves, out_tree = jax.tree.flatten(outputs)
            out_trees.append(out_tree)
            return out_leaves

        flat.__name__ = flat.__qualname__ = getattr(self.fn, "__name__", "program")
        if len(self.devices) > 1:
            from jax.sharding import NamedSharding, PartitionSpec

            sharding = NamedSharding(self._mesh(), PartitionSpec("seeds"))
            jitted = jax.jit(flat, in_shardings=sharding, out_shardings=sharding)
        else:
            jitted = jax.jit(flat)
        exported = jax.export.export(jitted)(*leaves)
        return exported, out_trees[-1]


def stored_program(
    key: tuple, build: Callable[[], Callable], devices: Sequence | None = None, compiler_options: dict | None = None
) -> Callable:
    """``programs.program(key, ...)`` of an ``ExportedProgram``: the one cache in memory, and
    the store on disk when one is set. ``devices``: where a sharded program runs (default: one
    device, JAX's default); ``compiler_options``: ``jax.jit``'s, as ``build``'s program has them."""
    devices = devices or jax.local_devices()[:1]
    return program(key, lambda: ExportedProgram(key, build, devices, compiler_options))
