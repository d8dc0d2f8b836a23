"""Prioritized planning: one robot plans alone, the other plans around it in space-time.

1. The first robot runs A* on its :class:`~narrowpass.world.lattice.SearchLattice`
   (8-neighbour, start and goal attached), ignoring the other robot. Its path is executed one
   move per time step; afterwards it stays at its goal.
2. The second robot runs space-time A* over states ``(node, t)``: each step it stays or takes one
   lattice edge, and a step is valid when the relative motion of the two robots during that step
   never brings them into contact (exact, see :mod:`narrowpass.world.geometry`). Waiting costs
   ``wait_cost`` metres per step (a tie-breaker towards short makespans); moving costs its
   length. It may stop at its goal only if the first robot's remaining motion never touches it.
   The heuristic is its single-robot lattice distance to the goal (Dijkstra).

``order="both"`` (default) tries robot 0 first and robot 1 first and keeps the cheaper valid
result; ``"01"`` / ``"10"`` fix the order. Incomplete by nature (the first robot never yields),
but fast. Both robots' moves are synchronized per step, so the result is a joint path.
"""

from __future__ import annotations

import heapq
import time

import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.planning.astar import LatticePlanner, RobotGraph
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker


class _OutOfTime(Exception):
    """The time budget ran out during a search (not: the search space holds no path)."""


def _single_astar(graph: RobotGraph, deadline: float) -> list[int] | None:
    """Shortest path of one robot alone from its start id to its goal id (``None``: there is none);
    raises :class:`_OutOfTime` at the deadline."""
    g_score = {graph.start_id: 0.0}
    parent = {graph.start_id: -1}
    heap = [(graph.heuristic[graph.start_id], 0.0, graph.start_id)]
    n = 0
    while heap:
        _, g, u = heapq.heappop(heap)
        if g > g_score[u]:
            continue
        if u == graph.goal_id:
            path = []
            while u >= 0:
                path.append(u)
                u = parent[u]
            return path[::-1]
        n += 1
        if n % 512 == 0 and time.perf_counter() > deadline:
            raise _OutOfTime
        ids, lens = graph.moves(u)
        for v, length in zip(ids[1:].tolist(), lens[1:].tolist()):
            gv = g + length
            if gv < g_score.get(v, np.inf):
                g_score[v] = gv
                parent[v] = u
                heapq.heappush(heap, (gv + graph.heuristic[v], gv, v))
    return None


def _space_time_astar(graph: RobotGraph, other: np.ndarray, checker: ValidityChecker, wait_cost: float,
                      horizon: int, deadline: float) -> tuple[list[int] | None, int]:
    """Path (node per step) of a robot avoiding ``other`` ((T, 2) positions per step, then parked);
    ``None`` when the horizon holds none; raises :class:`_OutOfTime` at the deadline."""
    model = checker.model
    t_last = len(other) - 1
    pos = graph.positions

    def other_at(t: int) -> np.ndarray:
        return other[min(t, t_last)]

    def parked_ok(node: int, t: int) -> bool:
        if t >= t_last:
            return True
        a0, a1 = other[t:-1], other[t + 1:]
        p = np.broadcast_to(pos[node], a0.shape)
        return not model.h2h_sweep_collides(a0, a1, p, p).any()

    start = (graph.start_id, 0)
    g_score = {start: 0.0}
    parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    heap = [(graph.heuristic[graph.start_id], 0.0, start)]
    expanded = 0
    while heap:
        _, g, state = heapq.heappop(heap)
        if g > g_score[state]:
            continue
        u, t = state
        if u == graph.goal_id and parked_ok(u, t):
            path = []
            s: tuple[int, int] | None = state
            while s is not None:
                path.append(s[0])
                s = parent[s]
            return path[::-1], expanded
        expanded += 1
        if expanded % 256 == 0 and time.perf_counter() > deadline:
            raise _OutOfTime
        if t >= horizon:
            continue
        ids, lens = graph.moves(u)
        costs = np.where(ids == u, wait_cost, lens)
        a0 = np.broadcast_to(other_at(t), (len(ids), 2))
        a1 = np.broadcast_to(other_at(t + 1), (len(ids), 2))
        ok = ~model.h2h_sweep_collides(a0, a1, np.broadcast_to(pos[u], (len(ids), 2)), pos[ids])
        for v, c in zip(ids[ok].tolist(), costs[ok].tolist()):
            nxt = (v, t + 1)
            gv = g + c
            if gv < g_score.get(nxt, np.inf):
                g_score[nxt] = gv
                parent[nxt] = state
                heapq.heappush(heap, (gv + graph.heuristic[v], gv, nxt))
    return None, expanded


class PrioritizedPlanner(LatticePlanner):
    """Prioritized planning with space-time A* (see the module docstring).

    Parameters: ``resolution`` (lattice step, m), ``order`` (``"01"``, ``"10"`` or ``"both"``),
    ``wait_cost`` (metres charged per waiting step), ``simplify`` (shortcut-smooth the joint path),
    ``snap`` (a lattice no corridor falls between, :class:`~narrowpass.planning.astar.LatticePlanner`).
    """

    name = "prioritized"

    def __init__(self, resolution: float = 0.1, order: str = "both", wait_cost: float = 0.01, simplify: bool = True,
                 snap: bool = False) -> None:
        super().__init__(resolution, simplify, snap)
        if order not in ("01", "10", "both"):
            raise ConfigError("order", f"must be '01', '10' or 'both', got {order!r}")
        self.order = order
        self.wait_cost = wait_cost

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        lattice = self.lattice(checker)
        graphs = [RobotGraph(lattice, problem.starts[i], problem.goals[i], direct=False) for i in range(2)]
        orders = [(0, 1), (1, 0)] if self.order == "both" else [tuple(int(c) for c in self.order)]
        best_path, best_cost = None, np.inf
        notes = []
        expanded = 0
        for first, second in orders:
            try:
                p_first = _single_astar(graphs[first], deadline)
            except _OutOfTime:
                notes.append(f"the time budget ran out while robot {first} planned alone")
                break
            if p_first is None:
                notes.append(f"robot {first} found no path alone")
                continue
            other = graphs[first].positions[p_first]
            if not np.isfinite(graphs[second].heuristic[graphs[second].start_id]):
                notes.append(f"robot {second}'s goal is not reachable on the {self.resolution:g} m lattice")
                continue
            horizon = 4 * len(p_first) + int(4 * graphs[second].heuristic[graphs[second].start_id] / self.resolution) + 50
            try:
                p_second, n = _space_time_astar(graphs[second], other, checker, self.wait_cost, horizon, deadline)
            except _OutOfTime:
                notes.append(f"the time budget ran out while robot {second} planned around robot {first}")
                break
            expanded += n
            if p_second is None:
                notes.append(f"robot {second} found no space-time path around robot {first}")
                continue
            steps = max(len(p_first), len(p_second))
            pf = np.concatenate([other, np.repeat(other[-1:], steps - len(other), axis=0)])
            ps = graphs[second].positions[p_second]
            ps = np.concatenate([ps, np.repeat(ps[-1:], steps - len(ps), axis=0)])
            joint = np.concatenate([pf, ps], axis=1) if first == 0 else np.concatenate([ps, pf], axis=1)
            keep = np.concatenate([[True], np.abs(np.diff(joint, axis=0)).max(axis=1) > 0])
            joint = joint[keep]
            cost = space.path_cost(joint)
            if cost < best_cost:
                best_path, best_cost = joint, cost
                result.stats["order"] = first * 10 + second
        result.iterations = expanded
        result.stats.update(expanded=expanded, lattice_nodes=lattice.num_nodes)
        if best_path is not None:
            result.path = best_path
            result.time_to_first_solution = time.perf_counter() - t0
        else:
            result.message = "; ".join(notes)
