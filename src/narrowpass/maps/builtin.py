"""The reference map of docs/world.md: a wall across the map crossed by corridor - chamber - corridor.

Every dimension is a parameter of :class:`NarrowPassageSpec`. The wall is rasterized by cell
centre: a cell is occupied when its centre lies in the wall and outside the passage. The spec is
validated *after* rasterization, so a corridor that is nominally wide enough but loses a cell to
the grid is reported too.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from narrowpass.core.errors import ConfigError, check_memory
from narrowpass.maps.grid import OccupancyGrid

RASTER_CELL_BYTES = 40
"""Peak bytes per cell of rasterizing the map (cell-centre coordinates and masks; 35 measured with tracemalloc)."""


@dataclass(frozen=True)
class NarrowPassageSpec:
    """Dimensions (metres) of the narrow-passage map; defaults are docs/world.md.

    The passage is centred at ``passage_y``: a corridor of ``corridor_width`` from ``wall_x0`` to
    ``chamber_x0``, a ``(chamber_x1 - chamber_x0) x chamber_height`` chamber, and the corridor
    again from ``chamber_x1`` to ``wall_x1``. ``robot_size`` is used only to validate that one
    robot fits the corridor and two fit the chamber side by side; with ``single_lane=True`` (the
    point of the map) a corridor in which two robots fit side by side is an error too.
    """

    width: float = 10.0
    height: float = 7.0
    resolution: float = 0.06
    wall_x0: float = 2.5
    wall_x1: float = 7.5
    passage_y: float = 3.5
    corridor_width: float = 0.60
    chamber_x0: float = 4.1
    chamber_x1: float = 5.9
    chamber_height: float = 1.80
    robot_size: float = 0.40
    single_lane: bool = True

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if name == "single_lane":
                continue
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(name, f"must be a finite number, got {value!r}")
        for name in ("width", "height", "resolution", "corridor_width", "chamber_height", "robot_size"):
            if getattr(self, name) <= 0:
                raise ConfigError(name, f"must be positive, got {getattr(self, name)!r}")
        if not 0 < self.wall_x0 < self.chamber_x0 < self.chamber_x1 < self.wall_x1 < self.width:
            raise ConfigError(
                "wall_x0/chamber_x0/chamber_x1/wall_x1",
                "must satisfy 0 < wall_x0 < chamber_x0 < chamber_x1 < wall_x1 < width, got "
                f"{self.wall_x0}, {self.chamber_x0}, {self.chamber_x1}, {self.wall_x1} (width {self.width})",
            )
        half = max(self.corridor_width, self.chamber_height) / 2
        if not (half <= self.passage_y <= self.height - half):
            raise ConfigError("passage_y", f"{self.passage_y} puts the passage outside the map (height {self.height})")
        if self.corridor_width > self.chamber_height:
            raise ConfigError("corridor_width", f"{self.corridor_width} m is wider than the chamber ({self.chamber_height} m)")

    # --- rasterization ----------------------------------------------------------------------
    def shape(self) -> tuple[int, int]:
        """Grid shape (rows, cols): enough cells to cover ``width x height``."""
        return (math.ceil(self.height / self.resolution - 1e-9), math.ceil(self.width / self.resolution - 1e-9))

    def build(self) -> OccupancyGrid:
        """Rasterize the map and validate that robots fit where they must (a resolution whose grid would
        not fit in memory is refused first, :class:`~narrowpass.core.errors.InsufficientMemoryError`)."""
        rows, cols = self.shape()
        check_memory(f"the narrow_passage map at {self.resolution:g} m/cell ({rows} x {cols} cells)",
                     RASTER_CELL_BYTES * rows * cols)
        xc = (np.arange(cols) + 0.5) * self.resolution
        yc = (np.arange(rows) + 0.5) * self.resolution
        X, Y = np.meshgrid(xc, yc)
        in_wall = (X >= self.wall_x0) & (X <= self.wall_x1)
        in_corridor = np.abs(Y - self.passage_y) <= self.corridor_width / 2
        in_chamber = (X >= self.chamber_x0) & (X <= self.chamber_x1) & (np.abs(Y - self.passage_y) <= self.chamber_height / 2)
        occupied = in_wall & ~(in_corridor | in_chamber)
        grid = OccupancyGrid(occupied, self.resolution, (0.0, 0.0), name="narrow_passage")
        self._validate_raster(occupied)
        return grid

    def _free_run(self, column: np.ndarray, centre_row: int) -> int:
        """Length (cells) of the free run of ``column`` that contains ``centre_row``."""
        if column[centre_row]:
            return 0
        lo = centre_row
        while lo > 0 and not column[lo - 1]:
            lo -= 1
        hi = centre_row
        while hi < len(column) - 1 and not column[hi + 1]:
            hi += 1
        return hi - lo + 1

    def _validate_raster(self, occupied: np.ndarray) -> None:
        res = self.resolution
        centre_row = int(self.passage_y / res)
        corridor_cols = [c for c in range(occupied.shape[1]) if self._is_corridor_col(c)]
        chamber_cols = [c for c in range(occupied.shape[1]) if self.chamber_x0 <= (c + 0.5) * res <= self.chamber_x1]
        if not corridor_cols or not chamber_cols:
            raise ConfigError("resolution", f"{res} m is too coarse to represent the corridor and chamber")
        corridor_free = min(self._free_run(occupied[:, c], centre_row) for c in corridor_cols) * res
        chamber_free = min(self._free_run(occupied[:, c], centre_row) for c in chamber_cols) * res
        chamber_len = len(chamber_cols) * res
        if corridor_free < self.robot_size:
            raise ConfigError(
                "corridor_width",
                f"{self.corridor_width:g} m rasterizes to a {corridor_free:g} m free corridor at {res:g} m/cell, "
                f"narrower than the robot ({self.robot_size:g} m): no robot can pass",
            )
        if self.single_lane and corridor_free >= 2 * self.robot_size:
            raise ConfigError(
                "corridor_width",
                f"{self.corridor_width:g} m ({corridor_free:g} m free) fits two {self.robot_size:g} m robots side by side; "
                "pass single_lane=False if that is intended",
            )
        if chamber_free < 2 * self.robot_size:
            raise ConfigError(
                "chamber_height",
                f"{self.chamber_height:g} m ({chamber_free:g} m free) cannot hold two {self.robot_size:g} m robots side by side",
            )
        if chamber_len < self.robot_size:
            raise ConfigError("chamber_x0/chamber_x1", f"the chamber ({chamber_len:g} m long) is shorter than the robot")
        if self.wall_x0 < self.robot_size or self.width - self.wall_x1 < self.robot_size:
            raise ConfigError("wall_x0/wall_x1", "the open areas beside the wall must be at least one robot wide")

    def _is_corridor_col(self, c: int) -> bool:
        x = (c + 0.5) * self.resolution
        return (self.wall_x0 <= x < self.chamber_x0) or (self.chamber_x1 < x <= self.wall_x1)


def narrow_passage(**params: float) -> OccupancyGrid:
    """The reference narrow-passage map; keyword arguments override :class:`NarrowPassageSpec` fields."""
    return NarrowPassageSpec(**params).build()


def tiled_narrow_passage(columns: int, rows: int) -> OccupancyGrid:
    """``columns x rows`` copies of the reference map side by side (``3 x 3``: 30 x 21 m, three
    walls of three single-lane passages each): large maps whose every passage is the reference one."""
    for name, value in (("columns", columns), ("rows", rows)):
        if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 20):
            raise ConfigError(name, f"a tiling takes 1 to 20 copies along each axis, got {value!r}")
    base = narrow_passage()
    return OccupancyGrid(np.tile(base.occupied, (rows, columns)), base.resolution, base.origin,
                         name=f"narrow_passage_tiled_{columns}x{rows}")
