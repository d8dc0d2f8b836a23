"""``narrowpass irl-eval``: the validation table of learned rewards against the expert's known cost
(:func:`narrowpass.irl.evaluate.validation_rows`) on the held-out problems of the first checkpoint, or on
every problem of fresh datasets; with many maps (a collection), one table per map family."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from narrowpass.cli.common import FOLDER
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.demos import load_collection
from narrowpass.demos.dataset import check_one_expert, dataset_identity
from narrowpass.experts.expert import ExpertConfig
from narrowpass.irl.checkpoint import load_checkpoint, load_reward
from narrowpass.irl.config import ValidationConfig, estimator_label
from narrowpass.irl.evaluate import HandReward, format_rows, pooled_rows, validation_rows_by_group
from narrowpass.irl.features import NUM_FEATURES
from narrowpass.irl.loss import random_choice_sets
from narrowpass.irl.networks import reward_network
from narrowpass.irl.samples import build_problem_sets, dataset_parts

DESCRIPTION = ("On the held-out problems of the first checkpoint: Spearman correlation of returns with -c*, EPIC and "
               "DARD distances to the true reward, held-out demonstration log-likelihood, effective sample size, and a "
               "permutation test that demonstrations score higher than samples; for each checkpoint, a random network, "
               "the simulator's hand reward and the true reward. With many maps (folders of datasets, e.g. from "
               "'narrowpass demos --map-seeds'), one table per map family. Needs the irl extra: pip install 'narrowpass[irl]'.")
CONFIGS = (ValidationConfig, ParallelConfig)
KEEP = {ParallelConfig: ("workers",)}
OUTPUTS = {"sample_cache": FOLDER}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, *CONFIGS, keep=KEEP)
    p.add_argument("--sample-cache", default=None, metavar="DIR",
                   help="keep each problem's samples in DIR and reuse them (resumes an interrupted draw)")


def _trained_on(meta: dict) -> list[Path]:
    """The dataset files a reward checkpoint's ``meta`` names (one path before collections, a list since)."""
    demos = meta.get("demos", [])
    return [Path(p).resolve() for p in ([demos] if isinstance(demos, str) else demos) if p]


def run(args: argparse.Namespace) -> int:
    table = build(ValidationConfig, args)
    workers = build(ParallelConfig, args).workers
    collection = load_collection(table.demos)
    check_one_expert(collection)
    file_of = {id(ds): f for f, ds in collection}
    files, datasets = [f.resolve() for f, _ in collection], [ds for _, ds in collection]
    first = load_checkpoint(table.rewards[0])
    config = first["config"]
    if table.all_problems:  # datasets none of the rewards was trained on: every problem is held out
        metas = [load_checkpoint(p)["meta"] for p in table.rewards]
        trained_on = {f for meta in metas for f in _trained_on(meta)}
        identities = {tuple(i) for meta in metas for i in meta.get("datasets", [])}
        for f, ds in zip(files, datasets):
            if f in trained_on or tuple(dataset_identity(ds)) in identities:
                raise ConfigError("all_problems", f"{f} is a dataset the rewards were trained on; --all-problems "
                                                  "is for fresh datasets (without it: the held-out split)")
        seen_maps = {i[0] for i in identities}
        shared = sum(ds.grid.fingerprint() in seen_maps for ds in datasets)
        if shared:
            print(f"note         {shared} of the {len(datasets)} maps are maps a reward was trained on (other problems "
                  "of them): not a held-out-map figure")
        test_ids = list(range(sum(len(ds) for ds in datasets)))
    else:
        test_ids = first["meta"].get("test") or []
        if not test_ids:
            raise ConfigError("rewards", f"{table.rewards[0]} was trained without held-out problems (--holdout 0)")
        if _trained_on(first["meta"]) and _trained_on(first["meta"]) != files:
            raise ConfigError("demos", f"the held-out split of {table.rewards[0]} numbers the problems of the datasets "
                                       "it was trained on; give those (the same --demos), or fresh ones with "
                                       "--all-problems")
    names = [Path(p).name for p in table.rewards]
    labels: dict[str, str] = {}
    for path in table.rewards:  # before the samples are drawn: a checkpoint that cannot be read is refused at once
        shown = Path(path).name if names.count(Path(path).name) == 1 else str(path)  # e.g. several runs' reward.pt
        ck = load_checkpoint(path)
        labels[path] = f"{shown} ({ck['meta'].get('algo', estimator_label(ck['config']))})"
    # held-out samples as drawn: a reward fitted to tilted (resampled) draws is judged on the draws
    config = replace(config, proposal_tilt=0.0, horizon=table.horizon or config.horizon)
    parts = dataset_parts(datasets, test_ids)
    dropped: list[tuple[int, int, str]] | None = [] if table.drop_unfit else None
    sets = build_problem_sets(parts, config, workers=workers, cache=args.sample_cache, dropped=dropped)
    if dropped:
        print(f"dropped      {len(dropped)} problems that do not fit the horizon of {config.horizon} steps, e.g. "
              f"{file_of[id(parts[dropped[0][0]][0])]} episode {dropped[0][1]}: {dropped[0][2]}")
    rewards: dict[str, object] = {label: load_reward(path)[0] for path, label in labels.items()}
    torch.manual_seed(table.seed)
    rewards["random network"] = reward_network(NUM_FEATURES, config.hidden, config.architecture).eval()
    rewards["hand reward"] = HandReward(replace(datasets[0].sim_config, absorbing_goal=True))
    rewards["true reward -c*"] = None
    expert = ExpertConfig.from_dict(datasets[0].expert)
    groups = validation_rows_by_group([(ds, problems) for (ds, _), problems in zip(parts, sets)], rewards, expert.cost,
                                      config.safety_radius, seed=table.seed, beta=expert.beta,
                                      estimator=config.estimator, choice_sets=random_choice_sets(config))
    if not groups:
        raise ConfigError("horizon", f"no held-out problem fits the horizon of {config.horizon} steps")
    where = ", ".join(table.demos)
    n_maps = sum(len(g) for g in groups.values())
    print(f"{sum(len(ps) for ps in sets)} held-out problems{' (all)' if table.all_problems else ''} x "
          f"{config.samples_per_problem} proposal samples of {where} ({n_maps} map{'s' if n_maps > 1 else ''}); "
          f"log-likelihood under the first checkpoint's model ({estimator_label(first['config'])})")
    if n_maps == 1:
        print(format_rows(groups[next(iter(groups))][0][1]))
        return 0
    print("every figure: the mean over a group's maps of each map's own, weighted by its problems")
    blocks = [b for group in groups.values() for b in group]
    for name, group in [*groups.items(), *([("all maps", blocks)] if len(groups) > 1 else [])]:
        pooled = pooled_rows(group)
        print(f"\n{name}: {pooled[0]['maps']} maps, {pooled[0]['problems']} problems")
        print(format_rows(pooled))
    return 0
