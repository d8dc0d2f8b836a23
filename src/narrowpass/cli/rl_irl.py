"""``narrowpass rl-irl``: the RL-IRL loop (:mod:`narrowpass.pipelines.rl_irl_loop`), its settings a
:class:`~narrowpass.pipelines.config.LoopConfig` with the learner's (the fast learner's recipe of
docs/learning.md), a :class:`~narrowpass.rl.config.FastPPOConfig`, nested in it."""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path

from narrowpass.cli.common import FOLDER
from narrowpass.core.options import add_options, build
from narrowpass.core.parallel import ParallelConfig
from narrowpass.pipelines.config import LoopConfig
from narrowpass.pipelines.rl_irl_loop import rl_irl_loop

DESCRIPTION = ("Each round trains the fast learner on the current reward from the previous policy, rolls the policy out "
               "on the reward's problems, offers the reaching rollouts with planner draws to the expert, who chooses one "
               "(exp(-beta c*)), and refits the reward (choice estimator, near the previous one) on the demonstrations "
               "and every round's choices. Writes <out>/round_<r>/ and <out>/loop.json with per-round figures; rerun the "
               "same command to resume. --reward-checkpoint is the starting reward (narrowpass irl --estimator choice with "
               "--holdout > 0), --init-policy the starting policy; --goal-bonus auto calibrates each round's bonus on "
               "--demos. Needs the rl extra: pip install 'narrowpass[rl]'.")
CONFIGS = (LoopConfig, ParallelConfig)
LEARNER = ("reward_checkpoint", "init_policy", "demos", "geodesic_shaping", "goal_bonus", "normalize_reward",
           "policy.guidance", "policy.mask_rule", "demo_resets", "num_worlds", "critic_warmup", "maps", "map_mix.seeds",
           "map_mix.families", "map_mix.reference_fraction")
"""The learner's options here: the loop's start and the recipe's; the loop sets the rest of each round's
(:func:`~narrowpass.pipelines.rl_irl_loop.round_learner`)."""
KEEP = {LoopConfig: (*(f.name for f in fields(LoopConfig) if f.name != "ppo"), *(f"ppo.{path}" for path in LEARNER)),
        ParallelConfig: ("workers",)}
DEFAULTS = {"ppo.reward": "learned", "ppo.geodesic_shaping": 10.0, "ppo.goal_bonus": "auto",
            "ppo.normalize_reward": True, "ppo.policy.guidance": True, "ppo.demo_resets": 0.5}
"""The fast learner's recipe (docs/learning.md) on the learned reward, where it differs from the library's defaults."""
OUTPUTS = {"out": FOLDER}
RESUME = "run the same command again to resume from the last finished round in --out"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, *CONFIGS, keep=KEEP, defaults=DEFAULTS)
    p.add_argument("--sample-cache", default=None, help="the IRL sample cache folder (as for narrowpass irl)")
    p.add_argument("--expert-cache", default=None, help="folder keeping the expert's costs of the evaluation queries")
    p.add_argument("--out", default="results/rl/loop", help="output folder (default results/rl/loop)")


def run(args: argparse.Namespace) -> int:
    out = rl_irl_loop(build(LoopConfig, args), args.out, command=args.command_line,
                      workers=build(ParallelConfig, args).workers, sample_cache=args.sample_cache,
                      expert_cache=args.expert_cache)
    log = json.loads((Path(args.out) / "loop.json").read_text())
    for rec in log["rounds"]:
        maps = f" on {rec['maps']} held-out maps" if "maps" in rec else ""
        line = (f"round {rec['round']}: held-out Spearman(R, -c*){maps} {rec['spearman_pooled']:.3f} pooled, "
                f"EPIC {rec['epic']:.3f}, DARD {rec['dard']:.3f}")
        if "records_ess" in rec:
            ess = "-" if rec["records_ess"] is None else f"{rec['records_ess']:.2f}"
            line += (f", {rec['records']} choices, ESS {ess} (importance stratum {rec['importance_ess']:.2f}, "
                     f"std log pi {rec['log_pi_std']:.0f})")
        if "policy" in rec:
            line += ", policy " + ", ".join(
                f"{sc} {f['success']:.0%} (c*/expert "
                f"{'-' if f['cost_over_expert'] is None else format(f['cost_over_expert'], '.2f')})"
                for sc, f in rec["policy"].items())
        print(line)
    print(f"policy       {out}")
    return 0
