"""A single-robot position lattice shared by the search planners (joint A*, prioritized A*).

Nodes sit at ``(x0 + j*h, y0 + i*h)`` where the robot fits (``h`` = ``step``, anchored at the map
origin so that lattices of round steps line up with round map coordinates). Edges join each node
to its 8 neighbours where the straight single-robot motion is valid (exact sweep). The robots'
real starts and goals are joined to the valid lattice nodes within ``1.5 h``
(:meth:`SearchLattice.attach`). The lattice knows nothing of the other robot: planners add that.

``snap=True``: a node where the robot does not fit moves, within its own cell (the ``h x h`` square
centred on it), to the nearest of :data:`SNAP_SUBSTEPS` ``^2`` trial points where it does, so that
a corridor whose free band of centres is narrower than ``h`` (a 0.45 m corridor leaves a 0.4 m robot
a 0.05 m band) cannot fall between the nodes: every cell the band crosses holds a node in it, up to
the trial points' spacing ``h / SNAP_SUBSTEPS``. Edges are then swept between the moved positions as
between any. Without it (the default) the nodes are the regular grid's, as every earlier result.
What it does not mend: where a corridor meets a room or a chamber at a blocked node, that node may
snap along the corridor's axis while the corridor's nodes snapped across it, and the sweep between
them then clips the mouth (the reference map's corridor at 0.45 m, off the 0.25 m rows, stays
unresolved at its chamber end).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from narrowpass.core.errors import ConfigError, check_memory
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.reachability import describe_lattice, free_placement_fraction

# 8-neighbour moves (di, dj); index k is the edge direction.
MOVES = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], dtype=np.int64)

NODE_BYTES = 96
"""Peak bytes per lattice node while the nodes are placed and tested (positions, index grids and the
footprint test's temporaries; 88-91 measured with tracemalloc on open and cluttered maps)."""
RESIDENT_NODE_BYTES = 33
"""Bytes per node that stay while the edges are built (positions, index grids, the free mask)."""
SNAP_SUBSTEPS = 9
"""Trial points per axis in a node's cell for ``snap=True`` (spacing ``step / 9``: 0.028 m at M*'s 0.25 m)."""

SNAP_RINGS = 2
"""Rings of unmoved nodes around the moved ones that take their offset, for ``snap=True``."""

EDGE_BYTES = 144
"""Peak bytes per candidate edge (8 per free node) while the edges are swept, sorted and put in the
sparse graph (128 measured on open maps)."""


def lattice_layout(model: CollisionModel, step: float) -> tuple[float, float, int, int]:
    """``(x0, y0, nx, ny)``: the first node and the node counts of :class:`SearchLattice` of ``model``
    at ``step``, known without building it."""
    if not (step > 0 and math.isfinite(step)):
        raise ConfigError("resolution", f"lattice step must be a positive number of metres, got {step!r}")
    xmin, xmax, ymin, ymax = model.grid.extent
    x0 = xmin + step * math.ceil((xmin + model.robot_size / 2 - xmin) / step - 1e-9)
    y0 = ymin + step * math.ceil((ymin + model.robot_size / 2 - ymin) / step - 1e-9)
    nx = int(math.floor((xmax - model.robot_size / 2 - x0) / step + 1e-9)) + 1
    ny = int(math.floor((ymax - model.robot_size / 2 - y0) / step + 1e-9)) + 1
    if nx < 1 or ny < 1:
        raise ConfigError("resolution", f"lattice step {step} m leaves no node inside the map")
    return x0, y0, nx, ny


def lattice_bytes(model: CollisionModel, step: float) -> int:
    """Estimated peak memory (bytes) of building :class:`SearchLattice` of ``model`` at ``step``: the
    node phase (:data:`NODE_BYTES` per node), or the nodes kept plus the edge phase (:data:`EDGE_BYTES`
    per candidate edge), whichever is larger. The free nodes are estimated by the robot's free
    placements on the map's cells (:func:`~narrowpass.world.reachability.free_placement_fraction`)."""
    _, _, nx, ny = lattice_layout(model, step)
    nodes = nx * ny
    free_nodes = nodes * free_placement_fraction(model)
    return int(max(NODE_BYTES * nodes, RESIDENT_NODE_BYTES * nodes + EDGE_BYTES * len(MOVES) * free_nodes))


class SearchLattice:
    """Free lattice nodes, their 8-neighbour valid edges, and attachments of off-lattice points.

    The memory it takes is estimated (:func:`lattice_bytes`) and checked against what is available
    before anything is allocated (:class:`~narrowpass.core.errors.InsufficientMemoryError`)."""

    def __init__(self, model: CollisionModel, step: float, snap: bool = False) -> None:
        self.x0, self.y0, nx, ny = lattice_layout(model, step)
        check_memory(describe_lattice("search lattice", model, nx, ny, step), lattice_bytes(model, step))
        self.model = model
        self.step = float(step)
        self.snap = bool(snap)
        self.shape = (ny, nx)
        ii, jj = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
        self.positions = np.stack([self.x0 + jj * step, self.y0 + ii * step], axis=-1).reshape(-1, 2)
        self.free = ~model.footprint_collides(self.positions)
        if self.snap:
            self._snap_blocked_nodes()
        n = ny * nx
        # Valid 8-neighbour edges, checked exactly in one batch.
        src, dst = [], []
        flat_i, flat_j = ii.ravel(), jj.ravel()
        for di, dj in MOVES:
            ti, tj = flat_i + di, flat_j + dj
            ok = (ti >= 0) & (ti < ny) & (tj >= 0) & (tj < nx)
            a = np.flatnonzero(ok)
            b = ti[ok] * nx + tj[ok]
            keep = self.free[a] & self.free[b]
            src.append(a[keep])
            dst.append(b[keep])
        src_a, dst_a = np.concatenate(src), np.concatenate(dst)
        valid = ~model.sweep_collides(self.positions[src_a], self.positions[dst_a])
        self.edge_src, self.edge_dst = src_a[valid], dst_a[valid]
        self.edge_len = np.linalg.norm(self.positions[self.edge_dst] - self.positions[self.edge_src], axis=1)
        order = np.argsort(self.edge_src, kind="stable")
        self.edge_src, self.edge_dst, self.edge_len = self.edge_src[order], self.edge_dst[order], self.edge_len[order]
        self.offsets = np.searchsorted(self.edge_src, np.arange(n + 1))
        self.graph = csr_matrix((self.edge_len, (self.edge_src, self.edge_dst)), shape=(n, n))

    def _snap_blocked_nodes(self, chunk: int = 4096) -> None:
        """``snap=True`` (module docstring): each blocked node to the nearest free trial point of its
        cell; then, :data:`SNAP_RINGS` times, each unmoved node beside a moved one to that one's offset
        where the robot fits there and the node keeps every edge it had (:meth:`_keeps_edges`), so
        that the way into a corridor lines up with the nodes in it (a room's node at the corridor's
        mouth, at the regular row, would sweep into its wall) and no way the lattice had is cut."""
        k = SNAP_SUBSTEPS
        u = (np.arange(k) - (k - 1) / 2) * (self.step / k)
        offsets = np.stack(np.meshgrid(u, u, indexing="ij"), axis=-1).reshape(-1, 2)
        offsets = offsets[np.argsort(np.linalg.norm(offsets, axis=1), kind="stable")]
        nominal = self.positions.copy()
        blocked = np.flatnonzero(~self.free & self._cell_touches_free_space())
        for start in range(0, len(blocked), chunk):
            ids = blocked[start:start + chunk]
            trial = nominal[ids, None, :] + offsets[None]  # (c, k^2, 2), nearest first
            fits = ~self.model.footprint_collides(trial.reshape(-1, 2)).reshape(len(ids), len(offsets))
            moved = fits.any(axis=1)
            first = np.argmax(fits, axis=1)
            self.positions[ids[moved]] = trial[moved, first[moved]]
            self.free[ids[moved]] = True
        ny, nx = self.shape
        shifted = (self.positions != nominal).any(axis=1).reshape(ny, nx)
        for _ in range(SNAP_RINGS):
            offset = (self.positions - nominal).reshape(ny, nx, 2)
            ids = np.pad(np.arange(ny * nx).reshape(ny, nx), 1, constant_values=-1)
            moved = np.pad(shifted, 1)
            take = np.full((ny, nx), -1, dtype=np.int64)  # the flat id of a moved neighbour, per node
            for di, dj in MOVES[::-1]:  # the last written wins: MOVES[0]'s neighbour first
                nb = ids[1 + di:1 + di + ny, 1 + dj:1 + dj + nx]
                take = np.where(moved[1 + di:1 + di + ny, 1 + dj:1 + dj + nx], nb, take)
            cand = np.flatnonzero((take.ravel() >= 0) & ~shifted.ravel() & self.free)
            if len(cand) == 0:
                break
            trial = nominal[cand] + offset.reshape(-1, 2)[take.ravel()[cand]]
            before = self.positions.copy()
            fits = ~self.model.footprint_collides(trial)
            fits[fits] = self._keeps_edges(cand[fits], trial[fits], before)
            movers = cand[fits]
            self.positions[movers] = trial[fits]
            # two neighbours that moved together may have lost the edge between them: both go back
            lost = ~self._keeps_edges(movers, self.positions[movers], before)
            self.positions[movers[lost]] = before[movers[lost]]
            shifted.ravel()[movers[~lost]] = True

    def _keeps_edges(self, ids: np.ndarray, at: np.ndarray, before: np.ndarray) -> np.ndarray:
        """``bool (len(ids),)``: whether nodes ``ids`` placed ``at (len(ids), 2)`` keep every edge they
        had at ``before`` (all nodes' positions) to their free 8-neighbours, at the neighbours' current
        positions. A ring's move that would cut a way the regular lattice has is not made."""
        ny, nx = self.shape
        ok = np.ones(len(ids), dtype=bool)
        ci, cj = np.divmod(ids, nx)
        for di, dj in MOVES:
            ti, tj = ci + di, cj + dj
            inside = (ti >= 0) & (ti < ny) & (tj >= 0) & (tj < nx)
            nb = np.where(inside, ti * nx + tj, 0)
            test = np.flatnonzero(ok & inside & self.free[nb])
            if len(test) == 0:
                continue
            had = ~self.model.sweep_collides(before[ids[test]], before[nb[test]])
            keeps = ~self.model.sweep_collides(at[test], self.positions[nb[test]])
            ok[test[had & ~keeps]] = False
        return ok

    def _cell_touches_free_space(self) -> np.ndarray:
        """``bool (nodes,)``: whether a node's cell (``step`` square centred on it) overlaps a free map
        cell; a node whose cell lies wholly in obstacles has no trial point where the robot's centre,
        let alone its footprint, is free (on large maps most blocked nodes: the test skips them)."""
        grid = self.model.grid
        reach = int(math.ceil(0.5 * self.step / grid.resolution)) + 1
        near_free = maximum_filter(~grid.occupied, size=2 * reach + 1, mode="constant", cval=False)
        rows = np.clip(((self.positions[:, 1] - grid.origin[1]) / grid.resolution).astype(np.int64), 0, grid.height - 1)
        cols = np.clip(((self.positions[:, 0] - grid.origin[0]) / grid.resolution).astype(np.int64), 0, grid.width - 1)
        return near_free[rows, cols]

    @property
    def num_nodes(self) -> int:
        return int(self.positions.shape[0])

    def neighbours(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        """Neighbour node ids and edge lengths of ``node``."""
        a, b = self.offsets[node], self.offsets[node + 1]
        return self.edge_dst[a:b], self.edge_len[a:b]

    def attach(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Free lattice nodes within ``1.5 step`` of ``p`` reachable in a straight line: (ids, lengths)."""
        p = np.asarray(p, dtype=np.float64)
        ny, nx = self.shape
        ci = int(round((p[1] - self.y0) / self.step))
        cj = int(round((p[0] - self.x0) / self.step))
        ids = []
        for i in range(ci - 1, ci + 2):
            for j in range(cj - 1, cj + 2):
                if 0 <= i < ny and 0 <= j < nx and self.free[i * nx + j]:
                    ids.append(i * nx + j)
        ids = np.asarray(ids, dtype=np.int64)
        if len(ids) == 0:
            return ids, np.zeros(0)
        pts = self.positions[ids]
        d = np.linalg.norm(pts - p, axis=1)
        ok = (d <= 1.5 * self.step + 1e-9) & ~self.model.sweep_collides(np.broadcast_to(p, pts.shape), pts)
        return ids[ok], d[ok]

    def distances_to(self, p: np.ndarray, exact: bool = True) -> np.ndarray:
        """Shortest lattice distance from every node to the point ``p`` (via its attachments); inf if none.

        ``exact=False`` runs one multi-source search from the attachments instead of one per
        attachment (9 against 78 ms on a 30 x 21 m map, ``benchmarks/guidance.py``); a node's
        distance then leaves out the straight offset from ``p`` to its attachment (at most
        ``1.5 step``), which is added for the nearest attachment only.
        """
        ids, d = self.attach(p)
        if len(ids) == 0:
            return np.full(self.num_nodes, np.inf)
        if not exact:
            return dijkstra(self.graph, indices=ids, min_only=True) + float(d.min())
        # Edges are symmetric (a valid sweep is valid both ways), so distances from p are distances to p.
        return np.min(dijkstra(self.graph, indices=ids).reshape(len(ids), -1) + d[:, None], axis=0)


_LATTICES: dict[tuple[str, float, float, float, bool], SearchLattice] = {}


def recently_used(cache: dict, key: Any, limit: int, make: Callable[[], Any]) -> Any:
    """``cache[key]``, made by ``make()`` when missing, ``cache`` keeping the ``limit`` most recently
    used entries (dicts keep insertion order: the most recently used is last): the per-map caches of
    lattices and geodesic fields."""
    value = cache.pop(key, None)
    if value is None:
        if len(cache) >= limit:
            cache.pop(next(iter(cache)))
        value = make()
    cache[key] = value
    return value


def search_lattice(model: CollisionModel, step: float, snap: bool = False) -> SearchLattice:
    """The :class:`SearchLattice` of ``model``'s map and robot at ``step`` (``snap``: module docstring),
    cached per map content, robot, step and snap: per-map preparation that the search planners share
    across queries."""
    key = (model.grid.fingerprint(), model.robot_size, model.margin, float(step), bool(snap))
    return recently_used(_LATTICES, key, 16, lambda: SearchLattice(model, step, snap))
