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

import numpy as np
from scipy import ndimage

from narrowpass.geometry import CollisionModel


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
    """

    def __init__(self, model: CollisionModel, outer: bool = False, step: float | None = None) -> None:
        grid = model.grid
        self.model = model
        self.outer = outer
        self.step = step or min(grid.resolution, model.robot_size / 4) / 4
        self.test_model = CollisionModel(grid, model.robot_size - self.step) if outer else model
        xmin, xmax, ymin, ymax = grid.extent
        self.x0, self.y0 = xmin + self.step / 2, ymin + self.step / 2
        nx = int(np.floor((xmax - self.x0) / self.step)) + 1
        ny = int(np.floor((ymax - self.y0) / self.step)) + 1
        xs = self.x0 + self.step * np.arange(nx)
        ys = self.y0 + self.step * np.arange(ny)
        pts = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).reshape(-1, 2)
        free = ~self.test_model.footprint_collides(pts).reshape(ny, nx)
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
