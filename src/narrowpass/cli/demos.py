"""``narrowpass demos``: expert demonstrations of seeded problems into an HDF5 dataset, on local
processes or Ray, resumable (:func:`narrowpass.demos.generate`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from narrowpass.cli.common import add_map_scales, map_kwargs
from narrowpass.cli.planner_options import planner_extras
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.demos import GenerationSpec, generate
from narrowpass.demos.minari_export import check_minari_id, export_minari
from narrowpass.experts.expert import ExpertConfig
from narrowpass.world.sim import SimConfig, sim_config_to_dict

DESCRIPTION = ("Sample --n problems, plan each with a known-cost expert (Boltzmann or best of --candidates planner "
               "solutions), execute the chosen path in the simulator and store positions and actions. Runs on local "
               "processes or Ray; an interrupted run continues where it stopped when restarted with the same arguments.")
CONFIGS = (GenerationSpec, ExpertConfig, ParallelConfig)
OUTPUTS = {"out": None}
RESUME = "run the same command again to resume"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_scales(p)
    add_options(p, *CONFIGS)
    p.add_argument("--out", default="results/demos.h5", help="dataset file (default results/demos.h5)")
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
