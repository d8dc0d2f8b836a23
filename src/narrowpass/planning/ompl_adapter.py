"""OMPL planners behind narrowpass's :class:`~narrowpass.planning.space.Planner` interface.

``OMPLPlanner("RRTConnect")`` plans in the same joint space, with the same validity checker, and
its path goes through the same base-class pipeline (shortcut smoothing, exact re-validation,
scoring) as our own planners, so results are directly comparable. ``ompl`` is optional
(``pip install 'narrowpass[ompl]'``) and imported only when an ``OMPLPlanner`` is created.

Notes on the OMPL 2.0.1 Python bindings (nanobind, PyPI) that this module relies on:

* No ``ScopedState``: states come from ``si.allocState()`` (uninitialised) and are written
  with ``s[i] = v``; ``s[0:4]`` reads them back as a list.
* ``SimpleSetup.setStateValidityChecker`` takes a plain Python callable. ``ob.MotionValidator``
  can be subclassed in Python (override ``checkMotion(s1, s2)``; the ``lastValid`` overload is
  not used by the planners offered here). Start and goal are set before ``setup()`` runs
  (``solve`` calls it); ``setup()`` without them segfaults.
* ``ou.RNG.setSeed(s)`` is global: it reseeds the seed generator for every OMPL RNG created
  *afterwards*. It logs a spurious "already started" error after the first use but still
  works in 2.0.1 (checked: same seed, same path, also later in the same process). Seed 0 is
  ignored by OMPL, so the seed is drawn from ``rng`` in ``[1, 2**31 - 1)``. Concurrent solves
  in several threads of one process therefore share (and race for) the seed.
* ``ProblemDefinition.setIntermediateSolutionCallback`` and
  ``Planner.getPlannerProgressProperties`` exist but cannot be used (no nanobind caster for
  their ``std::function`` types: ``TypeError``). A Python ``PlannerTerminationCondition``
  callable deadlocks PRMstar (which checks it from a second thread). So the optimizing
  planners are run in short timed slices (``ss.solve(seconds)`` resumes the same tree/roadmap)
  and the cost history is read between slices: its time resolution is the slice length
  (10 ms at first, doubling to 0.25 s once a solution exists).
* ``bool(status)`` is true for approximate solutions: only ``ss.haveExactSolutionPath()``
  counts as solved. An approximate path is still handed to the base class, which marks it
  ``APPROXIMATE`` (it does not end at the goal) after re-validating it.
* OMPL's ``PathLengthOptimizationObjective`` minimizes the 4-D Euclidean length of the joint
  path, whereas our cost is the sum of the two robots' 2-D lengths (always >= the 4-D length).
  ``cost_history`` and ``cost`` are in *our* metric (``space.path_cost``), so they can rise
  while OMPL's own cost falls; the history keeps the best so far, and the path returned is the
  best in our metric among those OMPL reported.
* Motion checking: with ``exact_motion=True`` every OMPL motion check calls our exact swept
  check; with ``exact_motion=False`` OMPL's discrete validator samples each motion at steps of
  at most half a map cell in the 4-D metric, i.e. resolution
  ``0.5 * grid.resolution / si.getMaximumExtent()`` (a fraction of the joint box's diagonal).
  Such paths can still clip corners; the base class then discards them (status ``FAILED``).
* ``iterations`` counts the state and motion checks OMPL made through our checker (with
  ``exact_motion=False`` each sub-state of a motion is a state check). OMPL's planner data vertex
  count was not used: ``ss.getPlannerData`` takes ~0.1 s for a 2 s PRMstar roadmap (117k edges),
  after the deadline.
* OMPL's default ``range`` (0.2 x the joint box diagonal, ~3.3 m here) is kept unless given.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from narrowpass.core.errors import ConfigError, require
from narrowpass.planning.planner import Planner
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker

OPTIMIZING = ("RRTstar", "InformedRRTstar", "BITstar", "PRMstar")
SUPPORTED = ("RRTConnect", "RRT") + OPTIMIZING
_FIRST_SLICE, _MAX_SLICE_BEFORE, _MAX_SLICE_AFTER = 0.01, 0.05, 0.25


def _import_ompl() -> tuple[Any, Any, Any]:
    require("OMPL's planners (ompl-*)", "ompl", "ompl")  # MissingDependencyError naming the extra
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    return ob, og, ou


def _setter(key: str) -> str:
    """``goal_bias`` / ``goalBias`` / ``GoalBias`` -> ``setGoalBias``."""
    camel = "".join(p[:1].upper() + p[1:] for p in key.split("_"))
    return "set" + camel


class OMPLPlanner(Planner):
    """An OMPL geometric planner on our joint space and validity checker (see the module docstring).

    Parameters
    ----------
    algorithm:
        One of ``SUPPORTED``; the optimizing ones (``OPTIMIZING``) minimize path length and run
        until the budget is spent, the others stop at their first solution.
    exact_motion:
        Check motions with our exact swept check (``True``) or OMPL's discrete one at half a cell.
    simplify:
        Shortcut-smooth the result with our smoother (OMPL's simplifier is not used); by default
        on for the feasibility planners and off for the optimizing ones, as for our own planners.
    range:
        Maximum extension length in the joint metric (m) for the RRT family; OMPL's default if ``None``.
    **params:
        Further planner settings, each passed to the OMPL setter of that name
        (``goal_bias=0.1`` -> ``setGoalBias(0.1)``, ``rewire_factor`` -> ``setRewireFactor``).
    """

    def __init__(self, algorithm: str = "RRTConnect", exact_motion: bool = True, simplify: bool | None = None,
                 range: float | None = None, **params: Any) -> None:
        super().__init__(algorithm not in OPTIMIZING if simplify is None else simplify)
        if algorithm not in SUPPORTED:
            raise ConfigError("algorithm", f"unknown OMPL algorithm {algorithm!r}; supported: {', '.join(SUPPORTED)}")
        _, og, _ = _import_ompl()
        cls = getattr(og, algorithm)
        if range is not None:
            if not hasattr(cls, "setRange"):
                raise ConfigError("range", f"OMPL {algorithm} has no range setting")
            if not (isinstance(range, (int, float)) and range > 0 and np.isfinite(range)):
                raise ConfigError("range", f"must be a positive joint-space distance in metres, got {range!r}")
        for key in params:
            if not hasattr(cls, _setter(key)):
                options = sorted(n[3:] for n in dir(cls) if n.startswith("set") and n not in ("setName", "setup",
                                 "setProblemDefinition", "setRange"))
                raise ConfigError(key, f"OMPL {algorithm} has no setting {key!r}; it has: {', '.join(options)}")
        self.algorithm = algorithm
        self.name = f"ompl-{algorithm.lower()}"
        self.exact_motion = exact_motion
        self.range = range
        self.params = params

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        ob, og, ou = _import_ompl()
        previous_level = ou.getLogLevel()
        ou.setLogLevel(ou.LOG_NONE)  # hides the spurious "seed changed after start" error
        ou.RNG.setSeed(int(rng.integers(1, 2**31 - 1)))
        if previous_level.value < ou.LOG_WARN.value:
            ou.setLogLevel(ou.LOG_WARN)  # OMPL's default (DEBUG) prints several lines per solve
        else:
            ou.setLogLevel(previous_level)
        try:
            self._run(ob, og, problem, space, checker, deadline, t0, result)
        finally:
            ou.setLogLevel(previous_level)

    def _run(self, ob: Any, og: Any, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
             deadline: float, t0: float, result: PlanResult) -> None:
        rv = ob.RealVectorStateSpace(4)
        bounds = ob.RealVectorBounds(4)
        for i in range(4):
            bounds.setLow(i, float(space.low[i]))
            bounds.setHigh(i, float(space.high[i]))
        rv.setBounds(bounds)
        ss = og.SimpleSetup(rv)
        si = ss.getSpaceInformation()
        ss.setStateValidityChecker(lambda s: bool(checker.state_valid(np.array(s[0:4]))[0]))
        if self.exact_motion:
            validator = _exact_validator_class(ob)(si, checker)  # kept alive by this frame during solve
            si.setMotionValidator(validator)
        else:
            si.setStateValidityCheckingResolution(0.5 * problem.grid.resolution / si.getMaximumExtent())
        start, goal = si.allocState(), si.allocState()
        for i in range(4):
            start[i] = float(problem.q_start[i])
            goal[i] = float(problem.q_goal[i])
        ss.setStartAndGoalStates(start, goal)  # before setup(): setup() without them segfaults
        planner = getattr(og, self.algorithm)(si)
        if self.range is not None:
            planner.setRange(float(self.range))
        for key, value in self.params.items():
            getattr(planner, _setter(key))(value)
        ss.setPlanner(planner)
        optimizing = self.algorithm in OPTIMIZING
        checks_before = checker.state_checks + checker.motion_checks
        if optimizing:
            ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))

        def path_of() -> np.ndarray:
            p = ss.getSolutionPath()
            return np.array([p.getState(i)[0:4] for i in range(p.getStateCount())], dtype=np.float64)

        status = None
        if not optimizing:
            status = ss.solve(max(deadline - time.perf_counter(), 1e-3))
            if ss.haveExactSolutionPath():
                result.path = path_of()
                result.time_to_first_solution = time.perf_counter() - t0
        else:
            best, slice_s = np.inf, _FIRST_SLICE
            while (remaining := deadline - time.perf_counter()) > 0:
                status = ss.solve(min(slice_s, remaining))
                if ss.haveExactSolutionPath():
                    path = path_of()
                    cost = space.path_cost(path)
                    if cost < best:
                        best, result.path = cost, path
                        result.cost_history.append((time.perf_counter() - t0, cost))
                    slice_s = min(2 * slice_s, _MAX_SLICE_AFTER)
                else:
                    slice_s = min(2 * slice_s, _MAX_SLICE_BEFORE)
            if result.cost_history:
                result.time_to_first_solution = result.cost_history[0][0]
        if result.path is None:
            if status is not None and ss.haveSolutionPath():
                result.path = path_of()  # approximate: the base class marks it APPROXIMATE
            result.message = (f"OMPL {self.algorithm}: {status}" if status is not None
                              else "the time budget was spent before OMPL could start")
        result.iterations = checker.state_checks + checker.motion_checks - checks_before


_VALIDATOR_CLASSES: dict[int, type] = {}


def _exact_validator_class(ob: Any) -> type:
    """An ``ob.MotionValidator`` subclass whose ``checkMotion`` is our exact swept check."""
    cls = _VALIDATOR_CLASSES.get(id(ob))
    if cls is None:
        class ExactMotionValidator(ob.MotionValidator):
            def __init__(self, si: Any, checker: ValidityChecker) -> None:
                super().__init__(si)
                self.checker = checker

            def checkMotion(self, s1: Any, s2: Any) -> bool:  # noqa: N802 - OMPL's name
                return bool(self.checker.motion_valid(np.array(s1[0:4]), np.array(s2[0:4]))[0])

        cls = _VALIDATOR_CLASSES[id(ob)] = ExactMotionValidator
    return cls
