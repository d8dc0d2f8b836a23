"""Loaders and writers for real map formats: ROS map_server, MovingAI, plain images and ``.npy``.

Every loader returns an :class:`~narrowpass.maps.grid.OccupancyGrid` in the project's convention
(row 0 at the *bottom*, y up). Formats whose row 0 is the top of the map (PGM/PNG images, MovingAI
text) are flipped here. Malformed files raise :class:`~narrowpass.core.errors.MapFormatError` naming
the file and the offending key, line or value; bad arguments raise
:class:`~narrowpass.core.errors.ConfigError`. Nothing here ever unpickles.

ROS map_server semantics (``mode``):

* ``trinary`` (default) and ``scale``: with ``v`` the grey value (mean of R, G, B for colour
  images; alpha ignored), occupancy ``p = (255 - v) / 255`` (``v / 255`` when ``negate: 1``);
  ``p > occupied_thresh`` is occupied, ``p < free_thresh`` is free, anything in between is
  unknown. ``scale`` would give in-between cells a graded cost in ROS; a boolean grid cannot hold
  that, so they are treated as unknown exactly like ``trinary``.
* ``raw``: the pixel value is the occupancy in percent, ``p = v / 100``; ``v > 100`` is unknown;
  the same thresholds apply. ``negate`` is ignored in raw mode (as in ROS 2's map_io).

Unknown cells become occupied when ``unknown_as_occupied`` (the default), else free. Note that
the usual ROS "unknown" grey 205 gives ``p = 0.19608 > 0.196``: it is unknown, not free.
"""

from __future__ import annotations

import io
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from numbers import Real
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from narrowpass.core.errors import ConfigError, MapFormatError, MapWarning
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.maps.builtin import narrow_passage
from narrowpass.maps.grid import OccupancyGrid

__all__ = [
    "IMAGE_SUFFIXES",
    "MOVINGAI_BLOCKED",
    "MOVINGAI_PASSABLE",
    "ROS_MODES",
    "load_image_map",
    "load_map",
    "load_movingai_map",
    "load_npy_map",
    "load_ros_map",
    "save_npy_map",
    "save_ros_map",
]

PathLike = str | os.PathLike[str]

ROS_MODES: tuple[str, ...] = ("trinary", "scale", "raw")
MOVINGAI_PASSABLE: frozenset[str] = frozenset(".GS")
MOVINGAI_BLOCKED: frozenset[str] = frozenset("@OTW")
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".pgm", ".bmp", ".jpg", ".jpeg")
_YAML_SUFFIXES = (".yaml", ".yml")
_BUILTIN_NAMES = ("narrow_passage",)

_ROS_DEFAULT_OCCUPIED_THRESH = 0.65
_ROS_DEFAULT_FREE_THRESH = 0.196
_PGM_OCCUPIED = 0
_PGM_FREE = 254
_YAW_TOL = 1e-9


# --------------------------------------------------------------------------------------------
# small validation helpers
# --------------------------------------------------------------------------------------------
def _is_real(value: object) -> bool:
    """A real number that is not a bool (YAML ``true`` must not pass as 1)."""
    return isinstance(value, Real) and not isinstance(value, bool)


def _positive_finite(field: str, value: object) -> float:
    """``value`` as a float if it is a positive finite real, else :class:`ConfigError`."""
    try:
        number = float(value) if _is_real(value) else math.nan  # type: ignore[arg-type]
    except OverflowError:
        number = math.inf
    if not math.isfinite(number) or number <= 0:
        raise ConfigError(field, f"must be a positive finite number, got {value!r}")
    return number


def _origin_pair(origin: object) -> tuple[float, float]:
    """Validate a ``(x0, y0)`` argument."""
    try:
        items = list(origin)  # type: ignore[call-overload]
    except TypeError:
        items = []
    if len(items) != 2 or not all(_is_real(v) and math.isfinite(float(v)) for v in items):
        raise ConfigError("origin", f"must be two finite numbers (x0, y0), got {origin!r}")
    return (float(items[0]), float(items[1]))


def _existing_file(path: PathLike) -> Path:
    """``path`` as a :class:`Path`; :class:`MapFormatError` if it is missing or not a file."""
    p = Path(path)
    if not p.exists():
        raise MapFormatError(p, "file does not exist")
    if p.is_dir():
        raise MapFormatError(p, "is a folder, not a map file")
    if not p.is_file():
        raise MapFormatError(p, "is not a regular file")
    if p.stat().st_size == 0:
        raise MapFormatError(p, "file is empty")
    return p


def _read_gray(image_path: Path, referenced_by: Path | None = None) -> np.ndarray:
    """Decode an image to a float64 grey array (image convention: row 0 at the top).

    Grey is the mean of R, G and B (as ROS map_server computes it); alpha is ignored. 16-bit and
    floating-point images are rejected. Any decoding problem (unknown format, truncated data)
    raises :class:`MapFormatError` naming ``image_path`` (and the YAML that referenced it).
    """
    where = f" (referenced by {referenced_by})" if referenced_by is not None else ""
    try:
        with Image.open(image_path) as im:
            im.load()
            mode = im.mode
            if mode in ("L", "LA", "La"):
                gray = np.asarray(im.getchannel(0), dtype=np.float64)
            elif mode in ("RGB", "RGBA", "RGBX", "RGBa"):
                gray = np.asarray(im, dtype=np.float64)[..., :3].mean(axis=-1)
            elif mode == "1":
                gray = np.asarray(im.convert("L"), dtype=np.float64)
            elif mode in ("P", "PA"):
                gray = np.asarray(im.convert("RGBA"), dtype=np.float64)[..., :3].mean(axis=-1)
            elif mode in ("CMYK", "YCbCr", "LAB", "HSV"):
                gray = np.asarray(im.convert("RGB"), dtype=np.float64).mean(axis=-1)
            else:
                raise MapFormatError(
                    image_path,
                    f"unsupported image mode {mode!r}{where}: only 8-bit grey, palette and RGB(A) images are supported",
                )
    except MapFormatError:
        raise
    except UnidentifiedImageError as exc:
        raise MapFormatError(image_path, f"cannot decode image{where}: not a recognised image format") from exc
    except (OSError, ValueError, SyntaxError, EOFError, Image.DecompressionBombError) as exc:
        raise MapFormatError(image_path, f"cannot decode image{where} (truncated or corrupt?): {exc}") from exc
    if gray.ndim != 2 or gray.shape[0] < 1 or gray.shape[1] < 1:
        raise MapFormatError(image_path, f"image{where} has no pixels (shape {gray.shape})")
    return gray


# --------------------------------------------------------------------------------------------
# ROS map_server
# --------------------------------------------------------------------------------------------
def _yaml_number(value: object) -> float | None:
    """``value`` as a float if it is a YAML number, else ``None``.

    PyYAML implements YAML 1.1, which reads ``1e-5`` (no dot) as a *string*; ROS's yaml-cpp reads
    it as a number. Strings that Python parses as a float are therefore accepted too. Booleans
    are not numbers here.
    """
    if _is_real(value):
        return float(value)  # type: ignore[arg-type]
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


def _ros_key_real(yaml_path: Path, doc: Mapping[str, Any], key: str, default: float | None = None) -> float:
    """A finite real value of ``key`` (or ``default`` when absent); MapFormatError otherwise."""
    if key not in doc:
        if default is None:
            raise MapFormatError(yaml_path, f"missing required key '{key}'")
        return default
    value = doc[key]
    number = _yaml_number(value)
    if number is None:
        raise MapFormatError(yaml_path, f"key '{key}' must be a number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(number):
        raise MapFormatError(yaml_path, f"key '{key}' must be finite, got {value!r}")
    return number


def load_ros_map(yaml_path: PathLike, unknown_as_occupied: bool = True) -> OccupancyGrid:
    """Load a ROS map_server map (YAML + PGM/PNG image) as an :class:`OccupancyGrid`.

    Parameters
    ----------
    yaml_path:
        The map's YAML file. Required keys: ``image`` (relative to the YAML's folder, or
        absolute), ``resolution`` (m/pixel, > 0), ``origin`` ``[x, y, yaw]`` (yaw must be 0).
        Optional: ``negate`` (0/1, default 0), ``occupied_thresh`` (0.65), ``free_thresh``
        (0.196), ``mode`` (``trinary``, ``scale`` or ``raw``). Other keys are ignored. Numbers
        may also be strings such as ``1e-5`` (which YAML 1.1 / PyYAML reads as a string).
    unknown_as_occupied:
        Whether cells between the two thresholds (unknown) are occupied (default) or free.

    Returns
    -------
    OccupancyGrid
        Flipped to row 0 at the bottom; ``origin`` is the lower-left corner of the lower-left
        pixel; ``name`` is the YAML file's stem.

    Raises
    ------
    MapFormatError
        Missing/ill-typed keys, out-of-range values, rotated origin, unknown ``mode`` or
        ``negate``, missing or undecodable image. The message names the file and the key.
    """
    yaml_path = _existing_file(yaml_path)
    try:
        text = yaml_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise MapFormatError(yaml_path, f"not UTF-8 text: {exc}") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MapFormatError(yaml_path, f"invalid YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise MapFormatError(yaml_path, f"must be a YAML mapping of keys, got {type(doc).__name__}")

    # image
    if "image" not in doc:
        raise MapFormatError(yaml_path, "missing required key 'image'")
    image = doc["image"]
    if not isinstance(image, str) or not image.strip():
        raise MapFormatError(yaml_path, f"key 'image' must be a non-empty file name, got {image!r}")
    image_path = Path(image)
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path

    # resolution
    resolution = _ros_key_real(yaml_path, doc, "resolution")
    if resolution <= 0:
        raise MapFormatError(yaml_path, f"key 'resolution' must be positive, got {doc['resolution']!r}")

    # origin
    if "origin" not in doc:
        raise MapFormatError(yaml_path, "missing required key 'origin'")
    origin_raw = doc["origin"]
    origin = [_yaml_number(v) for v in origin_raw] if isinstance(origin_raw, (list, tuple)) else []
    if len(origin) != 3 or not all(v is not None and math.isfinite(v) for v in origin):
        raise MapFormatError(
            yaml_path, f"key 'origin' must be a list of three finite numbers [x, y, yaw], got {origin_raw!r}"
        )
    if abs(origin[2]) > _YAW_TOL:  # type: ignore[arg-type]
        raise MapFormatError(
            yaml_path,
            f"key 'origin': yaw {origin_raw[2]!r} is not 0; rotated maps are unsupported (rotate the image instead)",
        )

    # negate
    negate = doc.get("negate", 0)
    if not isinstance(negate, (int, bool)) or negate not in (0, 1):
        raise MapFormatError(yaml_path, f"key 'negate': unknown value {negate!r} (expected 0 or 1)")
    negate = bool(negate)

    # thresholds
    occ_th = _ros_key_real(yaml_path, doc, "occupied_thresh", _ROS_DEFAULT_OCCUPIED_THRESH)
    free_th = _ros_key_real(yaml_path, doc, "free_thresh", _ROS_DEFAULT_FREE_THRESH)
    for key, value in (("occupied_thresh", occ_th), ("free_thresh", free_th)):
        if not 0.0 <= value <= 1.0:
            raise MapFormatError(yaml_path, f"key '{key}' must lie in [0, 1], got {value!r}")
    if free_th >= occ_th:
        raise MapFormatError(
            yaml_path, f"key 'free_thresh' ({free_th!r}) must be smaller than key 'occupied_thresh' ({occ_th!r})"
        )

    # mode
    mode = doc.get("mode", "trinary")
    if not isinstance(mode, str) or mode.strip().lower() not in ROS_MODES:
        raise MapFormatError(yaml_path, f"key 'mode': unknown mode {mode!r} (expected one of {', '.join(ROS_MODES)})")
    mode = mode.strip().lower()

    if not image_path.exists():
        raise MapFormatError(yaml_path, f"key 'image': image file {image_path} does not exist")
    if not image_path.is_file():
        raise MapFormatError(yaml_path, f"key 'image': {image_path} is not a regular file")
    gray = _read_gray(image_path, referenced_by=yaml_path)

    if mode == "raw":
        unknown_raw = gray > 100
        p = gray / 100.0
        occupied = (p > occ_th) & ~unknown_raw
        free = (p < free_th) & ~unknown_raw
    else:
        p = gray / 255.0 if negate else (255.0 - gray) / 255.0
        occupied = p > occ_th
        free = p < free_th
    unknown = ~(occupied | free)
    cells = occupied | unknown if unknown_as_occupied else occupied
    return OccupancyGrid(
        np.flipud(cells), resolution, (origin[0], origin[1]), name=yaml_path.stem  # type: ignore[arg-type]
    )


def _pgm_bytes(grid: OccupancyGrid) -> bytes:
    """Binary PGM (P5) of ``grid``: occupied 0, free 254, image row 0 = top of the map."""
    pixels = np.where(np.flipud(grid.occupied), _PGM_OCCUPIED, _PGM_FREE).astype(np.uint8)
    header = f"P5\n# narrowpass {grid.name}\n{grid.width} {grid.height}\n255\n".encode("ascii", "replace")
    return header + pixels.tobytes()


def save_ros_map(grid: OccupancyGrid, yaml_path: PathLike, image_name: str | None = None) -> Path:
    """Write ``grid`` as a ROS map_server map: a trinary P5 PGM and its YAML.

    Parameters
    ----------
    grid:
        The map to write.
    yaml_path:
        Where the YAML goes; its folder must exist.
    image_name:
        File name of the PGM, written next to the YAML and referenced relatively (default: the
        YAML's stem + ``.pgm``). Must be a plain file name ending in ``.pgm``.

    Returns
    -------
    Path
        The path of the image written.

    Both files are written atomically (image first, so the YAML never names a missing image).
    The result loads back identically: ``load_ros_map(p) == grid``.
    """
    if not isinstance(grid, OccupancyGrid):
        raise ConfigError("grid", f"must be an OccupancyGrid, got {type(grid).__name__}")
    yaml_path = Path(yaml_path)
    if image_name is None:
        image_name = yaml_path.stem + ".pgm"
    if (
        not isinstance(image_name, str)
        or not image_name
        or Path(image_name).name != image_name
        or image_name in (".", "..")
        or not image_name.lower().endswith(".pgm")
    ):
        raise ConfigError("image_name", f"must be a plain file name ending in .pgm, got {image_name!r}")
    image_path = yaml_path.parent / image_name
    if image_path.resolve() == yaml_path.resolve():
        raise ConfigError("image_name", f"{image_name!r} would overwrite the YAML file")
    x0, y0 = grid.origin
    doc = {
        "image": image_name,
        "resolution": float(grid.resolution),
        "origin": [float(x0), float(y0), 0.0],
        "negate": 0,
        "occupied_thresh": _ROS_DEFAULT_OCCUPIED_THRESH,
        "free_thresh": _ROS_DEFAULT_FREE_THRESH,
        "mode": "trinary",
    }
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
    atomic_write_bytes(image_path, _pgm_bytes(grid))
    atomic_write_bytes(yaml_path, text.encode("utf-8"))
    return image_path


# --------------------------------------------------------------------------------------------
# MovingAI
# --------------------------------------------------------------------------------------------
def _movingai_size(path: Path, lineno: int, line: str, key: str) -> int:
    tokens = line.split()
    if len(tokens) != 2 or tokens[0] != key:
        raise MapFormatError(path, f"line {lineno}: expected '{key} <positive integer>', got {line!r}")
    tok = tokens[1]
    if re.fullmatch(r"[+-]?[0-9]+", tok) is None:
        raise MapFormatError(path, f"line {lineno}: {key} must be an integer, got {tok!r}")
    value = int(tok)
    if value <= 0:
        raise MapFormatError(path, f"line {lineno}: {key} must be positive, got {value}")
    return value


def load_movingai_map(path: PathLike, cell_size: float, origin: Sequence[float] = (0.0, 0.0)) -> OccupancyGrid:
    """Load a MovingAI ``.map`` grid as an :class:`OccupancyGrid` with ``cell_size`` m cells.

    The file is ``type octile`` (square cells; other types are refused), ``height H``, ``width W``,
    ``map``, then exactly ``H`` rows of exactly ``W`` characters: ``.``, ``G``, ``S`` are passable,
    ``@``, ``O``, ``T``, ``W`` are blocked. ``\\r\\n`` line ends and trailing blank lines are accepted. File row 0 is the top of
    the map and is flipped to the bottom-up convention. ``name`` is the file's stem.

    Raises
    ------
    ConfigError
        ``cell_size`` not a positive finite number, or a bad ``origin``.
    MapFormatError
        Bad header (a type other than ``octile``), sizes, row count or row length, or an unknown
        terrain character; the message gives the line number (1-based).
    """
    cell_size = _positive_finite("cell_size", cell_size)
    origin_xy = _origin_pair(origin)
    path = _existing_file(path)
    try:
        text = path.read_bytes().decode("ascii")
    except UnicodeDecodeError as exc:
        raise MapFormatError(path, f"not an ASCII text file (byte {exc.start})") from exc
    lines = [ln[:-1] if ln.endswith("\r") else ln for ln in text.split("\n")]
    while lines and not lines[-1].strip():  # trailing blank lines: a short map then says so, not "row has 0 characters"
        lines.pop()

    def header_line(i: int) -> str:
        if i >= len(lines):
            raise MapFormatError(path, f"line {i + 1}: file ends inside the header")
        return lines[i]

    first = header_line(0).split()
    if not first or first[0] != "type":
        raise MapFormatError(path, f"line 1: expected 'type <name>', got {lines[0]!r}")
    if first[1:] != ["octile"]:
        raise MapFormatError(path, f"line 1: map type {' '.join(first[1:])!r} is not supported (only 'octile', square "
                                   f"cells)")
    height = _movingai_size(path, 2, header_line(1), "height")
    width = _movingai_size(path, 3, header_line(2), "width")
    if header_line(3).strip() != "map":
        raise MapFormatError(path, f"line 4: expected 'map', got {lines[3]!r}")

    rows = lines[4 : 4 + height]
    if len(rows) < height:
        raise MapFormatError(
            path, f"line {4 + len(rows) + 1}: file ends after {len(rows)} map row{'s' * (len(rows) != 1)}, header says "
                  f"height {height}"
        )
    allowed = MOVINGAI_PASSABLE | MOVINGAI_BLOCKED
    blocked = np.zeros((height, width), dtype=bool)
    blocked_codes = np.frombuffer("".join(sorted(MOVINGAI_BLOCKED)).encode(), dtype=np.uint8)
    for r, row in enumerate(rows):
        lineno = 5 + r
        if len(row) != width:
            raise MapFormatError(path, f"line {lineno}: row has {len(row)} characters, header says width {width}")
        bad = next((c for c in enumerate(row) if c[1] not in allowed), None)
        if bad is not None:
            raise MapFormatError(path, f"line {lineno}, column {bad[0] + 1}: unknown terrain character {bad[1]!r}")
        blocked[r] = np.isin(np.frombuffer(row.encode("ascii"), dtype=np.uint8), blocked_codes)
    for k, extra in enumerate(lines[4 + height :]):
        if extra.strip():
            raise MapFormatError(
                path, f"line {4 + height + k + 1}: more map rows than the header's height {height} (found {extra!r})"
            )
    return OccupancyGrid(np.flipud(blocked), cell_size, origin_xy, name=path.stem)


# --------------------------------------------------------------------------------------------
# plain images and .npy
# --------------------------------------------------------------------------------------------
def load_image_map(
    path: PathLike,
    resolution: float,
    origin: Sequence[float] = (0.0, 0.0),
    threshold: float = 128,
    negate: bool = False,
) -> OccupancyGrid:
    """Load any Pillow-readable image as a map: grey ``< threshold`` is occupied (``>=`` if ``negate``).

    Grey is the mean of R, G, B (alpha ignored). Image row 0 is the top of the map and is flipped
    to the bottom-up convention; ``origin`` is the lower-left corner of the lower-left pixel and
    ``name`` the file's stem.

    A ``.pgm`` is most likely a ROS map whose ``.yaml`` was left out: if the threshold makes free
    some pixels that ROS's default thresholds call unknown (the grey 205 of ``map_saver``), a
    :class:`~narrowpass.core.errors.MapWarning` says how many and to load the ``.yaml`` instead (which
    reads unknown as occupied).

    Raises
    ------
    ConfigError
        Bad ``resolution``, ``origin`` or ``threshold`` (must be a finite number in [0, 256]).
    MapFormatError
        Missing or undecodable image.
    """
    resolution = _positive_finite("resolution", resolution)
    origin_xy = _origin_pair(origin)
    if not _is_real(threshold) or not 0 <= float(threshold) <= 256:
        raise ConfigError("threshold", f"must be a number in [0, 256], got {threshold!r}")
    path = _existing_file(path)
    gray = _read_gray(path)
    occupied = gray >= float(threshold) if negate else gray < float(threshold)
    if path.suffix.lower() == ".pgm":
        p = gray / 255.0 if negate else (255.0 - gray) / 255.0  # ROS's occupancy probability
        unknown = (p >= _ROS_DEFAULT_FREE_THRESH) & (p <= _ROS_DEFAULT_OCCUPIED_THRESH)
        if (unknown & ~occupied).any():
            sidecar = next((y for y in (path.with_suffix(s) for s in _YAML_SUFFIXES) if y.is_file()), None)
            instead = f"load {sidecar} instead" if sidecar else "load it through its ROS .yaml instead"
            warnings.warn(f"{path}: {int(unknown.sum())} pixels have the grey of a ROS map's unknown cells and the "
                          f"plain image threshold made {int((unknown & ~occupied).sum())} of them free; {instead} "
                          f"(unknown cells are then occupied)", MapWarning, stacklevel=2)
    return OccupancyGrid(np.flipud(occupied), resolution, origin_xy, name=path.stem)


def load_npy_map(path: PathLike, resolution: float, origin: Sequence[float] = (0.0, 0.0)) -> OccupancyGrid:
    """Load a 2-D ``.npy`` array (row 0 = bottom, the grid's own convention) as a map.

    The array must be boolean, or integer/float holding only 0 and 1. Loaded with
    ``allow_pickle=False``. ``name`` is the file's stem.

    Raises
    ------
    ConfigError
        Bad ``resolution`` or ``origin``.
    MapFormatError
        Not a ``.npy`` array, pickled/object data, wrong number of dimensions, empty, or values
        other than 0/1.
    """
    resolution = _positive_finite("resolution", resolution)
    origin_xy = _origin_pair(origin)
    path = _existing_file(path)
    try:
        with path.open("rb") as fh:
            arr = np.load(fh, allow_pickle=False)
            if not isinstance(arr, np.ndarray):
                raise MapFormatError(path, "is an .npz archive, not a single .npy array")
    except MapFormatError:
        raise
    except (ValueError, OSError, EOFError, TypeError) as exc:
        raise MapFormatError(path, f"cannot read as a .npy array (pickled, truncated or not .npy): {exc}") from exc
    if arr.ndim != 2:
        raise MapFormatError(path, f"array must be 2-D, got shape {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise MapFormatError(path, f"array has no cells (shape {arr.shape})")
    if arr.dtype == np.bool_:
        cells = arr
    elif np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating):
        ok = (arr == 0) | (arr == 1)
        if not np.all(ok):
            bad = tuple(int(i) for i in np.argwhere(~ok)[0])
            raise MapFormatError(path, f"values must be 0 or 1, found {arr[bad]!r} at index {bad}")
        cells = arr == 1
    else:
        raise MapFormatError(path, f"dtype must be bool, integer or float, got {arr.dtype}")
    return OccupancyGrid(cells, resolution, origin_xy, name=path.stem)


def save_npy_map(grid: OccupancyGrid, path: PathLike) -> None:
    """Write ``grid.occupied`` (bool, row 0 = bottom) to ``path`` as ``.npy``, atomically.

    Only the cells are stored: resolution and origin must be given again to :func:`load_npy_map`.
    The file is written exactly at ``path`` (no ``.npy`` suffix is appended).
    """
    if not isinstance(grid, OccupancyGrid):
        raise ConfigError("grid", f"must be an OccupancyGrid, got {type(grid).__name__}")
    buf = io.BytesIO()
    np.save(buf, np.asarray(grid.occupied, dtype=np.bool_), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# dispatch
# --------------------------------------------------------------------------------------------
_SUPPORTED = "builtin 'narrow_passage', " + ", ".join((*_YAML_SUFFIXES, ".map", *IMAGE_SUFFIXES, ".npy"))


def _reject(spec: object, kind: str, **given: object) -> None:
    """ConfigError for arguments that make no sense for this kind of map."""
    for field, value in given.items():
        if value is not None:
            raise ConfigError(field, f"not used by {kind} maps ({spec}); do not pass it")


def _check_options(spec: object, kind: str, options: Mapping[str, Any], allowed: Sequence[str]) -> None:
    extra = sorted(set(options) - set(allowed))
    if extra:
        hint = f" (accepted: {', '.join(allowed)})" if allowed else ""
        raise ConfigError(extra[0], f"unexpected keyword argument for {kind} map {spec}{hint}")


def load_map(
    spec: str | os.PathLike[str],
    *,
    resolution: float | None = None,
    cell_size: float | None = None,
    origin: Sequence[float] = (0.0, 0.0),
    **builtin_params: Any,
) -> OccupancyGrid:
    """Load a map from a built-in name or a file, dispatching on the file's extension.

    * ``"narrow_passage"`` / ``"builtin:narrow_passage"``: :func:`narrowpass.maps.builtin.narrow_passage`
      with ``builtin_params`` (and ``resolution`` if given).
    * ``.yaml`` / ``.yml``: :func:`load_ros_map` (resolution and origin come from the YAML;
      ``unknown_as_occupied`` may be passed as a keyword).
    * ``.map``: :func:`load_movingai_map` (``cell_size`` required).
    * ``.png`` / ``.pgm`` / ``.bmp`` / ``.jpg`` / ``.jpeg``: :func:`load_image_map` (``resolution``
      required; ``threshold`` and ``negate`` may be passed as keywords).
    * ``.npy``: :func:`load_npy_map` (``resolution`` required).

    Raises
    ------
    ConfigError
        A required size is missing, or an argument is given that the format does not use.
    MapFormatError
        The file does not exist, the extension is unsupported, or the file is malformed.
    """
    if isinstance(spec, str):
        name = spec.strip()
        if name.startswith("builtin:"):
            name = name[len("builtin:") :]
            if name not in _BUILTIN_NAMES:
                raise ConfigError("spec", f"unknown built-in map {name!r} (available: {', '.join(_BUILTIN_NAMES)})")
        if name in _BUILTIN_NAMES:
            _reject(spec, "built-in", cell_size=cell_size)
            if _origin_pair(origin) != (0.0, 0.0):
                raise ConfigError("origin", f"built-in map {name!r} has its origin at (0, 0); do not pass it")
            params = dict(builtin_params)
            if resolution is not None:
                params["resolution"] = resolution
            return narrow_passage(**params)

    path = Path(spec)
    suffix = path.suffix.lower()
    if not path.exists():
        hint = "" if suffix else f" (built-in maps: {', '.join(_BUILTIN_NAMES)})"
        raise MapFormatError(path, f"file does not exist{hint}")
    if path.is_dir():
        raise MapFormatError(path, "is a folder, not a map file")
    if suffix in _YAML_SUFFIXES:
        _reject(path, "ROS", resolution=resolution, cell_size=cell_size)
        if _origin_pair(origin) != (0.0, 0.0):
            raise ConfigError("origin", f"ROS maps take their origin from the YAML ({path}); do not pass it")
        _check_options(path, "ROS", builtin_params, ("unknown_as_occupied",))
        return load_ros_map(path, **builtin_params)
    if suffix == ".map":
        _reject(path, "MovingAI", resolution=resolution)
        _check_options(path, "MovingAI", builtin_params, ())
        if cell_size is None:
            raise ConfigError("cell_size", f"required for MovingAI map {path} (its cells have no physical size)")
        return load_movingai_map(path, cell_size, origin)
    if suffix in IMAGE_SUFFIXES:
        _reject(path, "image", cell_size=cell_size)
        _check_options(path, "image", builtin_params, ("threshold", "negate"))
        if resolution is None:
            raise ConfigError("resolution", f"required for image map {path}")
        return load_image_map(path, resolution, origin, **builtin_params)
    if suffix == ".npy":
        _reject(path, "npy", cell_size=cell_size)
        _check_options(path, "npy", builtin_params, ())
        if resolution is None:
            raise ConfigError("resolution", f"required for .npy map {path}")
        return load_npy_map(path, resolution, origin)
    raise MapFormatError(path, f"unsupported map extension {path.suffix!r}; supported: {_SUPPORTED}")
