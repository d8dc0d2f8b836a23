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
manoeuvre is left to the policy. :class:`SlotGeodesics` does both lookups for all robot slots of a
vectorized env at once, each slot on its own map, in one compiled call per step.

``clearance_slack`` shrinks the robot for the lattice by that many metres: with a lattice step
``h`` a corridor only slightly wider than the robot may fall between lattice nodes, while a robot
``1.2 h`` smaller always has a node in it; a field for guidance should not lose such corridors
(the shrunk robot may then also squeeze where the real one cannot: the mask keeps the real one out).
"""

from __future__ import annotations

import numba
import numpy as np

from narrowpass.core.errors import ConfigError, InvalidStateError, check_choice, check_memory, check_number
from narrowpass.world.atlas import _grown
from narrowpass.world.geometry import EPS, CollisionModel, _kernel_ready, _outside, _sweep_hits
from narrowpass.world.lattice import SearchLattice, lattice_bytes, lattice_layout, recently_used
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
                 exact: bool = True, capacity: int | None = None, snap: bool = False) -> None:
        if clearance_slack:
            model = CollisionModel(model.grid, model.robot_size - clearance_slack, model.margin)
        if capacity is not None:
            self.CAPACITY = int(capacity)
        _, _, nx, ny = lattice_layout(model, step)
        check_memory(describe_lattice(f"geodesic distance ({self.CAPACITY} goals' fields and their search lattice)",
                                      model, nx, ny, step), geodesic_bytes(model, step, self.CAPACITY))
        self.lattice = SearchLattice(model, step, snap)  # snap: no corridor between its nodes (world/lattice.py)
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

    def cut_by(self, position: np.ndarray, goal: np.ndarray, obstacle: np.ndarray, reach: float) -> bool:
        """Whether an obstacle at ``obstacle`` (a parked robot: no centre within ``reach`` of it on both axes,
        the robots' contact distance) cuts every lattice way from ``position`` to ``goal`` that the field
        has. ``False`` when the field itself has none, or either end has no lattice node. Approximate as
        the field is: an edge between two allowed nodes may clip the obstacle's corner by under a step."""
        position, goal, obstacle = (np.asarray(v, dtype=np.float64).reshape(2) for v in (position, goal, obstacle))
        lat = self.lattice
        targets, _ = lat.attach(goal)
        node, dist = self._nodes(position[None], np.array([self._row(goal)]))
        if len(targets) == 0 or not np.isfinite(dist[0]):
            return False
        return not _reaches_around_kernel(lat.offsets, lat.edge_dst, lat.positions, int(node[0]), targets,
                                          float(obstacle[0]), float(obstacle[1]), float(reach))

    def tree(self, source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(field, successors)`` of ``source``: every node's distance to it and its next node on
        the way there (its shortest-path tree; a field is symmetric, so also the tree *from* it)."""
        row = self._row(np.asarray(source, dtype=np.float64))
        return self._fields[row], self._successor_row(row)

    def route(self, goal: np.ndarray, lookahead: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """``(field, carrots)`` of ``goal``: every node's distance to it and the node ``lookahead``
        metres (:func:`lookahead_hops` edges) down each node's way there, :meth:`guide`'s aim.
        Views of the cache, overwritten once it starts afresh: copy what must last."""
        row = self._row(np.asarray(goal, dtype=np.float64))
        return self._fields[row], self._carrot_row(row, lookahead_hops(lookahead, self.lattice.step))

    def _successor_row(self, row: int) -> np.ndarray:
        """Each node's next node down field ``row`` (steepest descent along lattice edges: the first of
        its edges, in the lattice's edge order, with the least ``field[dst] + length``, taken only where it
        goes down; itself at a minimum). Computed afresh: only the composed :meth:`_carrot_row` is kept."""
        lat = self.lattice
        succ = np.arange(len(lat.free))
        _successor_kernel(self._fields[row], lat.offsets, lat.edge_dst, lat.edge_len, succ)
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
        hops = lookahead_hops(lookahead, self.lattice.step)
        for r in set(rows.tolist()):
            self._carrot_row(int(r), hops)
        out = np.empty_like(positions)
        _guide_kernel(positions, goals, rows, self._fields, self._carrots, *self.lattice_args, out)
        return out

    @property
    def lattice_args(self) -> tuple:
        """``(free, nodes, x0, y0, step, ny, nx)``: the lattice as :func:`_guide_kernel` takes it after the
        fields and carrots (those of :meth:`route`, for compiled code that guides as :meth:`guide` does)."""
        lat = self.lattice
        return lat.free, lat.positions, lat.x0, lat.y0, lat.step, lat.shape[0], lat.shape[1]


def lookahead_hops(lookahead: float, step: float) -> int:
    """Lattice edges down the path to the point ``lookahead`` metres ahead (at least one)."""
    return max(1, int(round(lookahead / step)))


@numba.njit(cache=True)
def _guide_vector(px: float, py: float, gx: float, gy: float, field: np.ndarray, carrots: np.ndarray,
                  free: np.ndarray, nodes: np.ndarray, x0: float, y0: float, step: float, ny: int,
                  nx: int) -> tuple[float, float]:
    """The unit guidance vector at ``(px, py)`` to goal ``(gx, gy)`` (:meth:`GeodesicDistance.guide`)
    on the lattice ``(free, nodes, x0, y0, step, ny, nx)``, from the goal's ``field`` and ``carrots``."""
    sx, sy = gx - px, gy - py
    i = min(max(int(np.rint((py - y0) / step)), 0), ny - 1)
    j = min(max(int(np.rint((px - x0) / step)), 0), nx - 1)
    node = i * nx + j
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
        c = carrots[node]
        cx, cy = nodes[c, 0] - px, nodes[c, 1] - py
        if np.hypot(cx, cy) >= 1e-9:
            vx, vy = cx, cy
    norm = np.hypot(vx, vy)
    if norm > 1e-12:
        return vx / norm, vy / norm
    return 0.0, 0.0


@numba.njit(cache=True)
def _reaches_around_kernel(offsets: np.ndarray, edge_dst: np.ndarray, positions: np.ndarray, start: int,
                           targets: np.ndarray, cx: float, cy: float, half: float) -> bool:
    """Whether a walk along lattice edges from node ``start`` reaches one of ``targets`` without entering
    a node within ``half`` of ``(cx, cy)`` on both axes (depth first; ``start`` itself always allowed)."""
    n = len(offsets) - 1
    seen = np.zeros(n, dtype=np.bool_)
    stack = np.empty(n, dtype=np.int64)
    stack[0], seen[start], top = start, True, 1
    while top:
        top -= 1
        v = stack[top]
        for t in targets:
            if v == t:
                return True
        for e in range(offsets[v], offsets[v + 1]):
            u = edge_dst[e]
            if not seen[u]:
                seen[u] = True
                if abs(positions[u, 0] - cx) < half and abs(positions[u, 1] - cy) < half:
                    continue
                stack[top] = u
                top += 1
    return False


@numba.njit(cache=True)
def _successor_kernel(field: np.ndarray, offsets: np.ndarray, edge_dst: np.ndarray, edge_len: np.ndarray,
                      succ: np.ndarray) -> None:
    """:meth:`GeodesicDistance._successor_row` into ``succ`` (each node itself on entry)."""
    for n in range(len(offsets) - 1):
        best, arg = np.inf, -1
        for e in range(offsets[n], offsets[n + 1]):
            v = field[edge_dst[e]] + edge_len[e]
            if arg < 0 or v < best:
                best, arg = v, e
        if arg >= 0 and field[edge_dst[arg]] < field[n] - 1e-12:  # on a shortest path: field[dst] + len == field[n]
            succ[n] = edge_dst[arg]


@numba.njit(cache=True)
def _guide_kernel(positions: np.ndarray, goals: np.ndarray, rows: np.ndarray, fields: np.ndarray, carrots: np.ndarray,
                  free: np.ndarray, nodes: np.ndarray, x0: float, y0: float, step: float, ny: int, nx: int,
                  out: np.ndarray) -> None:
    for k in range(len(positions)):
        out[k, 0], out[k, 1] = _guide_vector(positions[k, 0], positions[k, 1], goals[k, 0], goals[k, 1],
                                             fields[rows[k]], carrots[rows[k]], free, nodes, x0, y0, step, ny, nx)


@numba.njit(cache=True, inline="always")
def _length(dx: float, dy: float) -> float:
    """``sqrt(dx^2 + dy^2)``, rounded as ``np.linalg.norm(..., axis=1)`` rounds it (not ``hypot``)."""
    return np.sqrt(dx * dx + dy * dy)


@numba.njit(cache=True)
def _sweep_collides(occ: np.ndarray, ox: float, oy: float, res: float, half: float,
                    ax: float, ay: float, bx: float, by: float) -> bool:
    """:meth:`CollisionModel.sweep_collides` of the one motion ``a -> b`` (metres; the model's
    :attr:`~CollisionModel.kernel_args`): the obstacle sweep and both end footprints' wall test."""
    rows, cols = occ.shape
    ux0, uy0 = (ax - ox) / res, (ay - oy) / res
    ux1, uy1 = (bx - ox) / res, (by - oy) / res
    return (_sweep_hits(occ, ux0, uy0, ux1 - ux0, uy1 - uy0, half, EPS) or _outside(ux0, uy0, half, rows, cols, EPS)
            or _outside(ux1, uy1, half, rows, cols, EPS))


@numba.njit(cache=True)
def _distance_to_goal(px: float, py: float, gx: float, gy: float, field: np.ndarray, free: np.ndarray,
                      nodes: np.ndarray, x0: float, y0: float, step: float, ny: int, nx: int,
                      occ: np.ndarray, ox: float, oy: float, res: float, half: float) -> float:
    """:meth:`GeodesicDistance.__call__` of one position ``p`` and goal ``g``, from the goal's ``field``
    on the lattice ``(free, nodes, x0, y0, step, ny, nx)`` of the robot ``(occ, ox, oy, res, half)``:
    ``field[n] + |n - p|`` through the nearest node ``n``; where ``n`` is blocked or cut off, the
    least such sum over :meth:`SearchLattice.attach`'s nodes (the free nodes of the 3 x 3 around
    ``p``'s rounded, unclipped index within ``1.5 step + 1e-9`` that a straight sweep from ``p``
    reaches; ``inf`` if none); then ``min(., |g - p|)`` where ``|g - p| <= 1.5 step``."""
    ci = int(np.rint((py - y0) / step))
    cj = int(np.rint((px - x0) / step))
    node = min(max(ci, 0), ny - 1) * nx + min(max(cj, 0), nx - 1)
    out = field[node] + _length(nodes[node, 0] - px, nodes[node, 1] - py)
    if not (free[node] and np.isfinite(out)):
        out = np.inf
        reach = 1.5 * step + 1e-9
        for i in range(max(ci - 1, 0), min(ci + 2, ny)):
            for j in range(max(cj - 1, 0), min(cj + 2, nx)):
                n = i * nx + j
                if free[n]:
                    d = _length(nodes[n, 0] - px, nodes[n, 1] - py)
                    if d <= reach and not _sweep_collides(occ, ox, oy, res, half, px, py, nodes[n, 0], nodes[n, 1]):
                        out = min(out, field[n] + d)
    near = _length(px - gx, py - gy)
    if near <= 1.5 * step:
        out = min(out, near)
    return out


@numba.njit(cache=True)
def _slot_distance_kernel(positions: np.ndarray, slots: np.ndarray, goals: np.ndarray, slot_map: np.ndarray,
                          fields: np.ndarray, free: np.ndarray, nodes: np.ndarray, occupied: np.ndarray,
                          lattice: np.ndarray, grid: np.ndarray, shape: np.ndarray, out: np.ndarray) -> None:
    for q in range(len(positions)):
        k = slots[q]
        m = slot_map[k]
        ny, nx, rows, cols = shape[m, 0], shape[m, 1], shape[m, 2], shape[m, 3]
        out[q] = _distance_to_goal(positions[q, 0], positions[q, 1], goals[k, 0], goals[k, 1], fields[k], free[m],
                                   nodes[m], lattice[m, 0], lattice[m, 1], lattice[m, 2], ny, nx,
                                   occupied[m, :rows, :cols], grid[m, 0], grid[m, 1], grid[m, 2], grid[m, 3])


@numba.njit(cache=True)
def _slot_guide_kernel(positions: np.ndarray, slots: np.ndarray, goals: np.ndarray, slot_map: np.ndarray,
                       fields: np.ndarray, carrots: np.ndarray, free: np.ndarray, nodes: np.ndarray,
                       lattice: np.ndarray, shape: np.ndarray, out: np.ndarray) -> None:
    for q in range(len(positions)):
        k = slots[q]
        m = slot_map[k]
        out[q, 0], out[q, 1] = _guide_vector(positions[q, 0], positions[q, 1], goals[k, 0], goals[k, 1], fields[k],
                                             carrots[k], free[m], nodes[m], lattice[m, 0], lattice[m, 1],
                                             lattice[m, 2], shape[m, 0], shape[m, 1])


SLOT_NODE_BYTES = 33
"""Bytes per slot and lattice node of :class:`SlotGeodesics`: the slot's field (float64) and lookahead
node (int64), and its map row's free mask (bool) and node position (2 float64)."""


class SlotGeodesics:
    """The geodesic distance and guidance of ``num_slots`` robots at once, each on its own map and
    with its own goal: one compiled call for all slots of a vectorized env per step.

    Slot ``k`` is given its map's :class:`GeodesicDistance` and its goal by :meth:`set_slot` (at an
    episode reset); :meth:`distance` is then ``geodesic_k(positions[k], goal_k)`` and :meth:`guide`
    ``geodesic_k.guide(positions[k], goal_k, lookahead)``, equal to them bit for bit. ``set_slot``
    copies the goal's field and lookahead nodes (:meth:`GeodesicDistance.route`) into the slot's
    own row, so that the geodesic's cache may start afresh later without touching a slot. What a
    map's lookups read of its lattice and robot (free mask, node positions, occupancy) is kept once
    per map in a table row shared by the slots on that map; a row no slot uses is taken by the next
    new map. Rows are as wide as the largest lattice and grid seen (zero-padded): memory is
    ``num_slots`` times :data:`SLOT_NODE_BYTES` per node and 1 byte per cell of the largest map
    (150 MB for 64 slots on a 255 x 255 lattice), besides the geodesics' own caches.
    """

    def __init__(self, num_slots: int, lookahead: float = 1.0) -> None:
        check_number("num_slots", num_slots, positive=True, integer=True)
        check_number("lookahead", lookahead, positive=True, unit="metres")
        self.num_slots = int(num_slots)
        self.lookahead = float(lookahead)
        n = self.num_slots
        # Per slot: its map's table row (-1: not set yet), goal, field and lookahead node of each node.
        self._slot_map = np.full(n, -1, dtype=np.int64)
        self._every_slot = np.arange(n)
        self._goals = np.zeros((n, 2))
        self._fields = np.zeros((n, 0))
        self._carrots = np.zeros((n, 0), dtype=np.int64)
        # Per map (at most one row per slot): lattice (free mask, node positions, x0 y0 step, ny nx) and
        # the lattice robot's occupancy grid (origin, resolution, half side in cells, rows cols).
        self._map_geodesic: list[GeodesicDistance | None] = [None] * n
        self._map_of: dict[int, int] = {}  # id(geodesic) -> row; the row keeps the geodesic alive
        self._map_users = np.zeros(n, dtype=np.int64)
        self._map_free = np.zeros((n, 0), dtype=bool)
        self._map_nodes = np.zeros((n, 0, 2))
        self._map_occupied = np.zeros((n, 0, 0), dtype=bool)
        self._map_lattice = np.zeros((n, 3))
        self._map_grid = np.zeros((n, 4))
        self._map_shape = np.zeros((n, 4), dtype=np.int64)

    @property
    def goals(self) -> np.ndarray:
        """``(num_slots, 2)`` goals of the slots (read-only)."""
        view = self._goals.view()
        view.flags.writeable = False
        return view

    def set_slot(self, k: int, geodesic: GeodesicDistance, goal: np.ndarray) -> None:
        """Slot ``k`` looks up ``goal`` on ``geodesic`` from now on (computing the goal's field if
        the geodesic does not hold it yet)."""
        check_number("slot", k, nonnegative=True, integer=True, at_most=self.num_slots - 1)
        goal = np.asarray(goal, dtype=np.float64)
        if goal.shape != (2,) or not np.isfinite(goal).all():
            raise InvalidStateError(f"slot {k}'s goal must be a finite (x, y), got {goal.tolist()!r}")
        if self._slot_map[k] >= 0:
            self._map_users[self._slot_map[k]] -= 1
            self._slot_map[k] = -1  # unset until done
        m = self._map_row(geodesic)
        field, carrots = geodesic.route(goal, self.lookahead)
        self._fields[k, :len(field)] = field
        self._carrots[k, :len(carrots)] = carrots
        self._goals[k] = goal
        self._slot_map[k] = m
        self._map_users[m] += 1

    def set_slots(self, slots: np.ndarray, geodesics: list[GeodesicDistance], goals: np.ndarray) -> None:
        """:meth:`set_slot` for each of ``slots`` with its geodesic and its row of ``goals (len(slots), 2)``."""
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
        if not len(slots) == len(geodesics) == len(goals):
            raise ValueError(f"slots, geodesics and goals must be as long, got {len(slots)}, {len(geodesics)}, "
                             f"{len(goals)}")
        for k, geodesic, goal in zip(slots, geodesics, goals, strict=True):
            self.set_slot(int(k), geodesic, goal)

    def _map_row(self, geodesic: GeodesicDistance) -> int:
        """The table row of ``geodesic``'s map, filled into a row no slot uses if it has none."""
        m = self._map_of.get(id(geodesic))
        if m is not None:
            return m
        m = int(np.flatnonzero(self._map_users == 0)[0])  # there is one: at most num_slots - 1 others are in use
        previous = self._map_geodesic[m]
        if previous is not None:
            del self._map_of[id(previous)]
        lat = geodesic.lattice
        occ, ox, oy, res, half, _ = lat.model.kernel_args
        (ny, nx), (rows, cols) = lat.shape, occ.shape
        n = self.num_slots
        width, cells = self._fields.shape[1], self._map_occupied.shape[1:]
        if ny * nx > width or rows > cells[0] or cols > cells[1]:  # grow by half again at least: few regrowths
            width = max(width, ny * nx, width + width // 2) if ny * nx > width else width
            cells = tuple(max(c, need, c + c // 2) if need > c else c for c, need in zip(cells, (rows, cols), strict=True))
            check_memory(f"batched geodesic lookups ({n} slots, lattices of up to {width} nodes, grids of up to "
                         f"{cells[0]} x {cells[1]} cells)", n * (SLOT_NODE_BYTES * width + cells[0] * cells[1]))
            self._fields = _grown(self._fields, (n, width), 0)
            self._carrots = _grown(self._carrots, (n, width), 0)
            self._map_free = _grown(self._map_free, (n, width), 0)
            self._map_nodes = _grown(self._map_nodes, (n, width, 2), 0)
            self._map_occupied = _grown(self._map_occupied, (n, *cells), 0)
        self._map_free[m, :ny * nx] = lat.free
        self._map_nodes[m, :ny * nx] = lat.positions
        self._map_occupied[m, :rows, :cols] = occ
        self._map_lattice[m] = (lat.x0, lat.y0, lat.step)
        self._map_grid[m] = (ox, oy, res, half)
        self._map_shape[m] = (ny, nx, rows, cols)
        self._map_geodesic[m] = geodesic
        self._map_of[id(geodesic)] = m
        return m

    def _checked(self, positions: np.ndarray, slots: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(positions, slots)`` ready for the kernels: every slot by default, each of them set."""
        positions = _kernel_ready(positions)
        if slots is None:
            slots = self._every_slot
        else:
            slots = np.asarray(slots, dtype=np.int64).reshape(-1)
            if ((slots < 0) | (slots >= self.num_slots)).any():
                raise ConfigError("slots", f"must be in [0, {self.num_slots}), got {slots.tolist()}")
        if positions.shape != (len(slots), 2):
            raise ValueError(f"positions must have shape ({len(slots)}, 2), one per slot, got {positions.shape}")
        unset = self._slot_map[slots] < 0
        if unset.any():
            raise InvalidStateError(f"slots {slots[unset].tolist()} have no goal yet (SlotGeodesics.set_slot)")
        if not np.isfinite(positions).all():
            raise InvalidStateError(f"positions of slots {slots[~np.isfinite(positions).all(axis=1)].tolist()} "
                                    "are not finite")
        return positions, slots

    def distance(self, positions: np.ndarray, slots: np.ndarray | None = None) -> np.ndarray:
        """``(S,)``: each slot's geodesic distance from its row of ``positions (S, 2)`` to its goal
        (:meth:`GeodesicDistance.__call__`; ``inf`` where disconnected), for ``slots (S,)`` (by
        default all, ``S = num_slots``)."""
        positions, slots = self._checked(positions, slots)
        out = np.empty(len(slots))
        _slot_distance_kernel(positions, slots, self._goals, self._slot_map, self._fields, self._map_free,
                              self._map_nodes, self._map_occupied, self._map_lattice, self._map_grid, self._map_shape,
                              out)
        return out

    def guide(self, positions: np.ndarray, slots: np.ndarray | None = None) -> np.ndarray:
        """``(S, 2)``: each slot's unit guidance vector at its row of ``positions (S, 2)`` towards the
        point :attr:`lookahead` metres down its way to its goal (:meth:`GeodesicDistance.guide`), for
        ``slots (S,)`` (by default all)."""
        positions, slots = self._checked(positions, slots)
        out = np.empty((len(slots), 2))
        _slot_guide_kernel(positions, slots, self._goals, self._slot_map, self._fields, self._carrots,
                           self._map_free, self._map_nodes, self._map_lattice, self._map_shape, out)
        return out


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
    return recently_used(_GUIDES, key, 48, lambda: GeodesicDistance(
        model, GUIDE_STEP, clearance_slack=GUIDE_SLACK, exact=False, capacity=_guidance_capacity(model)))


GUIDANCE_FIELDS = ("shrunk", "real")
"""The field a policy's guidance direction follows (:func:`guidance_geodesic`): the guidance lattice of the robot
shrunk by :data:`GUIDE_SLACK` (:func:`guidance_distance`), or the real robot's snapped lattice."""

_REAL_ROBOT_GUIDES: dict[tuple, GeodesicDistance] = {}


def guidance_geodesic(model: CollisionModel, field: str = "shrunk") -> GeodesicDistance:
    """The :class:`GeodesicDistance` whose :meth:`~GeodesicDistance.guide` is a policy's guidance input
    (``MaskedPolicyConfig.guidance_field``, one of :data:`GUIDANCE_FIELDS`): ``"shrunk"``,
    :func:`guidance_distance`, whose way may lead through a gap the real robot does not pass; ``"real"``,
    the real robot's field of :func:`real_robot_distance`, keeping as many goals as the guidance field does
    (a training env asks for many), cached per map content. Every place that builds a policy's inputs
    asks this function, so that a policy reads at run time the field it was trained on."""
    check_choice("guidance_field", field, GUIDANCE_FIELDS)
    if field == "shrunk":
        return guidance_distance(model)
    key = (model.grid.fingerprint(), model.robot_size, model.margin)
    return recently_used(_REAL_ROBOT_GUIDES, key, 48, lambda: GeodesicDistance(
        model, GUIDE_STEP, exact=False, capacity=_guidance_capacity(model), snap=True))


_REAL_ROBOT_FIELDS: dict[tuple, GeodesicDistance] = {}


def real_robot_distance(model: CollisionModel) -> GeodesicDistance:
    """The single-robot :class:`GeodesicDistance` of ``model``'s *real* robot: the guidance lattice's
    step with no ``clearance_slack``, on a snapped lattice (:mod:`narrowpass.world.lattice`), cached
    per map content like :func:`guidance_distance`. The guidance field shrinks the robot by
    :data:`GUIDE_SLACK` so that no corridor falls between its nodes; its way may then lead through a
    gap the real robot does not pass. This field has no such way, and its snapped nodes keep
    corridors barely wider than the robot; where it still misses one, its distance is infinite.
    The local fallback's solo drive follows it (:mod:`narrowpass.pipelines.policy_fallback`)."""
    key = (model.grid.fingerprint(), model.robot_size, model.margin)
    return recently_used(_REAL_ROBOT_FIELDS, key, 8, lambda: GeodesicDistance(
        model, GUIDE_STEP, exact=False, capacity=4, snap=True))
