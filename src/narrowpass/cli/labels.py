"""``narrowpass labels``: the local fallback's labelled robot steps on generated training maps
(:mod:`narrowpass.pipelines.fallback_labels`), for ``narrowpass train --imitation``."""

from __future__ import annotations

import argparse
import time

from narrowpass.cli.common import FOLDER
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.pipelines.fallback_labels import FallbackLabelsConfig, generate_fallback_labels, label_counts

DESCRIPTION = ("Run the policy with its local fallback on the crossings of generated maps and keep every step the "
               "fallback drove a robot (a joint plan or a solo drive) as a labelled step of that robot's own inputs: "
               "the teacher's way out of the policy's own stalls. One file per map in --out; an interrupted run "
               "continues where it stopped when restarted with the same arguments.")
CONFIGS = (FallbackLabelsConfig, ParallelConfig)
OUTPUTS = {"out": FOLDER}
RESUME = "run the same command again to resume"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, *CONFIGS)
    p.add_argument("--out", default="results/labels", help="folder of the label files (default results/labels)")


def extras(args: argparse.Namespace) -> list:
    return [("--backend ray", "ray", ("ray",))] if args.backend == "ray" else []


def run(args: argparse.Namespace) -> int:
    config = build(FallbackLabelsConfig, args, parallel=build(ParallelConfig, args))
    t0 = time.perf_counter()
    summary = generate_fallback_labels(config, args.out)
    elapsed = time.perf_counter() - t0
    print(f"{'family':<12}{'queries':>9}{'solved':>8}{'stalled':>9}{'labels':>9}")
    for family, c in label_counts(summary, config.families).items():
        print(f"{family:<12}{c['queries']:>9}{c['solved']:>8}{c['with_labels']:>9}{c['labels']:>9}")
    t = summary["totals"]
    print(f"{'all':<12}{t['queries']:>9}{t['solved']:>8}{t['with_labels']:>9}{t['labels']:>9}")
    print(f"labels in {args.out} ({elapsed:.0f} s this run); train on them: narrowpass train ... --imitation {args.out}")
    return 0
