"""A ``Config`` from what a user gives: ``KEY=VALUE`` text from a command line, JSON or TOML files
(or a run's ``config.json``), map files, on top of a preset (``build``)."""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import json
import math
import os
import re
from pathlib import Path
from typing import Any

from jaxplan.config import Config, field_names
from jaxplan.env.maps import read_map_spec
from jaxplan.presets import preset

__all__ = ["build", "check_field", "coerce", "parse_sets", "read_table"]


def check_field(name: str) -> None:
    """A ``ValueError`` naming ``name`` (and the closest field) unless it is a config field."""
    names = field_names()
    if name not in names:
        close = difflib.get_close_matches(name, names, n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ValueError(f"{name}: unknown config key{hint} (keys: {', '.join(names)})")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def coerce(name: str, value: Any) -> Any:
    """``value`` as the type of config field ``name``: a string from a command line (``1e4``,
    ``10_000``, ``3e-4``, ``true``, ``64,64``, ``64x64``, ``[64, 64]``, ``none``) or a number, bool,
    list or string from a JSON / TOML file. A ``ValueError`` names the field, the value, the rule
    and an example otherwise (field values are validated later, by ``Config``)."""
    check_field(name)
    default = next(f.default for f in dataclasses.fields(Config) if f.name == name)
    text = value.strip().replace("_", "") if isinstance(value, str) else None  # 10_000 reads as 10000
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if text is not None and text.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return text.lower() in ("1", "true", "yes", "on")
        raise ValueError(f"{name}: {value!r} is not a boolean; rule: true or false")
    if isinstance(default, int):
        number = value
        if text is not None:
            with contextlib.suppress(ValueError):
                number = float(text)
            with contextlib.suppress(ValueError):
                number = int(text)
        if _is_int(number):
            return number
        if isinstance(number, float) and math.isfinite(number) and number.is_integer():
            return int(number)
        example = int(number) if isinstance(number, float) and math.isfinite(number) else 1000
        raise ValueError(f"{name}: {value!r} is not an integer; e.g. {name}={example}")
    if isinstance(default, float):
        if _is_int(value) or isinstance(value, float):
            return float(value)
        if text is not None:
            with contextlib.suppress(ValueError):
                return float(text)
        raise ValueError(f"{name}: {value!r} is not a number; e.g. {name}=3e-4")
    if isinstance(default, tuple):
        if _is_int(value):
            return (value,)
        if isinstance(value, (list, tuple)) and all(_is_int(v) for v in value):
            return tuple(value)
        if text is not None:
            inner = text.strip("()[] ")
            if inner.lower() in ("", "none"):
                return ()
            with contextlib.suppress(ValueError):
                return tuple(int(part) for part in re.split(r"[x,\s]+", inner) if part)
        raise ValueError(f"{name}: {value!r} is not a list of integers; e.g. {name}=64,64")
    if isinstance(value, str):
        return value
    raise ValueError(f"{name}: {value!r} is not a string; e.g. {name}={default}")


def read_table(path: str | os.PathLike, what: str) -> dict:
    """The object in a ``.json`` or ``.toml`` file; a one-line ``ValueError`` starting with
    ``what:`` when it cannot be read, does not parse or is not an object."""
    path = Path(path)
    kind = {".json": "JSON", ".toml": "TOML"}.get(path.suffix.lower())
    if kind is None:
        raise ValueError(f"{what}: {path.name!r}; rule: a .toml or .json file")
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{what}: cannot read {str(path)!r} ({e.strerror or e})") from None
    try:
        if kind == "TOML":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                raise ValueError(f"{what}: TOML needs Python 3.11+ (tomllib); fix: use a JSON file") from None
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except ValueError as e:
        if str(e).startswith(f"{what}:"):
            raise
        raise ValueError(f"{what}: {str(path)!r} is not valid {kind} ({e})".replace("\n", " ")) from None
    if not isinstance(data, dict):
        raise ValueError(f"{what}: {str(path)!r} must hold a table/object at the top level")
    return data


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``['lr=3e-4', 'hidden=64,64']`` -> typed overrides (``coerce``); a ``ValueError`` otherwise."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise ValueError(f"--set: {item!r} is not key=value; e.g. --set lr=3e-4")
        out[key] = coerce(key, text)
    return out


def build(
    algorithm: str | None = None,
    preset_name: str | None = None,
    map_name: str | None = None,
    config_file: str | os.PathLike | None = None,
    sets: list[str] | None = None,
) -> Config:
    """A ``Config`` from what a user gives: the preset (default ``default``) for the algorithm
    (default the file's, else ``double_dueling``; ``dueling`` with the ``pqn`` preset), then the
    fields of ``config_file`` (JSON or TOML, or a run's ``config.json``), then ``map_name``, then
    the ``KEY=VALUE`` items of ``sets``.
    A map that names a file (``env.maps.read_map_spec``) is that file's ASCII text; in a config
    file, relative to the file's folder."""
    data = read_table(config_file, "config") if config_file else {}
    if isinstance(data.get("config"), dict):  # a run's config.json
        data = data["config"]
    fields = {key: coerce(key, value) for key, value in data.items()}
    if "map" in fields:  # a map file named in a config file: relative to that file's folder
        fields["map"] = read_map_spec(fields["map"], base=Path(config_file).parent)  # type: ignore[arg-type]
    file_algorithm = fields.pop("algorithm", None)
    if map_name is not None:
        fields["map"] = read_map_spec(map_name)
    sets_fields = parse_sets(sets or [])
    if "map" in sets_fields:
        sets_fields["map"] = read_map_spec(sets_fields["map"])
    fields.update(sets_fields)
    # The improved DQN by default; with PQN its dueling head alone (PQN has no target net for Double).
    default_algorithm = "dueling" if preset_name == "pqn" else "double_dueling"
    algorithm = fields.pop("algorithm", None) or algorithm or file_algorithm or default_algorithm
    return preset(algorithm, preset_name or "default", **fields)
