"""What no run can use is refused before anything compiles: int32 bounds, finite floats in range,
the suggested fixes themselves accepted, map files read or refused by name, and runs too large for
the machine's memory."""

import functools
import math
import re

import jax
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxplan import cli
from jaxplan.config import MAX_ATOMS, MAX_COUNT, MAX_N_STEP, Config, field_names
from jaxplan.config_io import build
from jaxplan.env import get_map, read_map_spec
from jaxplan.errors import UsageError
from jaxplan.training import driver, loop, memory

INT_FIELDS = [f for f in field_names() if type(getattr(Config(), f)) is int and f != "max_steps"]

# "fix: lr=1e-3", "fix: e.g. hidden=64,64" and the parser's "e.g. total_steps=1000"
FIX = re.compile(r"(?:fix: (?:e\.g\. )?|; e\.g\. )(\w+)=([^\s;|]+)")


def _problems(sets: list[str], algorithm: str | None = None, map_name: str | None = None) -> list[str] | None:
    """The problems ``build`` reports for ``sets`` on the default preset (None: it builds)."""
    try:
        build(algorithm, map_name=map_name, sets=sets)
    except ValueError as e:
        return [line.strip().removeprefix("- ") for line in str(e).splitlines() if not line.endswith("problems:")]
    return None


@pytest.mark.parametrize("field", INT_FIELDS)
def test_every_integer_field_fits_int32(field):
    """Each integer field takes its largest int32 value's neighbour as an error naming the bound
    (int32's, or the field's own when tighter: ``n_step``'s, ``num_atoms``'), whose suggested fix is accepted."""
    bound = {"n_step": MAX_N_STEP, "num_atoms": MAX_ATOMS}.get(field, MAX_COUNT)
    problems = _problems([f"{field}={MAX_COUNT + 1}"])
    assert problems and any(p.startswith(f"{field}: {MAX_COUNT + 1}") and str(bound) in p for p in problems)
    fixed = dict(FIX.findall(next(p for p in problems if p.startswith(field))))
    assert not any(p.startswith(f"{field}:") for p in _problems([f"{field}={fixed[field]}"]) or [])


@pytest.mark.parametrize(
    "item", ["learning_starts=2147483648", "buffer_size=2147483648", "hidden=2147483648", "eps_decay_steps=2147483648"]
)
def test_the_reported_overflows_are_refused(item):
    assert _problems([item])


@pytest.mark.parametrize("item", ["wall_density=nan", "hazard_density=inf", "wall_density=-0.1", "num_eval_maps=0"])
def test_fields_of_random_maps_are_checked_on_fixed_maps_too(item):
    """Unused on a fixed map, still a value no run could use."""
    (problem,) = _problems([item])
    assert problem.startswith(item.split("=")[0])


def test_a_huge_budget_suggests_one_that_is_accepted():
    """The reported case: total_steps=99999999999999 (and one just past the rows) name a fix that builds."""
    for steps in (99_999_999_999_999, MAX_COUNT, MAX_COUNT - 10):
        problems = _problems([f"total_steps={steps}"])
        (fix,) = [v for p in problems for k, v in FIX.findall(p) if k == "total_steps"]
        assert _problems([f"total_steps={fix}"]) is None, (steps, fix)


def _walk_fixes(sets: dict[str, str], *where, rounds: int = 10) -> list[str] | None:
    """Apply every suggested fix, round after round; the problems left (None: it builds)."""
    for _ in range(rounds):
        problems = _problems([f"{k}={v}" for k, v in sets.items()], *where)
        if problems is None:
            return None
        fixes = {k: v for p in problems for k, v in FIX.findall(p)}
        if not fixes:
            return problems
        sets = {**sets, **fixes}
    return _problems([f"{k}={v}" for k, v in sets.items()], *where)


NUMBERS = st.sampled_from(
    ["0", "-1", "1", "3", "64", "1e9", "2147483647", "2147483648", "99999999999999", "0.5", "nan", "inf", "-inf"]
)
TEXT = st.sampled_from(["abc", "", "64,64", "true", "1e-3", "paper-5x5", "random-8x8", "S.G"])
FIELDS = st.sampled_from([f for f in field_names() if f not in ("algorithm", "map", "network", "obs_mode")])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.dictionaries(FIELDS, st.one_of(NUMBERS, TEXT), min_size=1, max_size=4),
    st.sampled_from([None, "dqn", "tabular"]),
    st.sampled_from([None, "maze-10x10", "random-8x8"]),
)
def test_random_sets_build_or_give_one_clean_error_whose_fixes_lead_to_a_config(sets, algorithm, map_name):
    """Any --set combination either builds or raises one ValueError of 'field: ...' lines (no other
    exception); following the suggested fixes builds a config, or leaves problems with no fix."""
    problems = _problems([f"{k}={v}" for k, v in sets.items()], algorithm, map_name)
    if problems is None:
        return
    assert all(re.match(r"[\w-]+: ", p) for p in problems), problems
    left = _walk_fixes(sets, algorithm, map_name)
    assert left is None or not any(FIX.search(p) for p in left), left


# --------------------------------------------------------------------------- map files


def test_a_map_file_is_read_by_path_relative_or_absolute(tmp_path, monkeypatch):
    text = "S..#\n.#..\n...G\n"
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "mine.txt").write_text(text)
    monkeypatch.chdir(tmp_path)
    for spec in ("maps/mine.txt", str(tmp_path / "maps" / "mine.txt")):
        assert build(map_name=spec).map == text
        assert build(sets=[f"map={spec}"]).map == text
    assert get_map(read_map_spec("maps/mine.txt")).shape == (3, 4)
    assert read_map_spec("paper-5x5") == "paper-5x5" and read_map_spec("random-8x8") == "random-8x8"
    assert read_map_spec("S.G") == "S.G"


def test_a_config_file_names_its_map_relative_to_its_own_folder(tmp_path, monkeypatch):
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "mine.map").write_text("S.#\n..G\n")
    (tmp_path / "exp" / "run.toml").write_text('map = "mine.map"\nlr = 1e-3\n')
    monkeypatch.chdir("/")
    config = build(config_file=tmp_path / "exp" / "run.toml")
    assert config.map == "S.#\n..G\n" and config.lr == 1e-3


@pytest.mark.parametrize("name", ["missing.txt", "no/such/map", "empty.txt", "folder.txt"])
def test_a_missing_or_unreadable_map_file_is_one_line_naming_it(tmp_path, monkeypatch, capsys, name):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty.txt").write_text("\n")
    (tmp_path / "folder.txt").mkdir()
    with pytest.raises(ValueError, match=rf"^map: '{re.escape(name)}'"):
        read_map_spec(name)
    assert cli.main(["train", "-m", name, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxplan: error: map:") and "\n" not in err
    assert not (tmp_path / "run").exists()


def test_a_path_given_as_a_map_in_python_says_how_to_read_it(tmp_path):
    f = tmp_path / "mine.txt"
    f.write_text("S.G\n")
    with pytest.raises(ValueError, match="names a file.*read_map_spec"):
        Config(map=str(f))


# --------------------------------------------------------------------------- memory


@pytest.mark.parametrize(
    "overrides",
    [
        dict(),
        dict(map="maze-10x10", algorithm="dueling"),
        dict(map="random-8x8", network="mvprop", obs_mode="grid", buffer_size=2000),
    ],
)
def test_the_memory_estimate_covers_the_carry(overrides):
    """The estimate without its batch part is at least the carry's exact bytes (shapes from
    ``jax.eval_shape`` of ``loop.init``) and at most 1.5x of them."""
    algorithm = overrides.pop("algorithm", "dqn")
    config = build(algorithm, sets=[f"{k}={v}" for k, v in overrides.items()])
    hp, ep = loop.batch_inputs(config, 2, None, None)
    shapes = jax.eval_shape(jax.vmap(functools.partial(loop.init, config)), loop.seed_keys(0, 2), hp, ep)
    exact = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes)) / 2
    parts = memory.bytes_per_seed(config)
    carry = parts["replay"] + parts["params"] + parts["maps"]
    assert exact <= carry <= 1.5 * exact, (exact, parts)


def test_a_run_too_large_for_the_machine_is_refused_with_a_fix_that_fits(tmp_path, capsys):
    config = build("dqn", sets=["buffer_size=100000000"])  # 20 GB of replay per seed
    per_seed = sum(memory.bytes_per_seed(config).values())
    (problem,) = memory.memory_problems(config, 8, jax.devices(), available=3 * per_seed)
    assert problem.startswith("memory: about") and "fix: at most 3 seeds (--seeds 3)" in problem
    (problem,) = memory.memory_problems(config, 8, jax.devices(), available=per_seed // 2)
    slots = int(re.search(r"buffer_size=(\d+)", problem).group(1))
    smaller = config.replace(buffer_size=slots)
    assert not memory.memory_problems(smaller, 8, jax.devices(), available=per_seed // 2)
    assert memory.memory_problems(config, 1, jax.devices(), available=per_seed) == []
    if memory.machine_bytes(jax.devices()) < 8 * per_seed:  # this machine: refused before any folder exists
        with pytest.raises(UsageError, match="^memory: "):
            driver.check_fits(config, 8)
        assert cli.main(["train", "-a", "dqn", "--set", "buffer_size=100000000", "--out", str(tmp_path / "r")]) == 2
        assert capsys.readouterr().err.startswith("jaxplan: error: memory: about")
        assert not (tmp_path / "r").exists()


def test_max_count_is_int32():
    assert MAX_COUNT == 2**31 - 1 == int(jax.numpy.iinfo(jax.numpy.int32).max)
    assert math.log2(MAX_COUNT + 1) == 31
