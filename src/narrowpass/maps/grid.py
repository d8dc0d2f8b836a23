"""Occupancy grids and the one world <-> cell convention used everywhere in narrowpass.

Convention (y up, row 0 at the bottom):

* ``occupied[i, j]`` is cell row ``i``, column ``j``; ``True`` means occupied.
* Cell ``(i, j)`` is the closed square
  ``x in [x0 + j*res, x0 + (j+1)*res]``, ``y in [y0 + i*res, y0 + (i+1)*res]``
  where ``(x0, y0) = origin`` is the world position of the lower-left corner of cell ``(0, 0)``.
* Rows therefore grow with y and columns with x. Image formats whose row 0 is the *top* (PGM,
  PNG, MovingAI) are flipped by their loaders; plot with ``imshow(..., origin="lower")``.
* The map covers ``[x0, x0 + width*res] x [y0, y0 + height*res]``; everything outside it counts
  as obstacle for robots (see :mod:`narrowpass.world.geometry`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from narrowpass.core.errors import ConfigError


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """A boolean occupancy grid with a resolution (m/cell) and an origin (m).

    Parameters
    ----------
    occupied:
        2-D array (rows = y, columns = x, row 0 at the bottom); any non-zero value is occupied.
        Stored as a read-only boolean array.
    resolution:
        Side of one square cell in metres (> 0).
    origin:
        World position ``(x0, y0)`` of the lower-left corner of cell ``(0, 0)``.
    name:
        A label for plots and datasets (not part of the map's identity).
    """

    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)
    name: str = field(default="grid", compare=False)

    def __post_init__(self) -> None:
        occ = np.asarray(self.occupied)
        if occ.ndim != 2:
            raise ConfigError("occupied", f"must be a 2-D array, got shape {occ.shape}")
        if occ.shape[0] < 1 or occ.shape[1] < 1:
            raise ConfigError("occupied", f"must have at least one cell, got shape {occ.shape}")
        if occ.dtype != np.bool_:
            if not np.issubdtype(occ.dtype, np.number):
                raise ConfigError("occupied", f"must be boolean or numeric, got dtype {occ.dtype}")
            if not np.all(np.isfinite(occ)):
                raise ConfigError("occupied", "contains NaN or infinite values")
            occ = occ != 0
        occ = np.ascontiguousarray(occ, dtype=np.bool_)
        occ.flags.writeable = False
        res = float(self.resolution)
        if not np.isfinite(res) or res <= 0:
            raise ConfigError("resolution", f"must be a positive finite number of metres, got {self.resolution!r}")
        try:
            x0, y0 = (float(v) for v in self.origin)
        except (TypeError, ValueError) as exc:
            raise ConfigError("origin", f"must be two numbers (x0, y0), got {self.origin!r}") from exc
        if not (np.isfinite(x0) and np.isfinite(y0)):
            raise ConfigError("origin", f"must be finite, got {self.origin!r}")
        object.__setattr__(self, "occupied", occ)
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "origin", (x0, y0))

    # --- shape and extent -------------------------------------------------------------------
    @property
    def height(self) -> int:
        """Number of rows (cells along y)."""
        return int(self.occupied.shape[0])

    @property
    def width(self) -> int:
        """Number of columns (cells along x)."""
        return int(self.occupied.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World bounds ``(xmin, xmax, ymin, ymax)`` of the map (also matplotlib's ``extent``)."""
        x0, y0 = self.origin
        return (x0, x0 + self.width * self.resolution, y0, y0 + self.height * self.resolution)

    @property
    def size_m(self) -> tuple[float, float]:
        """Map size ``(width, height)`` in metres."""
        return (self.width * self.resolution, self.height * self.resolution)

    # --- coordinates ------------------------------------------------------------------------
    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Cell indices ``(row, col)`` (int64, shape ``(..., 2)``) of the cells containing ``xy``.

        ``xy`` has shape ``(..., 2)`` with columns ``(x, y)``. A point on a boundary between
        cells belongs to the cell above / to the right. Indices are not clipped: points outside
        the map give indices outside ``[0, height) x [0, width)``.
        """
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """World position ``(x, y)`` of the centres of cells ``rc`` (shape ``(..., 2)``: row, col)."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.origin[0] + (rc[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (rc[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Whether each point of ``xy`` (shape ``(..., 2)``) lies inside the map (boundary included)."""
        xy = np.asarray(xy, dtype=np.float64)
        xmin, xmax, ymin, ymax = self.extent
        return (xy[..., 0] >= xmin) & (xy[..., 0] <= xmax) & (xy[..., 1] >= ymin) & (xy[..., 1] <= ymax)

    def occupied_at(self, xy: np.ndarray) -> np.ndarray:
        """Occupancy of the cell containing each point; points outside the map count as occupied."""
        rc = self.world_to_cell(xy)
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < self.height) & (rc[..., 1] >= 0) & (rc[..., 1] < self.width)
        out = np.ones(rc.shape[:-1], dtype=bool)
        out[inside] = self.occupied[rc[..., 0][inside], rc[..., 1][inside]]
        return out

    # --- identity ---------------------------------------------------------------------------
    def fingerprint(self) -> str:
        """SHA-256 of the cells, resolution and origin: identifies a map in datasets and checkpoints."""
        h = hashlib.sha256()
        h.update(np.asarray(self.shape, dtype=np.int64).tobytes())
        h.update(np.packbits(self.occupied).tobytes())
        h.update(np.asarray([self.resolution, *self.origin], dtype=np.float64).tobytes())
        return h.hexdigest()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, OccupancyGrid):
            return NotImplemented
        return (
            self.shape == other.shape
            and self.resolution == other.resolution
            and self.origin == other.origin
            and bool(np.array_equal(self.occupied, other.occupied))
        )

    def __hash__(self) -> int:
        return hash(self.fingerprint())

    def __repr__(self) -> str:
        w, h = self.size_m
        return (
            f"OccupancyGrid(name={self.name!r}, shape={self.shape}, resolution={self.resolution:g} m, "
            f"origin={self.origin}, size={w:g} x {h:g} m, occupied={self.occupied.mean():.1%})"
        )
