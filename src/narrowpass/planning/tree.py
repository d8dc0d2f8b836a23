"""A growable tree of joint configurations with a vectorized nearest-neighbour query (used by RRT)."""

from __future__ import annotations

import numpy as np


class Tree:
    """Nodes ``(n, 4)`` and their parents; the root is node 0."""

    def __init__(self, root: np.ndarray, capacity: int = 4096) -> None:
        self.nodes = np.empty((capacity, 4))
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.nodes[0] = root
        self.n = 1

    def add(self, q: np.ndarray, parent: int) -> int:
        if self.n == len(self.nodes):
            self.nodes = np.concatenate([self.nodes, np.empty_like(self.nodes)])
            self.parent = np.concatenate([self.parent, np.full(len(self.parent), -1, dtype=np.int64)])
        i = self.n
        self.nodes[i] = q
        self.parent[i] = parent
        self.n += 1
        return i

    def nearest(self, q: np.ndarray) -> int:
        d = self.nodes[: self.n] - q
        return int(np.argmin(np.einsum("ij,ij->i", d, d)))

    def path_to(self, i: int) -> np.ndarray:
        """Nodes from the root to ``i`` (inclusive), ``(k, 4)``."""
        idx = []
        while i >= 0:
            idx.append(i)
            i = int(self.parent[i])
        return self.nodes[idx[::-1]].copy()
