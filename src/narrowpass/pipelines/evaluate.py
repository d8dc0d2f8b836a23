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
- ``true_cost``: ``c*`` of the method's own path (solved queries, any map): methods compare on the
  queries they all solved (``benchmarks/protocol_table.py --cost``);
- ``makespan``: seconds until both robots are at their goals, executing the path at the velocity
  limit (``time_parameterize`` at ``vmax dt`` per step);
- ``seconds``: wall-clock planning time of the query (for a policy, the whole rollout);
- ``seconds_per_step``: for a policy, one decision of both robots (views, masks, the network and
  the simulator's step), the rollout's time over its steps.

Every query is an independent job (:func:`answer_query`: one method's answer, or the expert's
reference, for query ``i``, seeded by ``i`` alone), run by the one parallel layer
(:class:`~narrowpass.core.parallel.ParallelConfig`: ``workers`` local processes or Ray tasks) and
put back in query order, so the rows are the same whatever the workers and the backend (apart
from the wall-clock fields: ``seconds``, ``time_to_first_solution``, the times of
``cost_history``, ``seconds_per_step``). A worker makes each planner from its name and parameters
(the policy loads its checkpoint there) once per call; :func:`evaluate_methods` runs the expert
and every method of a run through one set of workers, started once.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from narrowpass.core.errors import ConfigError, check_choice, check_number, check_seed
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.core.options import option, parse_seed
from narrowpass.core.parallel import ParallelConfig, stream_jobs
from narrowpass.experts.cost import ExpertCost
from narrowpass.experts.expert import ExpertConfig, candidate_paths
from narrowpass.planning import PLANNERS, Planner, PlanningProblem, make_planner, runs_policy, time_parameterize
from narrowpass.planning.space import JointStateSpace
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.problems import MapSource, resolve_map, resolve_scenario
from narrowpass.world.scenarios import sample_problem
from narrowpass.world.sim import SimConfig

EXPERT_METHOD = "expert"
"""The expert itself as a method of a many-maps evaluation (``--methods expert,...``): the demonstrations'
planner with :class:`~narrowpass.experts.expert.ExpertConfig`'s own budget (not ``--time``), whose rows hold
each query's expert length and ``c*``. One map's evaluation has no such method: there the expert is the
reference of every other method's length and ``c*`` (on the reference map)."""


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
        unknown = [name for name in self.names if name not in PLANNERS and name != EXPERT_METHOD]
        if unknown:
            raise ConfigError("methods", f"unknown method(s) {unknown}; choose among {sorted(PLANNERS)} (and, on many "
                                         f"maps, {EXPERT_METHOD!r})")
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
    true_cost: float = math.nan  # c* of the path (solved queries), on any map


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


def expert_reference(problems: list[PlanningProblem], seed: int = 0, with_costs: bool = False,
                     parallel: ParallelConfig | None = None,
                     progress: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Path length (m) of the expert's best candidate for each problem (``inf`` if none); with
    ``with_costs`` also its true cost ``c*`` at ``vmax dt`` per step (:func:`path_true_cost`).
    The expert of query ``i`` is seeded by ``[seed, i]``; the queries run on ``parallel``'s workers."""
    answers = _answer_queries([ExpertQuery(i, p, seed, with_costs) for i, p in enumerate(problems)],
                              parallel or ParallelConfig(), progress, "expert")
    lengths, costs = (np.asarray([answers[EXPERT, i][k] for i in range(len(problems))]) for k in (0, 1))
    return (lengths, costs) if with_costs else lengths


def _expert_answer(problem: PlanningProblem, seed: int, index: int,
                   with_costs: bool) -> tuple[float, float, float, float]:
    """``(length, c*, seconds, makespan)`` of the expert's best candidate for one query (``c*`` nan unless
    ``with_costs``; length, ``c*`` and makespan ``inf`` when no candidate found a path)."""
    expert = ExpertConfig()
    step = expert.speed_fraction * SimConfig().step_length
    t0 = time.perf_counter()
    paths, cand_costs, _, _ = candidate_paths(problem, expert, step, np.random.default_rng([seed, index]))
    seconds = time.perf_counter() - t0
    if not np.isfinite(cand_costs).any():
        return math.inf, math.inf, seconds, math.inf
    best = paths[int(np.argmin(cand_costs))]
    makespan = (len(time_parameterize(best, SimConfig().step_length)) - 1) * SimConfig().dt
    return (JointStateSpace.path_cost(best), (path_true_cost(problem, best) if with_costs else math.nan), seconds,
            makespan)


def cached_expert_reference(problems: list[PlanningProblem], scenario: str, first_seed: int,
                            cache: str | Path | None = None,
                            parallel: ParallelConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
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
    lengths, costs = expert_reference(problems, with_costs=True, parallel=parallel)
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


EXPERT = -1
"""The slot of the expert's answers among a run's methods (:func:`answer_query`)."""


@dataclass(frozen=True)
class ExpertQuery:
    """Job: the expert's reference (length, ``c*`` when ``with_costs``) for query ``index``, seeded by
    ``[seed, index]``."""

    index: int
    problem: PlanningProblem
    seed: int
    with_costs: bool


@dataclass(frozen=True)
class MethodQuery:
    """Job: the answer of method ``slot`` (its :class:`QueryResult`, and the ``c*`` of its path when
    solved) to query ``index``, planned with seed ``seed`` in ``time_budget`` seconds.

    ``planner`` is a made planner when the job runs in the caller's process, else ``(name, params)``
    for :func:`~narrowpass.planning.make_planner`: a worker makes it once per ``call`` (a policy loads
    its checkpoint there) and keeps it for that call's other queries."""

    slot: int
    index: int
    problem: PlanningProblem
    planner: Planner | tuple[str, dict]
    call: str
    time_budget: float
    seed: int


_WORKER_PLANNERS: dict[tuple[str, int], Planner] = {}
"""The planners a worker process made for the call it serves (keyed by call and slot)."""


def _worker_planner(job: MethodQuery) -> Planner:
    if isinstance(job.planner, Planner):
        return job.planner
    key = (job.call, job.slot)
    if key not in _WORKER_PLANNERS:
        if any(call != job.call for call, _ in _WORKER_PLANNERS):  # a Ray worker outlives a call: drop the last one's
            _WORKER_PLANNERS.clear()
        name, params = job.planner
        if runs_policy(name):
            import torch

            # this process is a worker of ours: one intra-op thread per worker, as in the caller
            # (a rollout's batch of two gains nothing from more, and workers share the cores)
            torch.set_num_threads(1)
        _WORKER_PLANNERS[key] = make_planner(name, **params)
    return _WORKER_PLANNERS[key]


def answer_query(job: ExpertQuery | MethodQuery) -> tuple[tuple[int, int], tuple]:
    """Job body: ``((slot, index), answer)``; the expert's answer is ``(length, c*, seconds, makespan)`` (slot
    :data:`EXPERT`), a method's ``(row, c* of its path)`` with the row's ratios to the reference
    left nan (:func:`relative_to`)."""
    if isinstance(job, ExpertQuery):
        return (EXPERT, job.index), _expert_answer(job.problem, job.seed, job.index, job.with_costs)
    planner = _worker_planner(job)
    r = planner.solve(job.problem, job.time_budget, seed=job.seed)
    length = r.cost if r.solved else math.inf
    makespan = (len(time_parameterize(r.path, SimConfig().step_length)) - 1) * SimConfig().dt if r.solved else math.inf
    cost = path_true_cost(job.problem, r.path) if r.solved else math.nan
    row = QueryResult(planner.name, job.index, r.solved, int(r.stats.get("blocked_moves", 0)), length, math.nan,
                      makespan, r.planning_time, r.time_to_first_solution, list(r.cost_history),
                      float(r.stats.get("seconds_per_step", math.nan)))
    return (job.slot, job.index), (row, cost)


def relative_to(row: QueryResult, cost: float, expert_lengths: np.ndarray,
                 expert_costs: np.ndarray | None) -> QueryResult:
    """``row`` with its length (and ``c*``) relative to the reference's for its query: nan where the
    reference found no path (left out of medians) or, for ``c*``, where the query was not solved; and
    ``cost``, its path's own ``c*``, as ``true_cost`` (nan where it was not solved)."""
    i = row.instance
    relative_length = row.length / expert_lengths[i] if math.isfinite(expert_lengths[i]) else math.nan
    relative_cost = (cost / expert_costs[i] if expert_costs is not None and row.success and math.isfinite(expert_costs[i])
                     else math.nan)
    return replace(row, relative_length=relative_length, relative_cost=relative_cost,
                   true_cost=cost if row.success else math.nan)


def _answer_queries(jobs: list[ExpertQuery | MethodQuery], parallel: ParallelConfig, progress: bool,
                    desc: str) -> dict[tuple[int, int], tuple]:
    """Every job's answer by ``(slot, index)``, from ``parallel``'s workers; the bar counts finished queries."""
    return dict(stream_jobs(answer_query, jobs, parallel, progress, desc))


def in_caller(parallel: ParallelConfig) -> bool:
    """Whether ``parallel`` runs its jobs in this process (one local worker)."""
    return parallel.backend == "local" and parallel.workers == 1


def _method_queries(slot: int, planner: Planner | tuple[str, dict], problems: list[PlanningProblem], call: str,
                    time_budget: float, seed: int) -> list[MethodQuery]:
    return [MethodQuery(slot, i, p, planner, call, time_budget, seed + i) for i, p in enumerate(problems)]


def evaluate_method(planner: str | Planner, problems: list[PlanningProblem], expert_lengths: np.ndarray,
                    time_budget: float, seed: int = 0, progress: bool = True, expert_costs: np.ndarray | None = None,
                    parallel: ParallelConfig | None = None, **params: Any) -> list[QueryResult]:
    """Run ``planner`` on every problem (query ``i`` with seed ``seed + i``): a
    :class:`~narrowpass.planning.Planner`, or a :data:`~narrowpass.planning.PLANNERS` key
    (``"policy"`` included) made with ``params``; with ``expert_costs`` each solved query also gets
    ``c*`` relative to the expert's. On ``parallel``'s workers (other than one local worker) the
    planner must be given by name: each worker makes its own."""
    parallel = parallel or ParallelConfig()
    spec: Planner | tuple[str, dict]
    if isinstance(planner, str):
        name, planner = planner, make_planner(planner, **params)  # its options are checked here, before any query
        spec = planner if in_caller(parallel) else (name, params)
    elif params:
        raise ConfigError("params", "parameters are for a planner given by name; this one is already made")
    elif not in_caller(parallel):
        raise ConfigError("planner", "workers make their own planner: give it by name (and parameters), not made")
    else:
        spec = planner
    jobs = _method_queries(0, spec, problems, uuid.uuid4().hex, time_budget, seed)
    answers = _answer_queries(jobs, parallel, progress, planner.name)
    return [relative_to(*answers[0, i], expert_lengths, expert_costs) for i in range(len(problems))]


def evaluate_methods(methods: Sequence[tuple[str, dict]], problems: list[PlanningProblem], time_budget: float,
                     reference: Literal["expert", "geodesic"] = "expert", seed: int = 0,
                     parallel: ParallelConfig | None = None,
                     progress: bool = True) -> tuple[np.ndarray, np.ndarray | None, list[list[QueryResult]]]:
    """Every method ``(name, params)`` (what :func:`~narrowpass.planning.make_planner` takes) on every
    problem, as :func:`evaluate_method` does, with the reference of ``narrowpass evaluate``: the
    expert's (``"expert"``: :func:`expert_reference` with ``c*``) or the robots' own shortest paths
    (``"geodesic"``: :func:`geodesic_reference`, no ``c*``). The expert's queries and every method's
    run as one stream of jobs on ``parallel``'s workers (started once), the methods' query by query
    (query ``i`` of every method, then query ``i + 1``), so that a change of the machine's speed during
    the run slows every method alike and their times compare. Returns ``(reference
    lengths, reference c* or None, rows of each method)``."""
    check_choice("reference", reference, ("expert", "geodesic"))
    parallel = parallel or ParallelConfig()
    made = [make_planner(name, **params) for name, params in methods]  # every option checked before any query
    call, priced = uuid.uuid4().hex, reference == "expert"
    jobs: list[ExpertQuery | MethodQuery] = [ExpertQuery(i, p, seed, True) for i, p in enumerate(problems)] if priced else []
    per_method = [_method_queries(slot, planner if in_caller(parallel) else spec, problems, call, time_budget, seed)
                  for slot, (planner, spec) in enumerate(zip(made, methods, strict=True))]
    jobs += [job for query in zip(*per_method) for job in query]  # query by query: the machine's drift on all alike
    answers = _answer_queries(jobs, parallel, progress, "queries")
    n = len(problems)
    if priced:
        lengths, costs = (np.asarray([answers[EXPERT, i][k] for i in range(n)]) for k in (0, 1))
    else:
        lengths, costs = geodesic_reference(problems), None
    rows = [[relative_to(*answers[slot, i], lengths, costs) for i in range(n)] for slot in range(len(methods))]
    return lengths, costs, rows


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
            "relative_cost": med([r.relative_cost for r in ok if math.isfinite(r.relative_cost)]),
            "true_cost": med([r.true_cost for r in ok if math.isfinite(r.true_cost)])}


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
