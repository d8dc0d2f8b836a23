"""Evaluation and demonstration generation on 1 and 2 local workers (issue 30: >= 1.8x with 2 workers).

(a) ``narrowpass evaluate --methods rrtconnect,policy --instances N`` as the command runs it
(:func:`narrowpass.pipelines.evaluate.evaluate_methods`): the expert's reference and both methods on
``N`` held-out swap queries of the reference map (:func:`~narrowpass.pipelines.evaluate.held_out_problems`),
the expert's planning being most of the time; (b) ``narrowpass demos --n E`` (:func:`narrowpass.demos.generate`,
the default expert and chunks). Each with 1 and then 2 local workers in this one run, after one
query and one demonstration in this process (so that loading the compiled kernels is charged to
neither); the 2-worker times include their workers' start (spawn, imports, kernels, the policy's
checkpoint). Prints the seconds and the speed-up, and whether both runs gave the same answers
(evaluation rows apart from their clock fields; the datasets' actions). ``--check`` exits 1
unless both speed-ups reach 1.8.

Also printed: the CPU seconds of each run (this process and its joined workers). What the 2
workers add (their start, the jobs' transfer) shows there whatever the machine's load, and
``2 x CPU(1 worker) / CPU(2 workers)`` bounds the speed-up on 2 idle cores; the wall-clock
speed-up is that of the cores left free, so measure it on an idle machine.

The default size should take 3-4 minutes on 2 idle cores (about 0.6 s per query of the expert
and per demonstration on one; the workers' start is a fixed 1.5-2.5 s each, so smaller sizes
fall short of 1.8x); the issue's 300 queries are ``--instances 300`` (about 3 more minutes).

Usage: ``.venv/bin/python benchmarks/parallel_scaling.py [--instances 120] [--episodes 100] [--check]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import math
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

TARGET = 1.8
METHODS = [("rrtconnect", {}), ("policy", {})]


def cpu_seconds() -> float:
    """User and system CPU seconds of this process and of its finished (joined) worker processes."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


class Timed:
    """Wall-clock and CPU seconds (of this process and its workers) of a block."""

    def __enter__(self) -> Timed:
        self.wall, self.cpu = time.perf_counter(), cpu_seconds()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall, self.cpu = time.perf_counter() - self.wall, cpu_seconds() - self.cpu


def _clockless(rows: list) -> list:
    """Evaluation rows without their wall-clock fields, nan made comparable."""
    def plain(v: object) -> object:
        return "nan" if isinstance(v, float) and math.isnan(v) else v

    return [tuple(plain(v) for v in vars(replace(r, seconds=0.0, time_to_first_solution=0.0, seconds_per_step=0.0,
                                                  cost_history=[c for _, c in r.cost_history])).values())
            for rows_of_method in rows for r in rows_of_method]


def time_evaluation(instances: int) -> tuple[list[Timed], bool]:
    """The times of the evaluation with 1 and 2 workers, and whether their rows agree."""
    import torch

    from narrowpass.core.parallel import ParallelConfig
    from narrowpass.pipelines.evaluate import evaluate_methods, held_out_problems

    torch.set_num_threads(1)  # as the command does
    problems = held_out_problems("swap", instances)
    evaluate_methods(METHODS, problems[:1], 5.0, progress=False)  # this process's kernels and checkpoint, untimed
    seconds, answers = [], []
    for workers in (1, 2):
        with Timed() as timed:
            lengths, costs, rows = evaluate_methods(METHODS, problems, 5.0, parallel=ParallelConfig(workers=workers),
                                                    progress=False)
        seconds.append(timed)
        answers.append((lengths.tolist(), costs.tolist(), _clockless(rows)))
    return seconds, answers[0] == answers[1]


def time_demonstrations(episodes: int) -> tuple[list[Timed], bool]:
    """The times of generating ``episodes`` demonstrations with 1 and 2 workers, and whether the datasets agree."""
    import numpy as np

    from narrowpass.demos import GenerationSpec, generate
    from narrowpass.demos.generate import demonstrate

    spec = GenerationSpec(n=episodes)
    demonstrate(spec, 0)  # untimed, as above
    seconds, actions = [], []
    with tempfile.TemporaryDirectory() as folder:
        for workers in (1, 2):
            with Timed() as timed:
                ds = generate(spec, Path(folder) / f"demos_{workers}.h5", workers=workers, progress=False)
            seconds.append(timed)
            actions.append([e.actions for e in ds.episodes])
    same = len(actions[0]) == len(actions[1]) and all(np.array_equal(a, b) for a, b in zip(*actions))
    return seconds, same


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", type=int, default=120, help="evaluation queries (default 120; the issue's: 300)")
    ap.add_argument("--episodes", type=int, default=100, help="demonstrations to generate (default 100)")
    ap.add_argument("--check", action="store_true", help=f"exit 1 unless both reach {TARGET}x with 2 workers")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the start")
    ok = True
    for what, (seconds, same) in ((f"evaluate, {args.instances} queries (expert, rrtconnect, policy)",
                                   time_evaluation(args.instances)),
                                  (f"demos, {args.episodes} demonstrations", time_demonstrations(args.episodes))):
        one, two = seconds
        speedup = one.wall / two.wall
        ok &= speedup >= TARGET and same
        print(f"{what}: 1 worker {one.wall:.1f} s, 2 workers {two.wall:.1f} s, speed-up {speedup:.2f}x "
              f"(target {TARGET}x), same answers: {'yes' if same else 'NO'}", flush=True)
        # the CPU seconds the workers' start and the jobs' transfer add: 2 x (1 worker's / 2 workers') bounds the
        # speed-up on 2 idle cores, whatever the load here
        print(f"  CPU seconds: 1 worker {one.cpu:.1f}, 2 workers {two.cpu:.1f} (bound on 2 idle cores: "
              f"{2 * one.cpu / two.cpu:.2f}x)", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0 if ok or not args.check else 1


if __name__ == "__main__":
    raise SystemExit(main())
