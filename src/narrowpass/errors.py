"""Exceptions raised by narrowpass.

Every error names what was wrong (the file, the field, the value) so that a user can fix it
without reading the source. All of them derive from :class:`NarrowpassError`; each also derives
from the built-in exception a caller would naturally catch (``ValueError``, ``FileNotFoundError``).
"""

from __future__ import annotations

from pathlib import Path


class NarrowpassError(Exception):
    """Base class of every narrowpass error."""


class ConfigError(NarrowpassError, ValueError):
    """A configuration or parameter value is invalid; the message names the field."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


class MapFormatError(NarrowpassError, ValueError):
    """A map file is malformed; the message names the file and what is wrong with it."""

    def __init__(self, path: str | Path, message: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class InvalidActionError(NarrowpassError, ValueError):
    """An action given to the simulator is malformed (wrong shape, NaN or infinite values)."""


class InvalidStateError(NarrowpassError, ValueError):
    """A start or goal configuration is in collision or otherwise impossible."""
