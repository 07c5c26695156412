"""Errors that tell the user what is wrong and how to fix it.

Every message names the offending file, channel, key or row and says what to do.
The CLI catches :class:`ShiftlabError` and prints its message on one line.
"""

from __future__ import annotations

import difflib


class ShiftlabError(Exception):
    """Base class of every error shiftlab raises on purpose."""


class DataError(ShiftlabError, ValueError):
    """A data file or array is unusable (missing channel, bad timestamps, ...)."""


class ConfigError(ShiftlabError, ValueError):
    """A configuration file or option is invalid."""


class ModelError(ShiftlabError, ValueError):
    """A model, parameter or state name does not exist or is inconsistent."""


class SimulationError(ShiftlabError, RuntimeError):
    """A simulation diverged or left the model's valid region."""


def closest(name: str, choices) -> str | None:
    """The closest of ``choices`` to ``name`` (difflib, ratio >= 0.5), or None."""
    match = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.5)
    return match[0] if match else None


def suggest(name: str, choices) -> str:
    """Return ' (did you mean `x`?)' for the closest of `choices`, or ''."""
    match = closest(name, choices)
    return f" (did you mean `{match}`?)" if match else ""
