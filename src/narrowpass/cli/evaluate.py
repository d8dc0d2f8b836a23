"""``narrowpass evaluate``: planners and policies on the same seeded queries
(:mod:`narrowpass.pipelines.evaluate`, the one protocol): success, length, time."""

from __future__ import annotations

import argparse

from narrowpass.cli.common import (
    PolicyPlannerOptions,
    add_map_options,
    is_reference_map,
    make_planners,
    map_kwargs,
    planner_extras,
)
from narrowpass.core.options import add_options, build
from narrowpass.pipelines import evaluate as protocol

DESCRIPTION = ("Answer --instances seeded queries of the reference map (or of --map: a file or generated:SEED) with each "
               "method and print success rate, collisions, path length relative to the expert (on other maps: to the "
               "robots' own shortest paths), makespan and planning time. On other maps the policy's step limit scales "
               "with the problem.")
CONFIGS = (protocol.EvaluationConfig, PolicyPlannerOptions)
OUTPUTS: dict = {}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_options(p)
    add_options(p, *CONFIGS)


def extras(args: argparse.Namespace) -> list:
    return planner_extras(args.methods.split(","))


def run(args: argparse.Namespace) -> int:
    config = build(protocol.EvaluationConfig, args)
    # every method is made (and every option checked) before the first query runs
    reference_map = is_reference_map(args.map)
    planners = make_planners(args, config.names, "methods", "the policy method; add policy to --methods",
                             scaled_limit=not reference_map)
    problems = protocol.held_out_problems(config.scenario, config.instances, config.first_seed, args.map, map_kwargs(args))
    # the expert's length (and true cost c*, defined against the expert's path) on the reference map; elsewhere
    # (large maps, where the expert is slow) the robots' own shortest paths
    reference, costs = (protocol.expert_reference(problems, with_costs=True) if reference_map
                        else (protocol.geodesic_reference(problems), None))
    summaries = [protocol.summarize(protocol.evaluate_method(planner, problems, reference, config.time_budget,
                                                             expert_costs=costs))
                 for planner in planners]
    print(f"{config.instances} {config.scenario} queries on {problems[0].grid.name} (seeds {config.first_seed}.."
          f"{config.first_seed + config.instances - 1}), budget {config.time_budget:g} s")
    print(protocol.format_summary(summaries, "expert" if reference_map else "own shortest"))
    return 0
