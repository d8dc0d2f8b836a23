"""Small file-system helpers shared by map, dataset and checkpoint writers."""

from __future__ import annotations

import io
import os
import pickle
import re
import secrets
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from narrowpass.core.errors import ConfigError

__all__ = ["atomic_write_bytes", "check_output_path", "load_npz_arrays", "load_torch_file", "save_npz_arrays"]


def check_output_path(field: str, path: str | os.PathLike[str], suffixes: tuple[str, ...] | None = None,
                      folder: bool = False) -> Path:
    """``path`` as a :class:`Path` if something can be written there, else :class:`ConfigError`
    naming ``field``: meant to be called before any work whose result goes to ``path``.

    A file (``folder=False``) must not be an existing folder and, when ``suffixes`` (lower case,
    with the dot) are given, must end in one of them; a folder (``folder=True``) must not be an
    existing file. Either way the nearest existing folder above it (or the folder itself) must be a
    writable folder (an empty file is made there and removed again); missing folders in between are
    created by the writers.
    """
    p = Path(path)
    if folder and p.exists() and not p.is_dir():
        raise ConfigError(field, f"{p} is a file, not a folder")
    if not folder:
        if p.is_dir():
            raise ConfigError(field, f"{p} is a folder; give a file name")
        if suffixes is not None and p.suffix.lower() not in suffixes:
            ending = f"extension {p.suffix!r} is not supported" if p.suffix else "has no extension"
            raise ConfigError(field, f"{p}: {ending}; use one of {', '.join(suffixes)}")
    start = p if folder else p.parent
    for above in (start, *start.parents):
        if above.exists():
            if not above.is_dir():
                raise ConfigError(field, f"{p}: {above} is a file, not a folder")
            if not os.access(above, os.W_OK | os.X_OK):
                raise ConfigError(field, f"{p}: folder {above} is not writable")
            _probe_writable(field, p, above)
            break
    return p


def _probe_writable(field: str, path: Path, folder: Path) -> None:
    """Create and remove an empty file in ``folder``: permissions are not the whole answer (a read-only
    file system, ``/proc``, or a superuser, whom :func:`os.access` always answers yes)."""
    probe = folder / f".narrowpass-write-test.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise ConfigError(field, f"{path}: folder {folder} is not writable ({exc.strerror or exc})") from None
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:  # pragma: no cover - created but not removable: leave it rather than fail the run
        pass


def _fsync_dir(folder: Path) -> None:
    """Flush a directory entry to disk (best effort; a no-op where directories cannot be opened)."""
    flags = getattr(os, "O_DIRECTORY", None)
    if flags is None:  # Windows: directories cannot be opened / fsynced
        return
    try:
        fd = os.open(folder, os.O_RDONLY | flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def safe_file_stem(text: str) -> str:
    """``text`` with every character but letters, digits, ``.``, ``_`` and ``-`` made ``_``: a file name
    for a label such as a map's (``walls:12`` -> ``walls_12``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes | bytearray | memoryview) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the complete new one.

    The bytes go to a temporary file in the same folder (``.<name>.<random>.tmp``), which is
    flushed and fsynced and then moved over ``path`` with :func:`os.replace` (atomic on POSIX and
    Windows when both are on the same file system). If anything fails the temporary file is
    removed, the exception propagates and an existing ``path`` is left untouched. The new file gets
    the usual permissions (``0o666`` minus the umask). The parent folder must exist.

    Raises
    ------
    ConfigError
        If ``data`` is not bytes-like.
    OSError
        If the folder does not exist or cannot be written.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ConfigError("data", f"must be bytes, bytearray or memoryview, got {type(data).__name__}")
    path = Path(path)
    folder = path.parent
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = folder / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:  # pragma: no cover - 48 random bits collided
            continue
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)


def load_torch_file(path: str | os.PathLike[str], what: str, error: type[Exception]) -> Any:
    """The contents of a ``torch.save`` file, read with ``weights_only=True`` (tensors and plain data
    only, nothing is unpickled); every failure raises ``error`` with one line naming the file and
    ``what`` it should hold (for example ``"policy checkpoint"``).

    A file that is not a zip archive is refused before torch reads it: torch's own messages for a
    truncated file or a text file are long, and for the latter advise loading it with
    ``weights_only=False``. Every file narrowpass writes is one (torch's format since 1.6); files
    saved with ``_use_new_zipfile_serialization=False`` are refused too.
    """
    import torch

    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder, not a {what} file")
    if not path.is_file():
        raise error(f"{path}: file does not exist")
    try:
        archive = zipfile.is_zipfile(path)
    except zipfile.BadZipFile:  # a damaged end-of-archive record can raise instead of answering False
        archive = False
    if not archive:
        raise error(f"{path}: not a readable {what}: not a torch archive (truncated, or another kind of file)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Unsupported global" in str(exc):  # the weights-only unpickler refused a class or function
            raise error(f"{path}: not a {what}: it holds objects other than tensors and plain data, "
                        f"which are never unpickled") from exc
        # torch's message opens with advice to load with weights_only=False; keep only its reason
        text = str(exc)
        reason = text.partition("WeightsUnpickler error:")[2].strip().partition("\n")[0] or "damaged pickle data"
        raise error(f"{path}: not a readable {what} (corrupted?): {reason[:200]}") from exc
    except Exception as exc:  # a damaged archive member, an unreadable file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise error(f"{path}: not a readable {what} (corrupted?): {first}") from exc


def save_npz_arrays(path: str | os.PathLike[str], compressed: bool = False, **arrays: Any) -> None:
    """Write ``arrays`` as one ``.npz`` file, atomically (:func:`atomic_write_bytes`)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    atomic_write_bytes(path, buf.getvalue())


def load_npz_arrays(path: str | os.PathLike[str], names: tuple[str, ...], what: str,
                    error: type[Exception]) -> dict[str, Any]:
    """The arrays ``names`` of an ``.npz`` file, read without unpickling (``allow_pickle=False``);
    a missing, truncated or foreign file raises ``error`` with one line naming the file and ``what``
    it should hold."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in names}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise error(f"{path}: not a readable {what} (truncated, or another kind of file): {exc}") from exc
