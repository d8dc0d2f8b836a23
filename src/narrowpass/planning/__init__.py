"""Dual-robot planners in the joint space, all with one call shape.

``make_planner(name, **params).solve(problem, time_budget, seed) -> PlanResult``; see
:mod:`narrowpass.planning.space` for the problem, result and status types.

:data:`PLANNERS` holds this layer's planners and every planner that an installed package declares
under the ``narrowpass.planners`` entry point (``name = "module:Class"``; narrowpass itself declares
the learned policy, :class:`narrowpass.pipelines.policy_planner.PolicyPlanner`, so ``"policy"`` is
known without this layer naming a layer above it or importing torch). A planner can also be
registered at run time with :func:`register_planner`.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any

from narrowpass.core.errors import ConfigError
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
    :class:`~narrowpass.core.errors.ConfigError`.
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


ENTRY_POINT_GROUP = "narrowpass.planners"


def _register_entry_points() -> None:
    """Register each ``narrowpass.planners`` entry point as a lazy ``"module:Class"`` planner."""
    for point in entry_points(group=ENTRY_POINT_GROUP):
        register_planner(point.name, point.value)


_register_entry_points()


def runs_policy(name: str) -> bool:
    """Whether the planner ``name`` runs the learned policy: ``policy`` or a method built on it
    (``policy+fallback``); those need the rl extra and take the policy planner's options."""
    return name == "policy" or name.startswith("policy+")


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
    "runs_policy", "subdivide", "time_parameterize",
]
