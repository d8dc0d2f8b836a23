"""Several maps stacked for the compiled kernels, so that one call serves worlds on different maps.

A :class:`MapAtlas` holds ``M`` *slots*, one map each, as arrays over the slot axis that the simulator's
step, render and valid-action kernels index with each world's slot (``map_of[k]``):

``occupied``  ``uint8 (M, Hmax, Wmax)``
    Slot ``m``'s cells (1 occupied) in ``[m, :rows_m, :cols_m]``; the rest is padding, marked occupied.
``shapes``  ``int64 (M, 2)``
    Each map's true ``(rows, cols)``. The kernels read slot ``m`` through the view
    ``occupied[m, :rows_m, :cols_m]`` (:func:`slot_map`), so every bound, clamp and wall test
    sees exactly the single map it would see alone; the padding is never read.
``origins (M, 2)``, ``resolutions (M,)``, ``half_cells (M,)``  ``float64``
    The map's origin and cell size, and the robot's half side in its cells (``robot_size / 2 / res``,
    the :class:`~narrowpass.world.geometry.CollisionModel`'s own number).
``padded``  ``uint8 (M, Hp, Wp)`` (only with ``view_size``)
    What the observation renderer samples: slot ``m``'s cells as 0 / 255, surrounded by ``pads[m] =
    ceil(view_size / 2 / res) + 2`` rings of 255 (outside the map is obstacle), in
    ``[m, :hp_m, :wp_m]`` with ``(hp_m, wp_m) = padded_shapes[m]``; the rest is 255.

``nearest``  ``int64 (M, 2, Hmax + 2, Wmax + 2)`` (filled for a slot the first time :meth:`clearance` needs it)
    Each slot's :class:`~narrowpass.world.geometry.CollisionModel`'s nearest-occupied-cell indices (its
    map padded by one occupied ring), so that :meth:`clearance` of worlds on many maps is one compiled
    call that gives each point exactly its own map's ``CollisionModel.clearance``.

The arrays are replaced (grown) when a map needs more room: read them from the atlas at each call.

Slots
    :meth:`acquire` puts a map in a slot and counts one more world on it: a map that is already
    there (the same :meth:`~narrowpass.maps.grid.OccupancyGrid.fingerprint`: cells, resolution and
    origin; the name is not compared) reuses its slot, whether worlds still use it or not; otherwise
    the first slot that no world uses any more is overwritten, and only then is a new one added.
    :meth:`release` counts one world fewer. A slot's map therefore changes only while no world is on
    it. Each slot has one :class:`~narrowpass.world.geometry.CollisionModel`, shared by its worlds.
"""

from __future__ import annotations

import math
import weakref

import numba
import numpy as np

from narrowpass.core.errors import ConfigError, check_number
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geometry import H2H_EPS, CollisionModel, clearance_kernel


@numba.njit(cache=True, inline="always")
def slot_map(occupied: np.ndarray, shapes: np.ndarray, origins: np.ndarray, resolutions: np.ndarray,
             half_cells: np.ndarray, m: int) -> tuple[np.ndarray, float, float, float, float]:
    """Slot ``m`` of :attr:`MapAtlas.kernel_args` as a single-map kernel sees its map: ``(occ, ox, oy,
    res, half_cells)``, ``occ`` the cells at their true shape."""
    return (occupied[m, :shapes[m, 0], :shapes[m, 1]], origins[m, 0], origins[m, 1], resolutions[m],
            half_cells[m])


def render_pad(resolution: float, view_size: float) -> int:
    """Rings of outside cells around a map so that a view centred anywhere on it samples only the
    padded array (half a view, plus 2 for rounding)."""
    return int(math.ceil(0.5 * view_size / resolution)) + 2


class MapAtlas:
    """Maps in slots, stacked into the arrays the kernels read (module docstring).

    Parameters
    ----------
    robot_size, margin:
        The robots' side and robot-robot margin in metres (every slot's collision model has them).
    view_size:
        The observation window's side in metres; ``None``: no render stack (masks and steps only).
    """

    def __init__(self, robot_size: float, margin: float = 0.0, view_size: float | None = None) -> None:
        if view_size is not None:
            check_number("view_size", view_size, positive=True, unit="metres")
        check_number("robot_size", robot_size, positive=True, unit="metres")
        check_number("margin", margin, nonnegative=True, unit="metres")
        self.robot_size, self.margin, self.view_size = float(robot_size), float(margin), view_size
        self.grids: list[OccupancyGrid] = []
        self.models: list[CollisionModel] = []
        self._fingerprints: list[str] = []
        self._users = np.zeros(0, dtype=np.int64)
        self.occupied = np.ones((0, 1, 1), dtype=np.uint8)
        self.shapes = np.zeros((0, 2), dtype=np.int64)
        self.origins = np.zeros((0, 2))
        self.resolutions = np.zeros(0)
        self.half_cells = np.zeros(0)
        self.padded = np.full((0, 1, 1), 255, dtype=np.uint8)
        self.padded_shapes = np.zeros((0, 2), dtype=np.int64)
        self.pads = np.zeros(0, dtype=np.int64)
        self.nearest = np.zeros((0, 2, 1, 1), dtype=np.int64)
        self._has_nearest = np.zeros(0, dtype=bool)

    @property
    def num_slots(self) -> int:
        return len(self.grids)

    @property
    def users(self) -> np.ndarray:
        """``int64 (M,)``: how many worlds are on each slot (0: the slot may be overwritten)."""
        return self._users[:self.num_slots].copy()

    @property
    def reach(self) -> float:
        """The robot-robot contact distance the kernels test against (``size + margin - H2H_EPS``)."""
        return self.robot_size + self.margin - H2H_EPS

    @property
    def kernel_args(self) -> tuple:
        """``(occupied, shapes, origins, resolutions, half_cells, reach)``: what the collision kernels take
        (the stacked counterpart of :attr:`CollisionModel.kernel_args`)."""
        return self.occupied, self.shapes, self.origins, self.resolutions, self.half_cells, self.reach

    @property
    def render_args(self) -> tuple:
        """``(padded, padded_shapes, pads, origins, resolutions)``: what the observation renderer takes."""
        if self.view_size is None:
            raise ConfigError("view_size", "this map atlas was built without a view size, so it has no render stack")
        return self.padded, self.padded_shapes, self.pads, self.origins, self.resolutions

    # --- slots ------------------------------------------------------------------------------------
    def slot_of(self, grid: OccupancyGrid) -> int | None:
        """The slot holding ``grid`` (the same fingerprint), or ``None``."""
        for m, g in enumerate(self.grids):
            if g is grid:
                return m
        fingerprint = grid.fingerprint()
        return self._fingerprints.index(fingerprint) if fingerprint in self._fingerprints else None

    def acquire(self, grid: OccupancyGrid, count: int = 1) -> int:
        """The slot of ``grid`` with ``count`` more worlds on it (module docstring: which slot)."""
        if not isinstance(grid, OccupancyGrid):
            raise ConfigError("grid", f"must be an OccupancyGrid, got {type(grid).__name__}")
        m = self.slot_of(grid)
        if m is None:
            free = np.flatnonzero(self.users == 0)
            m = int(free[0]) if len(free) else self._new_slot()
            self._write(m, grid, CollisionModel(grid, self.robot_size, self.margin))
        self._users[m] += count
        return m

    def release(self, slot: int, count: int = 1) -> None:
        """``count`` worlds fewer on ``slot`` (its map stays until another map needs the slot)."""
        if not 0 <= slot < self.num_slots or self._users[slot] < count:
            raise ValueError(f"slot {slot} has {self._users[slot] if 0 <= slot < self.num_slots else 'no'} "
                             f"worlds on it, cannot release {count}")
        self._users[slot] -= count

    def _new_slot(self) -> int:
        """Append an empty slot (capacity grows by doubling, so a run that adds maps copies little)."""
        m = self.num_slots
        self.grids.append(None)  # type: ignore[arg-type]  # written at once by _write
        self.models.append(None)  # type: ignore[arg-type]
        self._fingerprints.append("")
        if m >= len(self._users):
            capacity = max(2 * len(self._users), 1)
            self._users = _grown(self._users, (capacity,), 0)
            self.shapes = _grown(self.shapes, (capacity, 2), 0)
            self.origins = _grown(self.origins, (capacity, 2), 0.0)
            self.resolutions = _grown(self.resolutions, (capacity,), 1.0)
            self.half_cells = _grown(self.half_cells, (capacity,), 0.0)
            self.padded_shapes = _grown(self.padded_shapes, (capacity, 2), 0)
            self.pads = _grown(self.pads, (capacity,), 0)
            self._has_nearest = _grown(self._has_nearest, (capacity,), False)
            self.nearest = _grown(self.nearest, (capacity, *self.nearest.shape[1:]), 0)
            self.occupied = _grown(self.occupied, (capacity, *self.occupied.shape[1:]), 1)
            self.padded = _grown(self.padded, (capacity, *self.padded.shape[1:]), 255)
        return m

    def _write(self, m: int, grid: OccupancyGrid, model: CollisionModel) -> None:
        """Put ``grid`` (with its collision model) into slot ``m``, growing the stacks to fit it."""
        rows, cols = grid.shape
        self.occupied = _grown(self.occupied, (len(self.occupied), max(self.occupied.shape[1], rows),
                                               max(self.occupied.shape[2], cols)), 1)
        self.occupied[m] = 1
        self.occupied[m, :rows, :cols] = grid.occupied
        self.shapes[m] = rows, cols
        self.origins[m] = grid.origin
        self.resolutions[m] = grid.resolution
        self.half_cells[m] = model._half_cells
        if self.view_size is not None:
            pad = render_pad(grid.resolution, self.view_size)
            hp, wp = rows + 2 * pad, cols + 2 * pad
            self.padded = _grown(self.padded, (len(self.padded), max(self.padded.shape[1], hp),
                                               max(self.padded.shape[2], wp)), 255)
            self.padded[m] = 255
            self.padded[m, pad:pad + rows, pad:pad + cols] = np.where(grid.occupied, 255, 0)
            self.pads[m] = pad
            self.padded_shapes[m] = hp, wp
        self._has_nearest[m] = False
        self.grids[m], self.models[m], self._fingerprints[m] = grid, model, grid.fingerprint()

    # --- clearance ----------------------------------------------------------------------------
    def clearance(self, xy: np.ndarray, map_of: np.ndarray) -> np.ndarray:
        """``float64 (N,)``: each point's :meth:`~narrowpass.world.geometry.CollisionModel.clearance` on its
        slot ``map_of[n]``'s map (``xy (N, 2)`` in metres, ``map_of`` ``(N,)``), in one compiled call; equal
        to the slot's own model's (tested)."""
        xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
        slots = np.ascontiguousarray(map_of, dtype=np.int64).reshape(-1)
        if slots.shape != (len(xy),) or (len(slots) and not (0 <= slots.min() and slots.max() < self.num_slots)):
            raise ValueError(f"map_of must hold one slot of the atlas's {self.num_slots} per point ({len(xy)}), "
                             f"got {np.asarray(map_of).tolist()!r}")
        for m in np.unique(slots):
            if not self._has_nearest[m]:
                self._write_nearest(int(m))
        out = np.empty(len(xy))
        clearance_kernel(self.nearest, self.shapes, self.origins, self.resolutions, slots, xy, out)
        return out

    def _write_nearest(self, m: int) -> None:
        idx = self.models[m]._nearest_occupied  # (2, rows + 2, cols + 2)
        self.nearest = _grown(self.nearest, (len(self.nearest), 2, max(self.nearest.shape[2], idx.shape[1]),
                                             max(self.nearest.shape[3], idx.shape[2])), 0)
        self.nearest[m, :, :idx.shape[1], :idx.shape[2]] = idx
        self._has_nearest[m] = True


def point_clearance(model: CollisionModel | MapAtlas, xy: np.ndarray, map_of: np.ndarray | None = None) -> np.ndarray:
    """``(N,)``: the clearance of points ``xy (N, 2)`` on ``model``'s map, or with ``model`` a :class:`MapAtlas`
    each on its slot ``map_of[n]``: the one call the IRL features and the expert's cost make for worlds on
    one map or on many."""
    if isinstance(model, MapAtlas):
        if map_of is None:
            raise ValueError("clearance on a MapAtlas needs map_of, each point's slot (N,)")
        return model.clearance(xy, map_of)
    if map_of is not None:
        raise ValueError("map_of selects slots of a MapAtlas; a CollisionModel has one map")
    return model.clearance(xy)


def _grown(a: np.ndarray, shape: tuple[int, ...], fill: float) -> np.ndarray:
    """``a`` itself if it already has ``shape``, else a new array of ``shape`` filled with ``fill`` and
    ``a`` copied into its leading corner."""
    if a.shape == shape:
        return a
    out = np.full(shape, fill, dtype=a.dtype)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out


def model_kernel_args(model: CollisionModel) -> tuple:
    """:attr:`MapAtlas.kernel_args` of a one-slot atlas holding ``model``'s map (slot 0), as views of
    the map's own cells: how a single collision model calls the stacked kernels (with ``map_of`` all 0).
    Remembered per model (the arrays hold the map's cells, not the model, which may go)."""
    args = _MODEL_KERNEL_ARGS.get(model)
    if args is None:
        occupied, ox, oy, res, half_cells, reach = model.kernel_args
        args = (occupied.view(np.uint8)[None], np.array([occupied.shape], dtype=np.int64), np.array([[ox, oy]]),
                np.array([res]), np.array([half_cells]), reach)
        _MODEL_KERNEL_ARGS[model] = args
    return args


_MODEL_KERNEL_ARGS: weakref.WeakKeyDictionary[CollisionModel, tuple] = weakref.WeakKeyDictionary()
