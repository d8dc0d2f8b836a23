"""``narrowpass evaluate``: planners and policies on the same seeded queries
(:mod:`narrowpass.pipelines.evaluate`, the one protocol): success, length, time."""

from __future__ import annotations

import argparse

from narrowpass.cli.common import (
    PolicyPlannerOptions,
    add_map_options,
    is_reference_map,
    map_kwargs,
    planner_extras,
    planner_specs,
)
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.pipelines import evaluate as protocol
from narrowpass.planning import make_planner

DESCRIPTION = ("Answer --instances seeded queries of the reference map (or of --map: a file or generated:SEED) with each "
               "method and print success rate, collisions, path length relative to the expert (on other maps: to the "
               "robots' own shortest paths), makespan and planning time. On other maps the policy's step limit scales "
               "with the problem. The queries (the expert's too) run on --workers local processes or Ray tasks; the "
               "table is the same whatever their number, apart from the planning times.")
CONFIGS = (protocol.EvaluationConfig, PolicyPlannerOptions, ParallelConfig)
OUTPUTS: dict = {}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_options(p)
    add_options(p, *CONFIGS)


def extras(args: argparse.Namespace) -> list:
    needs = planner_extras(args.methods.split(","))
    if args.backend == "ray":
        needs.append(("--backend ray", "ray", ("ray",)))
    return needs


def run(args: argparse.Namespace) -> int:
    config = build(protocol.EvaluationConfig, args)
    parallel = build(ParallelConfig, args)
    reference_map = is_reference_map(args.map)
    methods = planner_specs(args, config.names, "methods", "the policy method; add policy to --methods",
                            scaled_limit=not reference_map)
    for name, params in methods:  # every method is made (and every option checked) before the first query runs
        make_planner(name, **params)
    problems = protocol.held_out_problems(config.scenario, config.instances, config.first_seed, args.map, map_kwargs(args))
    # the expert's length (and true cost c*, defined against the expert's path) on the reference map; elsewhere
    # (large maps, where the expert is slow) the robots' own shortest paths
    _, _, rows = protocol.evaluate_methods(methods, problems, config.time_budget,
                                           "expert" if reference_map else "geodesic", parallel=parallel)
    print(f"{config.instances} {config.scenario} queries on {problems[0].grid.name} (seeds {config.first_seed}.."
          f"{config.first_seed + config.instances - 1}), budget {config.time_budget:g} s, {parallel.workers} "
          f"worker(s) ({parallel.backend})")
    print(protocol.format_summary([protocol.summarize(r) for r in rows], "expert" if reference_map else "own shortest"))
    return 0
