"""``narrowpass irl``: a reward learned from demonstrations by MaxEnt deep IRL
(:func:`narrowpass.irl.maxent.train`) on a split of the datasets' problems, pooled over their maps
(:func:`narrowpass.irl.config.split_problems`), checkpointed and resumed in ``--out``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from narrowpass.cli.common import FOLDER
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.demos import load_collection
from narrowpass.demos.dataset import check_one_expert, dataset_identity
from narrowpass.envs.render import FIGURE_SUFFIXES, save_figure
from narrowpass.experts.expert import ExpertConfig
from narrowpass.irl.checkpoint import load_checkpoint
from narrowpass.irl.config import DataSplit, IRLConfig, split_problems
from narrowpass.irl.loss import trajectory_reward
from narrowpass.irl.maxent import resumable_checkpoint, train
from narrowpass.irl.metrics import spearman, true_returns
from narrowpass.irl.plots import plot_additive_terms, plot_reward
from narrowpass.irl.samples import build_problem_sets, concat_problems, dataset_parts
from narrowpass.world.geometry import CollisionModel

DESCRIPTION = ("Fit the per-robot reward network g(f) by maximum-entropy IRL, with the partition function estimated per "
               "problem by importance sampling from noisy path-tracking proposals or from draws of the expert's planner "
               "(or the seed's unweighted softmax). Checkpoints to --out and resumes from it; prints the Spearman "
               "correlation of the learned return with the expert's known cost on training and held-out problems. "
               "Measured against the known cost by benchmarks/irl_quality.py (figures in docs/results/irl-quality.md). "
               "Needs the irl extra: pip install 'narrowpass[irl]'.")
CONFIGS = (DataSplit, IRLConfig, ParallelConfig)
KEEP = {ParallelConfig: ("workers",)}
DEFAULTS = {"choice_candidates": None}  # the dataset's expert's, when not given
OUTPUTS = {"out": None, "plot": FIGURE_SUFFIXES, "sample_cache": FOLDER}
RESUME = "run the same command again to resume from the last checkpoint in --out"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, *CONFIGS, keep=KEEP, defaults=DEFAULTS)
    p.add_argument("--out", default="results/reward.pt", help="reward checkpoint (default results/reward.pt)")
    p.add_argument("--sample-cache", default=None, metavar="DIR",
                   help="keep each problem's samples in DIR and reuse them (resumes an interrupted draw)")
    p.add_argument("--plot", default=None, help="write a heat map of the learned reward next to the true cost")


def run(args: argparse.Namespace) -> int:
    data = build(DataSplit, args)
    workers = build(ParallelConfig, args).workers
    collection = load_collection(data.demos)
    files, datasets = [f for f, _ in collection], [ds for _, ds in collection]
    check_one_expert(collection)
    file_of = {id(ds): f for f, ds in collection}
    expert = ExpertConfig.from_dict(datasets[0].expert)
    config = build(IRLConfig, args, choice_candidates=args.choice_candidates or int(expert.candidates))
    split = split_problems(sum(len(ds) for ds in datasets), data)
    meta = {"demos": [str(f.resolve()) for f in files], "datasets": [dataset_identity(ds) for ds in datasets],
            "train": split.train, "validation": split.validation, "test": split.test}
    resumable_checkpoint(args.out, config, meta)  # an --out that cannot be resumed is refused before the samples
    t0 = time.perf_counter()
    names = ("training", "held-out", "validation")
    parts = {name: dataset_parts(datasets, ids) for name, ids in zip(names, (split.train, split.test, split.validation))}
    dropped: list[tuple[int, int, str]] | None = [] if data.drop_unfit else None
    flat = [p for name in names for p in parts[name]]
    built = build_problem_sets(flat, config, workers=workers, cache=args.sample_cache, dropped=dropped)
    if dropped:
        meta["dropped"] = [[str(file_of[id(flat[k][0])]), e, why] for k, e, why in dropped]
        print(f"dropped      {len(dropped)} problems that do not fit the horizon of {config.horizon} steps, e.g. "
              f"{meta['dropped'][0][0]} episode {dropped[0][1]}: {dropped[0][2]}")
    sets: dict[str, list] = {}
    for name in names:
        sets[name], built = built[:len(parts[name])], built[len(parts[name]):]
    problems, held_out, validation = (concat_problems(sets[name]) if sum(map(len, sets[name])) else None for name in names)
    if problems is None:
        raise ConfigError("horizon", f"no training problem fits the horizon of {config.horizon} steps")
    t_build = time.perf_counter() - t0
    result = train(problems, config, args.out, validation=validation, meta=meta)
    last = result.history[-1]
    secs = np.median([h["seconds"] for h in result.history])
    maps = f" on {len(datasets)} maps" if len(datasets) > 1 else ""
    print(f"reward       {args.out} ({config.estimator} estimator, {len(split.train)} training problems{maps} x "
          f"{config.samples_per_problem} samples, {config.iterations} updates)")
    print(f"time         samples and features {t_build:.1f} s; {secs:.3f} s per update")
    print(f"final        loss {last['loss']:.3f}, effective sample size mean {last['ess_mean']:.2f}, min {last['ess_min']:.2f}")
    if validation is not None:
        best = load_checkpoint(args.out)["best"]
        print(f"early stop   best validation loss {best['val_loss']:.3f} after {best['iteration']} updates "
              f"({len(split.validation)} validation problems); that state is the reward")
    for name in names[:2]:
        if sum(map(len, sets[name])):
            returns, truth = [], []
            for (ds, _), ps in zip(parts[name], sets[name]):
                if not len(ps):
                    continue
                model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
                with torch.no_grad():
                    returns.append(trajectory_reward(result.net, torch.as_tensor(ps.sample_feats)).numpy())
                truth.append(true_returns(ps.sample_positions, ps.goals, model, expert.cost, ds.sim_config.goal_tolerance))
            sp = spearman(np.concatenate(returns), np.concatenate(truth))
            print(f"{name:<12} Spearman(R, -c*) pooled {sp['pooled']:.3f}, per problem {sp['per_problem']:.3f}")
    if args.plot:
        ds = next(ds for (ds, _), ps in zip(parts["training"], sets["training"]) if len(ps))
        ep = ds.episodes[0]  # any problem of the map: the plot shows the reward field around one goal
        fig = plot_reward(result.net, ds.grid, ds.sim_config, ep.goals[0], ep.starts[1], expert.cost,
                          title=f"learned reward g(f) of robot 0 ({config.estimator})", safety_radius=config.safety_radius)
        save_figure(fig, args.plot)
        print(f"wrote        {args.plot}")
        if config.architecture == "additive":
            terms = Path(args.plot).with_name(Path(args.plot).stem + "_terms" + Path(args.plot).suffix)
            save_figure(plot_additive_terms(result.net, expert.cost, ds.sim_config, expert.beta,
                                            safety_radius=config.safety_radius), terms)
            print(f"wrote        {terms}")
    return 0
