"""Labels from the local fallback: the teacher's way out of the policy's own failure states.

MAPF-GPT-DDG (Andreychuk et al. 2025) fine-tunes its policy on the expert's continuations from the
states where the policy itself fails. Here the expert is the local fallback
(:mod:`narrowpass.pipelines.policy_fallback`): the policy runs alone on training maps; where the robots
stall, the fallback's joint plan (M*, prioritized or RRT-Connect on the window they share) or a
stuck robot's solo drive moves them out, step by step through the simulator. Each of those steps is
a labelled state of each robot it moves (:class:`~narrowpass.pipelines.policy_planner.DrivenSteps`):

* the robot's own inputs as the policy saw them at that step (view or stack of views, goal and guidance
  input, its own valid-action mask), nothing of the other robot's goal or plan;
* the target: the action nearest to the velocity the fallback drove it at
  (:func:`~narrowpass.world.actions.nearest_valid_action`), kept only where the robot's own mask allows it
  (a step it refuses is counted as ``outside_mask``: the policy could not take it).

So every label comes from a state the policy reached and could not leave (its stalls, which end most
of its failed crossings in sight of each other: docs/results/generalization.md), at the price of one
plan for a whole stretch of labels, where DAgger's joint teacher (:mod:`narrowpass.rl.dagger`) plans once
per labelled state. A parked robot (``parked_at_goal``) that a plan moves is not labelled: the policy
never acts for it.

The maps and queries are those of the many-maps evaluation (:mod:`narrowpass.pipelines.map_suite`):
``generated:FAMILY`` maps of ``map_seeds``, ``queries_per_map`` alternating crossings each, from
``first_seed``; use training map seeds (design section 9: training uses 0-399) and development query
seeds. Each map is one job on the parallel layer (:class:`~narrowpass.core.parallel.ParallelConfig`),
its labels one file ``<out>/<family>-<seed>.npz`` (written atomically the moment the map is done), so a
stopped run started again labels only the maps without a file; ``<out>/labels.json`` holds the
settings and per-map counts (queries, solved, with labels, labels, and the stalls' plans by planner:
``plans_<planner>``, ``plans_solo``). The fallback's planners run on time limits (``planner_time``, the query's
``time_budget``), so, unlike the policy's draws, its labels can change with the machine's load.

Rows of a file: ``image`` uint8 ``(N, C, P, P)``, ``goal (N, G)``, ``mask`` bool ``(N, K)``, ``target``
int ``(N,)``, and ``solved`` bool ``(N,)`` (whether the row's query ended solved). The fast learner reads
them as its imitation term (``FastPPOConfig.imitation``, :func:`narrowpass.rl.bc.load_labelled_steps`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from narrowpass.core.errors import ConfigError, check_number
from narrowpass.core.fileio import atomic_write_bytes, save_npz_arrays
from narrowpass.core.options import option, positive_int
from narrowpass.core.parallel import ParallelConfig, stream_jobs
from narrowpass.pipelines.evaluate import EvaluationConfig
from narrowpass.pipelines.map_suite import MapSuiteConfig, SuiteMap, draw_map_queries, parse_seed_range
from narrowpass.pipelines.policy_fallback import PolicyFallbackPlanner
from narrowpass.pipelines.policy_planner import DrivenSteps
from narrowpass.rl.bc import STEP_FIELDS, LabelFileError
from narrowpass.world.map_families import MAP_FAMILIES, map_family

LABEL_FIELDS = (*STEP_FIELDS, "solved")
"""The arrays of a label file (module docstring): a labelled step's, and whether its query ended solved."""


@dataclass(frozen=True)
class FallbackLabelsConfig:
    """Which maps and queries to label and with which policy (module docstring)."""

    policy: str = option("", "the masked-policy checkpoint that runs with the fallback (none: the shipped one)")
    families: tuple[str, ...] = option(tuple(MAP_FAMILIES), "the generated map families to label on",
                                       metavar="FAMILY")
    map_seeds: range = option(range(0, 100), "the map seeds A:B, half-open (training maps: design section 9's 0-399)",
                              parse=parse_seed_range, metavar="A:B")
    queries_per_map: int = option(2, "crossings per map, swap and follow alternating", parse=positive_int)
    first_seed: int = option(200_000, "seed of the first query (development query seeds: below 300,000)")
    time_budget: float = option(2.0, "seconds per query, the fallback's plans included", flag="--time")
    convention: bool = option(False, "the fallback's joint plans first follow the yielding rule both robots see "
                                     "(narrowpass.world.actions.convention_order): labels of one rule")
    parallel: ParallelConfig = option(default_factory=ParallelConfig, cli=False)

    def __post_init__(self) -> None:
        if not self.families:
            raise ConfigError("families", "name at least one map family")
        check_number("time_budget", self.time_budget, positive=True, unit="seconds")
        for family in self.families:
            map_family(family, field="families")
            self.suite(family)  # a bad seed range, refused in the evaluation's words

    def suite(self, family: str) -> MapSuiteConfig:
        """The maps of ``family`` as the many-maps evaluation draws them."""
        return MapSuiteConfig(maps=f"generated:{family}", map_seeds=self.map_seeds, queries_per_map=self.queries_per_map,
                              evaluation=EvaluationConfig(first_seed=self.first_seed, time_budget=self.time_budget))


@dataclass(frozen=True)
class LabelMapJob:
    """Job: label one map's queries (:func:`label_map`)."""

    suite_map: SuiteMap
    queries: int
    time_budget: float
    policy: str
    convention: bool = False


def label_map(job: LabelMapJob) -> tuple[str, dict[str, np.ndarray], dict[str, int]]:
    """Job body: ``(map label, its rows, its counts)``: the policy with its local fallback on each of the
    map's queries (seeded by the query), every step the fallback drove recorded."""
    _, queries = draw_map_queries((0, job.suite_map, job.queries))
    # the policy's step limit scaled with the problem, as the many-maps evaluation runs it
    planner = PolicyFallbackPlanner(checkpoint=job.policy or None, convention=job.convention, scaled_limit=True)
    cfg = planner.masked.policy.config
    rows: list[dict[str, np.ndarray]] = []
    counts = {"queries": len(queries.problems), "solved": 0, "with_labels": 0}
    for i, problem in enumerate(queries.problems):
        planner.driven = DrivenSteps()
        result = planner.solve(problem, job.time_budget, seed=job.suite_map.first_seed + i)
        got = planner.driven.arrays(cfg.channels, cfg.view_pixels, cfg.goal_size, cfg.actions.size)
        got["solved"] = np.full(len(got["target"]), result.solved)
        counts["solved"] += int(result.solved)
        counts["with_labels"] += int(len(got["target"]) > 0)
        counts["outside_mask"] = counts.get("outside_mask", 0) + planner.driven.outside_mask
        for key, value in result.stats.items():  # the stalls' plans by planner, and the solo drives
            if key.startswith("fallback_by_") or key == "fallback_solo":
                name = "plans_" + key.removeprefix("fallback_by_").removeprefix("fallback_")
                counts[name] = counts.get(name, 0) + int(value)
        rows.append(got)
    planner.driven = None
    joined = {k: np.concatenate([r[k] for r in rows]) for k in LABEL_FIELDS}
    counts["labels"] = len(joined["target"])
    return job.suite_map.label, joined, counts


def _file(out: Path, label: str) -> Path:
    return out / (label.replace(":", "-") + ".npz")


def generate_fallback_labels(config: FallbackLabelsConfig, out: str | Path, progress: bool = True) -> dict:
    """Label every map of ``config`` not yet labelled in ``out`` (module docstring); returns the summary
    written to ``<out>/labels.json``. A ``labels.json`` of other settings is refused, not mixed in."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: v for k, v in asdict(config).items() if k != "parallel"}
    settings["map_seeds"] = f"{config.map_seeds.start}:{config.map_seeds.stop}"
    settings["families"] = list(config.families)
    summary_path = out / "labels.json"
    summary = {"settings": settings, "maps": {}}
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, ValueError) as exc:
            raise LabelFileError(f"{summary_path}: not a readable label summary: {exc}") from exc
        if summary.get("settings") != settings:
            raise ConfigError("out", f"{out} holds labels of other settings ({summary.get('settings')}); "
                                     "name another folder")
    jobs = [LabelMapJob(m, config.queries_per_map, config.time_budget, config.policy, config.convention)
            for family in config.families for m in config.suite(family).suite_maps()
            if not (m.label in summary["maps"] and _file(out, m.label).exists())]
    for label, rows, counts in stream_jobs(label_map, jobs, config.parallel, progress, "fallback labels", unit="map"):
        save_npz_arrays(_file(out, label), compressed=True, **rows)
        summary["maps"][label] = counts
        atomic_write_bytes(summary_path, json.dumps(summary, indent=1).encode())
    summary["totals"] = _summed(summary["maps"].values())
    atomic_write_bytes(summary_path, json.dumps(summary, indent=1).encode())
    return summary


def label_counts(summary: dict, families: Iterable[str]) -> dict[str, dict[str, int]]:
    """Per family, the summed counts of a :func:`generate_fallback_labels` summary."""
    return {family: _summed(c for label, c in summary["maps"].items() if label.split(":")[0] == family)
            for family in families}


def _summed(counts: Iterable[dict[str, int]]) -> dict[str, int]:
    """Maps' counts summed key by key (a key a map lacks counts 0 there)."""
    counts = list(counts)
    return {k: sum(c.get(k, 0) for c in counts) for k in sorted({k for c in counts for k in c})}
