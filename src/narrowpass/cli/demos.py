"""``narrowpass demos``: expert demonstrations of seeded problems into an HDF5 dataset, on local
processes or Ray, resumable (:func:`narrowpass.demos.generate`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from narrowpass.cli.common import FOLDER, add_map_scales, map_kwargs
from narrowpass.cli.planner_options import planner_extras
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.demos import GenerationSpec, generate
from narrowpass.demos.generate import generate_collection
from narrowpass.demos.minari_export import check_minari_id, export_minari
from narrowpass.experts.expert import ExpertConfig
from narrowpass.pipelines import map_suite as suite
from narrowpass.pipelines.evaluate import EvaluationConfig
from narrowpass.world.sim import SimConfig, sim_config_to_dict

DESCRIPTION = ("Sample --n problems, plan each with a known-cost expert (Boltzmann or best of --candidates planner "
               "solutions), execute the chosen path in the simulator and store positions and actions. Many maps at "
               "once: --map generated[:FAMILY] --map-seeds A:B or --map real[:DIR] (the maps of 'narrowpass evaluate') "
               "write a collection, a folder --out with one dataset of --n problems per map (map k's problems drawn "
               "with seed --seed + k n). Runs on local processes or Ray; an interrupted run continues where it stopped "
               "when restarted with the same arguments.")
CONFIGS = (GenerationSpec, ExpertConfig, suite.MapSuiteConfig, ParallelConfig)
KEEP = {suite.MapSuiteConfig: ("map_seeds",)}


ONE_MAP_OUT, MANY_MAPS_OUT = "results/demos.h5", "results/demos"


def OUTPUTS(args: argparse.Namespace) -> dict:  # noqa: N802 (a command's OUTPUTS, here depending on --map)
    """``--out``, a folder for many maps; its default (which depends on ``--map``) is settled here, so the
    default is checked writable before the work too."""
    many = suite.is_map_suite(args.map)
    if args.out is None:
        args.out = MANY_MAPS_OUT if many else ONE_MAP_OUT
    return {"out": FOLDER if many else None}
RESUME = "run the same command again to resume"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_scales(p)
    add_options(p, *CONFIGS, keep=KEEP)
    p.add_argument("--out", default=None, help=f"dataset file (default {ONE_MAP_OUT}); with many maps a folder, one "
                                               f"dataset per map (default {MANY_MAPS_OUT})")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--minari", default=None, metavar="DATASET_ID",
                   help="also export to Minari under this id, e.g. narrowpass/swap-v0 (needs the minari extra)")


def extras(args: argparse.Namespace) -> list:
    needs = planner_extras([args.planner])
    if args.backend == "ray":
        needs.append(("--backend ray", "ray", ("ray",)))
    if args.minari:
        needs.append(("--minari", "minari", ("minari",)))
    return needs


def run(args: argparse.Namespace) -> int:
    expert = build(ExpertConfig, args)
    parallel = build(ParallelConfig, args)
    spec = build(GenerationSpec, args, map_kwargs=map_kwargs(args), expert=expert.to_dict(),
                 sim_config=sim_config_to_dict(SimConfig()))
    if suite.is_map_suite(args.map):
        return run_many(args, spec, parallel)
    if args.map_seeds is not None:
        raise ConfigError("map_seeds", "is for many maps: --map generated[:FAMILY] --map-seeds A:B")
    if args.minari:  # a malformed or taken id is refused before the planning work
        try:
            check_minari_id(args.minari)
        except ConfigError as exc:
            raise ConfigError("minari", str(exc).partition(": ")[2]) from None
    t0 = time.perf_counter()
    ds = generate(spec, args.out, backend=parallel.backend, workers=parallel.workers, address=parallel.address,
                  overwrite=args.overwrite)
    elapsed = time.perf_counter() - t0
    size = Path(args.out).stat().st_size
    steps = sum(len(e.actions) for e in ds.episodes)
    print(f"dataset      {args.out}: {len(ds)} demonstrations, {steps} steps, {len(ds.skipped)} problems skipped")
    for i, reason in ds.skipped[:5]:
        print(f"  skipped    problem {i}: {reason}")
    print(f"time         {elapsed:.1f} s: {60 * len(ds) / elapsed:.1f} demonstrations/min with {parallel.workers} "
          f"worker(s) ({parallel.backend}), {len(ds.skipped)} skipped")
    print(f"size         {size / 1024:.1f} KiB ({size / max(len(ds), 1) / 1024:.1f} KiB per demonstration)")
    if args.minari:
        print(f"minari       wrote dataset {export_minari(ds, args.minari)!r}")
    return 0


def run_many(args: argparse.Namespace, spec: GenerationSpec, parallel: ParallelConfig) -> int:
    """A collection: ``--n`` demonstrations on each map of ``--map`` (:func:`narrowpass.demos.generate.generate_collection`)."""
    if args.minari:
        raise ConfigError("minari", "exports one dataset; many maps write one per map (export each file alone)")
    if args.resolution is not None:
        raise ConfigError("resolution", "is for one map; a real folder's ROS maps carry their own resolution")
    out = args.out
    if Path(out).suffix == ".h5":
        raise ConfigError("out", f"{out}: many maps write a folder of datasets, one per map; give a folder")
    config = suite.MapSuiteConfig(maps=args.map, map_seeds=args.map_seeds, queries_per_map=spec.n,
                                  cell_size=args.cell_size, evaluation=EvaluationConfig(first_seed=spec.seed))
    maps = [(m.label, m.source, m.load_kwargs, m.first_seed) for m in config.suite_maps()]
    t0 = time.perf_counter()
    made = generate_collection(spec, maps, out, backend=parallel.backend, workers=parallel.workers,
                               address=parallel.address, overwrite=args.overwrite)
    elapsed = time.perf_counter() - t0
    demos = sum(len(ds) for _, ds, _ in made)
    steps = sum(len(e.actions) for _, ds, _ in made for e in ds.episodes)
    skipped = [(path, i, reason) for path, ds, _ in made for i, reason in ds.skipped]
    new = sum(len(ds) for _, ds, now in made if now)
    print(f"collection   {out}: {len(made)} maps, {demos} demonstrations, {steps} steps, {len(skipped)} problems skipped")
    for path, i, reason in skipped[:5]:
        print(f"  skipped    {path.name} problem {i}: {reason}")
    print(f"time         {elapsed:.1f} s: {60 * new / max(elapsed, 1e-9):.1f} demonstrations/min with {parallel.workers} "
          f"worker(s) ({parallel.backend}); {new} of the {demos} made by this run")
    return 0
