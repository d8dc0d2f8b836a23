"""The planner base class: one call shape, ``solve(problem, time_budget, seed) -> PlanResult``.

:meth:`Planner.solve` validates the query (start and goal states, reachability of each robot's goal
alone), runs the planner's search (:meth:`Planner._solve`), then the simplification step
(:class:`~narrowpass.planning.simplify.PathSimplifier`, when ``simplify`` is on), re-validates the
path and scores it. Planners subclass it and implement ``_solve``.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod

import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.planning.simplify import PathSimplifier
from narrowpass.planning.space import JointStateSpace, PlannerStatus, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.reachability import position_lattice, surely_unreachable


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
            if self.simplify and len(path) > 2:  # the simplification step (OMPL's PathSimplifier)
                path = PathSimplifier(checker).shortcut(path, rng, deadline=self.smoothing_deadline(deadline))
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
