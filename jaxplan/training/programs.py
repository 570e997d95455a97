"""The one cache of compiled programs: every jitted program in jaxplan (training, evaluation,
map generation, walks) is made once per key here and kept while it is among the most recently
used ``CACHE_SIZE``.

The XLA options a program is compiled with (``cpu_options``, ``ELEMENTAL_EMITTERS``,
``QUICK_LLVM``, ``XLA_DEFAULTS_ENV``) and the compiles of a block of code (``compile_events``)
live in ``jaxplan.training.xla``; they are imported here too, under their names of 0.2.0."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

# Their home of 0.2.0: callers and tests that read them here keep working.
from jaxplan.training.xla import (  # noqa: F401
    ELEMENTAL_EMITTERS,
    QUICK_LLVM,
    XLA_DEFAULTS_ENV,
    compile_events,
    cpu_options,
)

CACHE_SIZE = 32  # programs kept; the least recently used beyond this are dropped (and freed)

_PROGRAMS: OrderedDict[tuple, Callable] = OrderedDict()


def program(key: tuple, build: Callable[[], Callable]) -> Callable:
    """The program cached under ``key``, made by ``build()`` on first use (a jitted function:
    it compiles on its first call and keeps one executable per input shape)."""
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
    else:
        _PROGRAMS[key] = build()
        while len(_PROGRAMS) > CACHE_SIZE:
            _PROGRAMS.popitem(last=False)
    return _PROGRAMS[key]


def cached_keys() -> list[tuple]:
    """The keys of the programs held now, least recently used first."""
    return list(_PROGRAMS)


def clear() -> None:
    """Drop every cached program."""
    _PROGRAMS.clear()
