"""User-facing errors: one line naming the field, the value, the rule and a fix."""

from __future__ import annotations


class UsageError(ValueError):
    """A bad argument or setting: reported as one line on stderr, exit status 2."""


def one_line(message: BaseException | str) -> str:
    """A (maybe multi-problem) message on one line: its lines joined by `` | ``, without the
    ``N problems:`` header and the ``- `` bullets of ``jaxplan.env.maps.format_problems``."""
    text = str(message).strip() or (type(message).__name__ if isinstance(message, BaseException) else "")
    lines = [line.strip().removeprefix("- ").strip() for line in text.splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].endswith("problems:"):
        lines = lines[1:]
    return " | ".join(lines)
