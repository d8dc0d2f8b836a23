"""``narrowpass evaluate``: planners and policies on the same seeded queries
(:mod:`narrowpass.pipelines.evaluate`, the one protocol): success, length, time; on one map, or on
many (:mod:`narrowpass.pipelines.map_suite`: ``--map generated[:FAMILY] --map-seeds A:B`` or
``--map real[:DIR]``), a table per map and the total."""

from __future__ import annotations

import argparse

from narrowpass.cli.common import FOLDER, add_map_scales, is_reference_map, map_kwargs
from narrowpass.cli.planner_options import PolicyPlannerOptions, planner_extras, planner_specs
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build, given_options
from narrowpass.core.parallel import ParallelConfig
from narrowpass.pipelines import evaluate as protocol
from narrowpass.pipelines import map_suite as suite
from narrowpass.planning import make_planner
from narrowpass.world.problems import MAP_HELP

DESCRIPTION = ("Answer --instances seeded queries of the reference map (or of --map: a file or generated:SEED) with each "
               "method and print success rate, collisions, path length relative to the expert (on other maps: to the "
               "robots' own shortest paths), makespan and planning time. On other maps the policy's step limit scales "
               "with the problem. Many maps at once: --map generated[:FAMILY] --map-seeds A:B (the maps of seeds "
               "A..B-1) or --map real[:DIR] (every MovingAI .map and ROS .yaml under DIR), --queries-per-map each "
               "(query i: a swap crossing for even i, a follow crossing for odd i; random queries where a map holds no "
               "crossing), a table per map and the total per method; --out keeps the rows as they finish, and the same "
               "command resumes from them. The queries (the expert's too) run on --workers local processes or Ray "
               "tasks; the table is the same whatever their number, apart from the planning times.")
CONFIGS = (protocol.EvaluationConfig, suite.MapSuiteConfig, PolicyPlannerOptions, ParallelConfig)
OUTPUTS = {"out": FOLDER}
ONE_MAP = {"scenario": "queries on many maps alternate swap and follow crossings",
           "instances": "on many maps give --queries-per-map",
           "resolution": "a real folder's ROS maps carry their own resolution, and image maps are not in it"}
"""Options of one map, refused with many (what to say)."""
MANY_MAPS = ("map_seeds", "queries_per_map", "out")
"""Options of many maps, refused with one."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", default="narrow_passage",
                   help=MAP_HELP + "; or many maps: 'generated[:FAMILY]' with --map-seeds A:B, or 'real[:DIR]' (every "
                                   "map file under DIR, default ../shared/maps beside the repository; MovingAI maps at "
                                   "0.5 m per cell or --cell-size, maze-32-32-2 at 0.25 m) (default: narrow_passage)")
    add_map_scales(p)
    add_options(p, *CONFIGS)
    p.add_argument("--out", default=None, help="with many maps: a folder that keeps each map's rows as they finish; "
                                               "the same command resumes from them")


def extras(args: argparse.Namespace) -> list:
    needs = planner_extras(args.methods.split(","))
    if args.backend == "ray":
        needs.append(("--backend ray", "ray", ("ray",)))
    return needs


def resume_hint(args: argparse.Namespace) -> str | None:
    return "run the same command again to resume from the rows in --out" if args.out else None


def _given(args: argparse.Namespace) -> set[str]:
    """The options given, the map scales and --out (plain arguments) among them."""
    return set(given_options(args)) | {d for d in ("resolution", "cell_size", "out") if getattr(args, d) is not None}


def run(args: argparse.Namespace) -> int:
    if suite.is_map_suite(args.map):
        return run_many(args)
    for dest in MANY_MAPS:
        if dest in _given(args):
            raise ConfigError(dest, "is for many maps: --map generated[:FAMILY] --map-seeds A:B or --map real[:DIR]")
    config = build(protocol.EvaluationConfig, args)
    if protocol.EXPERT_METHOD in config.names:
        raise ConfigError("methods", f"{protocol.EXPERT_METHOD!r} is a method on many maps (--map generated:FAMILY "
                                     "--map-seeds A:B); on one map the expert is the reference of every method")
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


def run_many(args: argparse.Namespace) -> int:
    """The protocol on many maps (:func:`narrowpass.pipelines.map_suite.evaluate_maps`)."""
    for dest, why in ONE_MAP.items():
        if dest in _given(args):
            raise ConfigError(dest, f"is for one map; {why}")
    config = build(suite.MapSuiteConfig, args, maps=args.map, evaluation=build(protocol.EvaluationConfig, args),
                   cell_size=args.cell_size)
    parallel = build(ParallelConfig, args)
    methods = planner_specs(args, config.evaluation.names, "methods", "the policy method; add policy to --methods",
                            scaled_limit=True)
    maps = config.suite_maps()  # a missing or empty folder is refused before any work
    blocks = suite.evaluate_maps(config, dict(methods), parallel, args.out)
    first, n = config.evaluation.first_seed, config.queries
    seeds = config.map_seeds
    print(f"{len(maps)} maps ({args.map}{f', map seeds {seeds.start}..{seeds.stop - 1}' if seeds else ''}), "
          f"{n} queries each (query seeds {first}..{first + len(maps) * n - 1}), budget "
          f"{config.evaluation.time_budget:g} s, {parallel.workers} worker(s) ({parallel.backend})")
    print(suite.format_suite(blocks))
    return 0
