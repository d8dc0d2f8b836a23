"""A growable tree of joint configurations with vectorized nearest-neighbour queries."""

from __future__ import annotations

import numpy as np


class Tree:
    """Nodes ``(n, 4)``, parents, costs from the root, and children (for RRT* rewiring)."""

    def __init__(self, root: np.ndarray, capacity: int = 4096, track_children: bool = False):
        self.nodes = np.empty((capacity, 4))
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.cost = np.zeros(capacity)
        self.nodes[0] = root
        self.n = 1
        self.children: list[list[int]] | None = [[]] if track_children else None

    def _grow(self, extra: int) -> None:
        need = self.n + extra
        if need <= len(self.nodes):
            return
        cap = max(need, 2 * len(self.nodes))
        self.nodes = np.concatenate([self.nodes, np.empty((cap - len(self.nodes), 4))])
        self.parent = np.concatenate([self.parent, np.full(cap - len(self.parent), -1, dtype=np.int64)])
        self.cost = np.concatenate([self.cost, np.zeros(cap - len(self.cost))])

    def add(self, q: np.ndarray, parent: int, cost: float = 0.0) -> int:
        self._grow(1)
        i = self.n
        self.nodes[i] = q
        self.parent[i] = parent
        self.cost[i] = cost
        self.n += 1
        if self.children is not None:
            self.children.append([])
            self.children[parent].append(i)
        return i

    def add_chain(self, qs: np.ndarray, parent: int) -> int:
        """Append ``qs`` (k, 4) as a chain hanging from ``parent``; returns the last index."""
        k = len(qs)
        self._grow(k)
        idx = np.arange(self.n, self.n + k)
        self.nodes[idx] = qs
        self.parent[idx] = np.concatenate([[parent], idx[:-1]])
        self.n += k
        return int(idx[-1])

    def sq_dist(self, q: np.ndarray) -> np.ndarray:
        d = self.nodes[: self.n] - q
        return np.einsum("ij,ij->i", d, d)

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(self.sq_dist(q)))

    def k_nearest(self, q: np.ndarray, k: int) -> np.ndarray:
        d = self.sq_dist(q)
        if k >= self.n:
            return np.arange(self.n)
        return np.argpartition(d, k)[:k]

    def path_to(self, i: int) -> np.ndarray:
        """Nodes from the root to ``i`` (inclusive), ``(k, 4)``."""
        idx = []
        while i >= 0:
            idx.append(i)
            i = int(self.parent[i])
        return self.nodes[idx[::-1]].copy()
