"""``narrowpass train``: the shared masked policy, by PPO (:mod:`narrowpass.rl.fast_ppo`), behaviour
cloning (:func:`narrowpass.rl.bc.train_bc`) or DAgger (:mod:`narrowpass.rl.dagger`).

The options are those of the three learners' configs (:mod:`narrowpass.rl.config`); an option
given that the chosen learner's config does not have is refused
(:func:`~narrowpass.core.options.refuse_foreign_options`), and every other rule is the config's own."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from narrowpass.cli.common import FOLDER
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import add_options, build, given_options, option, positive_int, refuse_foreign_options
from narrowpass.core.parallel import ParallelConfig
from narrowpass.rl.airl import AIRLReward
from narrowpass.rl.bc import train_bc
from narrowpass.rl.config import DAGGER_TIMESTEPS, BCConfig, DAggerConfig, FastPPOConfig
from narrowpass.rl.dagger import train_dagger
from narrowpass.rl.fast_ppo import prepared_config, train_fast_ppo, training_sim_config
from narrowpass.rl.gail import GAILReward
from narrowpass.rl.map_mix import prepare_maps
from narrowpass.world.map_cache import cache_folder

DESCRIPTION = ("Trains the masked policy (narrowpass.rl.fast_ppo: valid actions only, each robot's own mask, 25 x 25 "
               "views and a small encoder, swap and follow mixed). --algo ppo trains it with PPO on the hand-written "
               "reward, the true (expert cost), a learned IRL reward or GAIL's or AIRL's discriminator; --algo bc fits "
               "it to --demos; --algo dagger goes on from there with the planner expert (its --timesteps are its "
               f"rollouts' agent steps in all, default {DAGGER_TIMESTEPS}; its --worlds default 16). Each option belongs "
               "to the learners whose config has it (narrowpass.rl.config). Checkpoints in --out: PPO's on Ctrl-C too, "
               "DAgger's after every iteration, behaviour cloning's only at its end; rerun the same command to resume. "
               "PPO trains on --workers N rollout workers, each with its share of the worlds and a replica of the "
               "policy, their gradients averaged (local processes, or Ray actors with --backend ray, on a cluster with "
               "--address; docs/scale.md); the worker count is part of the result, the backend is not. "
               "Needs the rl extra: pip install 'narrowpass[rl]'.")


@dataclass(frozen=True)
class LearnerThreads:
    """The learner's torch threads (``train_fast_ppo(threads=)``)."""

    threads: int = option(1, "torch intra-op threads of each learner process (each worker's with --workers N)",
                          parse=positive_int)


@dataclass(frozen=True)
class MapPreparation:
    """Maps drawn before training (``narrowpass.rl.map_mix.prepare_maps``)."""

    prepare_maps: bool = option(False, "--maps mix: first draw every map of the mix into the map cache on the run's "
                                       "workers (narrowpass.world.map_cache), so that no worker draws one while training")


ALGOS = {"ppo": (FastPPOConfig, ParallelConfig, LearnerThreads, MapPreparation), "bc": (BCConfig,),
         "dagger": (DAggerConfig, ParallelConfig)}
"""Each ``--algo``'s config: the options it takes."""
CONFIGS = (FastPPOConfig, BCConfig, DAggerConfig, ParallelConfig, LearnerThreads, MapPreparation)
DEFAULTS = {"reward": "learned", "total_timesteps": 3_000_000, "epochs": 6}
"""The command's defaults where they differ from the library's (``epochs``: ``--bc-epochs``, BC's and DAgger's ``bc.epochs``)."""
OUTPUTS = {"out": FOLDER}
REWARD_HOOKS = {"gail": GAILReward.for_training, "airl": AIRLReward.for_training}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--algo", default="ppo", choices=list(ALGOS),
                   help="ppo (default), bc (behaviour cloning on --demos) or dagger (behaviour cloning, then "
                        "--dagger-iterations rounds of the policy's own states labelled by the planner expert)")
    add_options(p, *CONFIGS, defaults=DEFAULTS)
    p.add_argument("--out", default="results/policy", help="output folder (default results/policy)")


def resume_hint(args: argparse.Namespace) -> str:
    """What Ctrl-C left, and how to go on: the checkpoint, if one was written."""
    out = Path(args.out)
    if args.algo == "bc":
        return "behaviour cloning keeps no checkpoint before it ends: run the same command again to start over"
    if args.algo == "dagger":
        if (out / "policy.pt").exists():
            return "run the same command again to resume after the last finished DAgger iteration in --out"
        return "no DAgger iteration had finished: run the same command again to start over"
    if (out / "state.pt").exists():
        return "run the same command again to resume from the last checkpoint in --out"
    return "no checkpoint was written yet: run the same command again to start over"


def run(args: argparse.Namespace) -> int:
    refuse_foreign_options(args, "--algo", args.algo, ALGOS, also={"dagger": ("--timesteps",)})
    command = args.command_line  # recorded in the checkpoint
    if args.algo == "bc":
        out = train_bc(build(BCConfig, args), args.out, command=command)
    elif args.algo == "dagger":
        steps = args.timesteps if "timesteps" in given_options(args) else DAGGER_TIMESTEPS  # --timesteps is PPO's
        config = build(DAggerConfig, args).with_total_timesteps(steps)
        out = train_dagger(config, args.out, command=command, parallel=build(ParallelConfig, args))  # expert labels
    else:
        config, calibrated_on = prepared_config(build(FastPPOConfig, args))
        if build(MapPreparation, args).prepare_maps:
            if config.maps != "mix":
                raise ConfigError("prepare_maps", f"draws the maps of --maps mix; this run trains on --maps {config.maps}")
            if cache_folder() is None:
                raise ConfigError("prepare_maps", "keeps the maps in the map cache, which NARROWPASS_CACHE_DIR turns off")
            maps, usable = prepare_maps(config.map_mix, training_sim_config(config), build(ParallelConfig, args))
            print(f"maps         {maps} drawn into {cache_folder()}, {usable} usable")
        if calibrated_on:
            print(f"goal bonus   {config.goal_bonus:g} per arriving robot (calibrated on {calibrated_on})")
        out = train_fast_ppo(config, args.out, command=command, reward_hook=REWARD_HOOKS.get(config.reward),
                             threads=build(LearnerThreads, args).threads, parallel=build(ParallelConfig, args))
    print(f"policy       {out}")
    return 0
