"""Centralized dual-robot RRT and RRT-Connect in the joint space ``q = (x1, y1, x2, y2)``.

RRT (LaValle 1998): grow one tree from the start towards uniform samples (goal-biased), each
extension at most ``step`` long in the joint metric, until the goal can be joined.

RRT-Connect (Kuffner & LaValle 2000): grow trees from both ends; each iteration EXTENDs one tree
towards a sample and then CONNECTs the other tree to the new node (repeated extension until
blocked or joined), swapping the trees' roles every iteration. Here CONNECT is batched: all the
step-long pieces from the nearest node towards the target are checked in one vectorized call,
and the valid prefix is added at once.

Both return the first path found (after shortcut smoothing when ``simplify``); they do not
optimize it further (use :class:`~narrowpass.planning.rrt_star.RRTStar` for that).
"""

from __future__ import annotations

import math
import time

import numpy as np

from narrowpass.errors import ConfigError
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


def connect(tree: Tree, q_target: np.ndarray, step: float, checker: ValidityChecker) -> tuple[int, int]:
    """Repeated extension towards ``q_target``, checked in one batch: ``(status, last index)``."""
    near = tree.nearest(q_target)
    q_near = tree.nodes[near]
    d = float(np.linalg.norm(q_target - q_near))
    k = max(1, math.ceil(d / step))
    t = np.arange(0, k + 1)[:, None] / k
    pts = q_near + t * (q_target - q_near)
    pts[-1] = q_target
    ok = checker.motion_valid(pts[:-1], pts[1:])
    n_ok = k if ok.all() else int(np.argmin(ok))
    if n_ok == 0:
        return TRAPPED, -1
    last = tree.add_chain(pts[1:n_ok + 1], near)
    return (REACHED if n_ok == k else ADVANCED), last


class RRT(Planner):
    """Goal-biased single-tree RRT in the joint space.

    Parameters: ``step`` (joint-space extension length, m), ``goal_bias`` (probability of
    sampling the goal), ``simplify`` (shortcut-smooth the result).
    """

    name = "rrt"

    def __init__(self, step: float = 0.5, goal_bias: float = 0.05, simplify: bool = True):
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


class RRTConnect(Planner):
    """Bidirectional RRT-Connect in the joint space (see the module docstring).

    Parameters: ``step`` (joint-space extension length, m), ``simplify``.
    """

    name = "rrtconnect"

    def __init__(self, step: float = 0.5, simplify: bool = True):
        super().__init__(simplify)
        self.step = _check_step(step)

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        start_tree, goal_tree = Tree(problem.q_start), Tree(problem.q_goal)
        # A straight joint motion may already do.
        if checker.motion_valid(problem.q_start, problem.q_goal)[0]:
            result.path = np.stack([problem.q_start, problem.q_goal])
            result.time_to_first_solution = time.perf_counter() - t0
            result.iterations = 0
            return
        ta, tb = start_tree, goal_tree
        it = 0
        while time.perf_counter() < deadline:
            it += 1
            q_rand = space.sample_uniform(rng, 1)[0]
            status, i = extend(ta, q_rand, self.step, checker)
            if status != TRAPPED:
                q_new = ta.nodes[i]
                status_b, j = connect(tb, q_new, self.step, checker)
                if status_b == REACHED:
                    pa, pb = ta.path_to(i), tb.path_to(j)
                    if ta is start_tree:
                        path = np.concatenate([pa, pb[::-1][1:]])
                    else:
                        path = np.concatenate([pb, pa[::-1][1:]])
                    result.path = path
                    result.time_to_first_solution = time.perf_counter() - t0
                    break
            ta, tb = tb, ta
        result.iterations = it
