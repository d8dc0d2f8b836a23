"""One evaluation protocol for planners and policies (docs/results/learning-vs-planning.md).

Every method answers the same seeded queries (``PlanningProblem`` instances) through the one
``Planner.solve`` interface - a trained policy through
:class:`~narrowpass.pipelines.policy_planner.PolicyPlanner`, the ``"policy"`` planner of the
``narrowpass.planners`` entry point - and is scored the same way:

- ``success``: an exact, valid path to both goals;
- ``collisions``: blocked moves during a policy rollout (planners' paths are collision-free by
  construction and re-validation, so 0);
- ``length``: sum of both robots' path lengths (m), and ``length / expert`` relative to the
  expert's path for the same query (best of the expert's candidates, :func:`expert_reference`);
  on other maps relative to the sum of the robots' own shortest paths (:func:`geodesic_reference`);
- ``cost / expert``: the expert's true cost ``c*`` (:class:`~narrowpass.experts.cost.ExpertCost`) of the
  method's path relative to that of the expert's path, both time-parameterized at ``vmax dt``
  per step (when :func:`evaluate_method` is given the expert's costs, ``expert_reference(...,
  with_costs=True)``);
- ``makespan``: seconds until both robots are at their goals, executing the path at the velocity
  limit (``time_parameterize`` at ``vmax dt`` per step);
- ``seconds``: wall-clock planning time of the query (for a policy, the whole rollout);
- ``seconds_per_step``: for a policy, one decision of both robots (views, masks, the network and
  the simulator's step), the rollout's time over its steps.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from narrowpass.core.errors import ConfigError, check_number, check_seed
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.core.options import option, parse_seed
from narrowpass.experts.cost import ExpertCost
from narrowpass.experts.expert import ExpertConfig, candidate_paths
from narrowpass.planning import PLANNERS, Planner, PlanningProblem, make_planner, time_parameterize
from narrowpass.planning.space import JointStateSpace
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.problems import MapSource, resolve_map, resolve_scenario
from narrowpass.world.scenarios import sample_problem
from narrowpass.world.sim import SimConfig


@dataclass(frozen=True)
class EvaluationConfig:
    """One run of the protocol (``narrowpass evaluate``): the methods, and the seeded queries they answer."""

    methods: str = option("rrtconnect,rrtstar,policy", "comma-separated planner names: those of 'narrowpass plan "
                                                       "--planner' (policy needs the rl extra, ompl-* the ompl extra)")
    scenario: str = option("swap", "swap or follow (on other maps than narrow_passage: robots crossing a single-lane "
                                   "place in opposite or the same direction, narrowpass.world.scenarios."
                                   "CrossingScenario) or random", choices=("swap", "follow", "random"))
    instances: int = option(20, "seeded queries")
    first_seed: int = option(10_000, "seed of the first query (held out: disjoint from the demonstrations' seeds)",
                             parse=parse_seed)
    time_budget: float = option(5.0, "planners' time budget per query in seconds", flag="--time")

    def __post_init__(self) -> None:
        unknown = [name for name in self.names if name not in PLANNERS]
        if unknown:
            raise ConfigError("methods", f"unknown method(s) {unknown}; choose among {sorted(PLANNERS)}")
        if not (isinstance(self.instances, int | np.integer) and not isinstance(self.instances, bool)
                and self.instances >= 1):
            raise ConfigError("instances", f"must be a positive number of queries, got {self.instances!r}")
        check_seed("first_seed", self.first_seed)
        check_number("time_budget", self.time_budget, positive=True, unit="seconds")  # Planner.solve's rule

    @property
    def names(self) -> list[str]:
        """The methods' planner names."""
        return self.methods.split(",")


@dataclass
class QueryResult:
    method: str
    instance: int
    success: bool
    collisions: int
    length: float
    relative_length: float
    makespan: float
    seconds: float
    time_to_first_solution: float
    cost_history: list
    seconds_per_step: float = math.nan  # a policy's decision for both robots, simulation step included
    relative_cost: float = math.nan  # c* of the path / c* of the expert's (when the expert's costs are given)


def held_out_problems(scenario: str, n: int, first_seed: int = 10_000, map_: MapSource = "narrow_passage",
                      map_kwargs: dict | None = None) -> list[PlanningProblem]:
    """``n`` seeded queries (query ``i`` drawn with seed ``first_seed + i``; the default seeds are
    disjoint from those of generated demonstrations) on the reference map or on ``map_`` (any
    :data:`~narrowpass.world.problems.MapSource`: a file, ``"generated:SEED"``; ``swap`` and ``follow``
    there are :class:`~narrowpass.world.scenarios.CrossingScenario` s)."""
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ConfigError("instances", f"must be a positive number of queries, got {n!r}")
    grid, spec = resolve_map(map_, **(map_kwargs or {}))
    model = CollisionModel(grid, 0.4)
    sc = resolve_scenario(scenario, model, spec)
    return [PlanningProblem(grid, *sample_problem(model, sc, np.random.default_rng(first_seed + i))) for i in range(n)]


def geodesic_reference(problems: list[PlanningProblem]) -> np.ndarray:
    """The sum of both robots' own shortest-path lengths (m) for each problem, each robot alone on
    the guidance lattice (:func:`~narrowpass.world.geodesic.guidance_distance`): what no joint plan can
    beat by more than the lattice's slack, and cheap on any map, where the expert is slow."""
    out = []
    for p in problems:
        geo = guidance_distance(CollisionModel(p.grid, p.robot_size, p.margin))
        out.append(float(geo(p.starts, p.goals).sum()))
    return np.asarray(out)


def expert_reference(problems: list[PlanningProblem], seed: int = 0,
                     with_costs: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Path length (m) of the expert's best candidate for each problem (``inf`` if none); with
    ``with_costs`` also its true cost ``c*`` at ``vmax dt`` per step (:func:`path_true_cost`)."""
    expert = ExpertConfig()
    step = expert.speed_fraction * SimConfig().step_length
    lengths, costs = [], []
    for i, p in enumerate(problems):
        paths, cand_costs, _, _ = candidate_paths(p, expert, step, np.random.default_rng([seed, i]))
        if not np.isfinite(cand_costs).any():
            lengths.append(math.inf)
            costs.append(math.inf)
            continue
        best = paths[int(np.argmin(cand_costs))]
        lengths.append(JointStateSpace.path_cost(best))
        if with_costs:
            costs.append(path_true_cost(p, best))
    return (np.asarray(lengths), np.asarray(costs)) if with_costs else np.asarray(lengths)


def cached_expert_reference(problems: list[PlanningProblem], scenario: str, first_seed: int,
                            cache: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`expert_reference` ``(lengths, c*)`` of the held-out queries ``problems`` (those of
    :func:`held_out_problems` for ``scenario`` from ``first_seed``), kept in ``cache`` as
    ``expert_<scenario>_<first_seed>_<n>.json``. The expert of query ``i`` is seeded by ``i``, so a
    file for more queries from the same first seed answers fewer (its first ``n``)."""
    n = len(problems)
    if cache is not None:
        cache = Path(cache)
        for path in sorted(cache.glob(f"expert_{scenario}_{first_seed}_*.json")):
            try:
                m = int(path.stem.rsplit("_", 1)[1])
            except ValueError:
                continue
            data = json.loads(path.read_text()) if m >= n else None
            if isinstance(data, dict):  # lengths and costs (a plain list: lengths only, from before c*)
                return tuple(np.asarray(data[k][:n], dtype=float) for k in ("lengths", "costs"))
    lengths, costs = expert_reference(problems, with_costs=True)
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(cache / f"expert_{scenario}_{first_seed}_{n}.json",
                           json.dumps({"lengths": lengths.tolist(), "costs": costs.tolist()}).encode())
    return lengths, costs


def path_true_cost(problem: PlanningProblem, path: np.ndarray) -> float:
    """The expert's true cost ``c*`` of a joint path on ``problem``'s map, time-parameterized at
    ``vmax dt`` per step (the simulator's full speed, so that planners, policies and the expert are
    priced on the same steps)."""
    model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
    return ExpertCost().path_cost(model, path, SimConfig().step_length)


def evaluate_method(planner: str | Planner, problems: list[PlanningProblem], expert_lengths: np.ndarray,
                    time_budget: float, seed: int = 0, progress: bool = True, expert_costs: np.ndarray | None = None,
                    **params: Any) -> list[QueryResult]:
    """Run ``planner`` on every problem: a :class:`~narrowpass.planning.Planner`, or a
    :data:`~narrowpass.planning.PLANNERS` key (``"policy"`` included) made with ``params``; with
    ``expert_costs`` each solved query also gets ``c*`` relative to the expert's."""
    if isinstance(planner, str):
        planner = make_planner(planner, **params)
    elif params:
        raise ConfigError("params", "parameters are for a planner given by name; this one is already made")
    step = SimConfig().step_length
    rows = []
    for i, problem in enumerate(tqdm(problems, desc=planner.name, unit="query", disable=not progress)):
        r = planner.solve(problem, time_budget, seed=seed + i)
        length = r.cost if r.solved else math.inf
        makespan = (len(time_parameterize(r.path, step)) - 1) * SimConfig().dt if r.solved else math.inf
        # relative to the expert only where the expert found a path (else nan, left out of medians)
        relative_length = length / expert_lengths[i] if math.isfinite(expert_lengths[i]) else math.nan
        relative_cost = (path_true_cost(problem, r.path) / expert_costs[i]
                         if expert_costs is not None and r.solved and math.isfinite(expert_costs[i]) else math.nan)
        rows.append(QueryResult(planner.name, i, r.solved, int(r.stats.get("blocked_moves", 0)), length,
                                relative_length, makespan, r.planning_time, r.time_to_first_solution,
                                list(r.cost_history), float(r.stats.get("seconds_per_step", math.nan)), relative_cost))
    return rows


def summarize(rows: list[QueryResult]) -> dict:
    """Success rate, collisions and medians over the solved queries (length ratios, makespan, time)."""
    if not rows:
        raise ConfigError("rows", "no query results to summarize")
    ok = [r for r in rows if r.success]
    med = lambda xs: float(np.median(xs)) if xs else math.inf  # noqa: E731
    return {"method": rows[0].method, "queries": len(rows), "success_rate": len(ok) / len(rows),
            "collisions": int(sum(r.collisions for r in rows)),
            "relative_length": med([r.relative_length for r in ok if math.isfinite(r.relative_length)]),
            "length": med([r.length for r in ok]), "makespan": med([r.makespan for r in ok]),
            "seconds": float(np.median([r.seconds for r in rows])),
            "time_to_first": med([r.time_to_first_solution for r in ok]),
            "seconds_per_step": med([r.seconds_per_step for r in rows if math.isfinite(r.seconds_per_step)]),
            "relative_cost": med([r.relative_cost for r in ok if math.isfinite(r.relative_cost)])}


def time_to_reach(rows: list[QueryResult], expert_lengths: np.ndarray, factor: float) -> float:
    """Median seconds an anytime planner needed to reach ``factor`` x the expert's length (``inf`` when never)."""
    out = []
    for r in rows:
        target = factor * expert_lengths[r.instance]
        t = next((s for s, c in r.cost_history if c <= target), math.inf)
        out.append(t)
    return float(np.median(out))


def format_summary(summaries: list[dict], reference: str = "expert") -> str:
    """A Markdown table of :func:`summarize` results; "collisions" are a policy's refused moves (the
    simulator refuses a move into a wall or the other robot), and a median over no solved query is ``–``;
    the ``c*`` column appears when some summary has the expert-relative true cost.
    ``reference`` names what lengths are relative to (``"expert"``, or ``"own shortest"`` for
    :func:`geodesic_reference`)."""
    def median(value: float, digits: int) -> str:
        return f"{value:.{digits}f}" if math.isfinite(value) else "–"

    with_cost = any(math.isfinite(s.get("relative_cost", math.inf)) for s in summaries)
    cost_head, cost_rule = (f" c* / {reference} (median) |", "---|") if with_cost else ("", "")
    lines = [f"| method | queries | success | collisions (refused moves) | length / {reference} (median) |{cost_head} "
             "makespan s | planning s (median) | µs per step (median) |", f"|---|---|---|---|---|{cost_rule}---|---|---|"]
    for s in summaries:
        per_step = s.get("seconds_per_step", math.inf)
        cost = f" {median(s.get('relative_cost', math.inf), 3)} |" if with_cost else ""
        lines.append(f"| {s['method']} | {s['queries']} | {100 * s['success_rate']:.0f} % | {s['collisions']} | "
                     f"{median(s['relative_length'], 3)} |{cost} {median(s['makespan'], 1)} | {s['seconds']:.4f} | "
                     f"{median(1e6 * per_step, 0)} |")
    return "\n".join(lines)
