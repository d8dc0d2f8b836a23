"""Centralized dual-robot RRT and RRT-Connect in the joint space ``q = (x1, y1, x2, y2)``.

RRT (LaValle 1998): grow one tree from the start towards uniform samples (goal-biased), each
extension at most ``step`` long in the joint metric, until the goal can be joined.

RRT-Connect (Kuffner & LaValle 2000): grow trees from both ends; each iteration EXTENDs one tree
towards a sample and then CONNECTs the other tree to the new node (repeated extension from its
nearest node until blocked or joined), swapping the trees' roles every iteration.

Both inner loops (nearest-neighbour scans, steering, exact motion checks) are compiled with Numba
and run in chunks of pre-drawn samples between time checks, so the same seed gives the same trees;
``max_iterations`` gives an iteration budget under which the result does not depend on the clock.

Both return the first path found (after shortcut smoothing when ``simplify``); they do not
optimize it further (use :class:`~narrowpass.planning.rrt_star.RRTStar` for that).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba
import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.planning.planner import Planner
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.world.geometry import EPS, _joint_edge_valid


def _check_step(step: float) -> float:
    if not (isinstance(step, (int, float)) and step > 0 and math.isfinite(step)):
        raise ConfigError("step", f"must be a positive joint-space distance in metres, got {step!r}")
    return float(step)


def _check_max_iterations(max_iterations: int | None) -> int | None:
    if max_iterations is not None and not (isinstance(max_iterations, int) and max_iterations >= 1):
        raise ConfigError("max_iterations", f"must be a positive integer or None, got {max_iterations!r}")
    return max_iterations


class RRT(Planner):
    """Goal-biased single-tree RRT in the joint space.

    Parameters: ``step`` (joint-space extension length, m), ``goal_bias`` (probability of
    sampling the goal), ``max_iterations`` (an iteration budget), ``simplify`` (shortcut-smooth
    the result).
    """

    name = "rrt"

    def __init__(self, step: float = 0.5, goal_bias: float = 0.05, max_iterations: int | None = None,
                 simplify: bool = True) -> None:
        super().__init__(simplify)
        self.step = _check_step(step)
        if not 0 <= goal_bias <= 1:
            raise ConfigError("goal_bias", f"must be in [0, 1], got {goal_bias!r}")
        self.goal_bias = goal_bias
        self.max_iterations = _check_max_iterations(max_iterations)

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        _rrt_chunk(*checker.model.kernel_args, np.zeros((0, 4)), np.zeros(4), 1.0, np.zeros((4, 4)),
                   np.zeros(4, dtype=np.int64), np.zeros(4, dtype=np.int64))

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        goal = problem.q_goal.copy()
        cap = 4096
        nodes = np.empty((cap, 4))
        parent = np.full(cap, -1, dtype=np.int64)
        nodes[0] = problem.q_start
        state = np.array([1, 0, -1, 0], dtype=np.int64)  # [nodes, found, goal index, iterations]
        args = checker.model.kernel_args
        chunk = 128
        while not state[1] and time.perf_counter() < deadline:
            if self.max_iterations is not None and state[3] >= self.max_iterations:
                break
            if state[0] + 2 >= cap:
                nodes = np.concatenate([nodes, np.empty((cap, 4))])
                parent = np.concatenate([parent, np.full(cap, -1, dtype=np.int64)])
                cap *= 2
            samples = space.sample_uniform(rng, chunk)
            samples[rng.random(chunk) < self.goal_bias] = goal
            if self.max_iterations is not None:  # drawn in full all the same: the stream does not depend on the budget
                samples = samples[: self.max_iterations - int(state[3])]
            _rrt_chunk(*args, samples, goal, self.step, nodes, parent, state)
            chunk = min(2 * chunk, 4096)  # fixed schedule: the result depends on the seed only
        result.iterations = int(state[3])
        result.stats["nodes"] = int(state[0])
        if state[1]:
            idx, i = [], int(state[2])
            while i >= 0:
                idx.append(i)
                i = int(parent[i])
            result.path = nodes[idx[::-1]].copy()
            result.time_to_first_solution = time.perf_counter() - t0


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
def _rrt_chunk(occ: np.ndarray, ox: float, oy: float, res: float, half: float, reach: float, samples: np.ndarray,
               goal: np.ndarray, step: float, nodes: np.ndarray, parent: np.ndarray, state: np.ndarray) -> None:
    """RRT iterations over ``samples``: extend the tree ``nodes[:state[0]]`` by at most ``step``
    towards each; join the goal from a new node within ``step`` of it by a valid straight motion.
    ``state = [nodes, found, goal index, iterations]``; returns when found or when the arrays are full."""
    cap = nodes.shape[0]
    qn = np.empty(4)
    for s in range(samples.shape[0]):
        if state[0] + 2 >= cap:
            return
        state[3] += 1
        q = samples[s]
        near = _nearest(nodes, state[0], q)
        if _steer_into(qn, nodes[near], q, step) == 0.0:
            continue
        if not _joint_edge_valid(occ, ox, oy, res, half, reach, nodes[near], qn, EPS):
            continue
        n = state[0]
        nodes[n] = qn
        parent[n] = near
        state[0] += 1
        d = 0.0
        for c in range(4):
            d += (goal[c] - qn[c]) ** 2
        if d == 0.0:
            state[1], state[2] = 1, n
            return
        if math.sqrt(d) <= step and _joint_edge_valid(occ, ox, oy, res, half, reach, qn, goal, EPS):
            nodes[n + 1] = goal
            parent[n + 1] = n
            state[0] += 1
            state[1], state[2] = 1, n + 1
            return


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


@dataclass
class ConnectSearch:
    """What :func:`connect_search` found: the joint path (``None`` if none), the nodes of both
    trees, the iterations run and why it stopped without a path (``message``)."""

    path: np.ndarray | None
    nodes: int
    iterations: int
    message: str = ""


def connect_search(q_start: np.ndarray, q_goal: np.ndarray, space: JointStateSpace, checker: ValidityChecker,
                   rng: np.random.Generator, deadline: float, step: float, max_nodes: int,
                   max_iterations: int | None = None) -> ConnectSearch:
    """RRT-Connect from ``q_start`` to ``q_goal`` until joined, ``deadline`` (``time.perf_counter()``),
    ``max_nodes`` per tree or ``max_iterations``; a straight joint motion is tried first.

    The samples come from ``rng`` in chunks on a fixed schedule, so the same seed gives the same
    trees, whatever the machine, unless the deadline cuts the search short. Shared by
    :class:`RRTConnect` and the first phase of :class:`~narrowpass.planning.rrt_star.RRTStar`.
    """
    cap = 4096
    nodes = np.empty((2, cap, 4))
    parent = np.full((2, cap), -1, dtype=np.int64)
    nodes[0, 0], nodes[1, 0] = q_start, q_goal
    counts = np.ones(2, dtype=np.int64)
    if checker.motion_valid(q_start, q_goal)[0]:
        return ConnectSearch(np.stack([q_start, q_goal]), 2, 0)
    state = np.zeros(5, dtype=np.int64)
    args = checker.model.kernel_args
    chunk = 128
    message = ""
    while not state[1] and time.perf_counter() < deadline:
        if max_iterations is not None and state[4] >= max_iterations:
            message = f"no solution in {max_iterations} iterations"
            break
        if 2 * counts.max() > cap:
            if cap >= max_nodes:
                message = f"tree capacity ({max_nodes} nodes) reached"
                break
            new_cap = min(max_nodes, 2 * cap)
            nodes = np.concatenate([nodes, np.empty((2, new_cap - cap, 4))], axis=1)
            parent = np.concatenate([parent, np.full((2, new_cap - cap), -1, dtype=np.int64)], axis=1)
            cap = new_cap
        samples = space.sample_uniform(rng, chunk)
        if max_iterations is not None:  # drawn in full all the same: the stream does not depend on the budget
            samples = samples[: max_iterations - int(state[4])]
        _rrtconnect_chunk(*args, samples, step, nodes, parent, counts, state)
        chunk = min(2 * chunk, 4096)  # fixed schedule: the result depends on the seed only
    path = None
    if state[1]:
        halves = []
        for t in range(2):
            idx, i = [], int(state[2 + t])
            while i >= 0:
                idx.append(i)
                i = int(parent[t, i])
            halves.append(nodes[t, idx[::-1]])
        path = np.concatenate([halves[0], halves[1][::-1][1:]])
    return ConnectSearch(path, int(counts.sum()), int(state[4]), message)


def prepare_connect(checker: ValidityChecker) -> None:
    """Compile (or load) :func:`connect_search`'s kernel."""
    _rrtconnect_chunk(*checker.model.kernel_args, np.zeros((0, 4)), 1.0, np.zeros((2, 4, 4)),
                      np.zeros((2, 4), dtype=np.int64), np.ones(2, dtype=np.int64), np.zeros(5, dtype=np.int64))


class RRTConnect(Planner):
    """Bidirectional RRT-Connect in the joint space (see the module docstring).

    Parameters: ``step`` (joint-space extension length, m), ``max_nodes`` (capacity of each
    tree), ``max_iterations`` (stop after this many samples: with it, and a time budget that
    does not cut in first, the result depends only on the seed), ``simplify``.
    """

    name = "rrtconnect"

    def __init__(self, step: float = 0.5, max_nodes: int = 500_000, max_iterations: int | None = None,
                 simplify: bool = True) -> None:
        super().__init__(simplify)
        self.step = _check_step(step)
        if not (isinstance(max_nodes, int) and max_nodes >= 16):
            raise ConfigError("max_nodes", f"must be an integer >= 16, got {max_nodes!r}")
        self.max_nodes = max_nodes
        self.max_iterations = _check_max_iterations(max_iterations)

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        prepare_connect(checker)

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        found = connect_search(problem.q_start, problem.q_goal, space, checker, rng, deadline, self.step,
                               self.max_nodes, self.max_iterations)
        result.iterations = found.iterations
        result.stats["nodes"] = found.nodes
        result.message = found.message
        if found.path is not None:
            result.path = found.path
            result.time_to_first_solution = time.perf_counter() - t0
