"""The ablation's plan: the one table of components, the variants it trains, and their configs
on every map, all validated before anything compiles. The run is ``jaxplan.experiments.ablation``.

A *component* is a name and the settings that turn it on (``COMPONENTS``): ``Config`` fields
(any field: ``{"n_step": 3}``, ``{"prioritized": True}``) or the two algorithm flags
(``ALGORITHM_FLAGS``: ``double`` and ``dueling``, which ``Config.algorithm`` spells as ``dqn``,
``double``, ``dueling`` or ``double_dueling``). Off, every component's fields take the
``Config`` defaults and its flags are false, so the baseline is plain DQN whatever the preset.

A *variant* is the set of components that are on. For components ``C`` the ablation trains DQN
(none on), DQN plus each component alone, all of ``C``, and all less each one; sets that coincide
(with two components, "all less one" is "DQN plus the other") are trained once. Each component's
effect is read twice, as "with it minus without it": added to DQN (``{c}`` against none) and
removed from the full combination (all against all less ``c``) (``effect_pairs``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from jaxplan.config import Config, field_names
from jaxplan.errors import UsageError, one_line
from jaxplan.experiments.compare_plan import LOG_EVERY, QUICK_LOG_EVERY, fit_steps, stop_rule, target_steps
from jaxplan.experiments.sweep_spec import MapSpec, parse_map
from jaxplan.presets import PRESETS, preset
from jaxplan.training.outcome import SolvedStop

# The components, in the order of every table: name -> the settings that turn it on. Adding one
# is one line here (a Config field that is off at its default); ``--components`` picks a subset.
COMPONENTS: dict[str, dict[str, Any]] = {
    "double": {"double": True},  # the Double DQN target (an algorithm flag, traced)
    "dueling": {"dueling": True},  # the Dueling head (an algorithm flag, static)
    "n_step": {"n_step": 3},  # 3-step returns (off: the one-step target)
    "prioritized": {"prioritized": True},  # proportional prioritized replay (off: uniform)
    "c51": {"distributional": True},  # the C51 head, 51 atoms on [-1, 1] (off: one Q per action)
    "noisy": {"noisy": True},  # factorised noisy layers in the head (off: plain dense layers)
}
ALGORITHM_FLAGS = ("double", "dueling")  # spelled by Config.algorithm, not fields of their own
BASELINE, FULL = "dqn", "all"  # the labels of no component and of every component

DEFAULT_MAPS = ("paper-5x5", "suite-8x8-0", "suite-12x12-0")  # the paper's map, the suite's first of 8x8 and 12x12
DEFAULT_PRESET = "default"
ABLATION_PRESETS = tuple(p for p in PRESETS if p != "pqn")  # the replay learners' presets
DEFAULT_SEEDS = 16
QUICK_SEEDS = 3


def algorithm(double: bool, dueling: bool) -> str:
    """``Config.algorithm`` of the two flags: ``dqn``, ``double``, ``dueling`` or ``double_dueling``."""
    return {(False, False): "dqn", (True, False): "double", (False, True): "dueling", (True, True): "double_dueling"}[
        (bool(double), bool(dueling))
    ]


_OFF = {f.name: f.default for f in dataclasses.fields(Config)}  # a component's fields when it is off


def table_problems(table: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Every way ``table`` (name -> settings) is not a table of components, as one-line
    'field: value; rule; fix' messages: a setting that is neither an algorithm flag nor a
    ``Config`` field, a flag not ``True``, a value equal to the field's off default (the
    component would change nothing), a field two components set."""
    problems: list[str] = []
    owner: dict[str, str] = {}
    fields = field_names()
    for name, settings in table.items():
        if not settings:
            problems.append(f"component {name}: no settings; rule: at least one field=value; fix: e.g. {{'n_step': 3}}")
        for key, value in settings.items():
            if key in ALGORITHM_FLAGS:
                if value is not True:
                    problems.append(
                        f"component {name}: {key}={value!r}; rule: an algorithm flag is True; fix: {key}=True"
                    )
            elif key == "algorithm":
                problems.append(
                    f"component {name}: sets algorithm; rule: the algorithm is made of the flags"
                    f" {', '.join(ALGORITHM_FLAGS)}; fix: e.g. {{'double': True}}"
                )
            elif key not in fields:
                problems.append(
                    f"component {name}: {key!r} is not a Config field; rule: one of {', '.join(ALGORITHM_FLAGS)} or"
                    f" a field of jaxplan.config.Config ({', '.join(fields)}); fix: a field such as n_step"
                )
            elif value == _OFF[key] and type(value) is type(_OFF[key]):
                problems.append(
                    f"component {name}: {key}={value!r} is the field's default (off); rule: a component turns"
                    f" something on; fix: another value than {_OFF[key]!r}"
                )
            if key in owner:
                problems.append(f"component {name}: {key} is set by {owner[key]} too; rule: one component per field")
            owner.setdefault(key, name)
    return problems


def parse_components(text: str | None, table: Mapping[str, Mapping[str, Any]] = COMPONENTS) -> tuple[str, ...]:
    """``--components a,b`` as names of ``table`` in its order (``None``: all of them)."""
    if text is None:
        return tuple(table)
    names = [p.strip() for p in text.split(",") if p.strip()]
    if not names:
        raise UsageError(
            f"--components: empty; rule: a comma list among {', '.join(table)}; fix: --components double,n_step"
        )
    for name in names:
        if name not in table:
            raise UsageError(
                f"--components: {name!r} is unknown; rule: a comma list among {', '.join(table)};"
                f" fix: --components {','.join(table)}"
            )
        if names.count(name) > 1:
            raise UsageError(f"--components: {name!r} is listed twice; fix: list it once")
    return tuple(n for n in table if n in names)


# --------------------------------------------------------------------------- variants


def label(on: frozenset[str], components: tuple[str, ...]) -> str:
    """A variant's name: ``dqn``, ``all``, ``dqn+a+b`` or ``all-a``, whichever lists fewer components."""
    if not on:
        return BASELINE
    if on == frozenset(components):
        return FULL
    off = [c for c in components if c not in on]
    if len(off) < len(on):
        return FULL + "".join(f"-{c}" for c in off)
    return BASELINE + "".join(f"+{c}" for c in components if c in on)


def variants(components: tuple[str, ...]) -> list[frozenset[str]]:
    """The component sets to train, each once: none, each alone, all, all less each."""
    full = frozenset(components)
    wanted = [frozenset(), *(frozenset([c]) for c in components), full, *(full - {c} for c in components)]
    return list(dict.fromkeys(wanted))


@dataclasses.dataclass(frozen=True)
class Effect:
    """One reading of a component's effect: the variant with it against the one without."""

    component: str
    direction: str  # "added" (to DQN) or "removed" (from all)
    with_: frozenset[str]
    without: frozenset[str]


def effect_pairs(components: tuple[str, ...]) -> list[Effect]:
    """Per component: added to DQN, then removed from all (dropped when it is the same pair,
    i.e. with one component)."""
    full = frozenset(components)
    out: list[Effect] = []
    for c in components:
        added = Effect(c, "added", frozenset([c]), frozenset())
        removed = Effect(c, "removed", full, full - {c})
        out.append(added)
        if (removed.with_, removed.without) != (added.with_, added.without):
            out.append(removed)
    return out


def settings(on: frozenset[str], table: Mapping[str, Mapping[str, Any]]) -> tuple[str, dict[str, Any]]:
    """``(algorithm, fields)`` of a variant: the components in ``on`` on, every other one in
    ``table`` off (its fields at their ``Config`` defaults, its flags false)."""
    flags = dict.fromkeys(ALGORITHM_FLAGS, False)
    fields: dict[str, Any] = {}
    for name, values in table.items():
        for key, value in values.items():
            if key in ALGORITHM_FLAGS:
                flags[key] = flags[key] or name in on
            else:
                fields[key] = value if name in on else _OFF[key]
    return algorithm(flags["double"], flags["dueling"]), fields


# --------------------------------------------------------------------------- the plan


@dataclasses.dataclass
class Plan:
    """Everything the run trains, validated."""

    preset: str
    seeds: int
    components: tuple[str, ...]
    table: dict[str, dict[str, Any]]  # the selected components' settings
    maps: dict[str, MapSpec]  # label -> map
    variants: list[frozenset[str]]
    configs: dict[str, dict[str, Config]]  # map label -> variant label -> Config
    stop: SolvedStop | None  # the runs' stop rule (``compare_plan.stop_rule``)
    notes: list[str]

    def label(self, on: frozenset[str]) -> str:
        """The variant's name (``label``)."""
        return label(on, self.components)


def _map(name: str) -> MapSpec:
    spec = parse_map(name)
    if spec.kind == "random":
        raise UsageError(
            f"--maps: {name!r} is one random map per seed; rule: the ablation needs fixed maps (for V*, the BFS"
            " optimum and a shared budget); fix: a preset, a suite map such as suite-8x8-0, or a map file"
        )
    return spec


def build_plan(args, table: Mapping[str, Mapping[str, Any]] = COMPONENTS) -> Plan:
    """The plan of parsed flags (``ablation.build_parser``): every config built and validated,
    a ``UsageError`` (one line: field, value, rule, fix) for the first problem; nothing compiled."""
    problems = table_problems(table)
    if problems:
        raise UsageError(problems[0])
    if args.preset not in PRESETS:
        raise UsageError(f"--preset: {args.preset!r} is unknown; rule: one of {', '.join(ABLATION_PRESETS)}")
    if args.preset not in ABLATION_PRESETS:
        raise UsageError(
            f"--preset: {args.preset!r} with the ablation; rule: one of {', '.join(ABLATION_PRESETS)} (PQN has"
            " no replay buffer for n-step returns or prioritized replay, nor a target net for Double);"
            " fix: --preset default"
        )
    components = parse_components(args.components, table)
    chosen = {c: dict(table[c]) for c in components}
    names = [p.strip() for p in args.maps.split(",") if p.strip()] if args.maps else list(DEFAULT_MAPS)
    if not names or len(set(names)) != len(names):
        raise UsageError(
            f"--maps: {args.maps!r}; rule: a comma list of distinct maps; fix: --maps {','.join(DEFAULT_MAPS)}"
        )
    maps = {name: _map(name) for name in names}
    every = args.log_every if args.log_every is not None else (QUICK_LOG_EVERY if args.quick else LOG_EVERY)
    sets = variants(components)
    configs: dict[str, dict[str, Config]] = {}
    notes: list[str] = []
    for name, spec in maps.items():
        configs[name] = {}
        map_field = spec.label if spec.kind == "preset" else spec.ascii
        for on in sets:
            who = f"{name}/{label(on, components)}"
            alg, fields = settings(on, table)  # every component of the table off but those on
            try:
                cfg = preset(alg, args.preset, map=map_field, **fields)
                cfg, note = fit_steps(cfg, target_steps(cfg, args.steps, args.quick, every), every, who)
            except UsageError:
                raise
            except ValueError as e:
                raise UsageError(f"{who}: {one_line(e)}") from None
            if note and not on:  # every variant of a map rounds alike: one note per map
                notes.append(note)
            configs[name][label(on, components)] = cfg
    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else DEFAULT_SEEDS)
    stop = stop_rule(args.preset, BASELINE, args.full_budget)
    return Plan(args.preset, seeds, components, chosen, maps, sets, configs, stop, notes)
