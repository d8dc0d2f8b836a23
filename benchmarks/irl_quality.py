"""IRL quality and speed benchmark on the reference map (issue: MaxEnt deep IRL).

Builds the proposal samples of 100 demonstrations once, measures the time of one IRL update
(loss, backward pass and Adam step) over all 100 problems x 64 samples, then trains the
importance-weighted estimator and the seed's unweighted variant on the same training problems
and prints the validation table of DESIGN §7 on the held-out problems: Spearman(R, -c*),
EPIC distance to the true reward, held-out demonstration log-likelihood, effective sample size,
and the permutation test, for both learned rewards, a random network and the true reward.

Usage::

    .venv/bin/python benchmarks/irl_quality.py [--demos results/irl/demos100.h5] [--samples 64]
        [--paths 8] [--iterations 150] [--holdout 0.25] [--seed 0] [--out results/irl] [--timing-only]

The demonstrations are generated with ``narrowpass demos --n 100 --workers 2`` when the file does
not exist. Writes ``<out>/quality.md`` (the table), ``<out>/quality.json`` (figures and
settings), the two reward checkpoints and their heat maps.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", default="results/irl/demos100.h5")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--paths", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--holdout", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/irl")
    ap.add_argument("--timing-only", action="store_true", help="stop after measuring the time per update")
    args = ap.parse_args()

    import torch

    from narrowpass.cli import main as cli
    from narrowpass.demos import load_dataset
    from narrowpass.demos.expert import ExpertConfig
    from narrowpass.envs.render import save_figure
    from narrowpass.fileio import atomic_write_bytes
    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.evaluate import format_rows, validation_rows
    from narrowpass.irl.features import NUM_FEATURES
    from narrowpass.irl.maxent import IRLConfig, build_problems, irl_loss, reward_network, train
    from narrowpass.irl.plots import plot_reward

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not Path(args.demos).exists():
        cli(["demos", "--n", "100", "--workers", "2", "--out", args.demos])
    ds = load_dataset(args.demos, load_observations=False)
    base = IRLConfig(samples_per_problem=args.samples, paths_per_problem=args.paths, iterations=args.iterations,
                     seed=args.seed)
    t0 = time.perf_counter()
    problems = build_problems(ds, base)
    t_build = time.perf_counter() - t0

    # Time per update over every problem.
    torch.manual_seed(args.seed)
    net = reward_network(NUM_FEATURES, base.hidden)
    opt = torch.optim.Adam(net.parameters(), lr=base.lr)
    tensors = [torch.as_tensor(problems.demo_feats), torch.as_tensor(problems.sample_feats),
               torch.as_tensor(problems.log_q, dtype=torch.float32), torch.as_tensor(problems.demo_log_q, dtype=torch.float32)]
    times = []
    for _ in range(5):
        t = time.perf_counter()
        opt.zero_grad()
        loss, _ = irl_loss(net, *tensors)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    t_update = float(np.median(times))
    print(f"{len(problems)} problems x {args.samples} samples: samples and features {t_build:.1f} s, "
          f"{t_update:.2f} s per update (median of 5)")
    if args.timing_only:
        return

    n = len(problems)
    order = np.random.default_rng(args.seed).permutation(n)
    n_test = max(1, int(round(args.holdout * n)))
    test, train_ids = np.sort(order[:n_test]), np.sort(order[n_test:])
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    cost = ExpertConfig.from_dict(ds.expert).cost
    rewards: dict[str, object] = {}
    summary: dict[str, dict] = {}
    for estimator in ("importance", "unweighted"):
        config = IRLConfig(**{**base.__dict__, "estimator": estimator})
        ck = out / f"reward_{estimator}.pt"
        t = time.perf_counter()
        result = train(problems.subset(train_ids), config, ck, resume=True,
                       meta={"demos": str(args.demos), "train": train_ids.tolist(), "test": test.tolist()})
        ess = [h["ess_mean"] for h in result.history]
        summary[estimator] = {"train_seconds": time.perf_counter() - t, "ess_mean_first": ess[0],
                              "ess_mean_last": ess[-1], "ess_mean_max": max(ess), "loss_last": result.history[-1]["loss"]}
        rewards[estimator] = result.net
        ep = ds.episodes[int(train_ids[0])]
        fig = plot_reward(result.net, ds.grid, ds.sim_config, ep.goals[0], ep.starts[1], cost,
                          title=f"learned reward of robot 0 ({estimator})", safety_radius=config.safety_radius)
        save_figure(fig, out / f"reward_{estimator}.png")
    torch.manual_seed(args.seed)
    rewards["random network"] = reward_network(NUM_FEATURES, base.hidden).eval()
    rewards["true reward -c*"] = None
    rows = validation_rows(problems.subset(test), rewards, model, ds.sim_config, cost, base.safety_radius, seed=args.seed)
    table = format_rows(rows)
    # Spread of log q within a problem: why trajectory-level weights are degenerate.
    logq_std = float(problems.log_q.std(axis=1).mean())
    header = (f"{len(train_ids)} training / {len(test)} held-out problems of {args.demos}, {args.samples} samples and "
              f"{args.paths} planner paths per problem, {args.iterations} updates; {t_update:.2f} s per update for "
              f"{n} problems x {args.samples} samples ({platform.processor() or platform.machine()}, torch "
              f"{torch.__version__}); mean within-problem std of log q: {logq_std:.1f} nats")
    print(header)
    print(table)
    for est, s in summary.items():
        print(f"{est}: ESS mean first {s['ess_mean_first']:.2f}, last {s['ess_mean_last']:.2f}, max {s['ess_mean_max']:.2f}; "
              f"{s['train_seconds']:.0f} s")
    atomic_write_bytes(out / "quality.md", (header + "\n\n" + table + "\n").encode())
    atomic_write_bytes(out / "quality.json", json.dumps(
        {"settings": vars(args), "build_seconds": t_build, "seconds_per_update": t_update, "logq_std": logq_std,
         "rows": rows, "training": summary}, indent=2, default=float).encode())


if __name__ == "__main__":
    main()
