"""The collision model: one implementation shared by the simulator, the planners and IRL features.

A robot is an axis-aligned square of side ``size`` centred at ``(x, y)`` (no rotation). All checks
are *exact* for this geometry (docs/world.md) and *batch-first*: they take ``(N, 2)`` positions or
``(N, 4)`` joint configurations ``(x1, y1, x2, y2)`` and return ``(N,)`` booleans.

Contact convention: shapes that only *touch* (share a boundary but no area) do not collide. A
robot exactly as wide as a corridor fits it, and a robot may touch the map edge. To keep this
decision robust to floating-point rounding at cell boundaries, overlaps thinner than
``EPS = 1e-9`` cells (robot-obstacle) or ``H2H_EPS = 1e-9`` m (robot-robot) are treated as
touching.

* ``obs_collision`` - any occupied cell under the footprint (not only its corners), in O(1) per
  query from a summed-area table of the grid.
* ``wall_collision`` - any part of the footprint outside the map.
* ``h2h_collision`` - the two squares, each enlarged by ``margin / 2`` per side, overlap:
  ``max(|x1 - x2|, |y1 - y2|) < size + margin``.
* ``sweep_collides`` / ``joint_motion_valid`` - straight-line motion, checked exactly: the square
  moving from ``p0`` to ``p1`` collides with occupied cell ``c`` iff the centre's segment enters
  ``c`` dilated by ``size / 2`` (an open box; slab test). The robot-robot part of a joint motion
  is the same slab test on the relative motion, which is linear in time when both robots move
  along their segments at once (synchronized, ``t in [0, 1]``).
* ``clearance`` - Euclidean distance from a point to the nearest occupied cell (the map's
  outside counts as occupied), from a distance transform; exact up to the choice among
  near-equidistant cells (see :meth:`CollisionModel.clearance`).
"""

from __future__ import annotations

from functools import cached_property

import numba
import numpy as np
from scipy import ndimage

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid

EPS = 1e-9
"""Overlaps thinner than this many cells are treated as touching (no collision)."""

H2H_EPS = 1e-9
"""Robot-robot overlaps thinner than this many metres are treated as touching."""


def h2h_collision(xy_a: np.ndarray, xy_b: np.ndarray, size: float, margin: float = 0.0) -> np.ndarray:
    """Whether robots at ``xy_a`` and ``xy_b`` (each ``(N, 2)``) overlap: ``max|d| < size + margin``."""
    d = np.abs(np.asarray(xy_a, dtype=np.float64) - np.asarray(xy_b, dtype=np.float64))
    return np.maximum(d[..., 0], d[..., 1]) < size + margin - H2H_EPS


def worst_case_separation(offset: np.ndarray, move: np.ndarray, other_step: float) -> np.ndarray:
    """``(N,)``: the smallest Chebyshev distance between two robot centres while the first moves
    straight by ``move (N, 2)`` and the second, at the same time, straight by any displacement in
    ``[-other_step, other_step]^2`` (``offset (N, 2)``: first centre minus second, at the start).

    At time ``t in [0, 1]`` the second robot can close each axis's gap by at most ``t * other_step``,
    independently, so the distance it can force is ``g(t) = max_k max(0, |offset_k + t move_k| -
    t other_step)``. Without the clamp at 0 the function is convex and piecewise linear, so its minimum
    over ``[0, 1]`` lies at an end, at a kink of one axis's term (``offset_k + t move_k = 0``) or where
    the two terms cross (``|offset_0 + t move_0| = |offset_1 + t move_1|``); all of these are tried.
    Where the clamp bends ``g`` the minimum is 0, and the set where ``g`` is 0 then holds one of those
    times as well. A first robot whose value is at least the contact distance cannot touch the
    second, whatever the second does. With both robots running, a step must therefore end with a
    gap of at least the contact distance plus ``other_step``: robots closer than that can only
    move apart.
    """
    d = np.asarray(offset, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(move, dtype=np.float64).reshape(-1, 2)
    if d.shape != v.shape:
        raise ValueError(f"offset and move must have the same shape, got {d.shape} and {v.shape}")
    if not (np.isfinite(other_step) and other_step >= 0):
        raise ValueError(f"other_step must be a non-negative number of metres, got {other_step!r}")
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # non-finite times are dropped
        times = [np.zeros(len(d)), np.ones(len(d)), -d[:, 0] / v[:, 0], -d[:, 1] / v[:, 1],
                 (d[:, 1] - d[:, 0]) / (v[:, 0] - v[:, 1]), (-d[:, 1] - d[:, 0]) / (v[:, 0] + v[:, 1])]
    best = np.full(len(d), np.inf)
    for t in times:
        t = np.where(np.isfinite(t), np.clip(t, 0.0, 1.0), 0.0)
        gap = np.abs(d + t[:, None] * v).max(axis=1) - t * other_step
        best = np.minimum(best, np.maximum(gap, 0.0))
    return best


@numba.njit(cache=True, inline="always")
def _segment_enters_box(px: float, py: float, dx: float, dy: float,
                        xlo: float, xhi: float, ylo: float, yhi: float) -> bool:
    """Whether ``p + t d``, ``t in [0, 1]``, passes through the *open* box (slab test)."""
    tlo = 0.0
    thi = 1.0
    if dx == 0.0:
        if not (xlo < px < xhi):
            return False
    else:
        t1 = (xlo - px) / dx
        t2 = (xhi - px) / dx
        if t1 > t2:
            t1, t2 = t2, t1
        tlo = max(tlo, t1)
        thi = min(thi, t2)
    if dy == 0.0:
        if not (ylo < py < yhi):
            return False
    else:
        t1 = (ylo - py) / dy
        t2 = (yhi - py) / dy
        if t1 > t2:
            t1, t2 = t2, t1
        tlo = max(tlo, t1)
        thi = min(thi, t2)
    return tlo < thi


@numba.njit(cache=True)
def _sweep_hits(occ: np.ndarray, px: float, py: float, dx: float, dy: float, half: float, eps: float) -> bool:
    """Whether a square (half side ``half``) whose centre moves ``p -> p + d`` (cell units) overlaps
    an occupied cell with positive area. The outside of the map is not checked here."""
    rows, cols = occ.shape
    j0 = max(int(np.floor(min(px, px + dx) - half + eps)), 0)
    j1 = min(int(np.ceil(max(px, px + dx) + half - eps)) - 1, cols - 1)
    i0 = max(int(np.floor(min(py, py + dy) - half + eps)), 0)
    i1 = min(int(np.ceil(max(py, py + dy) + half - eps)) - 1, rows - 1)
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            if occ[i, j] and _segment_enters_box(
                px, py, dx, dy, j - half + eps, j + 1 + half - eps, i - half + eps, i + 1 + half - eps
            ):
                return True
    return False


@numba.njit(cache=True, inline="always")
def _outside(ux: float, uy: float, half: float, rows: int, cols: int, eps: float) -> bool:
    """Whether a footprint centred at ``(ux, uy)`` (cell units) sticks out of the map."""
    return ux - half < -eps or ux + half > cols + eps or uy - half < -eps or uy + half > rows + eps


@numba.njit(cache=True)
def _sweep_collides_kernel(occ: np.ndarray, u0: np.ndarray, u1: np.ndarray, half: float, eps: float) -> np.ndarray:
    """Exact obstacle check of squares swept from ``u0`` to ``u1`` (``(N, 2)``, cell units)."""
    n = u0.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        out[k] = _sweep_hits(occ, u0[k, 0], u0[k, 1], u1[k, 0] - u0[k, 0], u1[k, 1] - u0[k, 1], half, eps)
    return out


@numba.njit(cache=True)
def _joint_edge_valid(occ: np.ndarray, ox: float, oy: float, res: float, half: float, reach: float,
                      a: np.ndarray, b: np.ndarray, eps: float) -> bool:
    """Validity of the straight joint motion ``a -> b`` (``(4,)`` each, metres): walls, obstacles, robots."""
    rows, cols = occ.shape
    dxa = b[0] - a[0]
    dya = b[1] - a[1]
    dxb = b[2] - a[2]
    dyb = b[3] - a[3]
    if _segment_enters_box(a[0] - a[2], a[1] - a[3], dxa - dxb, dya - dyb, -reach, reach, -reach, reach):
        return False
    for r in range(2):
        ux0 = (a[2 * r] - ox) / res
        uy0 = (a[2 * r + 1] - oy) / res
        ux1 = (b[2 * r] - ox) / res
        uy1 = (b[2 * r + 1] - oy) / res
        if (_outside(ux0, uy0, half, rows, cols, eps) or _outside(ux1, uy1, half, rows, cols, eps)
                or _sweep_hits(occ, ux0, uy0, ux1 - ux0, uy1 - uy0, half, eps)):
            return False
    return True


@numba.njit(cache=True)
def _joint_motion_valid_kernel(occ: np.ndarray, ox: float, oy: float, res: float, half: float, reach: float,
                               q0: np.ndarray, q1: np.ndarray, eps: float) -> np.ndarray:
    """``(N,)`` validity of straight joint motions ``q0 -> q1`` (``(N, 4)``, metres)."""
    n = q0.shape[0]
    out = np.empty(n, dtype=np.bool_)
    for k in range(n):
        out[k] = _joint_edge_valid(occ, ox, oy, res, half, reach, q0[k], q1[k], eps)
    return out


@numba.njit(cache=True)
def _relative_sweep_collides_kernel(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray,
                                    reach: float) -> np.ndarray:
    """Whether robots a and b, moving linearly and synchronously, come within ``max|d| < reach``."""
    n = a0.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        px = a0[k, 0] - b0[k, 0]
        py = a0[k, 1] - b0[k, 1]
        dx = (a1[k, 0] - a0[k, 0]) - (b1[k, 0] - b0[k, 0])
        dy = (a1[k, 1] - a0[k, 1]) - (b1[k, 1] - b0[k, 1])
        out[k] = _segment_enters_box(px, py, dx, dy, -reach, reach, -reach, reach)
    return out


def _kernel_ready(a: np.ndarray) -> np.ndarray:
    """A C-contiguous, *writable* float64 array (copied only if needed).

    Numba compiles a separate version of a kernel for read-only arrays (e.g. ``np.broadcast_to``
    views or frozen problem arrays); always passing writable ones keeps a single compiled version,
    so no compilation happens in the middle of a timed planning query.
    """
    return np.require(a, dtype=np.float64, requirements=["C", "W"])


def _as_points(xy: np.ndarray, name: str = "xy") -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim == 1 and xy.shape[0] == 2:
        xy = xy[None, :]
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {xy.shape}")
    return _kernel_ready(xy)


def _as_joint(q: np.ndarray, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1 and q.shape[0] == 4:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"{name} must have shape (N, 4) = (x1, y1, x2, y2), got {q.shape}")
    return _kernel_ready(q)


class CollisionModel:
    """Exact collision checks of square robots of side ``robot_size`` on an occupancy grid.

    Parameters
    ----------
    grid:
        The map.
    robot_size:
        Side of the square footprint in metres (> 0).
    margin:
        Extra robot-robot safety distance in metres (>= 0): robots collide when
        ``max(|x1 - x2|, |y1 - y2|) < robot_size + margin``. Obstacle checks use the bare footprint.
    """

    def __init__(self, grid: OccupancyGrid, robot_size: float, margin: float = 0.0) -> None:
        if not np.isfinite(robot_size) or robot_size <= 0:
            raise ConfigError("robot_size", f"must be a positive number of metres, got {robot_size!r}")
        if not np.isfinite(margin) or margin < 0:
            raise ConfigError("margin", f"must be a non-negative number of metres, got {margin!r}")
        self.grid = grid
        self.robot_size = float(robot_size)
        self.margin = float(margin)
        self._res = grid.resolution
        self._origin = np.asarray(grid.origin, dtype=np.float64)
        self._half_cells = 0.5 * self.robot_size / self._res
        occ = grid.occupied
        # Summed-area table with a zero row and column in front: S[i, j] = occ[:i, :j].sum().
        sat = np.zeros((occ.shape[0] + 1, occ.shape[1] + 1), dtype=np.int64)
        sat[1:, 1:] = occ.astype(np.int64).cumsum(0).cumsum(1)
        self._sat = sat

    # --- footprint at a position ------------------------------------------------------------
    def _footprint_cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Inclusive cell ranges ``(i0, i1, j0, j1)`` overlapped (with positive area) by each footprint."""
        u = (xy - self._origin) / self._res
        h = self._half_cells
        j0 = np.floor(u[:, 0] - h + EPS).astype(np.int64)
        j1 = np.ceil(u[:, 0] + h - EPS).astype(np.int64) - 1
        i0 = np.floor(u[:, 1] - h + EPS).astype(np.int64)
        i1 = np.ceil(u[:, 1] + h - EPS).astype(np.int64) - 1
        return i0, i1, j0, j1

    def obs_collision(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)``: whether any occupied cell lies (with positive area) under each footprint."""
        xy = _as_points(xy)
        i0, i1, j0, j1 = self._footprint_cells(xy)
        rows, cols = self.grid.shape
        i0 = np.clip(i0, 0, rows)
        j0 = np.clip(j0, 0, cols)
        i1 = np.clip(i1 + 1, 0, rows)
        j1 = np.clip(j1 + 1, 0, cols)
        s = self._sat
        count = s[i1, j1] - s[i0, j1] - s[i1, j0] + s[i0, j0]
        return (count > 0) & (i1 > i0) & (j1 > j0)

    def wall_collision(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)``: whether any part of each footprint lies outside the map."""
        xy = _as_points(xy)
        u = (xy - self._origin) / self._res
        h = self._half_cells
        rows, cols = self.grid.shape
        return (
            (u[:, 0] - h < -EPS) | (u[:, 0] + h > cols + EPS) | (u[:, 1] - h < -EPS) | (u[:, 1] + h > rows + EPS)
        )

    def footprint_collides(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)``: obstacle or wall collision of each footprint."""
        xy = _as_points(xy)
        return self.obs_collision(xy) | self.wall_collision(xy)

    def h2h_collision(self, xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
        """``(N,)``: whether the two robots overlap (with this model's size and margin)."""
        return h2h_collision(_as_points(xy_a, "xy_a"), _as_points(xy_b, "xy_b"), self.robot_size, self.margin)

    def why_invalid(self, positions: np.ndarray, what: str = "position") -> str | None:
        """Why both robots' ``positions`` ``(2, 2)`` (their ``what``: start, goal...) are not a valid
        joint state, in words (``"robot 0's start (-5, -5) puts its footprint outside the map"``),
        or ``None`` when they are valid."""
        q = np.asarray(positions, dtype=np.float64).reshape(2, 2)

        def fmt(p: np.ndarray) -> str:
            return f"({p[0]:.6g}, {p[1]:.6g})"

        for i in range(2):
            if self.wall_collision(q[i])[0]:
                return f"robot {i}'s {what} {fmt(q[i])} puts its footprint outside the map"
            if self.obs_collision(q[i])[0]:
                return f"robot {i}'s {what} {fmt(q[i])} is in collision with an obstacle"
        if self.h2h_collision(q[0], q[1])[0]:
            return f"the two robots' {what}s {fmt(q[0])} and {fmt(q[1])} overlap"
        return None

    def state_valid(self, q: np.ndarray) -> np.ndarray:
        """``(N,)``: joint configurations ``(x1, y1, x2, y2)`` free of obstacle, wall and robot collisions.

        A state is the zero-length motion from itself, so this shares the compiled motion kernel.
        """
        q = _as_joint(q)
        return self.joint_motion_valid(q, q)

    # --- motion -----------------------------------------------------------------------------
    def sweep_collides(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """``(N,)``: whether a robot moving straight from ``p0`` to ``p1`` hits an obstacle or the wall.

        Exact: every occupied cell near the swept area is tested against the centre's segment
        (no sampling, so no corner is cut between samples). The map is convex, so the wall part
        reduces to the two end footprints.
        """
        p0 = _as_points(p0, "p0")
        p1 = _as_points(p1, "p1")
        if p0.shape != p1.shape:
            raise ValueError(f"p0 and p1 must have the same shape, got {p0.shape} and {p1.shape}")
        u0 = (p0 - self._origin) / self._res
        u1 = (p1 - self._origin) / self._res
        obs = _sweep_collides_kernel(self.grid.occupied, u0, u1, self._half_cells, EPS)
        return obs | self.wall_collision(p0) | self.wall_collision(p1)

    def h2h_sweep_collides(self, a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
        """``(N,)``: whether robots moving ``a0 -> a1`` and ``b0 -> b1`` at once ever overlap (exact)."""
        a0, a1, b0, b1 = (_as_points(v, n) for v, n in ((a0, "a0"), (a1, "a1"), (b0, "b0"), (b1, "b1")))
        if not (a0.shape == a1.shape == b0.shape == b1.shape):
            raise ValueError(f"a0, a1, b0, b1 must have the same shape, got {a0.shape}, {a1.shape}, {b0.shape}, {b1.shape}")
        return _relative_sweep_collides_kernel(a0, a1, b0, b1, self.robot_size + self.margin - H2H_EPS)

    def joint_motion_valid(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """``(N,)``: whether the straight joint motion ``q0 -> q1`` (both robots synchronized) is free.

        Equivalent to ``~(sweep_collides(robot 1) | sweep_collides(robot 2) | h2h_sweep_collides)``,
        fused into one compiled loop because planners call it in their inner loop.
        """
        q0 = _as_joint(q0, "q0")
        q1 = _as_joint(q1, "q1")
        if q0.shape != q1.shape:
            raise ValueError(f"q0 and q1 must have the same shape, got {q0.shape} and {q1.shape}")
        return _joint_motion_valid_kernel(*self.kernel_args, q0, q1, EPS)

    @property
    def kernel_args(self) -> tuple:
        """``(occ, ox, oy, res, half_cells, reach)``: the arguments compiled planners pass to
        :func:`_joint_edge_valid` (``reach`` is the robot-robot contact distance)."""
        return (self.grid.occupied, float(self._origin[0]), float(self._origin[1]), self._res, self._half_cells,
                self.robot_size + self.margin - H2H_EPS)

    def path_valid(self, path: np.ndarray) -> bool:
        """Whether every segment of a joint path ``(T, 4)`` is valid (a single state is checked as such)."""
        path = _as_joint(path, "path")
        if path.shape[0] == 0:
            raise ValueError("path must hold at least one joint configuration, got an empty (0, 4) array")
        if path.shape[0] == 1:
            return bool(self.state_valid(path)[0])
        return bool(np.all(self.joint_motion_valid(path[:-1], path[1:])))

    # --- clearance --------------------------------------------------------------------------
    @cached_property
    def _nearest_occupied(self) -> np.ndarray:
        """For each cell of the grid padded by one occupied ring: (row, col) of the nearest occupied cell."""
        padded = np.pad(self.grid.occupied, 1, constant_values=True)
        _, idx = ndimage.distance_transform_edt(~padded, return_indices=True)
        return idx.astype(np.int64)  # (2, H + 2, W + 2), padded coordinates

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)``: Euclidean distance (m) from each point to the nearest occupied cell or the map's outside.

        A point inside an occupied cell (or outside the map) has clearance 0. Computed from a
        Euclidean distance transform: for the cell containing the point and its 8 neighbours, the
        transform gives the occupied cell nearest to that cell's centre, and the exact point-to-cell
        distance is taken over those 9 candidates. The result is never below the true distance
        and exceeds it by at most a small fraction of a cell (measured in the tests). One compiled
        call (:func:`clearance_kernel`, which :meth:`narrowpass.world.atlas.MapAtlas.clearance` shares).
        """
        xy = _as_points(xy)
        out = np.empty(len(xy))
        clearance_kernel(self._nearest_occupied[None], np.array([self.grid.shape], dtype=np.int64), self._origin[None],
                         np.array([self._res]), np.zeros(len(xy), dtype=np.int64), xy, out)
        return out


@numba.njit(cache=True)
def clearance_kernel(nearest: np.ndarray, shapes: np.ndarray, origins: np.ndarray, resolutions: np.ndarray,
                     map_of: np.ndarray, xy: np.ndarray, out: np.ndarray) -> None:
    """:meth:`CollisionModel.clearance` of points ``xy (N, 2)`` into ``out (N,)``, point ``n`` on map
    ``map_of[n]`` of stacked maps: ``nearest (M, 2, >= rows + 2, >= cols + 2)`` each map's
    ``_nearest_occupied``, ``shapes (M, 2)`` its ``(rows, cols)``, ``origins (M, 2)``, ``resolutions (M,)``."""
    for n in range(xy.shape[0]):
        m = map_of[n]
        rows, cols = shapes[m, 0], shapes[m, 1]
        hp, wp = rows + 2, cols + 2
        res = resolutions[m]
        ux = (xy[n, 0] - origins[m, 0]) / res + 1.0  # padded cell units
        uy = (xy[n, 1] - origins[m, 1]) / res + 1.0
        ci = min(max(int(np.floor(uy)), 0), hp - 1)
        cj = min(max(int(np.floor(ux)), 0), wp - 1)
        best = np.inf
        for di in range(-1, 2):
            for dj in range(-1, 2):
                ni = min(max(ci + di, 0), hp - 1)
                nj = min(max(cj + dj, 0), wp - 1)
                oi = nearest[m, 0, ni, nj]
                oj = nearest[m, 1, ni, nj]
                gx = max(max(oj - ux, ux - (oj + 1)), 0.0)
                gy = max(max(oi - uy, uy - (oi + 1)), 0.0)
                best = min(best, np.hypot(gx, gy))
        # the padding ring stands for the outside at distance one cell; the true outside is the map edge
        edge = min(min(ux - 1, cols + 1 - ux), min(uy - 1, rows + 1 - uy))
        out[n] = min(best, max(edge, 0.0)) * res
