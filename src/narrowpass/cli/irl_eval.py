"""``narrowpass irl-eval``: the validation table of learned rewards against the expert's known cost
(:func:`narrowpass.irl.evaluate.validation_rows`) on the held-out problems of the first checkpoint."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from narrowpass.cli.common import FOLDER
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.demos import load_dataset
from narrowpass.experts.expert import ExpertConfig
from narrowpass.irl.checkpoint import load_checkpoint, load_reward
from narrowpass.irl.config import ValidationConfig, estimator_label
from narrowpass.irl.evaluate import format_rows, validation_rows
from narrowpass.irl.features import NUM_FEATURES
from narrowpass.irl.loss import random_choice_sets
from narrowpass.irl.networks import reward_network
from narrowpass.irl.samples import build_problems
from narrowpass.world.geometry import CollisionModel

DESCRIPTION = ("On the held-out problems of the first checkpoint: Spearman correlation of returns with -c*, EPIC and "
               "DARD distances to the true reward, held-out demonstration log-likelihood, effective sample size, and a "
               "permutation test that demonstrations score higher than samples; for each checkpoint, a random network "
               "and the true reward. Needs the irl extra: pip install 'narrowpass[irl]'.")
CONFIGS = (ValidationConfig, ParallelConfig)
KEEP = {ParallelConfig: ("workers",)}
OUTPUTS = {"sample_cache": FOLDER}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, *CONFIGS, keep=KEEP)
    p.add_argument("--sample-cache", default=None, metavar="DIR",
                   help="keep each problem's samples in DIR and reuse them (resumes an interrupted draw)")


def run(args: argparse.Namespace) -> int:
    table = build(ValidationConfig, args)
    workers = build(ParallelConfig, args).workers
    ds = load_dataset(table.demos, load_observations=False)
    first = load_checkpoint(table.rewards[0])
    config = first["config"]
    if table.all_problems:  # a dataset none of the rewards was trained on: every problem is held out
        trained_on = {str(Path(load_checkpoint(p)["meta"].get("demos", "")).resolve()) for p in table.rewards}
        if str(Path(table.demos).resolve()) in trained_on:
            raise ConfigError("all_problems", f"{table.demos} is a dataset the rewards were trained on; --all-problems "
                                              "is for a fresh dataset (without it: the held-out split)")
        test_ids = list(range(len(ds)))
    else:
        test_ids = first["meta"].get("test") or []
    if not test_ids:
        raise ConfigError("rewards", f"{table.rewards[0]} was trained without held-out problems (--holdout 0)")
    names = [Path(p).name for p in table.rewards]
    labels: dict[str, str] = {}
    for path in table.rewards:  # before the samples are drawn: a checkpoint that cannot be read is refused at once
        shown = Path(path).name if names.count(Path(path).name) == 1 else str(path)  # e.g. several runs' reward.pt
        ck = load_checkpoint(path)
        labels[path] = f"{shown} ({ck['meta'].get('algo', estimator_label(ck['config']))})"
    # held-out samples as drawn: a reward fitted to tilted (resampled) draws is judged on the draws
    config = replace(config, proposal_tilt=0.0, horizon=table.horizon or config.horizon)
    problems = build_problems(ds, config, test_ids, workers=workers, cache=args.sample_cache)
    rewards: dict[str, object] = {label: load_reward(path)[0] for path, label in labels.items()}
    torch.manual_seed(table.seed)
    rewards["random network"] = reward_network(NUM_FEATURES, config.hidden, config.architecture).eval()
    rewards["true reward -c*"] = None
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    expert = ExpertConfig.from_dict(ds.expert)
    rows = validation_rows(problems, rewards, model, ds.sim_config, expert.cost, config.safety_radius, seed=table.seed,
                           beta=expert.beta, estimator=config.estimator, choice_sets=random_choice_sets(config))
    print(f"{len(test_ids)} held-out problems{' (all)' if table.all_problems else ''} x {config.samples_per_problem} "
          f"proposal samples of {table.demos}; "
          f"log-likelihood under the first checkpoint's model ({estimator_label(first['config'])})")
    print(format_rows(rows))
    return 0
