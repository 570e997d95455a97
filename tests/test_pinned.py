"""Pinned digests of real outputs: a refactor must reproduce them bitwise.

Recorded at a594b12 (before the edge was reshaped around one driver) with jax 0.10.2 on the
2-core x86-64 CPU this project is built on (the comparison's default-preset part re-pinned since,
see ``PINNED_COMPARE``): the parameters, metrics, evaluation and Q tables of
``jaxplan.train`` for three configs (the paper preset, the default preset with batched
hyperparameters, a value iteration network on random maps), a ``jaxplan train`` run (its saved
state and metrics, and its summary), and the numbers of ``compare.py --quick``'s results.json.
The value iteration network's case was re-pinned when its Bellman steps became a fused scan,
and again when their backward pass was rewritten (float rounding both times: the evaluation
digest held); the plain steps behind the reference switch
still reproduce the old digests bitwise (``random-vin-reference``). The default preset's case
(Double + Dueling) was re-pinned when the dueling head's mean became adds (float rounding; the
evaluation digest held); ``$JAXPLAN_PLAIN_DUELING`` reproduces the old digests bitwise.

The digests hold for one JAX version on one kind of CPU (XLA's code generation differs between
releases and CPUs): pinned for three kinds (``CPU_KIND``), they skip with any other JAX release.
The second kind, an AMD EPYC without AVX-512, was met on 2026-12-17: there every digest differed
at the last landed commit (ff63980) as at 8cce525; its set was recorded from both, which agree.
The third, an AMD EPYC with AVX-512, was met on 2026-12-24 and recorded the same way (4c3e842
and the PQN commit).
"""

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from helpers import TINY_PAPER, digest

import jaxplan
from jaxplan.config import Config
from jaxplan.presets import preset

REPO = Path(__file__).resolve().parents[1]
PINNED_JAX = "0.10.2"
PINNED_MACHINE = "x86_64"


def _cpu_kind() -> str:
    """``"epyc-avx2"`` on an AMD EPYC without AVX-512, ``"epyc-avx512"`` on one with it, else
    ``"original"`` (the CPU of a594b12)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "original"
    model = re.search(r"^model name\s*:\s*(.*)$", info, re.M)
    flags = re.search(r"^flags\s*:\s*(.*)$", info, re.M)
    epyc = bool(model) and model.group(1).startswith("AMD EPYC")
    avx512 = bool(flags) and "avx512f" in flags.group(1).split()
    if not epyc:
        return "original"
    return "epyc-avx512" if avx512 else "epyc-avx2"


CPU_KIND = _cpu_kind()

pytestmark = pytest.mark.skipif(
    jax.__version__ != PINNED_JAX or __import__("platform").machine() != PINNED_MACHINE,
    reason=f"digests pinned with jax {PINNED_JAX} on {PINNED_MACHINE}",
)


def result_digests(result) -> dict[str, str]:
    return {
        "state": digest(result.state),
        "metrics": digest(result.metrics._asdict()),
        "evaluation": digest(result.evaluation._asdict()),
        "q_table": digest(result.q_table),
    }


PAPER = TINY_PAPER
# The default preset as it was pinned (exploring starts and keep_best came later; both off here).
DEFAULT = preset(
    "double_dueling",
    "default",
    map="paper-5x5",
    total_steps=3000,
    log_every=500,
    exploring_starts=False,
    keep_best=False,
)
RANDOM = Config(
    algorithm="dqn",
    map="random-5x5",
    obs_mode="grid",
    network="vin",
    hidden=(16,),
    buffer_size=2000,
    batch_size=16,
    learning_starts=200,
    train_freq=8,
    total_steps=200 + 2 * 400,
    log_every=400,
    num_eval_maps=8,
    max_steps=40,
)


def _default_hparams():
    hp = jax.tree.map(lambda x: jnp.stack([x, x]), DEFAULT.hyperparams())
    return hp.replace(lr=jnp.asarray([3e-4, 1e-3], jnp.float32))


CASES = {
    "paper": (lambda: jaxplan.train(PAPER, seeds=3, devices=1)),
    "default-batched-lr": (lambda: jaxplan.train(DEFAULT, seeds=2, hparams=_default_hparams(), devices=1)),
    "random-vin": (lambda: jaxplan.train(RANDOM, seeds=2, seed=5, devices=1)),
}

PINNED_ORIGINAL = {
    "paper": {
        "state": "1d7bad6285f0beb610cb6d66",
        "metrics": "a3595ae2b8715ed0395b10c0",
        "evaluation": "dd819312e57d7a830b543e0d",
        "q_table": "c8a29db72211160be57674bb",
    },
    # Not re-pinned on this kind since the dueling head became adds (``heads._dueling_combine``):
    # the test skips; the reference switch reproduces the old digests (``...-plain-dueling``).
    "default-batched-lr": None,
    "default-batched-lr-plain-dueling": {
        "state": "c6106b92646c3fce6cf5216f",
        "metrics": "8245bdb1fa930251dd9f6f80",
        "evaluation": "3e127ec1e564b1423efe4287",
        "q_table": "f921e123f892bf134747b91d",
    },
    # Re-pinned when the Bellman steps' backward pass became a scan of plain dots in (C, N, H, W)
    # layout: the weight gradient is summed per step (float rounding), the forward is bitwise as before.
    "random-vin": {
        "state": "caaf5aeca103c72ed2748c33",
        "metrics": "6e1efbc4159c16966fbeec76",
        "evaluation": "5a49592d2db1461e0e07e382",
        "q_table": "61bf8b950f6ce9a7e0006c24",
    },
    # As pinned at a594b12, before the fused Bellman steps.
    "random-vin-reference": {
        "state": "3ea26ec9f79b8b4c1bbfb71b",
        "metrics": "2de0013d57ed6af0725f4eb5",
        "evaluation": "5a49592d2db1461e0e07e382",
        "q_table": "289fa5b8709b402fce411d96",
    },
}

# Recorded on the AMD EPYC (AVX2, no AVX-512) at ff63980 and at 8cce525, equal; the evaluation
# digests (integers: success, path lengths) equal the original CPU's, the floats do not.
PINNED_EPYC_AVX2 = {
    "paper": {
        "state": "14e2077a485048bacc237914",
        "metrics": "0a0d9825438b0000fef7dfe1",
        "evaluation": "dd819312e57d7a830b543e0d",
        "q_table": "34a9dcfc46f7dfa5891755fb",
    },
    # Re-pinned when the dueling head's mean and its backward sums became adds
    # (``heads._dueling_combine``; float rounding: the evaluation digest held).
    "default-batched-lr": {
        "state": "55fff0230c00e89c86ea54c2",
        "metrics": "5e2a0d207dbe095db4176f9f",
        "evaluation": "3e127ec1e564b1423efe4287",
        "q_table": "80e4abff6430ba332b7b94d2",
    },
    # As pinned before: ``jnp.mean`` and autodiff (``$JAXPLAN_PLAIN_DUELING``).
    "default-batched-lr-plain-dueling": {
        "state": "20f4d766c9aa4b4a56687da9",
        "metrics": "0ab184cfe2a8863235cbbf87",
        "evaluation": "3e127ec1e564b1423efe4287",
        "q_table": "37ef2372f742ed477b4e9647",
    },
    "random-vin": {
        "state": "541a3907ed865ae14cbfa77f",
        "metrics": "7b866f7f8a2be75a1e3df07c",
        "evaluation": "5a49592d2db1461e0e07e382",
        "q_table": "914aa11c1122cbe62e196ea7",
    },
    "random-vin-reference": {
        "state": "bdbaa2567335952d3f123468",
        "metrics": "4b1b7ab4903011338b618e3d",
        "evaluation": "5a49592d2db1461e0e07e382",
        "q_table": "ac8a8f54ff417cd7443b3a32",
    },
}
# Recorded on an AMD EPYC with AVX-512 (met 2026-12-24) at 4c3e842, the last landed commit, and
# at the commit that added PQN, equal. Its value iteration network's digests are the original
# CPU's; the paper case's evaluation and Q table the AVX2 EPYC's; the rest its own.
PINNED_EPYC_AVX512 = {
    "paper": {
        "state": "14e2077a485048bacc237914",
        "metrics": "a213665eb3d39b7f92a7126a",
        "evaluation": "dd819312e57d7a830b543e0d",
        "q_table": "34a9dcfc46f7dfa5891755fb",
    },
    "default-batched-lr": {
        "state": "43b40759c989cc7e362496c1",
        "metrics": "ea949e63aecf4999ad56c440",
        "evaluation": "3e127ec1e564b1423efe4287",
        "q_table": "427410a9b0daa49bb9ec2161",
    },
    "default-batched-lr-plain-dueling": {
        "state": "7e69903cda9b1afecf8a9231",
        "metrics": "a577223f88322af939a435a2",
        "evaluation": "3e127ec1e564b1423efe4287",
        "q_table": "73518ee80ca202a62651b0ff",
    },
    "random-vin": PINNED_ORIGINAL["random-vin"],
    "random-vin-reference": PINNED_ORIGINAL["random-vin-reference"],
}
PINNED = {"epyc-avx2": PINNED_EPYC_AVX2, "epyc-avx512": PINNED_EPYC_AVX512}.get(CPU_KIND, PINNED_ORIGINAL)


@pytest.fixture(autouse=True)
def xla_defaults(monkeypatch):
    """Every case as pinned: compiled with XLA's default options. Since the pins, programs of
    small networks (the paper preset, small Q tables) compile with XLA:CPU's elemental emitters
    (``programs.ELEMENTAL_EMITTERS``), which round the paper case's ``bias_mean`` metric
    differently (1e-7) and change nothing else; ``test_programs.py`` checks that against these
    programs. The switch reaches the CLI and comparison subprocesses through the environment."""
    from jaxplan.training.programs import XLA_DEFAULTS_ENV

    monkeypatch.setenv(XLA_DEFAULTS_ENV, "1")


@pytest.fixture
def vin_reference(monkeypatch):
    """The value iteration network's plain reference steps, for this test only."""
    from jaxplan.agents.networks import VIN_REFERENCE_ENV
    from jaxplan.training import loop, programs

    def forget():  # the network is made (and the switch read) once per config, its programs kept
        loop.parts.cache_clear()
        programs.clear()

    monkeypatch.setenv(VIN_REFERENCE_ENV, "1")
    forget()
    yield
    forget()


@pytest.fixture
def plain_dueling(monkeypatch):
    """The dueling head's reference (``jnp.mean`` and autodiff), for this test only."""
    from jaxplan.agents.networks import PLAIN_DUELING_ENV
    from jaxplan.training import loop, programs

    def forget():  # the switch is read when a network is traced: no trace may be reused across it
        loop.parts.cache_clear()
        programs.clear()
        jax.clear_caches()

    monkeypatch.setenv(PLAIN_DUELING_ENV, "1")
    forget()
    yield
    forget()


@pytest.mark.parametrize("name", list(CASES))
def test_train_reproduces_the_pinned_digests(name):
    if PINNED[name] is None:
        pytest.skip(f"{name}: not re-pinned on this CPU kind since its program changed (see PINNED_ORIGINAL)")
    assert result_digests(CASES[name]()) == PINNED[name]


def test_the_vin_reference_switch_reproduces_the_old_program_bitwise(vin_reference):
    assert result_digests(CASES["random-vin"]()) == PINNED["random-vin-reference"]


def test_the_plain_dueling_switch_reproduces_the_old_program_bitwise(plain_dueling):
    assert result_digests(CASES["default-batched-lr"]()) == PINNED["default-batched-lr-plain-dueling"]


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jaxplan.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def _summary_digest(stdout: str) -> str:
    """The summary without its wall time (``, 12.3 s)``), the run folder's lines and the lines
    added since it was pinned (when seeds were solved, an early stop, divergence)."""
    import re

    lines = [re.sub(r", [0-9.]+ s\)$", ")", line) for line in stdout.splitlines() if "saved" not in line]
    added = ("next:", "solved", "stopped early", "diverged:")
    lines = [line for line in lines if not line.strip().startswith(added)]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:24]


# The chunked CLI run equals the one-shot ``jaxplan.train`` run of the same config bitwise.
PINNED_CLI = {
    "state": PINNED["paper"]["state"],
    "metrics": PINNED["paper"]["metrics"],
    "summary": "56f2f1c923a6e4876e4d1ad7",  # the same on both CPU kinds
}


@pytest.mark.slow
def test_cli_train_reproduces_the_pinned_digests(tmp_path):
    from jaxplan.training.checkpoint import load_run

    out = tmp_path / "run"
    proc = _cli(
        "train",
        "-a",
        "dqn",
        "-p",
        "paper",
        "-m",
        "tutorial-4x4",
        "--set",
        "total_steps=1400",
        "log_every=200",
        "--seeds",
        "3",
        "--chunk-rows",
        "2",
        "--out",
        str(out),
        "-q",
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    run = load_run(out)
    got = {
        "state": digest(run.state),
        "metrics": digest(run.metrics._asdict()),
        "summary": _summary_digest(proc.stdout),
    }
    assert got == PINNED_CLI


# The paper preset's part of results.json, with the config fields added since (exploring_starts,
# False there; keep_best and lr_decay_to, see ``_compare_quick``) dropped: pinned at a594b12 (its
# whole results.json gave 69a9dc70fb61324c5f432a5d); ``$JAXPLAN_PLAIN_DUELING`` reproduces it.
PINNED_COMPARE_PAPER = {"epyc-avx2": "6a102398e37da38a94f8191c", "epyc-avx512": "b395bae8cdccf582fda7efb6"}.get(
    CPU_KIND, "53d5585b74e26dabdc4ebb9d"
)
# Re-pinned (on epyc-avx2, recorded on epyc-avx512; None: not on the original kind) when the dueling
# head's mean became adds (``heads._dueling_combine``, float rounding). The whole was re-pinned
# before that when the default preset gained exploring starts and its map budget, and when
# keep_best's row score gained the rate of optimal walks from every free cell. (The whole under the
# plain-dueling switch, 225de59b65db516a2f1d4556, is no longer run: its default-preset part is the
# dueling trainer the train-level plain-dueling pin covers.)
PINNED_COMPARE_PAPER_ADDS = {"epyc-avx2": "b469f42ad42d499a24a7ed4e", "epyc-avx512": "21b8ed4c170bf7c48423aafc"}.get(
    CPU_KIND
)
PINNED_COMPARE_ADDS = {"epyc-avx2": "930989d4eb360d353e4c1072", "epyc-avx512": "61963e16bbf011a70137e208"}.get(CPU_KIND)


COMPONENTS_OFF = {
    "n_step": 1,
    "prioritized": False,
    "priority_alpha": 0.6,
    "priority_beta": 0.4,
    "distributional": False,
    "num_atoms": 51,
    "v_min": -1.0,
    "v_max": 1.0,
    "noisy": False,
    "noisy_sigma": 0.5,
    "pqn": False,
    "num_envs": 1,
    "rollout_steps": 10,
    "epochs": 4,
    "minibatches": 4,
    "q_lambda": 0.65,
    "layer_norm": False,
    # issue 38's plan options (the value propagation network's; compare trains none)
    "plan_scale_free": False,
    "plan_goal_gate": False,
    "plan_wall_gate": False,
    "plan_fixed_point": False,
}


@pytest.fixture(scope="session")
def compare_cache(tmp_path_factory):
    """The two pinned comparisons' own compilation cache, empty at the start of each session:
    the second run compiles only what the first did not (the dueling switch's programs), and no
    executable comes from another test's process or an earlier session."""
    return tmp_path_factory.mktemp("pinned-compare-cache")


def _compare_quick(tmp_path, cache, *args: str) -> dict:
    """``compare.py --quick --full-budget`` in a fresh process (every run trains its budget, in
    one program, as when the digests were pinned), compiled into ``cache``: its results.json
    presets, with the config fields and keys added since dropped (keep_best, on in the default
    preset's DQNs; lr_decay_to, 1; n_step, 1; prioritized and its exponents, off; the env steps
    each run trained, its whole budget here)."""
    out = tmp_path / "compare"
    proc = subprocess.run(
        [sys.executable, str(REPO / "experiments" / "compare.py"), "--quick", "--full-budget"]
        + ["--cache-dir", str(cache)]
        + ["--out", str(out), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((out / "results.json").read_text())
    for name, preset_doc in doc["presets"].items():
        for alg, config in preset_doc["configs"].items():
            assert config.pop("keep_best") is (name == "default" and alg != "tabular"), (name, alg)
            assert config.pop("lr_decay_to") == 1.0
            for field, off in COMPONENTS_OFF.items():  # issue 37's components, each off by default
                assert config.pop(field) == off, (name, alg, field)
            assert preset_doc["algorithms"][alg].pop("steps_run") == config["total_steps"]
    return doc["presets"]


def _paper_digest(presets: dict) -> str:
    paper = presets["paper"]
    for config in paper["configs"].values():
        assert config.pop("exploring_starts") is False
    return hashlib.sha256(json.dumps(paper, sort_keys=True).encode()).hexdigest()[:24]


@pytest.mark.slow
@pytest.mark.xdist_group("pinned-compare")  # one worker, one cache (``compare_cache``)
def test_compare_quick_reproduces_the_pinned_numbers(tmp_path, compare_cache):
    if PINNED_COMPARE_PAPER_ADDS is None:
        pytest.skip("not re-pinned on this CPU kind since the dueling head became adds")
    presets = _compare_quick(tmp_path, compare_cache)
    whole = json.dumps(presets, sort_keys=True)
    assert _paper_digest(presets) == PINNED_COMPARE_PAPER_ADDS, "the paper preset's results changed"
    assert hashlib.sha256(whole.encode()).hexdigest()[:24] == PINNED_COMPARE_ADDS


@pytest.mark.slow
@pytest.mark.xdist_group("pinned-compare")  # one worker, one cache (``compare_cache``)
def test_compare_quick_with_the_plain_dueling_switch_reproduces_the_paper_presets_old_numbers(
    tmp_path, monkeypatch, compare_cache
):
    """The paper preset's part as pinned at a594b12, before the dueling head became adds; the
    default preset's dueling trainers under the switch are pinned by
    ``test_the_plain_dueling_switch_reproduces_the_old_program_bitwise``."""
    from jaxplan.agents.networks import PLAIN_DUELING_ENV

    monkeypatch.setenv(PLAIN_DUELING_ENV, "1")  # reaches the comparison's process
    assert _paper_digest(_compare_quick(tmp_path, compare_cache, "--preset", "paper")) == PINNED_COMPARE_PAPER
