"""Each robot's own way to its goal: geodesic distance fields on a single-robot lattice, and the
guidance direction along them (design section 10).

:class:`GeodesicDistance` is the distance ``D(p, g)`` from a position to a goal through free space
for one robot alone, on the 8-neighbour lattice of :class:`~narrowpass.world.lattice.SearchLattice`
(one Dijkstra field per goal, cached). It gives the potential of the geodesic shaping term
(:class:`~narrowpass.rl.reward.GeodesicShaping`) and, by :meth:`GeodesicDistance.guide`, the
*guidance direction*: the unit vector from the robot to the point ``lookahead`` metres down its own
shortest path (steepest descent of the field, one lattice edge per hop), what a 6 m view and a
straight-line goal vector cannot tell in a maze or behind a wall (PRIMAL2 and G2RL give their
agents the same kind of single-agent route). It knows nothing of the other robot: the passing
manoeuvre is left to the policy.

``clearance_slack`` shrinks the robot for the lattice by that many metres: with a lattice step
``h`` a corridor only slightly wider than the robot may fall between lattice nodes, while a robot
``1.2 h`` smaller always has a node in it; a field for guidance should not lose such corridors
(the shrunk robot may then also squeeze where the real one cannot: the mask keeps the real one out).
"""

from __future__ import annotations

import numba
import numpy as np

from narrowpass.core.errors import check_memory
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.lattice import SearchLattice, lattice_bytes, lattice_layout
from narrowpass.world.reachability import describe_lattice

FIELD_BYTES = 16
"""Bytes per lattice node and goal kept: its distance (float64) and the node down its path (int64)."""


def geodesic_bytes(model: CollisionModel, step: float, capacity: int) -> int:
    """Estimated peak memory (bytes) of a :class:`GeodesicDistance` of ``model`` (robot already
    shrunk by any slack) at ``step`` keeping ``capacity`` goals: its search lattice
    (:func:`~narrowpass.world.lattice.lattice_bytes`) and its fields (:data:`FIELD_BYTES` per node and goal)."""
    _, _, nx, ny = lattice_layout(model, step)
    return lattice_bytes(model, step) + FIELD_BYTES * capacity * nx * ny


class GeodesicDistance:
    """Shortest free-space distance (m) from positions to a goal for one robot, on the 8-neighbour
    lattice of :class:`~narrowpass.world.lattice.SearchLattice` (one Dijkstra field per goal, cached).

    A position is looked up through its nearest free lattice node (plus the straight offset), or
    through :meth:`SearchLattice.attach` when that node is not free; ``inf`` when disconnected.
    Vectorized: the fields are rows of one array, and the row of each query slot is remembered
    while its goal stays the same (a training VecEnv asks with the same goals step after step),
    so a call is a handful of array operations; only positions whose nearest node is blocked
    (next to a wall) take the per-position :meth:`SearchLattice.attach` path.
    """

    CAPACITY = 256

    def __init__(self, model: CollisionModel, step: float = 0.1, clearance_slack: float = 0.0,
                 exact: bool = True, capacity: int | None = None) -> None:
        if clearance_slack:
            model = CollisionModel(model.grid, model.robot_size - clearance_slack, model.margin)
        if capacity is not None:
            self.CAPACITY = int(capacity)
        _, _, nx, ny = lattice_layout(model, step)
        check_memory(describe_lattice(f"geodesic distance ({self.CAPACITY} goals' fields and their search lattice)",
                                      model, nx, ny, step), geodesic_bytes(model, step, self.CAPACITY))
        self.lattice = SearchLattice(model, step)
        self.exact = bool(exact)  # SearchLattice.distances_to(exact=...)
        self._row_of: dict[tuple[float, float], int] = {}
        self._fields = np.empty((0, len(self.lattice.free)))
        self._carrots = np.empty((0, len(self.lattice.free)), dtype=np.int64)
        self._has_carrot = np.zeros(0, dtype=bool)
        self._carrot_hops = 0  # _successors rows hold the node this many hops down (set by guide)
        self._slot_goals = np.empty((0, 2))
        self._slot_rows = np.empty(0, dtype=np.int64)

    def _row(self, goal: np.ndarray) -> int:
        key = (round(float(goal[0]), 9), round(float(goal[1]), 9))
        row = self._row_of.get(key)
        if row is None:
            if len(self._row_of) >= self.CAPACITY:  # start afresh; the slots' rows go with it
                self._row_of.clear()
                self._slot_goals = np.empty((0, 2))
            if len(self._fields) < self.CAPACITY:  # allocated once, on first use
                self._fields = np.empty((self.CAPACITY, len(self.lattice.free)))
                self._has_carrot = np.zeros(self.CAPACITY, dtype=bool)
            row = len(self._row_of)
            self._fields[row] = self.lattice.distances_to(np.asarray(goal, dtype=np.float64), exact=self.exact)
            self._has_carrot[row] = False
            self._row_of[key] = row
        return row

    def field(self, goal: np.ndarray) -> np.ndarray:
        """The distance of every lattice node to ``goal``."""
        return self._fields[self._row(goal)]

    def _rows(self, goals: np.ndarray, retry: bool = True) -> np.ndarray:
        if self._slot_goals.shape != goals.shape:
            self._slot_goals = np.full(goals.shape, np.nan)
            self._slot_rows = np.zeros(len(goals), dtype=np.int64)
        for k in np.flatnonzero((self._slot_goals != goals).any(axis=1)):
            self._slot_rows[k] = self._row(goals[k])
            if self._slot_goals.shape != goals.shape:  # the cache was cleared by that lookup: every slot again
                if not retry:
                    raise ValueError(f"one call asks for more distinct goals than the {self.CAPACITY} fields this "
                                     "GeodesicDistance keeps (pass a larger capacity, or ask in smaller batches)")
                return self._rows(goals, retry=False)
            self._slot_goals[k] = goals[k]
        return self._slot_rows

    def _nodes(self, positions: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(node, distance)`` of each position: its entry node on the lattice and ``D`` through it."""
        lat = self.lattice
        ny, nx = lat.shape
        i = np.clip(np.rint((positions[:, 1] - lat.y0) / lat.step).astype(np.int64), 0, ny - 1)
        j = np.clip(np.rint((positions[:, 0] - lat.x0) / lat.step).astype(np.int64), 0, nx - 1)
        node = i * nx + j
        out = self._fields[rows, node] + np.linalg.norm(lat.positions[node] - positions, axis=1)
        for k in np.flatnonzero(~lat.free[node] | ~np.isfinite(out)):
            ids, d = lat.attach(positions[k])
            if len(ids):
                best = int(np.argmin(self._fields[rows[k], ids] + d))
                node[k], out[k] = ids[best], float(self._fields[rows[k], ids[best]] + d[best])
            else:
                out[k] = np.inf
        return node, out

    def __call__(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N,)`` distances of ``positions (N, 2)`` to their ``goals (N, 2)``."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
        _, out = self._nodes(positions, self._rows(goals))
        near = np.linalg.norm(positions - goals, axis=1)
        return np.where(near <= 1.5 * self.lattice.step, np.minimum(out, near), out)

    def tree(self, source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(field, successors)`` of ``source``: every node's distance to it and its next node on
        the way there (its shortest-path tree; a field is symmetric, so also the tree *from* it)."""
        row = self._row(np.asarray(source, dtype=np.float64))
        return self._fields[row], self._successor_row(row)

    def _successor_row(self, row: int) -> np.ndarray:
        """Each node's next node down field ``row`` (steepest descent along lattice edges; itself at a
        minimum). Computed afresh: only the composed :meth:`_carrot_row` is kept."""
        lat, field = self.lattice, self._fields[row]
        succ = np.arange(len(field))
        if len(lat.edge_src):
            vals = field[lat.edge_dst] + lat.edge_len
            starts = lat.offsets[:-1]
            has = np.flatnonzero(lat.offsets[1:] > starts)
            best = np.minimum.reduceat(vals, starts[has])
            hit = np.flatnonzero(vals <= np.repeat(best, lat.offsets[1:][has] - starts[has]))
            first = hit[np.r_[True, lat.edge_src[hit][1:] != lat.edge_src[hit][:-1]]]
            src = lat.edge_src[first]
            down = field[lat.edge_dst[first]] < field[src] - 1e-12  # on a shortest path: field[dst] + len == field[src]
            succ[src[down]] = lat.edge_dst[first[down]]
        return succ

    def _carrot_row(self, row: int, hops: int) -> np.ndarray:
        """Each node's node ``hops`` edges down field ``row`` (the successor map composed by squaring)."""
        if self._carrot_hops != hops:  # another lookahead: every row anew
            self._has_carrot[:] = False
            self._carrot_hops = hops
        if len(self._carrots) < self.CAPACITY:
            self._carrots = np.empty((self.CAPACITY, len(self.lattice.free)), dtype=np.int64)
        if not self._has_carrot[row]:
            succ = self._successor_row(row)
            power, out = succ, np.arange(len(succ))
            k = hops
            while k:
                if k & 1:
                    out = power[out]
                power, k = power[power], k >> 1
            self._carrots[row] = out
            self._has_carrot[row] = True
        return self._carrots[row]

    def guide(self, positions: np.ndarray, goals: np.ndarray, lookahead: float = 1.0) -> np.ndarray:
        """``(N, 2)`` unit guidance vectors (module docstring): towards the point ``lookahead`` metres
        down each position's own shortest path to its goal; the straight goal direction when the goal
        is nearer than one lattice step, or unreachable on the lattice; zero at the goal itself.

        A position enters the lattice at its nearest free node, or next to a wall at the free node
        of the 3 x 3 around it that is nearest the goal through the field (without
        :meth:`SearchLattice.attach`'s sweep test: a direction, not a path). One compiled kernel."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
        rows = self._rows(goals)
        hops = max(1, int(round(lookahead / self.lattice.step)))
        for r in set(rows.tolist()):
            self._carrot_row(int(r), hops)
        lat = self.lattice
        out = np.empty_like(positions)
        _guide_kernel(positions, goals, rows, self._fields, self._carrots, lat.free, lat.positions,
                      lat.x0, lat.y0, lat.step, lat.shape[0], lat.shape[1], out)
        return out


@numba.njit(cache=True)
def _guide_kernel(positions: np.ndarray, goals: np.ndarray, rows: np.ndarray, fields: np.ndarray, carrots: np.ndarray,
                  free: np.ndarray, nodes: np.ndarray, x0: float, y0: float, step: float, ny: int, nx: int,
                  out: np.ndarray) -> None:
    for k in range(len(positions)):
        px, py = positions[k, 0], positions[k, 1]
        sx, sy = goals[k, 0] - px, goals[k, 1] - py
        i = min(max(int(np.rint((py - y0) / step)), 0), ny - 1)
        j = min(max(int(np.rint((px - x0) / step)), 0), nx - 1)
        node = i * nx + j
        field = fields[rows[k]]
        if not (free[node] and np.isfinite(field[node])):
            best, node = np.inf, -1
            for a in range(max(i - 1, 0), min(i + 2, ny)):
                for b in range(max(j - 1, 0), min(j + 2, nx)):
                    n = a * nx + b
                    if free[n]:
                        d = field[n] + np.hypot(nodes[n, 0] - px, nodes[n, 1] - py)
                        if d < best:
                            best, node = d, n
        vx, vy = sx, sy
        if node >= 0 and np.isfinite(field[node]) and np.hypot(sx, sy) > step:
            c = carrots[rows[k], node]
            cx, cy = nodes[c, 0] - px, nodes[c, 1] - py
            if np.hypot(cx, cy) >= 1e-9:
                vx, vy = cx, cy
        norm = np.hypot(vx, vy)
        out[k, 0] = vx / norm if norm > 1e-12 else 0.0
        out[k, 1] = vy / norm if norm > 1e-12 else 0.0


GUIDE_STEP = 0.1
"""Lattice step (m) of the guidance fields."""
GUIDE_SLACK = 1.2 * GUIDE_STEP
"""How much smaller than the robot the guidance lattice's robot is (module docstring)."""
_GUIDES: dict[tuple, GeodesicDistance] = {}


def _guidance_model(model: CollisionModel) -> CollisionModel:
    return CollisionModel(model.grid, model.robot_size - GUIDE_SLACK, model.margin)


def _guidance_capacity(model: CollisionModel) -> int:
    """Goals a guidance field keeps: many where the fields are small (the reference map, shared by
    many worlds), fewer on large maps."""
    _, _, nx, ny = lattice_layout(_guidance_model(model), GUIDE_STEP)
    return int(np.clip(2_000_000 // max(1, nx * ny), 32, 256))


def guidance_bytes(model: CollisionModel) -> int:
    """Estimated peak memory (bytes) of :func:`guidance_distance` of ``model`` (:func:`geodesic_bytes`)."""
    return geodesic_bytes(_guidance_model(model), GUIDE_STEP, _guidance_capacity(model))


def guidance_distance(model: CollisionModel) -> GeodesicDistance:
    """The guidance :class:`GeodesicDistance` of ``model``'s map and robot (step :data:`GUIDE_STEP`,
    slack :data:`GUIDE_SLACK`, one multi-source search per goal), cached per map content: the
    environments, the scenario sampler and the policy planner share one per map."""
    key = (model.grid.fingerprint(), model.robot_size, model.margin)
    geo = _GUIDES.pop(key, None)
    if geo is None:
        if len(_GUIDES) >= 48:
            _GUIDES.pop(next(iter(_GUIDES)))
        geo = GeodesicDistance(model, GUIDE_STEP, clearance_slack=GUIDE_SLACK, exact=False,
                               capacity=_guidance_capacity(model))
    _GUIDES[key] = geo  # most recently used last
    return geo
