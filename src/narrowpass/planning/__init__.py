"""Dual-robot planners in the joint space, all with one call shape.

``make_planner(name, **params).solve(problem, time_budget, seed) -> PlanResult``; see
:mod:`narrowpass.planning.space` for the problem, result and status types.
"""

from __future__ import annotations

from typing import Any

from narrowpass.errors import ConfigError
from narrowpass.planning.astar import JointAStar
from narrowpass.planning.prioritized import PrioritizedPlanner
from narrowpass.planning.rrt import RRT, RRTConnect
from narrowpass.planning.rrt_star import RRTStar
from narrowpass.planning.smoothing import shortcut, time_parameterize
from narrowpass.planning.space import (
    JointStateSpace,
    Planner,
    PlannerStatus,
    PlanningProblem,
    PlanResult,
    ValidityChecker,
)

PLANNERS: dict[str, tuple[type[Planner], dict[str, Any]]] = {
    "rrt": (RRT, {}),
    "rrtconnect": (RRTConnect, {}),
    "rrtstar": (RRTStar, {}),
    "astar": (JointAStar, {}),
    "prioritized": (PrioritizedPlanner, {}),
}
OMPL_ALGORITHMS = ("RRTConnect", "RRTstar", "InformedRRTstar", "BITstar", "PRMstar", "RRT")
for _alg in OMPL_ALGORITHMS:
    PLANNERS[f"ompl-{_alg.lower()}"] = (None, {"algorithm": _alg})  # resolved lazily: ompl is optional


def make_planner(name: str, **params: Any) -> Planner:
    """A planner by registry name (``narrowpass plan --help`` lists them), with its parameters."""
    if name not in PLANNERS:
        raise ConfigError("planner", f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    cls, defaults = PLANNERS[name]
    if cls is None:
        from narrowpass.planning.ompl_adapter import OMPLPlanner

        cls = OMPLPlanner
    return cls(**{**defaults, **params})


__all__ = [
    "PLANNERS", "RRT", "JointAStar", "JointStateSpace", "PlanResult", "Planner", "PlannerStatus", "PlanningProblem",
    "PrioritizedPlanner", "RRTConnect", "RRTStar", "ValidityChecker", "make_planner", "shortcut", "time_parameterize",
]
