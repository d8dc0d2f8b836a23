"""Centralized dual-robot RRT* (Karaman & Frazzoli 2011) with informed sampling (Gammell et al. 2014).

Cost: sum of the two robots' path lengths, ``c(a, b) = |a1 - b1| + |a2 - b2|``.

Each iteration:

1. sample ``x_rand`` (goal with probability ``goal_bias``; after a first solution of cost
   ``c_best``, uniformly in the prolate hyperspheroid ``|x - x_s| + |x_g - x| <= c_best`` of the
   4-D Euclidean metric, which never excludes a better path because the sum of two 2-D norms is
   at least the 4-D norm);
2. ``x_new = steer(nearest, x_rand)``; skip unless the motion is valid;
3. *choose parent*: among the ``k = ceil(k_rrt * log n)`` nearest nodes (``k_rrt = e (1 + 1/d)``,
   the k-nearest form of the shrinking radius, d = 4), the valid one minimizing
   ``cost(x) + c(x, x_new)``; the motions to all of them are checked in one batched call;
4. *rewire*: every neighbour ``x`` with ``cost(x_new) + c(x_new, x) < cost(x)`` and a valid
   motion gets ``x_new`` as parent; the cost change is propagated through its subtree;
5. the goal joins the tree as an ordinary node the first time it can be connected, so later
   rewiring improves it too.

Anytime: it keeps improving until the time budget is spent and records ``(time, best cost)``
whenever the best cost improves. Nodes whose heuristic cost ``cost(x) + |x - x_g|`` cannot beat
the best solution are never chosen as parents (branch-and-bound through informed sampling).
"""

from __future__ import annotations

import math
import time

import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.planning.rrt import _check_step, steer
from narrowpass.planning.space import JointStateSpace, Planner, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.planning.tree import Tree


def _rotation_to_world(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the first axis to the direction ``b - a`` (via SVD, Gammell et al.)."""
    d = b - a
    n = np.linalg.norm(d)
    a1 = d / n
    m = np.outer(a1, np.eye(len(a))[0])
    u, _, vt = np.linalg.svd(m)
    diag = np.ones(len(a))
    diag[-1] = np.linalg.det(u) * np.linalg.det(vt.T)
    return u @ np.diag(diag) @ vt


class RRTStar(Planner):
    """Asymptotically optimal RRT* in the joint space (see the module docstring).

    Parameters
    ----------
    step:
        Largest extension in the joint metric (m).
    goal_bias:
        Probability of sampling the goal configuration.
    informed:
        Sample the informed set once a solution exists.
    k_factor:
        Multiplier of ``k_rrt``; 1 is the theoretical minimum for asymptotic optimality.
    simplify:
        Shortcut-smooth the final path (off by default so that reported costs are RRT*'s own).
    """

    name = "rrtstar"

    def __init__(self, step: float = 0.5, goal_bias: float = 0.05, informed: bool = True, k_factor: float = 1.0,
                 simplify: bool = False):
        super().__init__(simplify)
        self.step = _check_step(step)
        if not 0 <= goal_bias <= 1:
            raise ConfigError("goal_bias", f"must be in [0, 1], got {goal_bias!r}")
        if not k_factor >= 1:
            raise ConfigError("k_factor", f"must be >= 1, got {k_factor!r}")
        self.goal_bias = goal_bias
        self.informed = informed
        self.k_factor = k_factor

    @staticmethod
    def _informed_batch(space: JointStateSpace, rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                        c_best: float, rot: np.ndarray, n: int = 512) -> np.ndarray:
        """Up to ``n`` uniform samples of the informed set that lie inside the space's bounds."""
        c_min = float(np.linalg.norm(goal - start))
        centre = 0.5 * (start + goal)
        r2 = math.sqrt(max(c_best**2 - c_min**2, 0.0)) / 2
        radii = np.array([c_best / 2, r2, r2, r2])
        x = rng.normal(size=(n, 4))
        x *= (rng.random(n) ** 0.25 / np.linalg.norm(x, axis=1))[:, None]
        q = centre + (x * radii) @ rot.T
        inside = np.all((q >= space.low) & (q <= space.high), axis=1)
        return q[inside]

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        start, goal = problem.q_start, problem.q_goal
        tree = Tree(start, track_children=True)
        edge = space.edge_cost
        k_rrt = self.k_factor * math.e * (1 + 1 / space.dimension)
        rot = _rotation_to_world(start, goal)
        goal_idx = -1
        best = math.inf
        it = 0
        samples = np.empty((0, 4))
        sampled_for = math.inf  # the best cost the buffered samples were drawn for
        while time.perf_counter() < deadline:
            it += 1
            if goal_idx < 0 and rng.random() < self.goal_bias:
                q_rand = goal
            else:
                if len(samples) == 0 or (self.informed and best < sampled_for):
                    if self.informed and goal_idx >= 0:
                        samples = self._informed_batch(space, rng, start, goal, best, rot)
                    else:
                        samples = space.sample_uniform(rng, 512)
                    sampled_for = best
                    if len(samples) == 0:
                        continue
                q_rand, samples = samples[-1], samples[:-1]
            near_i = tree.nearest(q_rand)
            q_new = steer(tree.nodes[near_i], q_rand, self.step)
            if np.array_equal(q_new, tree.nodes[near_i]):
                continue
            if not checker.motion_valid(tree.nodes[near_i], q_new)[0]:
                continue
            is_goal = goal_idx < 0 and np.array_equal(q_new, goal)
            if not is_goal and goal_idx >= 0 and np.array_equal(q_new, goal):
                continue  # the goal is already a node
            k = min(tree.n, math.ceil(k_rrt * math.log(tree.n + 1)))
            nbrs = tree.k_nearest(q_new, k)
            c_via = tree.cost[nbrs] + edge(tree.nodes[nbrs], q_new)
            if math.isfinite(best):
                keep = c_via + np.linalg.norm(goal - q_new) < best
                nbrs, c_via = nbrs[keep], c_via[keep]
                if len(nbrs) == 0:
                    continue
            order = np.argsort(c_via)
            nbrs, c_via = nbrs[order], c_via[order]
            valid = checker.motion_valid(tree.nodes[nbrs], np.broadcast_to(q_new, (len(nbrs), 4)))
            if not valid.any():
                continue
            p = int(np.argmax(valid))
            new = tree.add(q_new, int(nbrs[p]), float(c_via[p]))
            if is_goal:
                goal_idx = new
            # Rewire: neighbours (other than the chosen parent) that become cheaper through x_new.
            others = nbrs[valid]
            others = others[others != nbrs[p]]
            if len(others):
                c_new = tree.cost[new] + edge(np.broadcast_to(q_new, (len(others), 4)), tree.nodes[others])
                better = c_new < tree.cost[others] - 1e-12
                # Valid motions are symmetric, so x_new -> x is valid for every neighbour checked above.
                for j, cj in zip(others[better], c_new[better]):
                    self._reparent(tree, int(j), new, float(cj))
            if goal_idx < 0 and not is_goal and np.linalg.norm(goal - q_new) <= self.step:
                if checker.motion_valid(q_new, goal)[0]:
                    goal_idx = tree.add(goal, new, float(tree.cost[new] + edge(q_new, goal)))
            if goal_idx >= 0 and tree.cost[goal_idx] < best - 1e-12:
                best = float(tree.cost[goal_idx])
                now = time.perf_counter() - t0
                if not math.isfinite(result.time_to_first_solution):
                    result.time_to_first_solution = now
                result.cost_history.append((now, best))
        result.iterations = it
        if goal_idx >= 0:
            result.path = tree.path_to(goal_idx)

    @staticmethod
    def _reparent(tree: Tree, j: int, new_parent: int, new_cost: float) -> None:
        old_parent = int(tree.parent[j])
        tree.children[old_parent].remove(j)
        tree.children[new_parent].append(j)
        tree.parent[j] = new_parent
        delta = new_cost - tree.cost[j]
        stack = [j]
        while stack:
            x = stack.pop()
            tree.cost[x] += delta
            stack.extend(tree.children[x])
