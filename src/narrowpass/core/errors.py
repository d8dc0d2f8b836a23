"""Exceptions raised by narrowpass.

Every error names what was wrong (the file, the field, the value) so that a user can fix it
without reading the source. All of them derive from :class:`NarrowpassError`; each also derives
from the built-in exception a caller would naturally catch (``ValueError``, ``FileNotFoundError``).
Configuration values are checked with :func:`check_number` and :func:`check_choice`, so that every
config class words the same fault the same way; seeds with :func:`check_seed` (one rule for all);
what a map's lattices and fields will take with :func:`check_memory`, before they are allocated.
"""

from __future__ import annotations

import importlib
import math
import numbers
import os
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
    for module in modules:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if (exc.name or "").partition(".")[0] != module.partition(".")[0]:
                raise  # installed, but something it needs is not: its own message says what
            raise MissingDependencyError(what, module, extra) from exc


class InsufficientMemoryError(NarrowpassError, MemoryError):
    """What a map's lattices or fields would take exceeds the memory available (checked before allocating,
    :func:`check_memory`); the message gives both figures."""


class WorkerError(NarrowpassError, RuntimeError):
    """A worker process ended without its result (killed, or out of memory); finished work is kept."""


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


SEED_END = 2**63
"""Seeds are integers in ``[0, SEED_END)``: what NumPy's generators take and what a checkpoint
stores as an int64 (HDF5 attributes, torch tensors)."""


def check_seed(field: str, value: object) -> None:
    """Raise :class:`ConfigError` naming ``field`` unless ``value`` is an integer in ``[0, 2**63)``
    (:data:`SEED_END`): the one rule for every seed."""
    check_number(field, value, nonnegative=True, integer=True)
    if value >= SEED_END:  # type: ignore[operator]
        raise ConfigError(field, f"must be below 2**63 = {SEED_END}, got {value!r}")


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units: ``'512 B'``, ``'47.7 GiB'``, ``'11.6 TiB'``; beyond EiB in scientific
    notation of bytes."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if n < 1024 or unit == "EiB":
            break
        n /= 1024
    if unit == "EiB" and n >= 1024:
        return f"{n * 1024.0**6:.1e} B"
    return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"


def available_memory() -> int | None:
    """Bytes this process can still allocate without swapping: the system's ``MemAvailable``, capped
    by the container's memory limit (cgroup v2 or v1) less its usage; ``None`` where neither can be read."""
    figures = []
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    figures.append(int(line.split()[1]) * 1024)
                    break
    except (OSError, ValueError, IndexError):
        pass
    if not figures:
        try:
            figures.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, ValueError, OSError):
            pass
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = Path(limit_file).read_text().strip()
            usage = int(Path(usage_file).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 2**60:  # "max", or v1's "no limit" (a huge number)
            figures.append(max(0, int(limit) - usage))
        break
    return min(figures) if figures else None


def check_memory(what: str, needed: float, available: int | None = None) -> None:
    """Raise :class:`InsufficientMemoryError` when ``needed`` bytes (an estimate, made before allocating)
    exceed ``available`` (default :func:`available_memory`; nothing is checked where that is unknown):
    ``"the search lattice of map 'big' (...; 4000 x 4000 nodes at 0.1 m): 15.2 GiB of memory needed, 11.3 GiB available"``."""
    available = available_memory() if available is None else available
    if available is not None and needed > available:
        raise InsufficientMemoryError(f"{what}: {format_bytes(needed)} of memory needed, {format_bytes(available)} "
                                      "available")
