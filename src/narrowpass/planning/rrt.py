"""Centralized dual-robot RRT and RRT-Connect in the joint space ``q = (x1, y1, x2, y2)``.

RRT (LaValle 1998): grow one tree from the start towards uniform samples (goal-biased), each
extension at most ``step`` long in the joint metric, until the goal can be joined.

RRT-Connect (Kuffner & LaValle 2000): grow trees from both ends; each iteration EXTENDs one tree
towards a sample and then CONNECTs the other tree to the new node (repeated extension from its
nearest node until blocked or joined), swapping the trees' roles every iteration. Its inner
loop (nearest-neighbour scans, steering, exact motion checks) is compiled with Numba and runs in
chunks of pre-drawn samples between time checks, so the same seed gives the same trees.

Both return the first path found (after shortcut smoothing when ``simplify``); they do not
optimize it further (use :class:`~narrowpass.planning.rrt_star.RRTStar` for that).
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.geometry import EPS, _joint_edge_valid
from narrowpass.planning.space import JointStateSpace, Planner, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.planning.tree import Tree

TRAPPED, ADVANCED, REACHED = 0, 1, 2


def _check_step(step: float) -> float:
    if not (isinstance(step, (int, float)) and step > 0 and math.isfinite(step)):
        raise ConfigError("step", f"must be a positive joint-space distance in metres, got {step!r}")
    return float(step)


def steer(q_from: np.ndarray, q_to: np.ndarray, step: float) -> np.ndarray:
    """The point at most ``step`` from ``q_from`` towards ``q_to``."""
    d = q_to - q_from
    n = float(np.sqrt(d @ d))
    return q_to.copy() if n <= step else q_from + (step / n) * d


def extend(tree: Tree, q_target: np.ndarray, step: float, checker: ValidityChecker) -> tuple[int, int]:
    """One RRT extension towards ``q_target``: ``(TRAPPED | ADVANCED | REACHED, new index)``."""
    near = tree.nearest(q_target)
    q_near = tree.nodes[near]
    q_new = steer(q_near, q_target, step)
    if not checker.motion_valid(q_near, q_new)[0]:
        return TRAPPED, -1
    i = tree.add(q_new, near)
    return (REACHED if np.array_equal(q_new, q_target) else ADVANCED), i


class RRT(Planner):
    """Goal-biased single-tree RRT in the joint space.

    Parameters: ``step`` (joint-space extension length, m), ``goal_bias`` (probability of
    sampling the goal), ``simplify`` (shortcut-smooth the result).
    """

    name = "rrt"

    def __init__(self, step: float = 0.5, goal_bias: float = 0.05, simplify: bool = True) -> None:
        super().__init__(simplify)
        self.step = _check_step(step)
        if not 0 <= goal_bias <= 1:
            raise ConfigError("goal_bias", f"must be in [0, 1], got {goal_bias!r}")
        self.goal_bias = goal_bias

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        tree = Tree(problem.q_start)
        goal = problem.q_goal
        it = 0
        while time.perf_counter() < deadline:
            it += 1
            q_rand = goal if rng.random() < self.goal_bias else space.sample_uniform(rng, 1)[0]
            status, i = extend(tree, q_rand, self.step, checker)
            if status == TRAPPED:
                continue
            q_new = tree.nodes[i]
            if np.linalg.norm(goal - q_new) <= self.step and (
                np.array_equal(q_new, goal) or checker.motion_valid(q_new, goal)[0]
            ):
                if not np.array_equal(q_new, goal):
                    i = tree.add(goal, i)
                result.path = tree.path_to(i)
                result.time_to_first_solution = time.perf_counter() - t0
                break
        result.iterations = it


@numba.njit(cache=True, inline="always")
def _nearest(nodes: np.ndarray, n: int, q: np.ndarray) -> int:
    best = 0
    dmin = np.inf
    for i in range(n):
        d = 0.0
        for c in range(4):
            e = nodes[i, c] - q[c]
            d += e * e
        if d < dmin:
            dmin = d
            best = i
    return best


@numba.njit(cache=True, inline="always")
def _steer_into(out: np.ndarray, frm: np.ndarray, to: np.ndarray, step: float) -> float:
    """Write into ``out`` the point at most ``step`` from ``frm`` towards ``to``; return ``|to - frm|``."""
    d = 0.0
    for c in range(4):
        d += (to[c] - frm[c]) ** 2
    d = math.sqrt(d)
    if d <= step:
        for c in range(4):
            out[c] = to[c]
    else:
        for c in range(4):
            out[c] = frm[c] + (step / d) * (to[c] - frm[c])
    return d


@numba.njit(cache=True, inline="always")
def _add_node(nodes: np.ndarray, parent: np.ndarray, counts: np.ndarray, t: int, q: np.ndarray, p: int) -> int:
    """Append ``q`` with parent ``p`` to tree ``t``; return its index."""
    i = counts[t]
    nodes[t, i] = q
    parent[t, i] = p
    counts[t] += 1
    return i


@numba.njit(cache=True)
def _rrtconnect_chunk(occ: np.ndarray, ox: float, oy: float, res: float, half: float, reach: float, samples: np.ndarray,
                      step: float, nodes: np.ndarray, parent: np.ndarray, counts: np.ndarray, state: np.ndarray) -> None:
    """RRT-Connect iterations over ``samples``. Trees ``t = 0`` (start) and ``1`` (goal) live in
    ``nodes[t]`` / ``parent[t]`` with sizes ``counts[t]``; ``state = [active tree, found, i0, i1,
    iterations]`` where ``i0``/``i1`` are the joining nodes of the start and goal trees once found.
    Returns early when found or when a tree is full."""
    cap = nodes.shape[1]
    qn = np.empty(4)
    nxt = np.empty(4)
    for s in range(samples.shape[0]):
        state[4] += 1
        a = state[0]
        b = 1 - a
        state[0] = b  # swap roles for the next iteration
        if counts[0] + 2 >= cap or counts[1] + 2 >= cap:
            return
        q = samples[s]
        near = _nearest(nodes[a], counts[a], q)
        if _steer_into(qn, nodes[a, near], q, step) == 0.0:
            continue
        if not _joint_edge_valid(occ, ox, oy, res, half, reach, nodes[a, near], qn, EPS):
            continue
        new = _add_node(nodes, parent, counts, a, qn, near)
        # CONNECT tree b towards qn, one step at a time from its nearest node.
        cur = _nearest(nodes[b], counts[b], qn)
        while counts[b] + 1 < cap:
            reached = _steer_into(nxt, nodes[b, cur], qn, step) <= step
            if not _joint_edge_valid(occ, ox, oy, res, half, reach, nodes[b, cur], nxt, EPS):
                break
            cur = _add_node(nodes, parent, counts, b, nxt, cur)
            if reached:
                state[1] = 1
                state[2 + a] = new
                state[2 + b] = cur
                return


class RRTConnect(Planner):
    """Bidirectional RRT-Connect in the joint space (see the module docstring).

    Parameters: ``step`` (joint-space extension length, m), ``max_nodes`` (capacity of each
    tree), ``simplify``.
    """

    name = "rrtconnect"

    def __init__(self, step: float = 0.5, max_nodes: int = 500_000, simplify: bool = True) -> None:
        super().__init__(simplify)
        self.step = _check_step(step)
        if not (isinstance(max_nodes, int) and max_nodes >= 16):
            raise ConfigError("max_nodes", f"must be an integer >= 16, got {max_nodes!r}")
        self.max_nodes = max_nodes

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        _rrtconnect_chunk(*checker.model.kernel_args, np.zeros((0, 4)), 1.0, np.zeros((2, 4, 4)),
                          np.zeros((2, 4), dtype=np.int64), np.ones(2, dtype=np.int64), np.zeros(5, dtype=np.int64))

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        if checker.motion_valid(problem.q_start, problem.q_goal)[0]:  # a straight joint motion may do
            result.path = np.stack([problem.q_start, problem.q_goal])
            result.time_to_first_solution = time.perf_counter() - t0
            return
        cap = 4096
        nodes = np.empty((2, cap, 4))
        parent = np.full((2, cap), -1, dtype=np.int64)
        nodes[0, 0], nodes[1, 0] = problem.q_start, problem.q_goal
        counts = np.ones(2, dtype=np.int64)
        state = np.zeros(5, dtype=np.int64)
        args = checker.model.kernel_args
        chunk = 128
        while not state[1] and time.perf_counter() < deadline:
            if 2 * counts.max() > cap:
                if cap >= self.max_nodes:
                    result.message = f"tree capacity ({self.max_nodes} nodes) reached"
                    break
                new_cap = min(self.max_nodes, 2 * cap)
                nodes = np.concatenate([nodes, np.empty((2, new_cap - cap, 4))], axis=1)
                parent = np.concatenate([parent, np.full((2, new_cap - cap), -1, dtype=np.int64)], axis=1)
                cap = new_cap
            samples = space.sample_uniform(rng, chunk)
            _rrtconnect_chunk(*args, samples, self.step, nodes, parent, counts, state)
            chunk = min(2 * chunk, 4096)  # fixed schedule: the result depends on the seed only
        result.iterations = int(state[4])
        result.stats["nodes"] = int(counts.sum())
        if state[1]:
            halves = []
            for t in range(2):
                idx, i = [], int(state[2 + t])
                while i >= 0:
                    idx.append(i)
                    i = int(parent[t, i])
                halves.append(nodes[t, idx[::-1]])
            result.path = np.concatenate([halves[0], halves[1][::-1][1:]])
            result.time_to_first_solution = time.perf_counter() - t0
