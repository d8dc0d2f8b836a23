"""IRL quality and speed benchmark on the reference map (issue: MaxEnt deep IRL).

Builds the proposal samples of 100 demonstrations once, measures the time of one IRL update
(loss, backward pass and Adam step) over all 100 problems x 64 samples, then trains on the same
training problems

- the importance-weighted estimator over noisy path-tracker samples (``proposal="trackers"``),
- the seed's unweighted variant over the same samples,
- the estimator relative to the planner's base measure (``proposal="planner"``: fresh draws of
  the expert's candidate paths, ``log q = 0``; relative-entropy IRL),
- the expert's own model on the same planner samples, a Boltzmann choice among its K candidates
  (``estimator="choice"``), with the MLP reward and with the additive reward
  (``architecture="additive"``), and the additive reward under the other estimators,
- the additive rewards with the shaping direction pinned (``pin_shaping``; "pinned"),
- the planner draws resampled towards short paths (``proposal_tilt``, "tilted"), a biased
  proposal with an exact density: the importance-weighted estimator against the unweighted one,

and prints the validation table of docs/irl.md on the held-out problems (Spearman(R, -c*), EPIC
distance to the true reward, held-out demonstration log-likelihood, effective sample size, the
permutation test) for the learned rewards, a random network and the true reward, twice: on the
held-out problems' tracker samples and on their planner samples.

Usage::

    .venv/bin/python benchmarks/irl_quality.py [--demos results/irl/demos100.h5] [--samples 64]
        [--planner-samples 32] [--planner-iterations 600] [--additive-iterations 3000] [--paths 8]
        [--iterations 150] [--holdout 0.25] [--validation 0.2]
        [--estimators importance,unweighted,planner base measure,choice,choice additive,
                      planner base measure additive,importance additive,unweighted additive,
                      choice additive pinned,planner base measure additive pinned,tilted importance,tilted unweighted]
        [--tilt 0.5]
        [--workers 2] [--seed 0] [--sample-cache results/cache] [--out results/irl] [--timing-only]

The demonstrations are generated with ``narrowpass demos --n 100 --workers 2`` when the file does
not exist. Writes ``<out>/quality.md`` (the tables), ``<out>/quality.json`` (figures and
settings), the reward checkpoints and their heat maps (finished checkpoints are reused, so use
a new ``--out`` after changing the model). Each problem's samples are kept in ``--sample-cache``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", default="results/irl/demos100.h5")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--planner-samples", type=int, default=32)
    ap.add_argument("--planner-iterations", type=int, default=600,
                    help="updates of the planner-base-measure estimator (10x cheaper each; early stopping picks one)")
    ap.add_argument("--additive-iterations", type=int, default=3000,
                    help="updates of the additive reward (100x cheaper each: its return is linear in its knot values)")
    ap.add_argument("--paths", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--holdout", type=float, default=0.25, help="fraction of problems for the validation table")
    ap.add_argument("--validation", type=float, default=0.2,
                    help="fraction of the other problems used for early stopping (the rest trains)")
    ap.add_argument("--estimators", default="importance,unweighted,planner base measure,choice,choice additive,"
                                            "planner base measure additive,importance additive,unweighted additive,"
                                            "choice additive pinned,planner base measure additive pinned,tilted importance,"
                                            "tilted unweighted",
                    help="comma-separated subset of the estimators to train and compare")
    ap.add_argument("--tilt", type=float, default=0.5,
                    help="the tilted rows: planner draws resampled with probability ∝ exp(-tilt * path length in m)")
    ap.add_argument("--workers", type=int, default=2, help="processes drawing the samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample-cache", default="results/cache",
                    help="folder that keeps each problem's samples for reuse (default results/cache)")
    ap.add_argument("--out", default="results/irl")
    ap.add_argument("--timing-only", action="store_true", help="stop after measuring the time per update")
    args = ap.parse_args()

    from narrowpass.cli import main as cli
    from narrowpass.demos import load_dataset
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.samples import build_problems

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not Path(args.demos).exists():
        cli(["demos", "--n", "100", "--workers", "2", "--out", args.demos])
    ds = load_dataset(args.demos, load_observations=False)
    base = IRLConfig(samples_per_problem=args.samples, paths_per_problem=args.paths, iterations=args.iterations,
                     seed=args.seed)
    chosen = args.estimators.split(",")
    use_trackers = args.timing_only or bool({"importance", "unweighted", "importance additive",
                                             "unweighted additive"} & set(chosen))
    t0 = time.perf_counter()
    problems = build_problems(ds, base, workers=args.workers, cache=args.sample_cache) if use_trackers else None
    t_build = time.perf_counter() - t0
    if use_trackers:
        t_update = _time_per_update(problems, base, args)
    if args.timing_only:
        return
    _compare(args, ds, base, problems, chosen, t_build, t_update if use_trackers else float("nan"))


def _time_per_update(problems, base, args) -> float:
    """Median time of one update (loss, backward pass, Adam step) over every problem, for the MLP
    reward (returned) and the additive one (printed; its returns are precomputed-linear)."""
    import torch

    from narrowpass.irl.features import NUM_FEATURES
    from narrowpass.irl.loss import irl_loss, loss_inputs
    from narrowpass.irl.networks import reward_network

    tensors = loss_inputs(problems)  # as train() does
    out = {}
    for architecture, hidden, repeats in (("mlp", base.hidden, 5), ("additive", 16, 20)):
        torch.manual_seed(args.seed)
        net = reward_network(NUM_FEATURES, hidden, architecture)
        opt = torch.optim.Adam(net.parameters(), lr=base.lr)
        irl_loss(net, *tensors)  # the additive reward's one-off precomputation, not timed
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            opt.zero_grad()
            loss, _ = irl_loss(net, *tensors)
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t)
        out[architecture] = float(np.median(times))
        print(f"{len(problems)} problems x {args.samples} samples, {architecture} reward: {out[architecture]:.4f} s per "
              f"update (median of {repeats})")
    return out["mlp"]


def _compare(args, ds, base, problems, chosen, t_build, t_update) -> None:
    """Train the chosen estimators and write the validation tables."""
    import torch

    from narrowpass.core.fileio import atomic_write_bytes
    from narrowpass.envs.render import save_figure
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.irl.checkpoint import load_checkpoint
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.evaluate import format_rows, true_reward_network, validation_rows
    from narrowpass.irl.features import NUM_FEATURES
    from narrowpass.irl.loss import random_choice_sets
    from narrowpass.irl.maxent import train
    from narrowpass.irl.networks import reward_network
    from narrowpass.irl.plots import plot_additive_terms, plot_reward
    from narrowpass.irl.samples import build_problems
    from narrowpass.world.geometry import CollisionModel

    out = Path(args.out)
    n = len(ds)
    order = np.random.default_rng(args.seed).permutation(n)
    n_test = max(1, int(round(args.holdout * n)))
    n_val = int(round(args.validation * (n - n_test)))
    test, val_ids, train_ids = np.sort(order[:n_test]), np.sort(order[n_test:n_test + n_val]), np.sort(order[n_test + n_val:])
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    cost = ExpertConfig.from_dict(ds.expert).cost
    t0 = time.perf_counter()
    planner_base = replace(base, proposal="planner", samples_per_problem=args.planner_samples,
                           iterations=args.planner_iterations)
    planner_problems = build_problems(ds, planner_base, workers=args.workers, cache=args.sample_cache)
    # the expert's own model: a Boltzmann choice among its K candidates (same planner samples)
    choice = replace(planner_base, estimator="choice", choice_candidates=int(ExpertConfig.from_dict(ds.expert).candidates))
    t_build_planner = time.perf_counter() - t0
    rewards: dict[str, object] = {}
    summary: dict[str, dict] = {}

    def additive(config: IRLConfig) -> IRLConfig:  # settings chosen on the early-stopping problems' loss (docs/irl.md)
        return replace(config, architecture="additive", hidden=16, lr=1e-2, weight_decay=1e-3,
                       iterations=args.additive_iterations)

    importance, unweighted = replace(base, estimator="importance"), replace(base, estimator="unweighted")
    variants = {"importance": (importance, problems, "reward_importance"),
                "unweighted": (unweighted, problems, "reward_unweighted"),
                "planner base measure": (planner_base, planner_problems, "reward_planner"),
                "choice": (choice, planner_problems, "reward_choice"),
                "choice additive": (additive(choice), planner_problems, "reward_choice_additive"),
                # the same additive reward under the K -> infinity likelihood, on the same planner samples
                # (with log q = 0 the seed's unweighted softmax is this estimator up to a constant)
                "planner base measure additive": (additive(planner_base), planner_problems, "reward_planner_additive"),
                "importance additive": (additive(importance), problems, "reward_importance_additive"),
                "unweighted additive": (additive(unweighted), problems, "reward_unweighted_additive"),
                # the shaping direction the goal-reaching planner samples cannot identify, pinned
                "choice additive pinned": (replace(additive(choice), pin_shaping=True), planner_problems,
                                           "reward_choice_additive_pinned"),
                "planner base measure additive pinned": (replace(additive(planner_base), pin_shaping=True),
                                                         planner_problems, "reward_planner_additive_pinned")}
    # the same planner draws resampled towards short paths (a biased proposal with an exact density):
    # where the importance weights matter, against the seed's unweighted softmax on the same samples
    tilted = replace(additive(planner_base), pin_shaping=True, proposal_tilt=args.tilt)
    if {"tilted importance", "tilted unweighted"} & set(chosen):
        tilted_problems = build_problems(ds, tilted, workers=args.workers, cache=args.sample_cache)
        variants["tilted importance"] = (tilted, tilted_problems, "reward_planner_additive_pinned_tilted")
        variants["tilted unweighted"] = (replace(tilted, estimator="unweighted"), tilted_problems,
                                         "reward_unweighted_additive_pinned_tilted")
    for estimator, (config, source, stem) in variants.items():
        if estimator not in chosen:
            continue
        ck = out / f"{stem}.pt"
        t = time.perf_counter()
        result = train(source.subset(train_ids), config, ck, resume=True,
                       validation=source.subset(val_ids) if len(val_ids) else None,
                       meta={"demos": str(args.demos), "train": train_ids.tolist(), "validation": val_ids.tolist(),
                             "test": test.tolist()})
        ess = [h["ess_mean"] for h in result.history]
        best = load_checkpoint(ck).get("best", {"iteration": len(result.history)})
        summary[estimator] = {"train_seconds": time.perf_counter() - t, "best_iteration": best["iteration"],
                              "ess_mean_first": ess[0],
                              "ess_mean_last": ess[-1], "ess_mean_max": max(ess), "loss_last": result.history[-1]["loss"]}
        rewards[estimator] = result.net
        ep = ds.episodes[int(train_ids[0])]
        fig = plot_reward(result.net, ds.grid, ds.sim_config, ep.goals[0], ep.starts[1], cost,
                          title=f"learned reward of robot 0 ({estimator})", safety_radius=config.safety_radius)
        save_figure(fig, out / f"{stem}.png")
        if config.architecture == "additive":
            fig = plot_additive_terms(result.net, cost, ds.sim_config, ExpertConfig.from_dict(ds.expert).beta,
                                      safety_radius=config.safety_radius)
            save_figure(fig, out / f"{stem}_terms.png")
    torch.manual_seed(args.seed)
    rewards["random network"] = reward_network(NUM_FEATURES, base.hidden).eval()
    rewards["true reward -c*"] = None
    beta = ExpertConfig.from_dict(ds.expert).beta
    # the same reward up to potential shaping: what no estimator can tell apart (see true_reward_network)
    rewards["true reward + shaping"] = true_reward_network(cost, ds.sim_config, beta, shaping=beta * ds.sim_config.step_length,
                                                           safety_radius=base.safety_radius)
    rows = (validation_rows(problems.subset(test), rewards, model, ds.sim_config, cost, base.safety_radius, seed=args.seed,
                            beta=beta) if problems is not None else [])
    planner_rows = validation_rows(planner_problems.subset(test), rewards, model, ds.sim_config, cost, base.safety_radius,
                                   seed=args.seed, beta=beta, estimator="choice", choice_sets=random_choice_sets(choice))
    table = ((f"On the held-out problems' tracker samples ({args.samples} per problem):\n\n" + format_rows(rows) + "\n\n"
              if rows else "")
             + f"On the held-out problems' planner samples ({args.planner_samples} per problem; log-likelihood of the "
               f"held-out demonstrations under the expert's model, a Boltzmann choice among {choice.choice_candidates} "
               "planner candidates, relative to the planner's base measure (0 = a flat reward; for the true reward at "
               "the expert's beta); ESS of the softmax over the samples):\n\n" + format_rows(planner_rows))
    # Spread of log q within a problem: why trajectory-level weights are degenerate.
    logq_std = float(problems.log_q.std(axis=1).mean()) if problems is not None else float("nan")
    machine = f"{platform.processor() or platform.machine()}, torch {torch.__version__}"
    header = (f"{len(train_ids)} training / {len(val_ids)} early-stopping / {len(test)} held-out problems of {args.demos}; "
              f"planner base measure: {args.planner_samples} planner samples per problem, {args.planner_iterations} "
              f"updates at most, samples drawn in {t_build_planner:.0f} s")
    if problems is not None:
        header += (f"; trackers: {args.samples} samples around {args.paths} planner paths per problem, {args.iterations} "
                   f"updates at most, {t_update:.2f} s per update for {n} problems x {args.samples} samples ({machine}), "
                   f"mean within-problem std of log q {logq_std:.1f} nats, samples drawn in {t_build:.0f} s")
    print(header)
    print(table)
    for est, s in summary.items():
        print(f"{est}: best after {s['best_iteration']} updates; ESS mean first {s['ess_mean_first']:.2f}, last "
              f"{s['ess_mean_last']:.2f}, max {s['ess_mean_max']:.2f}; "
              f"{s['train_seconds']:.0f} s")
    atomic_write_bytes(out / "quality.md", (header + "\n\n" + table + "\n").encode())
    atomic_write_bytes(out / "quality.json", json.dumps(
        {"settings": vars(args), "build_seconds": t_build, "seconds_per_update": t_update, "logq_std": logq_std,
         "build_planner_seconds": t_build_planner, "rows": rows, "planner_rows": planner_rows, "training": summary},
        indent=2, default=float).encode())


if __name__ == "__main__":
    main()
