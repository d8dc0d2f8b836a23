"""Centralized dual-robot RRT* (Karaman & Frazzoli 2011) with informed sampling (Gammell et al. 2014).

Cost: sum of the two robots' path lengths, ``c(a, b) = |a1 - b1| + |a2 - b2|``.

First phase (``first_phase="connect"``, the default): RRT-Connect finds a first path, exactly as
:class:`~narrowpass.planning.rrt.RRTConnect` would with the same seed; it is shortcut-smoothed
and becomes the tree (a chain from the start to the goal, in pieces of at most ``step``), so the
tree starts with a solution of cost ``c_best``. On maps where a single tree from the start would
take minutes to find the goal (a corridor far away in a large map), RRT* then finds its first
path as fast as RRT-Connect and spends the rest of the budget improving it. With
``first_phase="none"`` the tree grows from the start alone, as in Karaman & Frazzoli.

Each iteration:

1. take the next sample ``x_rand`` (the goal with probability ``goal_bias`` until it is in the
   tree; after a first solution of cost ``c_best``, uniform in the prolate hyperspheroid
   ``|x - x_s| + |x_g - x| <= c_best`` of the 4-D Euclidean metric, which never excludes a better
   path because the sum of two 2-D norms is at least the 4-D norm);
2. ``x_new = steer(nearest(x_rand), x_rand, step)``; skip unless that motion is valid;
3. *choose parent*: among the ``k = ceil(k_factor * e * (1 + 1/d) * log n)`` nearest nodes
   (the k-nearest form of the shrinking radius, d = 4; Karaman & Frazzoli's ``k_RRT*``), the
   valid one minimizing ``cost(x) + c(x, x_new)``, trying candidates in increasing order of that
   sum; candidates whose ``cost(x) + c(x, x_new) + |x_new - x_g|`` cannot beat ``c_best`` are
   skipped (branch and bound);
4. *rewire*: every neighbour ``x`` with ``cost(x_new) + c(x_new, x) < cost(x)`` and a valid
   motion gets ``x_new`` as parent; the cost change is propagated through its subtree;
5. the goal joins the tree as an ordinary node the first time it can be connected (within
   ``step``), so later rewiring improves it too.

The loop is compiled with Numba and runs in chunks of iterations between time checks; the
samples are drawn in Python from the seeded generator, so the same seed gives the same tree for
the same number of iterations. Anytime: it keeps improving until the time budget is spent and
records ``(time, best cost)`` whenever the best cost improves. Chunks grow from 256 to 2048
iterations on a fixed schedule, so the deadline is kept to within one chunk.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.planning.planner import Planner
from narrowpass.planning.rrt import _check_max_iterations, _check_step, _steer_into, connect_search, prepare_connect
from narrowpass.planning.simplify import PathSimplifier, subdivide
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.world.geometry import EPS, _joint_edge_valid


def _rotation_to_world(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the first axis to the direction ``b - a`` (via SVD, Gammell et al.)."""
    a1 = (b - a) / np.linalg.norm(b - a)
    u, _, vt = np.linalg.svd(np.outer(a1, np.eye(len(a))[0]))
    diag = np.ones(len(a))
    diag[-1] = np.linalg.det(u) * np.linalg.det(vt.T)
    return u @ np.diag(diag) @ vt


@numba.njit(cache=True, inline="always")
def _edge_cost(a: np.ndarray, b: np.ndarray) -> float:
    return math.hypot(b[0] - a[0], b[1] - a[1]) + math.hypot(b[2] - a[2], b[3] - a[3])


@numba.njit(cache=True, inline="always")
def _sq(a: np.ndarray, b: np.ndarray) -> float:
    s = 0.0
    for i in range(4):
        d = a[i] - b[i]
        s += d * d
    return s


@numba.njit(cache=True)
def _rrtstar_chunk(occ: np.ndarray, ox: float, oy: float, res: float, half: float, reach: float, samples: np.ndarray,
                   start: np.ndarray, goal: np.ndarray, step: float, k_coef: float, nodes: np.ndarray, parent: np.ndarray,
                   cost: np.ndarray, first_child: np.ndarray, next_sib: np.ndarray, state: np.ndarray, best_arr: np.ndarray,
                   hist_it: np.ndarray, hist_cost: np.ndarray) -> None:
    """Run ``len(samples)`` RRT* iterations. ``state = [n, goal_idx, n_hist]``, ``best_arr = [best]``."""
    n = state[0]
    goal_idx = state[1]
    n_hist = state[2]
    best = best_arr[0]
    cap = nodes.shape[0]
    kmax = 256
    nb_idx = np.empty(kmax, dtype=np.int64)
    nb_d = np.empty(kmax)
    c_via = np.empty(kmax)
    status = np.zeros(kmax, dtype=np.int8)  # 0 unknown, 1 valid, 2 invalid
    qn = np.empty(4)
    stack = np.empty(cap, dtype=np.int64)
    for s in range(samples.shape[0]):
        if n + 2 >= cap:
            break
        q = samples[s]
        if goal_idx >= 0 and math.sqrt(_sq(q, start)) + math.sqrt(_sq(goal, q)) >= best:
            continue  # outside the informed set of the current best
        near = 0
        dmin = _sq(nodes[0], q)
        for i in range(1, n):
            d = _sq(nodes[i], q)
            if d < dmin:
                dmin = d
                near = i
        if _steer_into(qn, nodes[near], q, step) == 0.0:
            continue
        at_goal = _sq(qn, goal) == 0.0
        if at_goal and goal_idx >= 0:
            continue
        if not _joint_edge_valid(occ, ox, oy, res, half, reach, nodes[near], qn, EPS):
            continue
        # k nearest neighbours of qn (the scan keeps the k smallest distances).
        k = min(n, kmax, int(math.ceil(k_coef * math.log(n + 1))))
        m = 0
        worst = 0
        for i in range(n):
            d = _sq(nodes[i], qn)
            if m < k:
                nb_idx[m] = i
                nb_d[m] = d
                if d > nb_d[worst]:
                    worst = m
                m += 1
            elif d < nb_d[worst]:
                nb_idx[worst] = i
                nb_d[worst] = d
                worst = 0
                for j in range(1, m):
                    if nb_d[j] > nb_d[worst]:
                        worst = j
        h_goal = math.sqrt(_sq(goal, qn))
        for j in range(m):
            c_via[j] = cost[nb_idx[j]] + _edge_cost(nodes[nb_idx[j]], qn)
            status[j] = 0
        order = np.argsort(c_via[:m])
        p = -1
        c_p = 0.0
        for oj in range(m):
            j = order[oj]
            if c_via[j] + h_goal >= best:
                break
            if _joint_edge_valid(occ, ox, oy, res, half, reach, nodes[nb_idx[j]], qn, EPS):
                status[j] = 1
                p = nb_idx[j]
                c_p = c_via[j]
                break
            status[j] = 2
        if p < 0:
            continue
        new = n
        n += 1
        for i in range(4):
            nodes[new, i] = qn[i]
        parent[new] = p
        cost[new] = c_p
        first_child[new] = -1
        next_sib[new] = first_child[p]
        first_child[p] = new
        if at_goal:
            goal_idx = new
        # Rewire the neighbours through qn where that is cheaper.
        for j in range(m):
            x = nb_idx[j]
            if x == p:
                continue
            c_new = c_p + _edge_cost(qn, nodes[x])
            if c_new >= cost[x] - 1e-12:
                continue
            if status[j] == 2:
                continue
            if status[j] == 0 and not _joint_edge_valid(occ, ox, oy, res, half, reach, qn, nodes[x], EPS):
                continue
            # Unlink x from its old parent's child list.
            op = parent[x]
            if first_child[op] == x:
                first_child[op] = next_sib[x]
            else:
                c = first_child[op]
                while next_sib[c] != x:
                    c = next_sib[c]
                next_sib[c] = next_sib[x]
            parent[x] = new
            next_sib[x] = first_child[new]
            first_child[new] = x
            delta = c_new - cost[x]
            top = 0
            stack[top] = x
            top += 1
            while top > 0:
                top -= 1
                y = stack[top]
                cost[y] += delta
                c = first_child[y]
                while c >= 0:
                    stack[top] = c
                    top += 1
                    c = next_sib[c]
        if goal_idx < 0 and h_goal <= step and _joint_edge_valid(occ, ox, oy, res, half, reach, qn, goal, EPS):
            g = n
            n += 1
            for i in range(4):
                nodes[g, i] = goal[i]
            parent[g] = new
            cost[g] = c_p + _edge_cost(qn, goal)
            first_child[g] = -1
            next_sib[g] = first_child[new]
            first_child[new] = g
            goal_idx = g
        if goal_idx >= 0 and cost[goal_idx] < best - 1e-12:
            best = cost[goal_idx]
            hist_it[n_hist] = s
            hist_cost[n_hist] = best
            n_hist += 1
    state[0] = n
    state[1] = goal_idx
    state[2] = n_hist
    best_arr[0] = best


def auto_step(size_m: tuple[float, float]) -> float:
    """RRT*'s default extension for a map of ``size_m`` metres: its diagonal / 24, in [0.5, 2] m."""
    return float(np.clip(math.hypot(*size_m) / 24, 0.5, 2.0))


class RRTStar(Planner):
    """Asymptotically optimal RRT* in the joint space (see the module docstring).

    Parameters
    ----------
    step:
        Largest extension in the joint metric (m). ``None`` (default): the map's diagonal / 24,
        between 0.5 and 2 m (0.51 m on the 10 x 7 m reference map, 1.53 m on a 30 x 21 m one:
        longer extensions let the tree reach across a large map within the budget; on 4
        queries of a 30 x 21 m tiling the mean cost at 5 s was 38.5 m with 0.5 m steps, 34.2
        with 1 m and 32.5 with 1.5 m, and on the reference map 19.9-20.0 m with all three).
    first_phase_step:
        RRT-Connect's extension in the first phase (``rrtconnect``'s default, so that the first
        phase is its search).
    first_phase:
        ``"connect"`` (default): find the first solution with RRT-Connect
        (:func:`~narrowpass.planning.rrt.connect_search`, the same samples as
        :class:`~narrowpass.planning.rrt.RRTConnect` for the same seed), shortcut it, and seed the
        tree with it, subdivided into pieces of at most ``step``; RRT* then improves it with
        informed sampling. So RRT* finds a path whenever RRT-Connect does, as fast, and its cost
        is never above smoothed RRT-Connect's of the same seed. ``"none"``: the classic RRT*
        from the start alone (goal-biased).
    goal_bias:
        Probability of sampling the goal configuration while it is not in the tree.
    informed:
        Sample the informed set once a solution exists.
    k_factor:
        Multiplier of ``k_RRT* = e (1 + 1/d)``; 1 is the theoretical minimum for asymptotic
        optimality.
    max_nodes:
        Capacity of the tree; the planner stops growing when it is full.
    max_iterations:
        Stop after this many samples even if time is left (``None``: use the whole budget). With
        it, the result depends only on the seed, not on the machine's speed.
    simplify:
        Shortcut-smooth the final path (off by default so that reported costs are RRT*'s own).
    """

    name = "rrtstar"

    def __init__(self, step: float | None = None, goal_bias: float = 0.05, informed: bool = True, k_factor: float = 1.0,
                 max_nodes: int = 1_000_000, max_iterations: int | None = None, first_phase: str = "connect",
                 first_phase_step: float = 0.5, simplify: bool = False) -> None:
        super().__init__(simplify)
        self.step = None if step is None else _check_step(step)
        self.first_phase_step = _check_step(first_phase_step)
        if first_phase not in ("connect", "none"):
            raise ConfigError("first_phase", f"must be 'connect' or 'none', got {first_phase!r}")
        self.first_phase = first_phase
        if not 0 <= goal_bias <= 1:
            raise ConfigError("goal_bias", f"must be in [0, 1], got {goal_bias!r}")
        if not k_factor >= 1:
            raise ConfigError("k_factor", f"must be >= 1, got {k_factor!r}")
        if not (isinstance(max_nodes, int) and max_nodes >= 16):
            raise ConfigError("max_nodes", f"must be an integer >= 16, got {max_nodes!r}")
        self.goal_bias = goal_bias
        self.informed = informed
        self.k_factor = k_factor
        self.max_nodes = max_nodes
        self.max_iterations = _check_max_iterations(max_iterations)

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        prepare_connect(checker)
        z4, z1 = np.zeros(4), np.zeros(1)
        _rrtstar_chunk(*checker.model.kernel_args, np.zeros((0, 4)), z4, z4, 1.0, 1.0, np.zeros((2, 4)),
                       np.zeros(2, dtype=np.int64), np.zeros(2), np.zeros(2, dtype=np.int64), np.zeros(2, dtype=np.int64),
                       np.array([1, -1, 0], dtype=np.int64), z1, np.zeros(0, dtype=np.int64), np.zeros(0))

    @staticmethod
    def _informed_batch(space: JointStateSpace, rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                        c_best: float, rot: np.ndarray, n: int) -> np.ndarray:
        """Up to ``n`` uniform samples of the informed set that lie inside the space's bounds."""
        c_min = float(np.linalg.norm(goal - start))
        r2 = math.sqrt(max(c_best**2 - c_min**2, 0.0)) / 2
        radii = np.array([c_best / 2, r2, r2, r2])
        x = rng.normal(size=(n, 4))
        x *= (rng.random(n) ** 0.25 / np.linalg.norm(x, axis=1))[:, None]
        q = 0.5 * (start + goal) + (x * radii) @ rot.T
        return q[np.all((q >= space.low) & (q <= space.high), axis=1)]

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        start = problem.q_start.copy()  # writable: the kernel compiled in prepare() takes writable arrays
        goal = problem.q_goal.copy()
        cap = self.max_nodes
        step = self.step if self.step is not None else auto_step(problem.grid.size_m)
        result.stats["step"] = step
        iterations = 0
        chain = start[None]  # the tree's seed: the root, then the first phase's path
        if self.first_phase == "connect":
            found = connect_search(start, goal, space, checker, rng, deadline, self.first_phase_step, min(cap, 500_000),
                                   self.max_iterations)
            iterations = found.iterations
            result.stats["first_phase_iterations"] = found.iterations
            if found.path is None:
                result.iterations = iterations
                result.message = found.message
                return
            result.time_to_first_solution = time.perf_counter() - t0
            result.cost_history.append((result.time_to_first_solution, space.path_cost(found.path)))
            smoothed = found.path
            if len(found.path) > 2:
                smoothed = PathSimplifier(checker).shortcut(found.path, rng, deadline=self.smoothing_deadline(deadline))
            result.cost_history.append((time.perf_counter() - t0, space.path_cost(smoothed)))
            chain = subdivide(smoothed, step)
            if len(chain) + 2 >= cap:
                result.iterations = iterations
                result.path = smoothed
                result.message = f"the first path ({len(chain)} nodes) fills the tree's capacity; not improved"
                return
        n0 = len(chain)
        nodes = np.empty((min(cap, max(4096, 2 * n0)), 4))
        parent = np.full(len(nodes), -1, dtype=np.int64)
        cost = np.zeros(len(nodes))
        first_child = np.full(len(nodes), -1, dtype=np.int64)
        next_sib = np.full(len(nodes), -1, dtype=np.int64)
        nodes[:n0] = chain
        parent[1:n0] = np.arange(n0 - 1)
        first_child[: n0 - 1] = np.arange(1, n0)
        cost[:n0] = np.concatenate([[0.0], np.cumsum(space.edge_cost(chain[:-1], chain[1:]))])
        state = np.array([n0, n0 - 1 if n0 > 1 else -1, 0], dtype=np.int64)
        best = np.array([cost[n0 - 1] if n0 > 1 else math.inf])
        k_coef = self.k_factor * math.e * (1 + 1 / space.dimension)
        rot = _rotation_to_world(start, goal)
        args = checker.model.kernel_args
        chunk = 256
        iterations = 0
        while True:
            now = time.perf_counter()
            if now >= deadline or state[0] + 2 >= cap:
                break
            if self.max_iterations is not None:
                if iterations >= self.max_iterations:
                    break
                chunk = min(chunk, self.max_iterations - iterations)
            if state[0] + chunk + 2 > len(nodes):  # grow the arrays (amortized doubling)
                new_len = min(cap, max(2 * len(nodes), state[0] + chunk + 2))
                grow = new_len - len(nodes)
                nodes = np.concatenate([nodes, np.empty((grow, 4))])
                parent = np.concatenate([parent, np.full(grow, -1, dtype=np.int64)])
                cost = np.concatenate([cost, np.zeros(grow)])
                first_child = np.concatenate([first_child, np.full(grow, -1, dtype=np.int64)])
                next_sib = np.concatenate([next_sib, np.full(grow, -1, dtype=np.int64)])
            if state[1] >= 0 and self.informed:
                samples = self._informed_batch(space, rng, start, goal, float(best[0]), rot, chunk)
            else:
                samples = space.sample_uniform(rng, chunk)
                if state[1] < 0:
                    samples[rng.random(chunk) < self.goal_bias] = goal
            hist_it = np.empty(len(samples), dtype=np.int64)
            hist_cost = np.empty(len(samples))
            state[2] = 0
            _rrtstar_chunk(*args, samples, start, goal, step, k_coef, nodes, parent, cost, first_child,
                           next_sib, state, best, hist_it, hist_cost)
            iterations += len(samples)
            end = time.perf_counter()
            for it, c in zip(hist_it[: state[2]], hist_cost[: state[2]]):
                t = now + (end - now) * (it + 1) / max(len(samples), 1) - t0
                if not math.isfinite(result.time_to_first_solution):
                    result.time_to_first_solution = t
                if not result.cost_history or c < result.cost_history[-1][1]:
                    result.cost_history.append((float(t), float(c)))
            # A fixed schedule (not timing-based) keeps the sample stream, hence the result,
            # a function of the seed alone; 2048 iterations take some 50-100 ms here.
            chunk = min(2 * chunk, 2048)
        result.iterations = iterations
        result.stats["nodes"] = int(state[0])
        if state[1] >= 0:
            idx = []
            i = int(state[1])
            while i >= 0:
                idx.append(i)
                i = int(parent[i])
            result.path = nodes[idx[::-1]].copy()
