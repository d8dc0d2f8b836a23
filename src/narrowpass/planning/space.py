"""Joint configuration space, validity checker, problem and result types shared by all planners.

Following OMPL, the three concerns are separate objects, so planners are swappable:

* :class:`JointStateSpace` - ``q = (x1, y1, x2, y2)``: bounds, sampling, distance, path cost.
* :class:`ValidityChecker` - state and straight-motion validity, batched, from the one
  :class:`~narrowpass.geometry.CollisionModel` (exact; see :mod:`narrowpass.geometry`).
* a planner - anything with ``solve(problem, time_budget, seed) -> PlanResult``
  (:class:`Planner`).

Path cost everywhere is the sum of the two robots' path lengths. Motion along a joint segment is
synchronized: both robots start and end the segment together, moving linearly.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.geometry import CollisionModel
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.reachability import position_lattice, surely_unreachable


# Not StrEnum (UP042): that would change str() and format() of a member ("exact" instead of "PlannerStatus.EXACT").
class PlannerStatus(str, Enum):  # noqa: UP042
    """Outcome of a planning query."""

    EXACT = "exact"  # a valid path from the starts to exactly the goals
    APPROXIMATE = "approximate"  # a valid path towards the goals that does not reach them
    FAILED = "failed"  # nothing found in the budget, or the goal is provably unreachable
    INVALID_START = "invalid start"
    INVALID_GOAL = "invalid goal"


@dataclass(frozen=True)
class PlanningProblem:
    """Two robots of side ``robot_size`` on ``grid``: from ``starts`` (2, 2) to ``goals`` (2, 2)."""

    grid: OccupancyGrid
    starts: np.ndarray
    goals: np.ndarray
    robot_size: float = 0.4
    margin: float = 0.0

    def __post_init__(self) -> None:
        for name in ("starts", "goals"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (2, 2) or not np.isfinite(v).all():
                given = np.asarray(getattr(self, name)).tolist()
                raise ConfigError(name, f"must be a finite (2, 2) array (robot, (x, y)), got {given!r}")
            v = v.copy()
            v.flags.writeable = False
            object.__setattr__(self, name, v)

    @property
    def q_start(self) -> np.ndarray:
        return self.starts.reshape(4)

    @property
    def q_goal(self) -> np.ndarray:
        return self.goals.reshape(4)


@dataclass
class PlanResult:
    """What a planner returns. ``path`` is ``(T, 4)`` joint waypoints (``None`` if none found).

    Three timings, all in seconds, which add up to what a caller waits for:

    * ``preparation_time``: the per-map preparation before the clock starts (the collision
      model, compiled kernels, the reachability lattice and any planner roadmap or lattice;
      cached per map, so a second query on the same map pays little of it);
    * ``time_to_first_solution``: from the clock's start to the planner's first valid path,
      before any smoothing (``inf`` if none);
    * ``planning_time``: the whole query from the clock's start, smoothing and re-validation
      included (so a caller of :meth:`Planner.solve` waits ``preparation_time + planning_time``).
    """

    status: PlannerStatus
    planner: str
    path: np.ndarray | None = None
    cost: float = math.inf
    time_to_first_solution: float = math.inf
    planning_time: float = 0.0
    preparation_time: float = 0.0
    iterations: int = 0
    seed: int | None = None
    cost_history: list[tuple[float, float]] = field(default_factory=list)  # (seconds, best cost so far)
    message: str = ""
    stats: dict[str, float] = field(default_factory=dict)  # planner-specific counters

    @property
    def solved(self) -> bool:
        return self.status is PlannerStatus.EXACT

    def cost_at(self, seconds: float) -> float:
        """Best cost found within ``seconds`` of the start (``inf`` if none)."""
        best = math.inf
        for t, c in self.cost_history:
            if t <= seconds:
                best = min(best, c)
        return best


class JointStateSpace:
    """Joint space of two robots: each centre ranges over the map shrunk by half a robot."""

    dimension = 4

    def __init__(self, grid: OccupancyGrid, robot_size: float) -> None:
        xmin, xmax, ymin, ymax = grid.extent
        h = robot_size / 2
        lo = np.array([xmin + h, ymin + h])
        hi = np.array([xmax - h, ymax - h])
        if np.any(hi <= lo):
            raise ConfigError("robot_size", f"{robot_size} m robots do not fit in the {grid.size_m} m map")
        self.low = np.concatenate([lo, lo])
        self.high = np.concatenate([hi, hi])

    @property
    def volume(self) -> float:
        return float(np.prod(self.high - self.low))

    def sample_uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=(n, 4))

    @staticmethod
    def distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Euclidean distance in the joint space (the metric for nearest neighbours and steering)."""
        return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1)

    @staticmethod
    def edge_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Sum of the two robots' displacements: ``|a1 - b1| + |a2 - b2|``."""
        d = np.asarray(b) - np.asarray(a)
        return np.hypot(d[..., 0], d[..., 1]) + np.hypot(d[..., 2], d[..., 3])

    @staticmethod
    def path_cost(path: np.ndarray) -> float:
        path = np.asarray(path)
        if len(path) < 2:
            return 0.0
        return float(JointStateSpace.edge_cost(path[:-1], path[1:]).sum())


class ValidityChecker:
    """State and motion validity for joint configurations, batched; counts the checks it makes."""

    def __init__(self, model: CollisionModel) -> None:
        self.model = model
        self.state_checks = 0
        self.motion_checks = 0

    def state_valid(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
        self.state_checks += len(q)
        return self.model.state_valid(q)

    def motion_valid(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """``(N,)`` validity of straight joint motions; ``q0``/``q1`` are ``(N, 4)`` or ``(4,)``."""
        q0 = np.ascontiguousarray(q0, dtype=np.float64).reshape(-1, 4)
        q1 = np.ascontiguousarray(q1, dtype=np.float64).reshape(-1, 4)
        if len(q0) != len(q1):
            q0, q1 = np.broadcast_arrays(q0, q1)
            q0, q1 = np.ascontiguousarray(q0), np.ascontiguousarray(q1)
        self.motion_checks += len(q0)
        return self.model.joint_motion_valid(q0, q1)

    def path_valid(self, path: np.ndarray) -> bool:
        return self.model.path_valid(np.asarray(path, dtype=np.float64))


class Planner(ABC):
    """Base class: validates the query, runs :meth:`_solve`, re-validates and scores the path."""

    name = "planner"
    max_iterations: int | None = None  # an iteration budget: set, the smoothing runs its rounds whatever the clock

    def __init__(self, simplify: bool = True) -> None:
        self.simplify = simplify

    def solve(self, problem: PlanningProblem, time_budget: float = 5.0, seed: int | None = 0) -> PlanResult:
        """Plan for ``problem`` within ``time_budget`` seconds; the same seed gives the same result
        (for time-independent planners; an anytime planner's result depends on how far it got)."""
        if not (isinstance(time_budget, (int, float)) and time_budget > 0 and math.isfinite(time_budget)):
            raise ConfigError("time_budget", f"must be a positive number of seconds, got {time_budget!r}")
        t_prepare = time.perf_counter()
        model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
        checker = ValidityChecker(model)
        space = JointStateSpace(problem.grid, problem.robot_size)
        self.prepare(checker)  # per-map preparation and compiled kernels, outside the time budget
        t0 = time.perf_counter()
        result = PlanResult(PlannerStatus.FAILED, self.name, seed=seed, preparation_time=t0 - t_prepare)
        for what, q, status in (("start", problem.q_start, PlannerStatus.INVALID_START),
                                ("goal", problem.q_goal, PlannerStatus.INVALID_GOAL)):
            if not checker.state_valid(q)[0]:
                result.status = status
                result.message = (model.why_invalid(np.reshape(q, (2, 2)), what)
                                  or f"the {what} configuration {np.round(q, 4).tolist()} is in collision")
                result.planning_time = time.perf_counter() - t0
                return result
        for i in range(2):
            if surely_unreachable(model, problem.starts[i], problem.goals[i]):
                result.message = f"robot {i} cannot reach its goal even alone (its start and goal are disconnected)"
                result.planning_time = time.perf_counter() - t0
                return result
        rng = np.random.default_rng(seed)
        deadline = t0 + time_budget
        self._solve(problem, space, checker, rng, deadline, t0, result)
        if result.path is None and not result.message:
            result.message = f"no solution found in {time_budget:g} s ({result.iterations} iterations)"
        if result.path is not None:
            path = np.asarray(result.path, dtype=np.float64)
            if self.simplify and len(path) > 2:
                from narrowpass.planning.smoothing import shortcut

                path = shortcut(path, checker, rng, deadline=self.smoothing_deadline(deadline))
            if not checker.path_valid(path):
                result.status = PlannerStatus.FAILED
                result.message = "the planner's path failed re-validation and was discarded"
                result.path = None
            else:
                result.path = path
                result.cost = space.path_cost(path)
                exact = np.allclose(path[0], problem.q_start) and np.allclose(path[-1], problem.q_goal)
                result.status = PlannerStatus.EXACT if exact else PlannerStatus.APPROXIMATE
                if exact:
                    t = time.perf_counter() - t0
                    if not result.cost_history or result.cost < result.cost_history[-1][1]:
                        result.cost_history.append((t, result.cost))
        result.planning_time = time.perf_counter() - t0
        return result

    def smoothing_deadline(self, deadline: float) -> float | None:
        """When shortcut smoothing stops: at least 50 ms past the search, or, under an iteration
        budget, after all its rounds whatever the clock (the same seed, the same path)."""
        return None if self.max_iterations is not None else max(deadline, time.perf_counter() + 0.05)

    def prepare(self, checker: ValidityChecker) -> None:
        """Compile (or load from Numba's cache) whatever the planner runs, before the clock starts."""
        q = np.zeros((1, 4))
        # The reachability proof's lattice is map preprocessing (built once per map and cached), not planning.
        position_lattice(checker.model, outer=True)
        checker.model.joint_motion_valid(q, q)
        checker.model.sweep_collides(q[:, :2], q[:, :2])
        checker.model.h2h_sweep_collides(q[:, :2], q[:, :2], q[:, 2:], q[:, 2:])

    @abstractmethod
    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        """Fill ``result.path``, ``iterations``, ``time_to_first_solution`` and ``cost_history``."""
