"""A* on the discretized joint grid: the seed's slow but resolution-optimal reference.

Each robot moves on a :class:`~narrowpass.planning.lattice.SearchLattice` of step ``resolution``
(8-neighbour, plus its real start and goal attached to nearby nodes). A joint state is a pair of
nodes; a joint move lets each robot stay or take one of its edges, both synchronized (80
successors), and is valid when the straight joint motion is (exact check, batched per expansion).
Cost: the sum of the two robots' move lengths. Heuristic: the sum of each robot's exact
single-robot lattice distance to its goal (Dijkstra), which ignores the other robot and is
therefore admissible and consistent, so the first path popped is optimal on the lattice.

The joint state space grows as ``(number of lattice nodes)^2``, i.e. as ``resolution^-4``: the
benchmark reports how time and memory grow with it. ``stats`` holds ``expanded``,
``generated`` (states stored) and ``lattice_nodes``.
"""

from __future__ import annotations

import heapq
import time

import numpy as np

from narrowpass.planning.lattice import SearchLattice
from narrowpass.planning.space import JointStateSpace, Planner, PlanningProblem, PlanResult, ValidityChecker


class RobotGraph:
    """One robot's lattice with its start (id ``n``) and goal (id ``n + 1``) attached.

    With ``direct=True`` the start is also joined straight to the goal when that motion is valid
    (useful for joint A*, where any joint segment is one move; prioritized planning, which gives
    every move one time step, keeps moves lattice-sized).
    """

    def __init__(self, lattice: SearchLattice, start: np.ndarray, goal: np.ndarray, direct: bool = True) -> None:
        self.lattice = lattice
        n = lattice.num_nodes
        self.start_id, self.goal_id = n, n + 1
        self.positions = np.concatenate([lattice.positions, start[None], goal[None]])
        self.start_att, self.start_len = lattice.attach(start)
        self.goal_att, self.goal_len = lattice.attach(goal)
        self._goal_edge = dict(zip(self.goal_att.tolist(), self.goal_len.tolist()))
        dist = lattice.distances_to(goal)
        h_start = np.min(self.start_len + dist[self.start_att]) if len(self.start_att) else np.inf
        self._direct = None
        if direct and not lattice.model.sweep_collides(start, goal)[0]:
            self._direct = float(np.linalg.norm(goal - start))
            h_start = min(h_start, self._direct)
        self.heuristic = np.concatenate([dist, [h_start, 0.0]])

    def moves(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        """Nodes reachable in one move (including staying, first) and the move lengths."""
        if node == self.start_id:
            ids, lens = self.start_att, self.start_len
            if self._direct is not None:
                ids, lens = np.append(ids, self.goal_id), np.append(lens, self._direct)
        elif node == self.goal_id:
            ids, lens = self.goal_att, self.goal_len
        else:
            ids, lens = self.lattice.neighbours(node)
            g = self._goal_edge.get(node)
            if g is not None:
                ids, lens = np.append(ids, self.goal_id), np.append(lens, g)
        return np.concatenate([[node], ids]), np.concatenate([[0.0], lens])


class JointAStar(Planner):
    """A* over pairs of lattice nodes (see the module docstring).

    Parameters: ``resolution`` (lattice step in metres), ``simplify`` (off by default: the
    lattice-optimal path is the point of this baseline).
    """

    name = "astar"

    def __init__(self, resolution: float = 0.25, simplify: bool = False) -> None:
        super().__init__(simplify)
        self.resolution = resolution

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        lattice = SearchLattice(checker.model, self.resolution)
        ga = RobotGraph(lattice, problem.starts[0], problem.goals[0])
        gb = RobotGraph(lattice, problem.starts[1], problem.goals[1])
        m = lattice.num_nodes + 2
        start = ga.start_id * m + gb.start_id
        goal = ga.goal_id * m + gb.goal_id
        h0 = ga.heuristic[ga.start_id] + gb.heuristic[gb.start_id]
        result.stats["lattice_nodes"] = lattice.num_nodes
        if not np.isfinite(h0):
            result.message = f"a start or goal cannot be joined to the {self.resolution} m lattice"
            return
        g_score = {start: 0.0}
        parent = {start: -1}
        heap = [(h0, 0.0, start)]
        expanded = 0
        found = False
        while heap:
            f, g, key = heapq.heappop(heap)
            if g > g_score.get(key, np.inf):
                continue
            if key == goal:
                found = True
                break
            expanded += 1
            if expanded % 256 == 0 and time.perf_counter() > deadline:
                break
            a, b = divmod(key, m)
            na, la = ga.moves(a)
            nb, lb = gb.moves(b)
            A, B = np.meshgrid(np.arange(len(na)), np.arange(len(nb)), indexing="ij")
            A, B = A.ravel()[1:], B.ravel()[1:]  # drop (stay, stay)
            succ_a, succ_b = na[A], nb[B]
            q_next = np.concatenate([ga.positions[succ_a], gb.positions[succ_b]], axis=1)
            q_cur = np.concatenate([ga.positions[a], gb.positions[b]])
            g_next = g + la[A] + lb[B]
            keys = succ_a * m + succ_b
            known = np.fromiter((g_score.get(int(k), np.inf) for k in keys), dtype=np.float64, count=len(keys))
            better = g_next < known - 1e-12
            if not better.any():
                continue
            idx = np.flatnonzero(better)
            ok = checker.motion_valid(np.broadcast_to(q_cur, (len(idx), 4)), q_next[idx])
            for i in idx[ok]:
                k = int(keys[i])
                gk = float(g_next[i])
                g_score[k] = gk
                parent[k] = key
                heapq.heappush(heap, (gk + ga.heuristic[succ_a[i]] + gb.heuristic[succ_b[i]], gk, k))
        result.iterations = expanded
        result.stats.update(expanded=expanded, generated=len(g_score))
        if not found:
            result.message = ("time budget spent" if heap else "the lattice holds no joint path") + \
                f" after {expanded} expansions at {self.resolution} m"
            return
        keys = []
        k = goal
        while k >= 0:
            keys.append(k)
            k = parent[k]
        keys = keys[::-1]
        result.path = np.array([np.concatenate([ga.positions[k // m], gb.positions[k % m]]) for k in keys])
        result.time_to_first_solution = time.perf_counter() - t0
