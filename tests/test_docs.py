"""Every code block of the README, CONTRIBUTING.md and the docs runs: ``python`` blocks are
executed (a file's blocks in order, in one namespace, in an empty folder), and each command of a
``bash`` block goes through its parser and the validation a run would do first (``jaxplan``
commands, ``make`` targets with their ``ARGS``, the multi-process runner), so a documented
command that does not work fails here. A command whose comment says ``error:`` must be refused
with that message. Lines of other tools (``pip``, ``git``, ``tensorboard``, ``export``) are
skipped by name; anything else fails until this file says how to check it."""

import re
import shlex
from pathlib import Path

import pytest

from jaxplan import cli
from jaxplan.experiments import ablation, ablation_plan, bench, compare, generalize_setup, sweep_spec
from jaxplan.training import distributed, driver

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").rglob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```\s*$", re.S | re.M)
OTHER_TOOLS = ("pip", "git", "tensorboard", "export")
MY_MAP = "S..#\n.#..\n...G\n"  # the file the docs' `-m my-map.txt` reads

pytestmark = pytest.mark.xdist_group("docs")  # one worker: the blocks' programs are shared


def _blocks(page: Path, language: str) -> list[str]:
    return [m.group(2) for m in FENCE.finditer(page.read_text()) if m.group(1) == language]


def _commands(page: Path) -> list[tuple[list[str], str]]:
    """(argv, comment) of each command line of the page's bash blocks."""
    out = []
    for block in _blocks(page, "bash"):
        for line in block.splitlines():
            code, _, comment = line.partition("  #")
            code = code.strip().rstrip("&").strip()
            if code:
                out.append((shlex.split(code, comments=True), comment))
    return out


def _rel(page: Path) -> str:
    return str(page.relative_to(ROOT))


def test_every_page_closes_its_code_blocks():
    for page in PAGES:
        fences = [line for line in page.read_text().splitlines() if line.startswith("```")]
        assert len(fences) % 2 == 0, f"{_rel(page)}: an unclosed code block"


PYTHON_PAGES = [p for p in PAGES if _blocks(p, "python")]


@pytest.mark.parametrize("page", PYTHON_PAGES, ids=_rel)
def test_python_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    for i, block in enumerate(_blocks(page, "python")):
        exec(compile(block, f"{_rel(page)}[python block {i}]", "exec"), namespace)


def _make(target: str, args: list[str]) -> None:
    """``make TARGET ARGS="..."``: the target exists and its script takes the arguments."""
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(rf"^{re.escape(target)}:", makefile, re.M), f"make {target}: no such target"
    if target == "compare":
        compare.build_configs(compare.build_parser().parse_args(args))
    elif target == "ablation":
        ablation_plan.build_plan(ablation.build_parser().parse_args(args))
    elif target == "sweep":
        sweep_spec.parse_args(args)
    elif target == "suite":
        sweep_spec.parse_args(["--spec", str(ROOT / "experiments" / "suite.toml"), *args])
    elif target == "generalize":
        generalize_setup.parse_args(args)
    elif target == "bench":
        only = bench.build_parser().parse_args(args).only
        assert bench.chosen_workloads(only), f"make bench {args}: --only matches no workload"
    else:
        assert not args, f"make {target} takes no ARGS"


def _jaxplan(argv: list[str]) -> None:
    """A ``jaxplan`` command through its parser; ``train`` through the config and memory checks,
    the experiments through their own parsers."""
    if argv[0] in cli.EXPERIMENTS:
        _make(argv[0] if argv[0] != "sweep" else "sweep", argv[1:])
        return
    args = cli.build_parser().parse_args(argv)
    if args.command == "train":
        config = cli.build_config(args.algorithm, args.preset, args.map, args.config, args.set)
        driver.check_fits(config, args.seeds or 8)


def _check(argv: list[str]) -> None:
    env = {}
    while argv and re.match(r"^[A-Z_]+=", argv[0]):  # VAR=value prefixes
        key, _, value = argv.pop(0).partition("=")
        env[key] = value
    head = argv[0]
    if head == "jaxplan":
        _jaxplan(argv[1:])
    elif head == "make":
        target, *rest = argv[1:]
        args = shlex.split(rest[0].removeprefix("ARGS=")) if rest else []
        _make(target, args)
    elif head.endswith("python") and argv[1:3] == ["-m", "jaxplan.training.distributed"]:
        distributed.build_parser().parse_args(argv[3:])
    elif head.endswith("python") and argv[1:3] == ["-m", "pytest"]:
        assert (ROOT / argv[3].split("::")[0]).exists(), argv
    else:
        assert head in OTHER_TOOLS, f"{shlex.join(argv)}: tests/test_docs.py does not know how to check it"


COMMAND_PAGES = [p for p in PAGES if _commands(p)]


@pytest.mark.parametrize("page", COMMAND_PAGES, ids=_rel)
def test_shell_commands_parse_and_validate(page, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my-map.txt").write_text(MY_MAP)
    for argv, comment in _commands(page):
        expected = re.search(r"error: (\S+)", comment)
        where = f"{_rel(page)}: {shlex.join(argv)}"
        if expected is None:
            try:
                _check(list(argv))
            except SystemExit as e:  # argparse
                pytest.fail(f"{where}: refused ({capsys.readouterr().err.strip()}) [{e}]")
        else:
            with pytest.raises((ValueError, SystemExit)) as e:
                _check(list(argv))
            assert expected.group(1) in str(e.value), (where, str(e.value))
