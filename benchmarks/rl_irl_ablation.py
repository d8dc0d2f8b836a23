"""Is it the policy's rollouts? A control for the RL-IRL loop's reward updates (issue 19).

The loop (``narrowpass rl-irl``, :mod:`narrowpass.pipelines.rl_irl_loop`) offers the expert, on each training
problem where the policy's rollouts reached both goals, a set of those rollouts and planner
draws, and refits the reward on the expert's choices. Part of any gain could come from the extra
expert choices alone. This script replays a finished loop's reward updates with the same problems,
the same number of records per round, the same updates, trust region and early stopping, but
sets of ``K`` planner draws only (no rollout), and prints, per round, the held-out Spearman and
DARD of both rewards and their Spearman on the held-out problems' planner samples together with
the loop's held-out rollouts of that round (the states the policy visits).

Usage::

    .venv/bin/python benchmarks/rl_irl_ablation.py --loop results/i19/loop_s0 [--sample-cache results/cache]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--loop", required=True, help="a finished narrowpass rl-irl --out folder")
    ap.add_argument("--sample-cache", default=None)
    ap.add_argument("--out", default=None, help="folder for the control rewards (default <loop>/control)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from narrowpass.demos import load_dataset
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.irl.checkpoint import load_checkpoint, load_reward
    from narrowpass.irl.evaluate import validation_rows
    from narrowpass.irl.loss import ChoiceRecords, random_choice_sets
    from narrowpass.irl.maxent import train
    from narrowpass.irl.samples import build_problems, problem_features
    from narrowpass.pipelines.rl_irl_loop import _ROLLOUT_KEYS, _load_round_file, expert_choices, spearman_with_rollouts
    from narrowpass.world.geometry import CollisionModel

    loop = Path(args.loop)
    log = json.loads((loop / "loop.json").read_text())
    cfg = log["loop"]
    out = Path(args.out) if args.out else loop / "control"
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(cfg["demos"], load_observations=False)
    init = load_checkpoint(cfg["init_reward"])
    irl_cfg = init["config"]
    split = {k: list(init["meta"].get(k) or []) for k in ("train", "validation", "test")}
    sets = {k: build_problems(ds, irl_cfg, ids, progress=False, cache=args.sample_cache) for k, ids in split.items() if ids}
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    expert = ExpertConfig.from_dict(ds.expert)
    size = irl_cfg.choice_candidates
    records: dict[str, list] = {"train": [], "validation": []}
    reward_path = Path(cfg["init_reward"])
    rows = []
    for rec in log["rounds"][1:]:
        r = rec["round"]
        rollouts = _load_round_file(loop / f"round_{r}" / "rollouts.npz", _ROLLOUT_KEYS)
        rng = np.random.default_rng([cfg["seed"], r, 11])
        for k in ("train", "validation"):
            if k not in sets:
                continue
            problems = np.flatnonzero(rollouts[f"{k}_reached"].any(axis=1))  # where the loop made a record
            if not len(problems):
                continue
            pool = sets[k].sample_positions
            offered = np.stack([pool[p][rng.choice(pool.shape[1], size=size, replace=False)] for p in problems])
            chosen = expert_choices(offered, sets[k].goals[problems], model, expert.cost, ds.sim_config.goal_tolerance,
                                    expert.beta, rng)
            n = len(problems)
            f = problem_features(model, ds.sim_config, offered.reshape(n * size, 1, *offered.shape[2:]),
                                 np.repeat(sets[k].goals[problems], size, axis=0), irl_cfg.safety_radius)
            records[k].append((f.reshape(n, size, *f.shape[2:]), chosen))

        def joined(k: str) -> ChoiceRecords | None:
            if not records[k]:
                return None
            return ChoiceRecords(np.concatenate([x[0] for x in records[k]]), np.concatenate([x[1] for x in records[k]]))

        new = out / f"reward_{r}.pt"
        start = int(load_checkpoint(reward_path)["iteration"])
        if not new.exists():
            from narrowpass.pipelines.rl_irl_loop import _start_from

            _start_from(reward_path, new)
        prev, _ = load_reward(reward_path)
        res = train(sets["train"], replace(irl_cfg, iterations=start + cfg["irl_updates"]), new, progress=False,
                    meta={**init["meta"], "control_round": r}, validation=sets.get("validation"),
                    choices=joined("train"), validation_choices=joined("validation"),
                    anchor=dict(prev.named_parameters()), trust_region=cfg["trust_region"])
        row = validation_rows(sets["test"], {"control": res.net}, model, ds.sim_config, expert.cost,
                              irl_cfg.safety_radius, seed=cfg["seed"], estimator=irl_cfg.estimator,
                              choice_sets=random_choice_sets(irl_cfg))[0]
        with_roll = spearman_with_rollouts(res.net, sets["test"], rollouts["test_positions"], rollouts["test_reached"],
                                           model, ds.sim_config, expert.cost, irl_cfg.safety_radius)
        rows.append((r, rec, row, with_roll))
        reward_path = new
    print(f"{loop}: loop (policy's rollouts offered) against the control (planner draws only), same records per round")
    print("| round | records | Spearman loop / control | DARD loop / control | Spearman with the policy's rollouts "
          "loop / control |")
    print("|---|---|---|---|---|")
    for r, rec, row, with_roll in rows:
        print(f"| {r} | {rec['records']} | {rec['spearman_pooled']:.4f} / {row['spearman_pooled']:.4f} | "
              f"{rec['dard']:.3f} / {row['dard']:.3f} | {rec.get('spearman_with_rollouts_pooled', float('nan')):.4f} / "
              f"{with_roll['spearman_with_rollouts_pooled']:.4f} |")


if __name__ == "__main__":
    main()
