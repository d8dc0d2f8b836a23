"""Agent steps per second of whole PPO training (rollout and update), in one process.

Configurations of the fast learner (:mod:`narrowpass.rl.fast_ppo`: uint8 buffer, masked
categorical, 32 worlds, n_steps 64, minibatch 512, 4 epochs), both on the hand reward with the
geodesic shaping, one torch thread:

* ``fast, nature encoder, 100 px``: the Nature DQN CNN on 4 x 100 x 100 binary views (the layout
  of the Stable-Baselines3 learner's policy; that learner, 10 x slower, was removed in issue 29:
  its figures are in docs/results/ppo-throughput.md);
* ``fast, small encoder, 25 px``: the fast learner as shipped (area-averaged 25 x 25 views).

Each runs from scratch in a temporary folder, the shipped one ``--steps`` agent steps, the one at
100 px ``--old-steps`` (it is slow); the figure is agent steps over the wall-clock of the whole
``train_fast_ppo`` call, start-up included; the speed-up is over the 100 px configuration.

Usage: ``.venv/bin/python benchmarks/ppo_throughput.py [--steps 131072] [--old-steps 8192] [--check]``
``--check`` exits non-zero unless the shipped configuration reaches 2,500 agent steps/s.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from narrowpass.rl.config import FastPPOConfig, MaskedPolicyConfig
from narrowpass.rl.fast_ppo import train_fast_ppo

TARGET_STEPS_PER_S = 2_500


def timed(fn: callable) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=131_072, help="agent steps of each fast-learner run")
    ap.add_argument("--old-steps", type=int, default=8_192, help="agent steps of each run at 100 px")
    ap.add_argument("--check", action="store_true", help="exit 1 unless the targets are met")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, one thread")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # warm the numba caches and imports, so no configuration pays for them
        train_fast_ppo(FastPPOConfig(total_timesteps=64, num_worlds=1, n_steps=32, minibatch_size=64, max_steps=20),
                       tmp / "warm", progress=False)
        for name, kw, total in (("fast, nature encoder, 100 px",
                                 {"policy": MaskedPolicyConfig(view_pixels=100, encoder="nature")}, args.old_steps),
                                ("fast, small encoder, 25 px", {}, args.steps)):
            config = FastPPOConfig(reward="hand", total_timesteps=total, checkpoint_every=10**9, **kw)
            seconds = timed(lambda config=config, name=name: train_fast_ppo(config, tmp / name.replace(" ", "_"),
                                                                             progress=False, threads=1))
            steps = -(-total // (config.num_worlds * 2 * config.n_steps)) * config.num_worlds * 2 * config.n_steps
            rows.append((name, steps, seconds))
    base = rows[0][1] / rows[0][2]
    print(f"{'configuration':34s} {'agent steps':>11s} {'seconds':>8s} {'steps/s':>8s} {'speed-up':>8s}")
    for name, steps, seconds in rows:
        print(f"{name:34s} {steps:11,d} {seconds:8.1f} {steps / seconds:8,.0f} {steps / seconds / base:7.1f}x")
    shipped = rows[-1][1] / rows[-1][2]
    met = shipped >= TARGET_STEPS_PER_S
    print(f"target: >= {TARGET_STEPS_PER_S:,} agent steps/s: {'met' if met else 'NOT met'}")
    return 0 if met or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
