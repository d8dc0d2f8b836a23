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

# A class, or "module:Class" for planners whose dependencies are optional (imported on first use).
PLANNERS: dict[str, tuple[type[Planner] | str, dict[str, Any]]] = {
    "rrt": (RRT, {}),
    "rrtconnect": (RRTConnect, {}),
    "rrtstar": (RRTStar, {}),
    "astar": (JointAStar, {}),
    "prioritized": (PrioritizedPlanner, {}),
    "policy": ("narrowpass.planning.policy_planner:PolicyPlanner", {}),  # the learned policy (torch, SB3)
}
OMPL_ALGORITHMS = ("RRTConnect", "RRTstar", "InformedRRTstar", "BITstar", "PRMstar", "RRT")
for _alg in OMPL_ALGORITHMS:
    PLANNERS[f"ompl-{_alg.lower()}"] = ("narrowpass.planning.ompl_adapter:OMPLPlanner", {"algorithm": _alg})


def make_planner(name: str, **params: Any) -> Planner:
    """A planner by registry name (``narrowpass plan --help`` lists them), with its parameters."""
    if name not in PLANNERS:
        raise ConfigError("planner", f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    cls, defaults = PLANNERS[name]
    if isinstance(cls, str):
        import importlib

        module, _, attr = cls.partition(":")
        cls = getattr(importlib.import_module(module), attr)
    return cls(**{**defaults, **params})


__all__ = [
    "PLANNERS", "RRT", "JointAStar", "JointStateSpace", "PlanResult", "Planner", "PlannerStatus", "PlanningProblem",
    "PrioritizedPlanner", "RRTConnect", "RRTStar", "ValidityChecker", "make_planner", "shortcut", "time_parameterize",
]
