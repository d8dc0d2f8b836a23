"""A* on the discretized joint grid: the seed's slow but resolution-optimal reference.

Each robot moves on a :class:`~narrowpass.world.lattice.SearchLattice` of step ``resolution``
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

from narrowpass.core.errors import ConfigError
from narrowpass.planning.planner import Planner
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.world.lattice import SearchLattice, search_lattice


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


class JointLattice:
    """The joint graph of joint A* and M*: pairs of :class:`RobotGraph` nodes, keyed ``a * m + b``."""

    def __init__(self, lattice: SearchLattice, problem: PlanningProblem) -> None:
        self.graphs = (RobotGraph(lattice, problem.starts[0], problem.goals[0]),
                       RobotGraph(lattice, problem.starts[1], problem.goals[1]))
        ga, gb = self.graphs
        self.m = lattice.num_nodes + 2
        self.start = ga.start_id * self.m + gb.start_id
        self.goal = ga.goal_id * self.m + gb.goal_id

    def h(self, key: int) -> float:
        """Sum of both robots' lattice distances to their goals, each alone (admissible, consistent)."""
        a, b = divmod(key, self.m)
        return float(self.graphs[0].heuristic[a] + self.graphs[1].heuristic[b])

    def q(self, a: np.ndarray | int, b: np.ndarray | int) -> np.ndarray:
        """Joint configurations of node pairs: ``(4,)`` or ``(N, 4)``."""
        return np.concatenate([self.graphs[0].positions[a], self.graphs[1].positions[b]], axis=-1)

    def all_moves(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every joint move from ``(a, b)`` but staying together: ``(succ_a, succ_b, cost)``, 80 at most."""
        na, la = self.graphs[0].moves(a)
        nb, lb = self.graphs[1].moves(b)
        ia, ib = np.meshgrid(np.arange(len(na)), np.arange(len(nb)), indexing="ij")
        ia, ib = ia.ravel()[1:], ib.ravel()[1:]  # drop (stay, stay)
        return na[ia], nb[ib], la[ia] + lb[ib]

    def path(self, parent: dict[int, int]) -> np.ndarray:
        """Joint waypoints from the start to the goal through the ``parent`` pointers."""
        keys, k = [], self.goal
        while k >= 0:
            keys.append(k)
            k = parent[k]
        keys = np.array(keys[::-1])
        return self.q(keys // self.m, keys % self.m)


class LatticePlanner(Planner):
    """A planner on each robot's :class:`~narrowpass.world.lattice.SearchLattice` of step
    ``resolution``, built in :meth:`prepare` (per map, cached); ``snap``: its blocked nodes moved
    within their cells to where the robot fits, so that no corridor falls between them
    (:mod:`narrowpass.world.lattice`)."""

    def __init__(self, resolution: float, simplify: bool, snap: bool = False) -> None:
        super().__init__(simplify)
        if not isinstance(snap, bool):
            raise ConfigError("snap", f"must be True or False, got {snap!r}")
        self.resolution = resolution
        self.snap = snap

    def lattice(self, checker: ValidityChecker) -> SearchLattice:
        """This planner's lattice of ``checker``'s map (cached per map)."""
        return search_lattice(checker.model, self.resolution, self.snap)

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        self.lattice(checker)

    def joint_lattice(self, problem: PlanningProblem, checker: ValidityChecker, result: PlanResult) -> JointLattice | None:
        """The query's joint graph; ``None`` (with the reason in ``result.message``) when a start or
        goal cannot be joined to the lattice."""
        lattice = self.lattice(checker)
        joint = JointLattice(lattice, problem)
        result.stats["lattice_nodes"] = lattice.num_nodes
        for i, graph in enumerate(joint.graphs):
            if np.isfinite(graph.heuristic[graph.start_id]):
                continue
            if len(graph.start_att) == 0 or len(graph.goal_att) == 0:
                end = "start" if len(graph.start_att) == 0 else "goal"
                result.message = (f"robot {i}'s {end} cannot be joined to the {self.resolution:g} m lattice (no node "
                                  f"within {1.5 * self.resolution:g} m that it reaches in a straight line)")
            else:
                result.message = (f"robot {i}'s goal is not reachable from its start on the {self.resolution:g} m lattice "
                                  "(a passage the lattice does not resolve); a finer resolution may find it"
                                  + ("" if self.snap else ", or snap=True"))
            return None
        return joint


class JointAStar(LatticePlanner):
    """A* over pairs of lattice nodes (see the module docstring).

    Parameters: ``resolution`` (lattice step in metres), ``simplify`` (off by default: the
    lattice-optimal path is the point of this baseline), ``snap`` (:class:`LatticePlanner`).
    """

    name = "astar"

    def __init__(self, resolution: float = 0.25, simplify: bool = False, snap: bool = False) -> None:
        super().__init__(resolution, simplify, snap)

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        joint = self.joint_lattice(problem, checker, result)
        if joint is None:
            return
        m, goal = joint.m, joint.goal
        g_score = {joint.start: 0.0}
        parent = {joint.start: -1}
        heap = [(joint.h(joint.start), 0.0, joint.start)]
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
            succ_a, succ_b, move_cost = joint.all_moves(a, b)
            g_next = g + move_cost
            keys = succ_a * m + succ_b
            known = np.fromiter((g_score.get(int(k), np.inf) for k in keys), dtype=np.float64, count=len(keys))
            better = g_next < known - 1e-12
            if not better.any():
                continue
            idx = np.flatnonzero(better)
            ok = checker.motion_valid(np.broadcast_to(joint.q(a, b), (len(idx), 4)), joint.q(succ_a[idx], succ_b[idx]))
            for i in idx[ok]:
                k = int(keys[i])
                gk = float(g_next[i])
                g_score[k] = gk
                parent[k] = key
                heapq.heappush(heap, (gk + joint.h(k), gk, k))
        self._finish(result, joint, parent if found else None, expanded, len(g_score), bool(heap), t0)

    def _finish(self, result: PlanResult, joint: JointLattice, parent: dict[int, int] | None, expanded: int,
                generated: int, open_left: bool, t0: float) -> None:
        """Record the search's counters and its path (``parent``: the goal was reached), or why there is none."""
        result.iterations = expanded
        result.stats.update(expanded=expanded, generated=generated)
        if parent is None:
            result.message = ("budget spent" if open_left else "the lattice holds no joint path") + \
                f" after {expanded} expansions at {self.resolution} m"
            return
        result.path = joint.path(parent)
        result.time_to_first_solution = time.perf_counter() - t0
