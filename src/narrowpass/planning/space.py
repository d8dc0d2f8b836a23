"""Joint configuration space, validity checker, problem and result types shared by all planners.

Following OMPL, the three concerns are separate objects, so planners are swappable:

* :class:`JointStateSpace` - ``q = (x1, y1, x2, y2)``: bounds, sampling, distance, path cost.
* :class:`ValidityChecker` - state and straight-motion validity, batched, from the one
  :class:`~narrowpass.world.geometry.CollisionModel` (exact; see :mod:`narrowpass.world.geometry`).
* a planner - anything with ``solve(problem, time_budget, seed) -> PlanResult``
  (:class:`~narrowpass.planning.planner.Planner`), and its simplifier
  (:class:`~narrowpass.planning.simplify.PathSimplifier`).

Path cost everywhere is the sum of the two robots' path lengths. Motion along a joint segment is
synchronized: both robots start and end the segment together, moving linearly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geometry import CollisionModel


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
