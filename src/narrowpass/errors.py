"""Exceptions raised by narrowpass.

Every error names what was wrong (the file, the field, the value) so that a user can fix it
without reading the source. All of them derive from :class:`NarrowpassError`; each also derives
from the built-in exception a caller would naturally catch (``ValueError``, ``FileNotFoundError``).
Configuration values are checked with :func:`check_number` and :func:`check_choice`, so that every
config class words the same fault the same way.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from pathlib import Path


class NarrowpassError(Exception):
    """Base class of every narrowpass error."""

    def __reduce__(self) -> tuple[Callable[[type, str, dict], NarrowpassError], tuple[type, str, dict]]:
        # Subclasses take other arguments than the message they store in ``args``: rebuild from the
        # message and the attributes, so that an error raised in a worker process reaches the parent.
        return _rebuild_error, (type(self), str(self), self.__dict__)


def _rebuild_error(cls: type, message: str, attributes: dict) -> NarrowpassError:
    error = cls.__new__(cls)
    Exception.__init__(error, message)
    error.__dict__.update(attributes)
    return error


class ConfigError(NarrowpassError, ValueError):
    """A configuration or parameter value is invalid; the message names the field."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")


class MapFormatError(NarrowpassError, ValueError):
    """A map file is malformed; the message names the file and what is wrong with it."""

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class MapWarning(UserWarning):
    """A map file was read, but probably not as its author meant (e.g. a ROS image without its YAML)."""


class InvalidActionError(NarrowpassError, ValueError):
    """An action given to the simulator is malformed (wrong shape, NaN or infinite values)."""


class InvalidStateError(NarrowpassError, ValueError):
    """A start or goal configuration is in collision or otherwise impossible."""


class MissingDependencyError(NarrowpassError, ImportError):
    """An optional dependency is not installed; the message names the extra that provides it."""

    def __init__(self, what: str, module: str, extra: str) -> None:
        self.module, self.extra = module, extra
        super().__init__(f"{what} needs {module}, which is not installed: pip install 'narrowpass[{extra}]'",
                         name=module)


def require(what: str, extra: str, *modules: str) -> None:
    """Import ``modules`` (optional dependencies of ``what``) or raise :class:`MissingDependencyError`
    naming the first one missing and the ``extra`` that installs it."""
    import importlib

    for module in modules:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if (exc.name or "").partition(".")[0] != module.partition(".")[0]:
                raise  # installed, but something it needs is not: its own message says what
            raise MissingDependencyError(what, module, extra) from exc


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped a long run; the message says what was kept (and the command line how to go on)."""


def check_number(field: str, value: object, *, positive: bool = False, nonnegative: bool = False,
                 integer: bool = False, at_most: float | None = None, unit: str = "") -> None:
    """Raise :class:`ConfigError` naming ``field`` unless ``value`` is a finite number (never a bool).

    ``integer`` asks for an integer (Python or NumPy), ``positive`` for ``> 0``, ``nonnegative``
    for ``>= 0`` and ``at_most`` for ``<= at_most``; ``unit`` (e.g. ``"metres"``) is named in the
    message, ``"must be a positive number of metres, got -1"``.
    """
    if positive and nonnegative:
        raise ValueError("check_number: positive and nonnegative exclude each other")
    kind = numbers.Integral if integer else numbers.Real
    ok = isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > 0 if positive else value >= 0 if nonnegative else True) and (at_most is None or value <= at_most)
    if not ok:
        sign = "positive " if positive else "non-negative " if nonnegative else "" if integer else "finite "
        what = sign + ("integer" if integer else "number") + (f" of {unit}" if unit else "")
        bound = f" at most {at_most:g}" if at_most is not None else ""
        raise ConfigError(field, f"must be {'an' if what[0] in 'aeiou' else 'a'} {what}{bound}, got {value!r}")


def check_choice(field: str, value: object, choices: tuple) -> None:
    """Raise :class:`ConfigError` naming ``field`` unless ``value`` is one of ``choices``:
    ``"must be 'block' or 'terminate', got 'x'"``."""
    if value not in choices:
        names = [repr(c) for c in choices]
        listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
        raise ConfigError(field, f"must be {listed}, got {value!r}")
