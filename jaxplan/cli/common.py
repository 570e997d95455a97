"""What every ``jaxplan`` command shares: the program name, the one-line user error, the config
built from the command's flags; argparse's value types come from ``jaxplan.experiments.args``
(``positive_int``, ``integer``, still importable from here)."""

from __future__ import annotations

from jaxplan.errors import UsageError, one_line
from jaxplan.experiments.args import integer, positive_int  # noqa: F401 (re-exported)

PROG = "jaxplan"


class CLIError(UsageError):
    """A one-line user error (exit status ``code``)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(one_line(message))
        self.code = code


def build_config(algorithm=None, preset_name=None, map_name=None, config_file=None, sets=None):
    """``jaxplan.config_io.build`` with its errors as one-line ``CLIError``s."""
    from jaxplan.config_io import build

    try:
        return build(algorithm, preset_name, map_name, config_file, sets)
    except (ValueError, TypeError) as e:
        raise CLIError(str(e)) from None


def map_label(config) -> str:
    """The map's name (preset or random-HxW), or ``custom`` for an ASCII map."""
    return config.map if "\n" not in config.map.strip() else "custom"
