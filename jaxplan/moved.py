"""Public names that moved since 0.1.0, kept working under their old names with a warning.

``import jaxplan`` installs a finder for the old module paths (``MOVED_MODULES``): importing one
gives the module now at the new path and a ``DeprecationWarning`` naming it. Names that moved
out of a package that still exists (``MOVED_NAMES``) are served by that package's
``__getattr__`` through ``moved_name``, and so are names renamed in their own module
(``RENAMED_NAMES``). The old names go in 0.3.0 (see CHANGELOG.md).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from typing import Any

REMOVED_IN = "0.3.0"

# old module path -> where it lives now
MOVED_MODULES = {
    "jaxplan.agents.config": "jaxplan.config",
    "jaxplan.checkpoint": "jaxplan.training.checkpoint",
    "jaxplan.distributed": "jaxplan.training.distributed",
    "jaxplan.files": "jaxplan.training.files",
    "jaxplan.runtime": "jaxplan.training.runtime",
    "jaxplan.trainer": "jaxplan.training",
    "jaxplan.plotting": "jaxplan.report.plotting",
    "jaxplan.render": "jaxplan.report.render",
    "jaxplan.stats": "jaxplan.report.stats",
    "jaxplan.viewer": "jaxplan.report.viewer",
    "jaxplan.sweep": "jaxplan.experiments.sweep",
    "jaxplan.budget": "jaxplan.presets",
    "jaxplan.generalize": "jaxplan.experiments.generalize",
}

# package -> {old attribute: module that holds it now}
MOVED_NAMES = {
    "jaxplan.config": {
        "PRESETS": "jaxplan.presets",
        "preset": "jaxplan.presets",
        "fit_total_steps": "jaxplan.presets",
        "build": "jaxplan.config_io",
        "check_field": "jaxplan.config_io",
        "coerce": "jaxplan.config_io",
        "parse_sets": "jaxplan.config_io",
        "read_table": "jaxplan.config_io",
    },
    "jaxplan.agents": {
        "ALGORITHMS": "jaxplan.config",
        "PRESETS": "jaxplan.presets",
        "Config": "jaxplan.config",
        "HyperParams": "jaxplan.config",
        "preset": "jaxplan.presets",
    },
}

# module -> {old attribute: its new name in the same module}
RENAMED_NAMES = {
    # 0.2.0: each ``evaluate*`` says what it takes
    "jaxplan.training": {
        "evaluate": "evaluate_seeds",
        "evaluate_maps": "evaluate_params_on_maps",
        "evaluate_on_maps": "score_seeds_on_maps",
    },
    "jaxplan.training.loop": {
        "evaluate": "evaluate_state",
        "evaluate_maps": "evaluate_params_on_maps",
    },
    "jaxplan.training.evaluation": {
        "evaluate": "evaluate_seeds",
        "evaluate_on_maps": "score_seeds_on_maps",
        "evaluate_own_maps": "score_seeds_on_own_maps",
    },
}


def _warn(old: str, new: str, stacklevel: int) -> None:
    message = f"{old} moved to {new}; import it from there ({old} goes in {REMOVED_IN})"
    warnings.warn(message, DeprecationWarning, stacklevel=stacklevel)


def moved_name(package: str, name: str) -> Any:
    """``package``'s moved or renamed attribute ``name`` (with a warning naming where it is now);
    ``AttributeError`` if it never was one."""
    where = MOVED_NAMES.get(package, {}).get(name)
    if where is not None:
        _warn(f"{package}.{name}", f"{where}.{name}", stacklevel=4)  # the caller of the package's __getattr__
        return getattr(importlib.import_module(where), name)
    new = RENAMED_NAMES.get(package, {}).get(name)
    if new is not None:
        old = f"{package}.{name}"
        message = f"{old} is renamed {package}.{new}; use the new name ({old} goes in {REMOVED_IN})"
        warnings.warn(message, DeprecationWarning, stacklevel=3)  # the caller of the package's __getattr__
        return getattr(importlib.import_module(package), new)
    raise AttributeError(f"module {package!r} has no attribute {name!r}")


class _Alias(importlib.abc.Loader):
    def create_module(self, spec):
        new = MOVED_MODULES[spec.name]
        _warn(spec.name, new, stacklevel=3)  # the import statement (importlib's own frames are skipped)
        return importlib.import_module(new)

    def exec_module(self, module) -> None:
        pass  # the module at the new path is already executed


class MovedFinder(importlib.abc.MetaPathFinder):
    """Finds the old module paths of ``MOVED_MODULES``."""

    def find_spec(self, fullname, path, target=None):
        if fullname not in MOVED_MODULES:
            return None
        return importlib.util.spec_from_loader(fullname, _Alias())


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, MovedFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedFinder())
