"""A single-robot position lattice shared by the search planners (joint A*, prioritized A*).

Nodes sit at ``(x0 + j*h, y0 + i*h)`` where the robot fits (``h`` = ``step``, anchored at the map
origin so that lattices of round steps line up with round map coordinates). Edges join each node
to its 8 neighbours where the straight single-robot motion is valid (exact sweep). The robots'
real starts and goals are joined to the valid lattice nodes within ``1.5 h``
(:meth:`SearchLattice.attach`). The lattice knows nothing of the other robot: planners add that.
"""

from __future__ import annotations

import math

import numpy as np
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

    def __init__(self, model: CollisionModel, step: float) -> None:
        self.x0, self.y0, nx, ny = lattice_layout(model, step)
        check_memory(describe_lattice("search lattice", model, nx, ny, step), lattice_bytes(model, step))
        self.model = model
        self.step = float(step)
        self.shape = (ny, nx)
        ii, jj = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
        self.positions = np.stack([self.x0 + jj * step, self.y0 + ii * step], axis=-1).reshape(-1, 2)
        self.free = ~model.footprint_collides(self.positions)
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


_LATTICES: dict[tuple[str, float, float, float], SearchLattice] = {}


def search_lattice(model: CollisionModel, step: float) -> SearchLattice:
    """The :class:`SearchLattice` of ``model``'s map and robot at ``step``, cached per map content,
    robot and step: per-map preparation that the search planners share across queries."""
    key = (model.grid.fingerprint(), model.robot_size, model.margin, float(step))
    lattice = _LATTICES.pop(key, None)
    if lattice is None:
        if len(_LATTICES) >= 16:
            _LATTICES.pop(next(iter(_LATTICES)))
        lattice = SearchLattice(model, step)
    _LATTICES[key] = lattice  # most recently used last
    return lattice
