"""Time of one gradient sum of the workers of a PPO run (``rl/data_parallel.py``), shared memory
against gloo, on local processes of this machine (issue 30).

``--workers`` local worker processes (``core/parallel.py``'s ``LocalBackend``) join one
:class:`~narrowpass.rl.data_parallel.GradientAverage` per transport and time ``--calls`` averages of
a vector of each size in ``--sizes`` (71,858 floats: the shipped policy's parameters), all ranks
ready at once (a group of workers per transport and size): the cost of a sum itself, not of waiting
for a slower worker. Printed: milliseconds per average (rank 0's wall clock, best of ``--rounds``
blocks). Run it on an otherwise idle machine: a busy core delays every rank.

Usage: ``.venv/bin/python benchmarks/gradient_sum.py [--workers 2] [--sizes 1000 71858] [--calls 200]
[--rounds 3]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import platform
import sys
import time

import torch

from narrowpass.core.parallel import LocalBackend, free_port, node_address
from narrowpass.rl.data_parallel import GradientAverage


class SumWorker:
    """One rank: its ``GradientAverage`` and a parameter of each size (importable by the spawned processes)."""

    def __init__(self, rank: int, size: int) -> None:
        torch.set_num_threads(1)
        self.rank, self.size = rank, size

    def rendezvous(self) -> tuple[str, int]:
        return node_address(), free_port()

    def connect(self, host: str, port: int, transport: str) -> str:
        self.average = GradientAverage(host, port, self.rank, self.size, node_address(), transport)
        return self.average.transport

    def time_sums(self, numel: int, calls: int, rounds: int) -> float:
        """Milliseconds per average of ``numel`` floats, best of ``rounds`` blocks of ``calls``."""
        p = torch.nn.Parameter(torch.zeros(numel))
        p.grad = torch.randn(numel, generator=torch.Generator().manual_seed(self.rank))
        for _ in range(10):
            self.average.average([p])
        best = float("inf")
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(calls):
                self.average.average([p])
            best = min(best, (time.perf_counter() - t0) / calls * 1e3)
        return best

    def close(self) -> None:
        self.average.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 71_858])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{args.workers} local worker processes; " + time.strftime("%Y-%m-%d %H:%M"))
    print(f"{'transport':16s} " + " ".join(f"{f'{n:,} floats':>16s}" for n in args.sizes) + "   (ms per average)")
    for transport in ("auto", "gloo"):
        times = []
        for n in args.sizes:  # a group per size: an average keeps the size of its first call
            group = LocalBackend(args.workers).actors(SumWorker, [(r, args.workers) for r in range(args.workers)])
            try:
                host, port = group.call_all("rendezvous")[0]
                used = group.call_all("connect", [(host, port, transport)] * args.workers)[0]
                times.append(group.call_all("time_sums", [(n, args.calls, args.rounds)] * args.workers)[0])
            finally:
                group.close()
        print(f"{used:16s} " + " ".join(f"{t:16.3f}" for t in times))
    return 0


if __name__ == "__main__":
    sys.exit(main())
