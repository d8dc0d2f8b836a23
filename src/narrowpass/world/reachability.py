"""Single-robot reachability on a fine lattice of positions, in two directions of certainty.

* :func:`surely_reachable` (inner approximation): nodes where the robot itself fits, joined
  4-neighbour. Moving between 4-adjacent free nodes sweeps only the union of the two footprints,
  so two nodes of one component are joined by a valid path; ``True`` is therefore a proof. It may
  say ``False`` for a passage only slightly wider than the robot.
* :func:`surely_unreachable` (outer approximation): nodes where a robot *smaller by one lattice
  step* fits, joined 8-neighbour. Any valid path of the real robot maps, node by nearest node
  (within half a step per axis), onto a chain of 8-adjacent nodes whose shrunken footprints lie
  inside the real footprints along the path; so if the goal's node is not in the start's
  component, no path exists and ``True`` is a proof.

Planners use the second to report an unreachable goal at once instead of after the time budget;
scenario sampling uses the first to draw only solvable problems.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from narrowpass.core.errors import check_memory
from narrowpass.world.geometry import EPS, CollisionModel

CHUNK_NODES = 1 << 18
"""Positions whose footprints are tested in one batch: bounds the test's temporaries."""
FOOTPRINT_TEST_BYTES = 80
"""Peak bytes per position of one batch of footprint tests (the positions and the test's
temporaries; 72-74 measured with tracemalloc)."""
NODE_BYTES = 6
"""Peak bytes per lattice node while its components are labelled: the free mask (1) and the int32
labels (4); 5.0-5.5 measured on a 5.8 million node lattice."""


def describe_lattice(what: str, model: CollisionModel, nx: int, ny: int, step: float) -> str:
    """``"the search lattice of map 'x' (10 m x 7 m; 94 x 64 nodes at 0.1 m)"``: how memory errors name a lattice."""
    w, h = model.grid.size_m
    return f"the {what} of map {model.grid.name!r} ({w:g} m x {h:g} m; {nx} x {ny} nodes at {step:g} m)"


def free_placement_fraction(model: CollisionModel) -> float:
    """The fraction of the robot's placements on cell corners (inside the map) whose footprint
    covers no occupied cell; 0 when the robot fits nowhere on the map.

    A square of side ``s`` at a cell corner covers ``k = ceil(s / resolution)`` cells per axis and
    anywhere else at least as many, so a free placement exists if and only if one of these does
    (up to the collision model's :data:`~narrowpass.world.geometry.EPS` of a cell). The fraction
    estimates the share of any fine lattice's nodes where the robot fits."""
    grid = model.grid
    k = max(1, math.ceil(model.robot_size / grid.resolution - EPS))
    rows, cols = grid.shape
    if k > rows or k > cols:
        return 0.0
    table = np.zeros((rows + 1, cols + 1), dtype=np.int32 if rows * cols < 2**31 else np.int64)
    np.cumsum(np.cumsum(grid.occupied, axis=0, dtype=table.dtype), axis=1, out=table[1:, 1:])
    covered = table[k:, k:] - table[:-k, k:] - table[k:, :-k] + table[:-k, :-k]
    return float(np.count_nonzero(covered == 0)) / covered.size


def default_step(resolution: float, robot_size: float) -> float:
    """The default lattice step: a quarter of the smaller of one cell and a quarter robot."""
    return min(resolution, robot_size / 4) / 4


def _layout(model: CollisionModel, step: float) -> tuple[float, float, int, int]:
    """``(x0, y0, nx, ny)`` of the lattice of ``model`` at ``step``: nodes at cell-step centres."""
    xmin, xmax, ymin, ymax = model.grid.extent
    x0, y0 = xmin + step / 2, ymin + step / 2
    return x0, y0, int(np.floor((xmax - x0) / step)) + 1, int(np.floor((ymax - y0) / step)) + 1


def lattice_bytes(model: CollisionModel, outer: bool = False, step: float | None = None) -> int:
    """Estimated peak memory (bytes) of :class:`PositionLattice` ``(model, outer, step)``: the free
    mask and one batch of footprint tests (:data:`FOOTPRINT_TEST_BYTES` per position), or the
    labelling (:data:`NODE_BYTES` per node), whichever is larger; for the outer lattice also the
    shrunken robot's summed-area table."""
    step = step or default_step(model.grid.resolution, model.robot_size)
    _, _, nx, ny = _layout(model, step)
    nodes = nx * ny
    batch = min(nodes, max(nx, CHUNK_NODES))  # whole rows at a time
    table = 8 * (model.grid.height + 1) * (model.grid.width + 1) if outer else 0
    return int(max(nodes + FOOTPRINT_TEST_BYTES * batch, NODE_BYTES * nodes) + table)


class PositionLattice:
    """Connected components of free lattice positions of one robot (see the module docstring).

    Parameters
    ----------
    model:
        The collision model (map and robot size).
    outer:
        ``False``: inner approximation (real robot, 4-neighbour); ``True``: outer approximation
        (robot shrunk by one step, 8-neighbour).
    step:
        Lattice spacing in metres; default a quarter of the smaller of one cell and a quarter robot.

    The memory it takes is estimated (:func:`lattice_bytes`) and checked against what is available
    before anything is allocated (:class:`~narrowpass.core.errors.InsufficientMemoryError`); the
    footprints are tested a batch of rows at a time, so a large lattice costs about 5 bytes a node.
    """

    def __init__(self, model: CollisionModel, outer: bool = False, step: float | None = None) -> None:
        grid = model.grid
        self.model = model
        self.outer = outer
        self.step = step or default_step(grid.resolution, model.robot_size)
        self.x0, self.y0, nx, ny = _layout(model, self.step)
        what = "reachability proof lattice" if outer else "reachability lattice"
        check_memory(describe_lattice(what, model, nx, ny, self.step), lattice_bytes(model, outer, self.step))
        self.test_model = CollisionModel(grid, model.robot_size - self.step) if outer else model
        xs = self.x0 + self.step * np.arange(nx)
        ys = self.y0 + self.step * np.arange(ny)
        free = np.empty((ny, nx), dtype=bool)
        rows = max(1, CHUNK_NODES // nx)
        for i in range(0, ny, rows):
            pts = np.stack(np.meshgrid(xs, ys[i:i + rows], indexing="xy"), axis=-1).reshape(-1, 2)
            free[i:i + rows] = ~self.test_model.footprint_collides(pts).reshape(-1, nx)
        structure = np.ones((3, 3), dtype=bool) if outer else None
        self.labels, self.count = ndimage.label(free, structure=structure)

    def node(self, i: int, j: int) -> np.ndarray:
        return np.array([self.x0 + j * self.step, self.y0 + i * self.step])

    def component(self, p: np.ndarray) -> int:
        """Label of the component of position ``p`` (0: none)."""
        p = np.asarray(p, dtype=np.float64)
        ny, nx = self.labels.shape
        fi = (p[1] - self.y0) / self.step
        fj = (p[0] - self.x0) / self.step
        if self.outer:
            # The nearest node (within half a step per axis) holds the shrunken robot if p holds the real one.
            i, j = int(np.clip(np.rint(fi), 0, ny - 1)), int(np.clip(np.rint(fj), 0, nx - 1))
            return int(self.labels[i, j])
        for i in (int(np.floor(fi)), int(np.floor(fi)) + 1):
            for j in (int(np.floor(fj)), int(np.floor(fj)) + 1):
                if 0 <= i < ny and 0 <= j < nx and self.labels[i, j]:
                    if not self.model.sweep_collides(p, self.node(i, j))[0]:
                        return int(self.labels[i, j])
        return 0


_CACHE: dict[tuple[str, float, float, bool, float | None], PositionLattice] = {}


def position_lattice(model: CollisionModel, outer: bool, step: float | None = None) -> PositionLattice:
    """The lattice of ``model``, cached per map content, robot size, margin and step (built once per map)."""
    key = (model.grid.fingerprint(), model.robot_size, model.margin, outer, step)
    lat = _CACHE.get(key)
    if lat is None:
        if len(_CACHE) >= 32:
            _CACHE.pop(next(iter(_CACHE)))
        lat = _CACHE[key] = PositionLattice(model, outer=outer, step=step)
    return lat


def surely_reachable(model: CollisionModel, a: np.ndarray, b: np.ndarray, step: float | None = None) -> bool:
    """``True`` proves that one robot alone can move from ``a`` to ``b`` (``step``: the lattice's,
    default :class:`PositionLattice`'s; the map's cell size is much cheaper on large maps and still
    finds every corridor at least one cell wider than the robot)."""
    lat = position_lattice(model, False, step)
    la = lat.component(a)
    return bool(la != 0 and la == lat.component(b))


def surely_unreachable(model: CollisionModel, a: np.ndarray, b: np.ndarray) -> bool:
    """``True`` proves that one robot alone cannot move from ``a`` to ``b`` (both assumed collision-free)."""
    lat = position_lattice(model, True)
    return bool(lat.component(a) != lat.component(b))
