"""M* (Wagner & Choset 2015): optimal two-robot search that couples the robots only where they meet.

The graph, moves, costs and heuristic are joint A*'s (:mod:`narrowpass.planning.astar`): each
robot moves on the :class:`~narrowpass.world.lattice.SearchLattice` (its start and goal
attached), a joint move lets each robot stay or take one edge, synchronized, and is valid when
the straight joint motion is (exact check); cost is the sum of the two robots' move lengths;
``h(a, b) = d_0(a) + d_1(b)``, each robot's exact lattice distance to its goal alone.

Subdimensional expansion. Every robot has an *individual policy* ``pi_i``: the move that follows
its own shortest path to its goal (the neighbour minimizing ``len + d_i``; at its goal, stay). A
joint state ``v`` carries a *collision set* ``C(v)`` (for two robots: empty or both), and its
expansion generates

* ``C(v)`` empty: the single successor ``(pi_0(a), pi_1(b))``;
* ``C(v)`` full: every joint move (joint A*'s 80 successors).

Each generated successor ``u`` records ``v`` in its *back set*. When the motion ``v -> u`` is
invalid (the robots would touch; each robot's own edge is obstacle-free by construction), or ``u``
is already coupled, ``v`` becomes coupled and is put back on the open list, and so, recursively,
is every state in its back set whose set changes (``backprop``, Wagner & Choset, Alg. 2). Where the
robots never interact, the search follows both shortest paths at the cost of one successor per
step; where they do, it is joint A* restricted to the states that lead there. With a consistent
heuristic the first goal popped is optimal on the joint lattice (Wagner & Choset, Thm. 2): the same
cost as :class:`~narrowpass.planning.astar.JointAStar`, checked in the tests.

Ties in ``f`` go to the deeper state (larger ``g``): with waiting free, many states share the
optimal ``f`` and the deeper one is nearer a goal. ``stats``: ``expanded``, ``generated``,
``coupled`` (states whose collision set is full) and ``lattice_nodes``.
"""

from __future__ import annotations

import heapq
import time

import numpy as np

from narrowpass.core.errors import check_number
from narrowpass.planning.astar import JointAStar, RobotGraph
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker


class IndividualPolicy:
    """One robot's optimal move from each node of its :class:`RobotGraph` (computed on first use)."""

    def __init__(self, graph: RobotGraph) -> None:
        self.graph = graph
        self._move: dict[int, tuple[int, float]] = {graph.goal_id: (graph.goal_id, 0.0)}

    def __call__(self, node: int) -> tuple[int, float]:
        move = self._move.get(node)
        if move is None:
            ids, lens = self.graph.moves(node)
            ids, lens = ids[1:], lens[1:]  # never "stay" off the goal: it ties with the best move when waiting is free
            if len(ids) == 0:
                move = (node, 0.0)
            else:
                k = int(np.argmin(lens + self.graph.heuristic[ids]))
                move = (int(ids[k]), float(lens[k]))
            self._move[node] = move
        return move


class MStar(JointAStar):
    """M* over pairs of lattice nodes (see the module docstring).

    Parameters: ``resolution`` (lattice step in metres), ``simplify`` (off by default, as for
    joint A*: the lattice-optimal path is the point), ``max_expansions`` (an expansion budget
    besides the time budget: a search it stops gives the same result on any machine and under any load),
    ``snap`` (a lattice no corridor falls between, :class:`~narrowpass.planning.astar.LatticePlanner`).
    """

    name = "mstar"

    def __init__(self, resolution: float = 0.25, simplify: bool = False, max_expansions: int | None = None,
                 snap: bool = False) -> None:
        super().__init__(resolution, simplify, snap)
        if max_expansions is not None:
            check_number("max_expansions", max_expansions, positive=True, integer=True)
        self.max_expansions = max_expansions

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        joint = self.joint_lattice(problem, checker, result)
        if joint is None:
            return
        m, goal = joint.m, joint.goal
        policies = [IndividualPolicy(g) for g in joint.graphs]
        g_score = {joint.start: 0.0}
        parent = {joint.start: -1}
        back: dict[int, set[int]] = {}
        coupled: set[int] = set()
        done: dict[int, tuple[float, bool]] = {}  # g and coupling a state was last expanded with
        heap = [(joint.h(joint.start), -0.0, joint.start)]

        def backprop(key: int) -> None:
            stack = [key]
            while stack:
                k = stack.pop()
                if k in coupled:
                    continue
                coupled.add(k)
                heapq.heappush(heap, (g_score[k] + joint.h(k), -g_score[k], k))
                stack.extend(back.get(k, ()))

        expanded = 0
        found = False
        while heap:
            _, neg_g, key = heapq.heappop(heap)
            g = g_score[key]
            if -neg_g > g + 1e-12:
                continue  # a stale entry: the state was reached more cheaply since
            is_coupled = key in coupled
            if done.get(key) == (g, is_coupled):
                continue  # already expanded like this
            if key == goal:
                found = True
                break
            done[key] = (g, is_coupled)
            expanded += 1
            if (expanded % 256 == 0 and time.perf_counter() > deadline) or expanded == self.max_expansions:
                break
            a, b = divmod(key, m)
            if is_coupled:
                succ_a, succ_b, move_cost = joint.all_moves(a, b)
            else:
                (pa, ca), (pb, cb) = policies[0](a), policies[1](b)
                succ_a, succ_b, move_cost = np.array([pa]), np.array([pb]), np.array([ca + cb])
            q_next = joint.q(succ_a, succ_b)
            ok = checker.motion_valid(np.broadcast_to(joint.q(a, b), q_next.shape), q_next)
            if not ok.all():
                backprop(key)  # the robots meet on a move from here: couple this state and its ancestors
            for k, gk in zip((succ_a * m + succ_b)[ok].tolist(), (g + move_cost[ok]).tolist()):
                back.setdefault(k, set()).add(key)
                if k in coupled and key not in coupled:
                    backprop(key)
                if gk < g_score.get(k, np.inf) - 1e-12:
                    g_score[k] = gk
                    parent[k] = key
                    heapq.heappush(heap, (gk + joint.h(k), -gk, k))
        result.stats["coupled"] = len(coupled)
        self._finish(result, joint, parent if found else None, expanded, len(g_score), bool(heap), t0)
