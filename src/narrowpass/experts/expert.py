"""Experts whose cost is known: the ground truth that IRL is evaluated against (docs/irl.md).

The cost ``c*`` of an executed trajectory is :class:`~narrowpass.experts.cost.ExpertCost` (its own module,
below demonstrations, IRL and RL, which all use it).

:func:`expert_path` plans ``candidates`` solutions of one problem with a randomized planner,
improves each for ``c*`` with cost-aware shortcutting, and returns either the cheapest
(``mode="best"``) or one drawn with probability ``exp(-beta c*) / sum exp(-beta c*)``
(``mode="boltzmann"``, so that demonstrations follow the MaxEnt model exactly among the
candidates).

Demonstrations are executed at ``speed_fraction`` (0.95) of the velocity limit so that every
recorded action lies strictly inside ``(-vmax, vmax)``, where tanh-squashed Gaussian policies
and proposals have a positive, exact density.
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from narrowpass.core.errors import ConfigError, check_choice, check_number
from narrowpass.core.options import nested, option, positive_int
from narrowpass.experts.cost import ExpertCost
from narrowpass.planning import PathSimplifier, Planner, PlanningProblem, ValidityChecker, make_planner
from narrowpass.world.geometry import CollisionModel

ITERATION_BUDGET_CEILING_S = 3600.0


@dataclass(frozen=True)
class ExpertConfig:
    """How demonstrations are chosen (all recorded in the dataset)."""

    mode: Literal["boltzmann", "best"] = option(
        "boltzmann", "sample the demo with probability exp(-beta c*) among the candidates, or take the best")
    beta: float = option(2.0, "inverse temperature per metre of cost")
    candidates: int = option(8, "planner solutions per problem")
    planner: str = option("rrtconnect", "planner that proposes candidates")
    time_budget: float = option(2.0, "planning budget per candidate in seconds (without --iterations)", flag="--time")
    # rrt, rrtconnect, rrtstar have ``max_iterations``
    iterations: int | None = option(None, "an iteration budget per candidate instead of --time (rrt, rrtconnect, "
                                          "rrtstar): the same dataset on any machine and under any load",
                                    parse=positive_int)
    smoothing_rounds: int = 40
    speed_fraction: float = 0.95  # demos move at most this fraction of vmax per axis
    cost: ExpertCost = nested(ExpertCost, "the known cost c*")

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, ("boltzmann", "best"))
        check_number("beta", self.beta, nonnegative=True)
        check_number("time_budget", self.time_budget, positive=True)
        check_number("speed_fraction", self.speed_fraction, positive=True, at_most=1.0)
        for name in ("candidates", "smoothing_rounds"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        if self.iterations is not None:
            check_number("iterations", self.iterations, positive=True, integer=True)
        planner = make_planner(self.planner)  # raises ConfigError naming an unknown planner
        if self.iterations is not None and "max_iterations" not in inspect.signature(type(planner)).parameters:
            raise ConfigError("iterations", f"planner {self.planner!r} has no iteration budget; use one of "
                              "rrt, rrtconnect, rrtstar, or a time budget")

    def make_planner(self) -> Planner:
        """The candidates' planner, unsmoothed (the expert smooths for ``c*``), under the iteration budget if any."""
        budget = {} if self.iterations is None else {"max_iterations": self.iterations}
        return make_planner(self.planner, simplify=False, **budget)

    @property
    def solve_budget(self) -> float:
        """Seconds given to each candidate's ``solve()``: the time budget, or under an iteration budget
        a ceiling of an hour that the iterations end long before (so the clock never decides)."""
        return self.time_budget if self.iterations is None else ITERATION_BUDGET_CEILING_S

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cost"] = asdict(self.cost)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ExpertConfig:
        d = dict(d)
        d["cost"] = ExpertCost(**d.get("cost", {}))
        return cls(**d)


@dataclass
class ExpertChoice:
    """The chosen path and what it was chosen from."""

    path: np.ndarray  # (K, 4) waypoints
    cost: float  # c* of the chosen path
    candidate_costs: np.ndarray  # c* of every candidate that was found (inf for failures)
    chosen: int
    planning_time: float


def boltzmann_probabilities(costs: np.ndarray, beta: float) -> np.ndarray:
    """``exp(-beta c) / sum exp(-beta c)`` computed stably (infinite costs get probability 0)."""
    costs = np.asarray(costs, dtype=np.float64)
    finite = np.isfinite(costs)
    logits = np.where(finite, -beta * costs, -np.inf)
    logits -= logits[finite].max()
    p = np.exp(logits)
    return p / p.sum()


def candidate_paths(problem: PlanningProblem, config: ExpertConfig, step_length: float,
                    rng: np.random.Generator) -> tuple[list[np.ndarray | None], np.ndarray, float, list[str]]:
    """``config.candidates`` planner solutions improved for ``c*``: ``(paths, costs, seconds, reasons)``.

    A failed candidate has path ``None`` and cost ``inf``; ``reasons`` says why candidates failed.
    """
    model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
    checker = ValidityChecker(model)
    planner = config.make_planner()

    def c_star(path: np.ndarray) -> float:
        return config.cost.path_cost(model, path, step_length)

    paths, costs, total_time, reasons = [], [], 0.0, []
    for _ in range(config.candidates):
        result = planner.solve(problem, config.solve_budget, seed=int(rng.integers(2**31)))
        total_time += result.planning_time
        if not result.solved:
            reasons.append(f"{result.status.value}: {result.message}")
            if result.status.value in ("invalid start", "invalid goal") or "cannot reach" in result.message:
                break  # no other candidate can do better
            paths.append(None)
            costs.append(math.inf)
            continue
        path = PathSimplifier(checker).shortcut(result.path, rng, rounds=config.smoothing_rounds, cost=c_star)
        paths.append(path)
        costs.append(c_star(path))
    return paths, np.asarray(costs, dtype=np.float64), total_time, reasons


def expert_path(problem: PlanningProblem, config: ExpertConfig, step_length: float,
                rng: np.random.Generator) -> ExpertChoice | str:
    """Plan ``config.candidates`` solutions and choose one; returns the reason instead when none is found."""
    paths, costs_a, total_time, reasons = candidate_paths(problem, config, step_length, rng)
    if not np.isfinite(costs_a).any():
        return "; ".join(dict.fromkeys(reasons)) or "no candidate found"
    if config.mode == "best":
        k = int(np.argmin(costs_a))
    else:
        k = int(rng.choice(len(costs_a), p=boltzmann_probabilities(costs_a, config.beta)))
    return ExpertChoice(paths[k], float(costs_a[k]), costs_a, k, total_time)


TEACHER_CHAIN = ("mstar", "prioritized", "rrtconnect")
"""The joint planners a teacher tries, in their order of optimality: M* (optimal on its lattice),
prioritized planning (each robot optimal given the other's plan), RRT-Connect (probabilistically
complete, with no lattice a corridor can fall between)."""


@dataclass
class TeacherPlan:
    """A teacher's joint plan: its waypoints ``(K, 4)`` and the planner of the chain that found it."""

    path: np.ndarray
    planner: str
    planning_time: float


CHAIN_OPTIONS = {"mstar": {"snap": True}, "prioritized": {"snap": True}}
"""The lattice planners of a chain plan on lattices no corridor falls between (``snap``,
:mod:`narrowpass.world.lattice`): the local fallback's chain and the teacher's."""

TEACHER_BUDGETS = {"mstar": {"max_expansions": 4_000}, "rrtconnect": {"max_iterations": 20_000}}
"""Iteration budgets of the chain's planners (M*'s expansions at 0.25 m: 0.1-1 s here; RRT-Connect's
iterations, as the demonstrations' expert): their plans do not depend on the machine's speed."""


def teacher_plan(problem: PlanningProblem, time_budget: float, seed: int,
                 chain: tuple[str, ...] = TEACHER_CHAIN) -> TeacherPlan | str:
    """The first joint plan of ``chain`` (:data:`TEACHER_CHAIN`) for ``problem``, each planner given
    :data:`TEACHER_BUDGETS` and ``time_budget`` seconds (seeded with ``seed``); the reasons of all
    failures when none solves (:func:`first_plan`).

    M* plans on its default 0.25 m lattice: finer lattices resolve more corridors but the joint search
    grows as ``resolution^-4`` (0.1 m took 1-5 s on reference-map queries 0.25 m solves in 0.03-0.3 s);
    a crossing the lattice misses falls to RRT-Connect, which has no lattice. A planner stopped by
    ``time_budget`` rather than its iteration budget makes the label depend on the machine's speed:
    keep ``time_budget`` above what the budgets take (prioritized planning has only the time budget).
    """
    planners = [(name, make_planner(name, **CHAIN_OPTIONS.get(name, {}), **TEACHER_BUDGETS.get(name, {}))) for name in chain]
    return first_plan(problem, planners, time_budget, seed)


def first_plan(problem: PlanningProblem, chain: Sequence[tuple[str, Planner]], time_budget: float, seed: int,
               deadline: float | None = None) -> TeacherPlan | str:
    """The plan of the first planner of ``chain`` (``(name, planner)`` pairs, in order) that solves
    ``problem``, each given ``time_budget`` seconds and none past ``deadline`` (a
    :func:`time.perf_counter` time; ``None``: no deadline); else the reasons of all failures. A
    start or goal in collision ends the chain: no planner can do better."""
    reasons, total = [], 0.0
    for name, planner in chain:
        budget = time_budget if deadline is None else min(time_budget, deadline - time.perf_counter())
        if budget <= 0:
            reasons.append("out of time")
            break
        result = planner.solve(problem, budget, seed=seed)
        total += result.preparation_time + result.planning_time
        if result.solved:
            return TeacherPlan(result.path, name, total)
        reasons.append(f"{name}: {result.status.value} {result.message}".strip())
        if result.status.value in ("invalid start", "invalid goal"):
            break
    return "; ".join(reasons)
