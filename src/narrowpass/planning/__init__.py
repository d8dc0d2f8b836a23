"""Dual-robot planners in the joint space, all with one call shape.

``make_planner(name, **params).solve(problem, time_budget, seed) -> PlanResult``; see
:mod:`narrowpass.planning.space` for the problem, result and status types.

:data:`PLANNERS` holds this layer's planners; a planner that lives in a layer above (the learned
policy, with the policy it rolls out) registers itself with :func:`register_planner`, and the
top layers that offer every planner (the command line, the evaluation protocol) make sure it has.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from narrowpass.errors import ConfigError
from narrowpass.planning.astar import JointAStar
from narrowpass.planning.mstar import MStar
from narrowpass.planning.planner import Planner
from narrowpass.planning.prioritized import PrioritizedPlanner
from narrowpass.planning.rrt import RRT, RRTConnect
from narrowpass.planning.rrt_star import RRTStar
from narrowpass.planning.simplify import PathSimplifier, subdivide, time_parameterize
from narrowpass.planning.space import (
    JointStateSpace,
    PlannerStatus,
    PlanningProblem,
    PlanResult,
    ValidityChecker,
)

# name -> (a Planner class or "module:Class" imported on first use, default parameters); see register_planner
PLANNERS: dict[str, tuple[type[Planner] | str, dict[str, Any]]] = {}


def register_planner(name: str, planner: type[Planner] | str, defaults: Mapping[str, Any] | None = None) -> None:
    """Make ``planner`` known to :func:`make_planner` as ``name``, with ``defaults`` for its parameters.

    ``planner`` is a :class:`Planner` subclass, or ``"module:Class"``, imported when the planner is
    first made (for a planner whose dependencies are optional, or that lives in a layer above this
    one). Registering the same entry again does nothing; another entry under a taken name is a
    :class:`~narrowpass.errors.ConfigError`.
    """
    entry = (planner, dict(defaults or {}))
    if name in PLANNERS and PLANNERS[name] != entry:
        raise ConfigError("planner", f"{name!r} is already registered as {PLANNERS[name][0]!r}")
    PLANNERS[name] = entry


for _name, _cls in (("rrt", RRT), ("rrtconnect", RRTConnect), ("rrtstar", RRTStar), ("astar", JointAStar),
                    ("mstar", MStar), ("prioritized", PrioritizedPlanner)):
    register_planner(_name, _cls)
OMPL_ALGORITHMS = ("RRTConnect", "RRTstar", "InformedRRTstar", "BITstar", "PRMstar", "RRT")
for _alg in OMPL_ALGORITHMS:  # OMPL's planners need the ompl extra
    register_planner(f"ompl-{_alg.lower()}", "narrowpass.planning.ompl_adapter:OMPLPlanner", {"algorithm": _alg})


def make_planner(name: str, **params: Any) -> Planner:
    """A planner by registry name (``narrowpass plan --help`` lists them), with its parameters."""
    if name not in PLANNERS:
        raise ConfigError("planner", f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    cls, defaults = PLANNERS[name]
    if isinstance(cls, str):
        module, _, attr = cls.partition(":")
        cls = getattr(importlib.import_module(module), attr)
    return cls(**{**defaults, **params})


__all__ = [
    "PLANNERS", "RRT", "JointAStar", "JointStateSpace", "MStar", "PathSimplifier", "PlanResult", "Planner", "PlannerStatus",
    "PlanningProblem", "PrioritizedPlanner", "RRTConnect", "RRTStar", "ValidityChecker", "make_planner", "register_planner",
    "subdivide", "time_parameterize",
]
