"""The command-line helpers of every jaxplan command, once: the one-line-error parser, argparse
value types and the flags the experiments share.

A bad value reads ``argument --seeds: 0; rule: a positive integer`` (argparse names the flag,
the type says the value and the rule). ``jaxplan`` (``jaxplan.cli``) and every experiment
(``compare``, ``sweep``, ``generalize``) build their parsers from here. Only ``argparse`` and
``jaxplan.errors`` are imported, so ``jaxplan --help`` starts no JAX.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from jaxplan.errors import UsageError, one_line

__all__ = [
    "Parser",
    "add_device_flags",
    "add_jax_flags",
    "int_at_least",
    "integer",
    "names",
    "positive_int",
    "probability",
]


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def _int(text: str) -> int:
    """``text`` as an integer (``_`` between digits allowed), or an ``ArgumentTypeError``."""
    try:
        return int(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def integer(text: str) -> int:
    """An argparse type: any integer."""
    return _int(text)


def int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``lo`` (``lo=1``: a positive integer)."""
    rule = "a positive integer" if lo == 1 else f"an integer >= {lo}"

    def parse(text: str) -> int:
        value = _int(text)
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value}; rule: {rule}")
        return value

    parse.__name__ = f"integer >= {lo}"
    return parse


positive_int = int_at_least(1)
positive_int.__doc__ = "An argparse type: a positive integer."


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{value}; rule: a probability in [0, 1)")
    return value


def names(values, flag: str, allowed=None, aliases=None) -> tuple[str, ...]:
    """A list of names from a flag (``a,b`` or ``a b``) or a spec file (a list or a string), with
    ``aliases`` resolved; a ``UsageError`` for an empty list, a name twice or one not ``allowed``."""
    values = [values] if isinstance(values, str) else values
    if not isinstance(values, (list, tuple)) or not all(isinstance(v, str) for v in values):
        raise UsageError(f"{flag}: {values!r}; rule: a list of names")
    out = [(aliases or {}).get(p.strip(), p.strip()) for v in values for p in v.split(",") if p.strip()]
    if not out:
        raise UsageError(f"{flag}: empty; rule: at least one name")
    for name in out:
        if allowed is not None and name not in allowed:
            raise UsageError(f"{flag}: {name!r} is unknown; rule: a comma list among {', '.join(allowed)}")
        if out.count(name) > 1:
            raise UsageError(f"{flag}: {name!r} is listed twice")
    return tuple(out)


def add_device_flags(p: argparse.ArgumentParser, workers: int | None = None) -> None:
    """``--workers`` (default ``runtime.default_device_count()``: one CPU device per core),
    ``--cache-dir`` and ``--no-cache`` (the persistent compilation cache is on by default)."""
    if workers is None:
        from jaxplan.training.runtime import default_device_count  # only here: it imports jaxplan.training

        workers = default_device_count()
    p.add_argument(
        "--workers", type=positive_int, default=workers, help=f"CPU devices to use (default {workers}: one per core)"
    )
    p.add_argument("--cache-dir", default=None, help="JAX persistent compilation cache (default ~/.cache/jaxplan/xla)")
    p.add_argument("--no-cache", action="store_true", help="no persistent compilation cache (a cold run)")


def add_jax_flags(p: argparse.ArgumentParser, workers: int | None = None) -> None:
    """``add_device_flags`` and ``--logdir``, shared by the experiments."""
    add_device_flags(p, workers)
    p.add_argument("--logdir", default=None, help="also write TensorBoard event files and metrics.csv per run here")
