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
- ``fingerprint(module)``: JAX's and jaxlib's versions, the backend, the device kind, the digest
  of the jaxplan source the program can run (``source_digest``: the module that builds it and
  every jaxplan module it imports, transitively, with the packages above them and the package's
  data files; an edit of any of them is a miss, an edit of the reports, the experiments or the
  CLI is not), every ``JAXPLAN_*`` environment variable (``JAXPLAN_VIN_REFERENCE`` changes the
  network) and the JAX flags that change a trace.

An entry is one pickle of the serialized ``Exported``, the outputs' pytree structure (as a
skeleton with ``0`` leaves) and its key text; it is written atomically (``files.atomic_write``).

Beside each entry the store keeps the program's compiled executable (``.jaxexe``, written after
its first compile in a process, unless XLA's persistent cache supplied it: such an executable
does not serialize whole on CPU; ``jax.experimental.serialize_executable``): a later process that finds it
loads it and runs, with neither lowering (which on CPU starts LAPACK by importing SciPy, a
sixth of a second) nor a lookup in the XLA cache. The ``paper`` preset at 256 seeds starts in
about half the time of the entry path (0.30 s against 0.61 s, measured in alternated fresh
processes). Its key adds what fixes the compiled code: the compiler options, ``$XLA_FLAGS``,
the backend's platform version and the host CPU (model and instruction set flags).
``JAXPLAN_NO_EXECUTABLES=1`` keeps the store to traced programs (a debugger's switch: every
process then compiles, or loads from XLA's cache).

Like the XLA cache beside it, the store loads what is in it: keep it in a folder only you
write to. An entry that cannot be read is reported (a warning), traced (or compiled) again
and replaced.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import os
import pickle
import platform
import threading
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxplan.training.files import atomic_write
from jaxplan.training.programs import program
from jaxplan.training.xla import compile_events

ENTRY_SUFFIX = ".jaxexport"
EXECUTABLE_SUFFIX = ".jaxexe"  # a compiled executable beside an entry
NO_EXECUTABLES_ENV = "JAXPLAN_NO_EXECUTABLES"  # set (not 0): keep no executables (traced programs only)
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


PACKAGE = Path(__file__).resolve().parents[1]  # the jaxplan package folder
# ``ast.parse`` in two threads at once can fail on CPython 3.11 with "SystemError: AST
# constructor recursion depth mismatch" (python/cpython#106905); the experiments' worker
# threads (one per CPU device) build programs side by side, so the parses take turns.
_AST_LOCK = threading.Lock()


def _module_file(name: str) -> Path | None:
    """The file of jaxplan module ``name`` (a module or a package's ``__init__``), or None."""
    path = PACKAGE.parent.joinpath(*name.split("."))
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


@functools.cache
def imported_modules(name: str) -> frozenset[str]:
    """The jaxplan modules that module ``name`` can run: itself, the packages above it and every
    jaxplan module they import (at the top or inside a function), transitively; read from the
    source (``ast``), nothing is imported."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        mod = todo.pop()
        path = _module_file(mod)
        if mod in seen or path is None:
            continue
        seen.add(mod)
        parts = mod.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        package = parts if path.name == "__init__.py" else parts[:-1]
        with _AST_LOCK:
            tree = ast.parse(path.read_bytes())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the package ``level - 1`` above this one
                    base = ".".join([*package[: len(package) - node.level + 1], *filter(None, [base])])
                todo += [base, *(f"{base}.{a.name}" for a in node.names)]  # a name may be a submodule
            elif isinstance(node, ast.Import):
                todo += [a.name for a in node.names]
    return frozenset(m for m in seen if m.split(".")[0] == PACKAGE.name)


@functools.cache
def source_digest(module: str | None = None) -> str:
    """A sha256 of the jaxplan source that module ``module`` can run (``imported_modules``) and of
    the package's files other than Python (maps), paths and contents; of every file of the package
    when ``module`` is None or not a jaxplan module (a caller's own program)."""
    files = [p for p in PACKAGE.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    if module is not None and module.split(".")[0] == PACKAGE.name and _module_file(module) is not None:
        ours = {_module_file(m) for m in imported_modules(module)}
        files = [p for p in files if p.suffix != ".py" or p in ours]
    h = hashlib.sha256()
    for path in sorted(files):
        h.update(path.relative_to(PACKAGE).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def fingerprint(module: str | None = None) -> str:
    """What outside the program's key fixes its trace: versions, backend, the jaxplan source that
    ``module`` (the one that builds the program) can run, ``JAXPLAN_*`` variables and
    trace-changing JAX flags (one line of text)."""
    import jaxlib

    device = jax.local_devices()[0]
    env = sorted((k, v) for k, v in os.environ.items() if k.startswith("JAXPLAN_"))
    flags = [(name, str(getattr(jax.config, name, None))) for name in TRACE_FLAGS]
    versions = (FORMAT, jax.__version__, jaxlib.__version__, device.platform, device.device_kind)
    return repr((*versions, source_digest(module), env, flags))


@functools.cache
def host_cpu() -> str:
    """The host CPU as compiled code depends on it: model name and instruction set flags (from
    ``/proc/cpuinfo`` on Linux, else ``platform``'s machine and processor)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                name, _, value = line.partition(":")
                name = name.strip()
                if name in ("model name", "flags", "Features", "CPU implementer", "CPU part"):
                    fields.setdefault(name, value.strip())
                if not line.strip() and fields:  # the first processor's block is enough
                    break
    except OSError:
        pass
    if not fields:
        fields = {"machine": platform.machine(), "processor": platform.processor()}
    return repr(sorted(fields.items()))


def executable_fingerprint(compiler_options: dict | None) -> str:
    """What fixes a compiled executable beyond its traced program: the compiler options,
    ``$XLA_FLAGS``, the backend's platform version and the host CPU (one line of text)."""
    device = jax.local_devices()[0]
    options = sorted((compiler_options or {}).items())
    return repr((options, os.environ.get("XLA_FLAGS", ""), device.client.platform_version, host_cpu()))


def executables_on() -> bool:
    """Whether the store keeps compiled executables too (unless ``$JAXPLAN_NO_EXECUTABLES`` is set
    to anything but 0, as jaxplan's other switches read)."""
    return os.environ.get(NO_EXECUTABLES_ENV, "") in ("", "0")


def signature(leaves: Sequence[Any], in_tree) -> str:
    """The input pytree's structure and each leaf's shape, dtype and weak type (one line)."""
    avals = []
    for leaf in leaves:
        aval = jax.typeof(leaf)
        avals.append(f"{aval.dtype}{list(aval.shape)}{'~' if getattr(aval, 'weak_type', False) else ''}")
    return f"{in_tree} {' '.join(avals)}"


class _Entry:
    """One (program, input signature) of the store: its executable, compiled on first use (or
    loaded from the store), and how to place its inputs and rebuild its outputs.

    Exactly one of ``jitted`` (a ``jax.jit`` of the exported program: flat leaves -> flat
    output leaves) and ``blob`` (a stored executable, loaded on first use) is set. ``origin``
    says where the program came from: ``"executable"`` (a stored executable), ``"entry"`` (a
    stored traced program) or ``"traced"`` (traced in this process)."""

    def __init__(
        self, out_tree, in_shardings, devices, exe_path: Path, exe_text: str, jitted=None, blob=None, origin="traced"
    ):
        self.origin = origin
        self.out_tree = out_tree  # the outputs' PyTreeDef
        self.in_shardings = in_shardings  # the shardings to put the leaves in first (several devices)
        self.devices, self.exe_path, self.exe_text = devices, exe_path, exe_text
        self.jitted, self.blob = jitted, blob
        self.compiled: Any = None  # jax.stages.Compiled, once made
        self._lock = threading.Lock()

    def place(self, leaves: list) -> list:
        """The input leaves in the exported program's shardings (as they are on one device)."""
        return leaves if self.in_shardings is None else jax.device_put(leaves, list(self.in_shardings))

    def lower(self, leaves: list):
        """``jitted``'s ``jax.stages.Lowered`` for the placed ``leaves``, or ``None`` for a
        stored executable (nothing to lower)."""
        return None if self.jitted is None else self.jitted.lower(*leaves)

    def compile(self, leaves: list, lowered=None) -> Any:
        """The executable (made once): the stored one loaded, else ``lowered`` (or ``leaves``
        lowered) compiled and, when executables are kept, stored."""
        with self._lock:
            if self.compiled is None:
                if self.blob is not None:
                    from jax.experimental.serialize_executable import deserialize_and_load

                    blob, in_skeleton, out_skeleton = self.blob
                    in_tree, out_tree = jax.tree.structure(in_skeleton), jax.tree.structure(out_skeleton)
                    self.compiled = deserialize_and_load(blob, in_tree, out_tree, execution_devices=self.devices)
                    self.blob = None
                else:
                    with compile_events() as events:
                        self.compiled = (lowered or self.lower(leaves)).compile()
                    # Only an executable this process compiled is stored: one XLA:CPU loaded from
                    # its persistent cache serializes without its kernels (loaded again, it fails
                    # with "Function ... not found"; tests/test_exported.py).
                    if not any(e["kind"] == "cache_hit" for e in events):
                        self._store()
        return self.compiled

    def __call__(self, leaves: list) -> list:
        """The flat output leaves for the placed input ``leaves``."""
        return self.compiled(*leaves) if self.compiled is not None else self.compile(leaves)(*leaves)

    def _store(self) -> None:
        """Write the executable beside the traced entry: one pickle of (the serialized executable
        and its flat input and output structures as skeletons), the outputs' skeleton, the key."""
        if not executables_on():
            return
        from jax.experimental.serialize_executable import serialize

        def skeleton(tree):
            return jax.tree.unflatten(tree, [0] * tree.num_leaves)

        try:
            blob, in_tree, out_tree = serialize(self.compiled)
            executable = (blob, skeleton(in_tree), skeleton(out_tree))
            atomic_write(self.exe_path, pickle.dumps((executable, skeleton(self.out_tree), self.exe_text)))
        except Exception as e:  # noqa: BLE001 -- a backend that cannot serialize, a full disk: run on
            message = f"compiled program {self.exe_path}: not stored ({e}); the next process compiles it again"
            warnings.warn(message, stacklevel=4)


class _Lowered(NamedTuple):
    """``ExportedProgram.lower``'s result: ``compile()`` gives a callable of the program's pytrees."""

    lowered: Any  # jax.stages.Lowered; None for a stored executable
    entry: _Entry | None  # None: the program itself was lowered (store off)
    leaves: list | None = None  # the entry's placed input leaves

    def compile(self) -> Callable:
        entry = self.entry
        if entry is None:
            return self.lowered.compile()
        compiled = entry.compile(self.leaves or [], self.lowered)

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
        self.module = getattr(build, "__module__", None)  # whose source fixes the trace (``fingerprint``)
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
        return jax.tree.unflatten(entry.out_tree, entry(leaves))

    def lower(self, *args) -> _Lowered:
        """Like ``jax.jit(...).lower``, through the store when one is set (for timing the
        trace and the XLA compile apart, as the bench does): ``.compile()`` gives a callable."""
        folder = store()
        if folder is None:
            return _Lowered(self.top.lower(*args), None)
        entry, leaves = self._entry(folder, args)
        return _Lowered(entry.lower(leaves), entry, leaves)

    def _entry(self, folder: Path, args: tuple) -> tuple[_Entry, list]:
        """The entry for ``args`` (made or read on first use) and their leaves, placed."""
        leaves, in_tree = jax.tree.flatten(args)
        text = f"{self.key!r}\n{signature(leaves, in_tree)}\n{fingerprint(self.module)}"
        with self._lock:
            entry = self._entries.get(text)
            if entry is None:
                entry = self._entries[text] = self._load_or_export(folder, text, leaves, in_tree)
        return entry, entry.place(leaves)

    def _mesh(self):
        from jax.sharding import Mesh

        return Mesh(np.asarray(self.devices), ("seeds",))

    def _load_or_export(self, folder: Path, text: str, leaves: list, in_tree) -> _Entry:
        exe_text = f"{text}\n{executable_fingerprint(self.compiler_options)}"
        exe_path = folder / (hashlib.sha256(exe_text.encode()).hexdigest() + EXECUTABLE_SUFFIX)
        in_shardings = self._in_shardings(len(leaves))
        if executables_on() and exe_path.exists():
            try:
                blob, skeleton, stored_text = pickle.loads(exe_path.read_bytes())
                if stored_text != exe_text:
                    raise ValueError("its key text differs from this program's (a hash collision?)")
                out_tree = jax.tree.structure(skeleton)
                return _Entry(out_tree, in_shardings, self.devices, exe_path, exe_text, blob=blob, origin="executable")
            except Exception as e:  # noqa: BLE001 -- any unreadable executable is compiled again and replaced
                warnings.warn(f"compiled program {exe_path}: unreadable ({e}); compiling it again", stacklevel=3)
        exported, out_tree = self._read(folder, text)
        origin = "entry" if exported is not None else "traced"
        if exported is None:
            exported, out_tree = self._export(leaves, in_tree)
            skeleton = jax.tree.unflatten(out_tree, [0] * out_tree.num_leaves)
            path = self._path(folder, text)
            try:
                atomic_write(path, pickle.dumps((bytes(exported.serialize()), skeleton, text)))
            except OSError as e:  # a full disk or a folder not ours: train on, and say so
                message = f"exported program {path}: not stored ({e}); the next process traces it again"
                warnings.warn(message, stacklevel=3)

        def call(*flat_leaves):
            return exported.call(*flat_leaves)

        call.__name__ = call.__qualname__ = exported.fun_name  # compile logs and accounting name the program
        jitted = jax.jit(call, compiler_options=self.compiler_options)
        return _Entry(out_tree, in_shardings, self.devices, exe_path, exe_text, jitted=jitted, origin=origin)

    @staticmethod
    def _path(folder: Path, text: str) -> Path:
        """The traced entry's file for the key ``text``."""
        return folder / (hashlib.sha256(text.encode()).hexdigest() + ENTRY_SUFFIX)

    def _read(self, folder: Path, text: str) -> tuple[Any, Any]:
        """The stored ``Exported`` for ``text`` and its outputs' structure, or ``(None, None)``
        when there is none or it cannot be read (a warning)."""
        path = self._path(folder, text)
        if not path.exists():
            return None, None
        try:
            blob, skeleton, stored_text = pickle.loads(path.read_bytes())
            if stored_text != text:
                raise ValueError("its key text differs from this program's (a hash collision?)")
            return jax.export.deserialize(bytearray(blob)), jax.tree.structure(skeleton)
        except Exception as e:  # noqa: BLE001 -- any unreadable entry is traced again and replaced
            warnings.warn(f"exported program {path}: unreadable ({e}); tracing it again", stacklevel=4)
            return None, None

    def _seed_sharding(self):
        """The seed axis (every input's and output's first) split over the devices."""
        from jax.sharding import NamedSharding, PartitionSpec

        return NamedSharding(self._mesh(), PartitionSpec("seeds"))

    def _in_shardings(self, n: int) -> list | None:
        """Every input leaf's sharding (as ``_export`` compiles it), ``None`` on one device."""
        return None if len(self.devices) == 1 else [self._seed_sharding()] * n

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
            sharding = self._seed_sharding()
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
