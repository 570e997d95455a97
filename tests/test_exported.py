"""Traced programs kept on disk (``training.exported``): a stored program gives bitwise the
outputs of the program it was traced from, a later "process" (a fresh program cache) reads it
back without tracing, the key covers what fixes the trace, and a damaged entry is replaced."""

import collections
import pickle
import subprocess
import sys
import textwrap

import pytest
from helpers import REPO, TINY_PAPER, digest, subprocess_env

import jaxplan
from jaxplan.training import exported, loop, programs, runtime


@pytest.fixture
def store(tmp_path, monkeypatch, no_xla_cache):
    """The store on at a fresh folder, with a program cache of this test's own (a new process:
    nothing traced in memory) and no persistent XLA cache (every program compiled here, so its
    executable is stored); all put back afterwards."""
    folder = tmp_path / "exported"
    monkeypatch.setattr(exported, "_STORE", folder)
    monkeypatch.setattr(programs, "_PROGRAMS", collections.OrderedDict())
    return folder


def fresh_process(monkeypatch):
    """Forget every program in memory, as a new process would."""
    monkeypatch.setattr(programs, "_PROGRAMS", collections.OrderedDict())


def no_tracing(monkeypatch):
    """Make building any training program fail: what runs now must come from the store."""

    def refuse(*args, **kwargs):
        raise AssertionError("a program was traced")

    for name in ("make_train", "init", "run", "evaluate_state", "evaluate_params_on_maps", "q_values"):
        monkeypatch.setattr(loop, name, refuse)


def entries(folder, suffix=exported.ENTRY_SUFFIX):
    """The store's traced entries (or, with ``suffix``, its executables) by file name."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(suffix)) if folder.exists() else []


def executables(folder):
    return entries(folder, exported.EXECUTABLE_SUFFIX)


def no_compiling(monkeypatch):
    """Make lowering any stored program fail: what runs now must be a stored executable."""

    def refuse(self, leaves):
        raise AssertionError("a program was lowered")

    monkeypatch.setattr(exported._Entry, "lower", refuse)


def test_the_store_is_off_unless_set():
    code = "from jaxplan.training import exported; print(exported.store())"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "None"


def test_a_stored_program_is_bitwise_the_program_and_a_new_process_reads_it_without_tracing(
    store, monkeypatch, tiny_paper_run
):
    with programs.compile_events() as events:
        first = jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert digest(first) == digest(tiny_paper_run)  # the run with the store off
    assert "jit(train_one)" in [e["fun"] for e in events]  # compile logs still name the program
    (name,) = entries(store)  # one program (the one-shot run), no temporary left
    (exe,) = executables(store)  # and its executable
    assert len(list(store.iterdir())) == 2

    fresh_process(monkeypatch)
    no_tracing(monkeypatch)
    no_compiling(monkeypatch)
    with programs.compile_events() as events:
        again = jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert digest(again) == digest(tiny_paper_run)
    assert not [e for e in events if e["fun"] == "jit(train_one)"]  # loaded, not compiled
    assert entries(store) == [name] and executables(store) == [exe]


def test_without_executables_a_new_process_compiles_the_stored_trace(store, monkeypatch, tiny_paper_run):
    monkeypatch.setenv(exported.NO_EXECUTABLES_ENV, "1")
    jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert len(entries(store)) == 1 and executables(store) == []
    fresh_process(monkeypatch)
    no_tracing(monkeypatch)
    with programs.compile_events() as events:
        again = jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert digest(again) == digest(tiny_paper_run)
    assert "jit(train_one)" in [e["fun"] for e in events]
    assert executables(store) == []


def test_an_unreadable_executable_is_compiled_again_and_replaced(store, monkeypatch, tiny_paper_run):
    jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    (exe,) = executables(store)
    (store / exe).write_bytes(b"not an executable")
    fresh_process(monkeypatch)
    no_tracing(monkeypatch)  # the traced entry is still good: only the compile runs again
    with pytest.warns(UserWarning, match="compiled program .* unreadable"):
        again = jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert digest(again) == digest(tiny_paper_run)
    assert executables(store) == [exe] and (store / exe).read_bytes() != b"not an executable"
    fresh_process(monkeypatch)
    no_compiling(monkeypatch)
    assert digest(jaxplan.train(TINY_PAPER, seeds=3, devices=1)) == digest(tiny_paper_run)


def test_the_executable_key_covers_compiler_options_xla_flags_and_the_host(monkeypatch):
    base = exported.executable_fingerprint({"a": "1"})
    assert exported.executable_fingerprint({"a": "2"}) != base
    assert exported.executable_fingerprint(None) != base
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert exported.executable_fingerprint({"a": "1"}) != base
    assert exported.host_cpu() in base and len(exported.host_cpu()) > 10


@pytest.mark.slow
def test_a_chunked_run_through_the_store_is_bitwise_the_run_without(store, monkeypatch, tmp_path):
    monkeypatch.setattr(exported, "_STORE", None)
    plain = jaxplan.train(TINY_PAPER, seeds=2, devices=1, chunk_rows=4)
    monkeypatch.setattr(exported, "_STORE", store)
    stored = jaxplan.train(TINY_PAPER, seeds=2, devices=1, chunk_rows=4)
    assert digest(stored) == digest(plain)
    assert len(entries(store)) == 4  # init, run(4 rows), run(the last 2 rows), evaluate_state
    assert len(executables(store)) == 4

    fresh_process(monkeypatch)
    no_tracing(monkeypatch)
    no_compiling(monkeypatch)
    assert digest(jaxplan.train(TINY_PAPER, seeds=2, devices=1, chunk_rows=4)) == digest(plain)


@pytest.mark.slow
def test_the_key_covers_the_inputs_and_the_source(store, monkeypatch):
    jaxplan.train(TINY_PAPER, seeds=2, devices=1)
    jaxplan.train(TINY_PAPER, seeds=2, devices=1, seed=5)  # other keys, the same signature
    assert len(entries(store)) == 1
    jaxplan.train(TINY_PAPER, seeds=1, devices=1)  # another seed count: another input shape
    assert len(entries(store)) == 2
    monkeypatch.setattr(exported, "source_digest", lambda module=None: "an edited jaxplan")
    jaxplan.train(TINY_PAPER, seeds=1, devices=1)
    assert len(entries(store)) == 3


def test_the_fingerprint_follows_jaxplan_variables_and_trace_flags(monkeypatch):
    base = exported.fingerprint()
    monkeypatch.setenv("JAXPLAN_VIN_REFERENCE", "1")
    assert exported.fingerprint() != base
    monkeypatch.delenv("JAXPLAN_VIN_REFERENCE")
    assert exported.fingerprint() == base
    assert "jax_enable_x64" in base and exported.source_digest() in base
    assert exported.source_digest("jaxplan.training.driver") in exported.fingerprint("jaxplan.training.driver")


def test_an_unreadable_entry_is_traced_again_and_replaced(store, monkeypatch, tiny_paper_run):
    jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    (name,) = entries(store)
    (store / name).write_bytes(b"not a stored program")
    for exe in executables(store):  # with its executable gone too, the trace is needed
        (store / exe).unlink()
    fresh_process(monkeypatch)
    with pytest.warns(UserWarning, match="unreadable"):
        again = jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert digest(again) == digest(tiny_paper_run)
    blob, skeleton, text = pickle.loads((store / name).read_bytes())  # a whole entry again
    assert "'train'" in text and len(blob) > 0
    assert entries(store) == [name]


SHARDED = """
    import collections, sys
    import jax
    jax.config.update("jax_num_cpu_devices", 2)
    sys.path.insert(0, "tests")
    from helpers import TINY_PAPER, digest
    import jaxplan
    from jaxplan.training import exported, loop, programs, runtime
    plain = digest(jaxplan.train(TINY_PAPER, seeds=4))  # sharded over 2 devices, store off
    exported.use_store(sys.argv[1])
    stored = digest(jaxplan.train(TINY_PAPER, seeds=4))
    programs._PROGRAMS = collections.OrderedDict()  # a new process
    loop.make_train = None  # nothing may be traced now
    again = digest(jaxplan.train(TINY_PAPER, seeds=4))  # read back: the executable, loaded
    print(len(list(exported.store().glob("*" + exported.EXECUTABLE_SUFFIX))), plain == stored == again)
"""


def env_without_xla_cache() -> dict:
    """``subprocess_env()`` without the shared test XLA cache: the child compiles afresh."""
    return {k: v for k, v in subprocess_env().items() if not k.startswith("JAX_COMPILATION_CACHE")}


WARM_XLA_CACHE = """
    import sys
    sys.path.insert(0, "tests")
    from jaxplan.training import runtime
    runtime.use_compilation_cache(sys.argv[1])
    from helpers import TINY_PAPER, digest
    import jaxplan
    print(digest(jaxplan.train(TINY_PAPER, seeds=3, devices=1)))
"""


def test_an_executable_from_the_xla_cache_is_not_stored_and_the_next_process_runs(tmp_path, tiny_paper_run):
    # XLA:CPU's executable loaded from its persistent cache serializes without its kernels: stored,
    # the next process would fail ("Function ... not found"). A process that hit the cache stores none.
    cache = tmp_path / "cache"
    store = cache / runtime.EXPORTED_SUBDIR
    cmd = [sys.executable, "-c", textwrap.dedent(WARM_XLA_CACHE), str(cache)]
    env = env_without_xla_cache()

    def run():
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=400)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return proc.stdout.split()[-1]

    assert run() == digest(tiny_paper_run)  # compiled here: the XLA cache, the trace and the executable
    assert len(executables(store)) == 1
    for exe in executables(store):
        (store / exe).unlink()
    assert run() == digest(tiny_paper_run)  # compiled from the XLA cache: no executable stored
    assert executables(store) == []
    assert run() == digest(tiny_paper_run)


def test_a_program_sharded_over_two_devices_is_stored_and_read_back(tmp_path):
    cmd = [sys.executable, "-c", textwrap.dedent(SHARDED), str(tmp_path / "exported")]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env_without_xla_cache(), timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-2:] == ["1", "True"]


def test_evaluation_programs_go_through_the_store_too(store, monkeypatch, tiny_paper_run):
    import jax
    import numpy as np

    from jaxplan.env import make_params
    from jaxplan.training import evaluation

    one_map = jax.tree.map(lambda x: np.stack([x, x]), make_params("tutorial-4x4", 30))  # 2 maps
    params = tiny_paper_run.state.params
    monkeypatch.setattr(exported, "_STORE", None)
    plain = evaluation.score_seeds_on_maps(TINY_PAPER, params, one_map)
    monkeypatch.setattr(exported, "_STORE", store)
    fresh_process(monkeypatch)
    stored = evaluation.score_seeds_on_maps(TINY_PAPER, params, one_map)
    assert len(entries(store)) == 1
    fresh_process(monkeypatch)
    no_tracing(monkeypatch)
    again = evaluation.score_seeds_on_maps(TINY_PAPER, params, one_map)
    for k in ("success", "hazard", "length"):
        assert np.array_equal(plain[k], stored[k]) and np.array_equal(plain[k], again[k])


def test_a_store_that_cannot_be_written_warns_and_trains_on(store, monkeypatch, tiny_paper_run):
    store.parent.mkdir(parents=True, exist_ok=True)
    store.write_text("a file where the folder should be")  # every write below fails
    with pytest.warns(UserWarning, match="not stored"):
        result = jaxplan.train(TINY_PAPER, seeds=3, devices=1)
    assert digest(result) == digest(tiny_paper_run)


def test_the_source_digest_covers_what_the_program_can_run_and_nothing_above():
    trainer = exported.imported_modules("jaxplan.training.driver")
    # what the trainer's trace runs, reached through module-level and function-level imports
    for name in ("jaxplan.training.loop", "jaxplan.env.dynamics", "jaxplan.agents.heads", "jaxplan.agents.planners"):
        assert name in trainer
    assert "jaxplan" in trainer and "jaxplan.training" in trainer  # the packages above it run too
    # the edge is not: an edit of a report, an experiment or the CLI keeps the trainer's entries
    assert not [m for m in trainer if m.split(".")[1:2] in (["report"], ["experiments"], ["cli"])]
    assert "jaxplan.experiments.heldout" in exported.imported_modules("jaxplan.experiments.heldout")
    assert trainer <= exported.imported_modules("jaxplan.training.evaluation")
    whole = exported.source_digest()
    assert exported.source_digest("jaxplan.training.driver") != whole
    assert exported.source_digest("not_jaxplan.module") == whole  # a caller's own program: the whole package
