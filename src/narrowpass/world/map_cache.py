"""Generated maps kept on disk: drawn once, read by every later process (training workers, later runs).

Drawing a generated map (:func:`~narrowpass.world.map_families.generate_family_map`) takes 10 ms to
1 s: its generator draws layouts until one passes its checks, and each check samples crossings. A
training run across maps (:mod:`narrowpass.rl.map_mix`) draws a new map every few episodes of every
world, thousands in a run, and those draws fell unevenly on the rollout workers (issue 30). So each
map's grid, and small facts computed from it (``usable``: whether both crossings can be drawn on it for
a robot), are kept in a folder:

* ``<root>/maps-<version>/<family>-<seed>.npz``: the grid (cells bit-packed, resolution, origin, name) and
  its fingerprint;
* ``<root>/maps-<version>/<family>-<seed>.<fact>``: a fact, ``1`` or ``0``.

``<root>`` is the environment variable ``NARROWPASS_CACHE_DIR`` when set (empty or ``off``: no cache,
every map drawn in the process as before), else ``$XDG_CACHE_HOME/narrowpass``, else
``~/.cache/narrowpass``. ``<version>`` hashes the source of every module of the installed package and
the versions of Python, numpy, scipy and Numba: a change of any of them starts an empty folder (older
folders are left as they are), so that a map read from the cache is the map this code draws (a cached
and a drawn grid are equal, tested). Only the family's default settings are cached (the maps a
:class:`~narrowpass.rl.config.MapMix` draws). The cache is per machine: on a Ray cluster each node
keeps the maps its own workers drew.

Entries are written atomically (:func:`~narrowpass.core.fileio.atomic_write_bytes`; two processes
drawing the same map write the same bytes), read without unpickling, and an entry that does not read
back (truncated, foreign, cells that do not match its fingerprint) is drawn again and rewritten. A
folder that cannot be written leaves the maps drawn in the process, with one warning.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np
import scipy

from narrowpass.core.fileio import atomic_write_bytes, load_npz_arrays, save_npz_arrays
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.map_families import generate_family_map, map_family

CACHE_ENV = "NARROWPASS_CACHE_DIR"
"""The environment variable naming the cache's root folder (module docstring); empty or ``off``: none."""

_PACKAGE = Path(__file__).resolve().parent.parent


@functools.cache
def code_version() -> str:
    """16 hex digits: SHA-256 of every ``.py`` file of the package (path and bytes, in sorted order) and
    the versions of Python, numpy, scipy and Numba; the cache's folder is named by it. Computed when this
    module is imported, so that a process keeps the version of the code it runs while files are edited."""
    h = hashlib.sha256(f"{sys.version_info[:3]} {np.__version__} {scipy.__version__} {numba.__version__}".encode())
    for path in sorted(_PACKAGE.rglob("*.py")):
        try:
            data = path.read_bytes() if path.is_file() and not path.is_symlink() else None
        except OSError:  # an editor's lock file, a file removed meanwhile
            data = None
        if data is not None:
            h.update(path.relative_to(_PACKAGE).as_posix().encode())
            h.update(data)
    return h.hexdigest()[:16]


code_version()

_WARNED: set[str] = set()


def _warn(folder: str, why: str) -> None:
    if folder not in _WARNED:
        _WARNED.add(folder)
        warnings.warn(f"{folder}: generated maps are not cached there ({why}); set {CACHE_ENV} to a writable "
                      "folder, or to 'off'", RuntimeWarning, stacklevel=4)


def cache_folder() -> Path | None:
    """The folder of this code's cached maps (module docstring), or ``None`` when the cache is off (or no
    folder can be named: no home folder)."""
    root = os.environ.get(CACHE_ENV)
    if root is not None:
        if root.strip() in ("", "off"):
            return None
        base = Path(root).expanduser().absolute()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
        try:
            base = (Path(xdg) if xdg else Path.home() / ".cache") / "narrowpass"
        except RuntimeError as exc:  # no HOME and no passwd entry
            _warn("~/.cache", str(exc))
            return None
    return base / f"maps-{code_version()}"


class _UnreadableEntry(Exception):
    """A cached entry that does not read back: it is drawn again."""


def _write(path: Path, write: Callable[[Path], None]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(path)
    except OSError as exc:
        _warn(str(path.parent), exc.strerror or str(exc))


def _entry(family: str, seed: int) -> Path | None:
    folder = cache_folder()
    return None if folder is None else folder / f"{map_family(family).name}-{int(seed)}"


def _read_grid(path: Path) -> OccupancyGrid | None:
    try:
        if not path.is_file():  # may raise PermissionError (Python 3.11) in a folder this process cannot enter
            return None
        a = load_npz_arrays(path, ("cells", "shape", "resolution", "origin", "name", "fingerprint"),
                            "cached generated map", _UnreadableEntry)
        shape = tuple(int(v) for v in a["shape"])
        occupied = np.unpackbits(a["cells"], count=shape[0] * shape[1]).reshape(shape).astype(bool)
        grid = OccupancyGrid(occupied, float(a["resolution"]), tuple(float(v) for v in a["origin"]), name=str(a["name"]))
    except (_UnreadableEntry, OSError, ValueError, TypeError, IndexError):
        return None
    return grid if grid.fingerprint() == str(a["fingerprint"]) else None


def cached_family_grid(family: str, seed: int) -> OccupancyGrid:
    """The grid of ``generate_family_map(family, seed)`` (default settings), read from the cache when it
    holds it, else drawn and written there (module docstring)."""
    entry = _entry(family, seed)
    path = None if entry is None else entry.with_suffix(".npz")
    grid = None if path is None else _read_grid(path)
    if grid is None:
        grid = generate_family_map(family, seed).grid
        if path is not None:
            _write(path, lambda p: save_npz_arrays(
                p, compressed=True, cells=np.packbits(grid.occupied), shape=np.asarray(grid.shape, dtype=np.int64),
                resolution=np.float64(grid.resolution), origin=np.asarray(grid.origin, dtype=np.float64),
                name=np.str_(grid.name), fingerprint=np.str_(grid.fingerprint())))
    return grid


def cached_map_fact(family: str, seed: int, fact: str, compute: Callable[[], bool]) -> bool:
    """A yes-or-no fact about ``family``'s map ``seed`` named ``fact`` (letters, digits, ``.``, ``_``,
    ``-``; it must name everything the answer depends on besides the map and the code, such as the
    robot's size), read from the cache, else ``compute()`` and written there."""
    if not fact or not all(c.isalnum() or c in "._-" for c in fact):
        raise ValueError(f"fact must be letters, digits, '.', '_' or '-', got {fact!r}")
    entry = _entry(family, seed)
    path = None if entry is None else entry.with_name(f"{entry.name}.{fact}")
    if path is not None:
        try:
            text = path.read_bytes() if path.is_file() else b""
        except OSError:
            text = b""
        if text in (b"0", b"1"):
            return text == b"1"
    value = bool(compute())
    if path is not None:
        _write(path, lambda p: atomic_write_bytes(p, b"1" if value else b"0"))
    return value
