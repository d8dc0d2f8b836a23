"""The ``narrowpass`` command line. Run ``narrowpass --help`` or ``narrowpass COMMAND --help``."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from narrowpass.core.errors import (
    ConfigError,
    Interrupted,
    MissingDependencyError,
    NarrowpassError,
    WorkerError,
    check_number,
    check_seed,
    require,
)

if TYPE_CHECKING:
    from collections.abc import Callable

    from narrowpass.irl.samples import ProblemSet

FOLDER = "folder"
"""An output option that names a folder (``set_defaults(outputs={dest: FOLDER})``; a suffix tuple
names a file with one of those endings, ``None`` any file): checked by :func:`main` before the work."""
MAP_HELP = ("map: 'narrow_passage' (built-in reference map), 'generated:SEED' (narrowpass.world.generated_maps), a ROS "
            "map_server .yaml, a MovingAI .map of type "
            "octile (needs --cell-size), an image (.png/.pgm; needs --resolution; grey >= 128 is free: give a ROS "
            "map's .yaml, not its .pgm, which warns) or a .npy grid (needs --resolution)")


def _add_map_args(p: argparse.ArgumentParser, positional: bool = False) -> None:
    if positional:
        p.add_argument("map", help=MAP_HELP)
    else:
        p.add_argument("--map", default="narrow_passage", help=MAP_HELP + " (default: narrow_passage)")
    p.add_argument("--cell-size", type=float, default=None, help="metres per cell for MovingAI .map files")
    p.add_argument("--resolution", type=float, default=None, help="metres per pixel for image and .npy maps")


def _map_kwargs(args: argparse.Namespace) -> dict:
    kw = {}
    if args.cell_size is not None:
        kw["cell_size"] = args.cell_size
    if args.resolution is not None:
        kw["resolution"] = args.resolution
    return kw


def _cmd_map(args: argparse.Namespace) -> int:
    from narrowpass.core.errors import available_memory, format_bytes
    from narrowpass.envs.render import plot_scene, save_figure
    from narrowpass.world.problems import check_map, resolve_map
    from narrowpass.world.sim import SimConfig

    grid, _ = resolve_map(args.map, **_map_kwargs(args))
    w, h = grid.size_m
    print(f"map          {grid.name}")
    print(f"cells        {grid.height} rows x {grid.width} cols at {grid.resolution:g} m/cell")
    print(f"size         {w:g} m x {h:g} m, origin {grid.origin}")
    print(f"occupied     {grid.occupied.mean():.1%}")
    print(f"fingerprint  {grid.fingerprint()}")
    robot_size = SimConfig().robot_size
    needs = check_map(grid, robot_size)  # robots that fit nowhere, lattices larger than the memory: refused
    available = available_memory()
    short = (f"; more than the {format_bytes(available)} available: swap, follow and the policy are refused here"
             if available is not None and needs["guidance"] > available else "")
    print(f"memory       reachability lattices {format_bytes(needs['reachability'])}, guidance fields "
          f"{format_bytes(needs['guidance'])} at most ({robot_size:g} m robots){short}")
    if args.plot:
        save_figure(plot_scene(grid, title=grid.name), args.plot)
        print(f"wrote        {args.plot}")
    return 0


def _episode(args: argparse.Namespace, out: Path) -> int:
    from narrowpass.envs.pettingzoo import NarrowPassParallelEnv
    from narrowpass.envs.render import plot_scene, save_figure, save_gif
    from narrowpass.envs.rollout import GreedyPolicy, RandomPolicy, run_episode
    from narrowpass.world.sim import SimConfig

    config = SimConfig(max_steps=args.steps, collision=args.collision)
    env = NarrowPassParallelEnv(map=args.map, scenario=args.scenario, config=config, render_mode="rgb_array",
                                map_kwargs=_map_kwargs(args))
    policy = RandomPolicy(config.vmax, seed=args.seed) if args.policy == "random" else GreedyPolicy(config.vmax, config.dt)
    t0 = time.perf_counter()
    ep = run_episode(env, policy, seed=args.seed, record_frames=True)
    elapsed = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    grid = env.world.grid
    save_figure(plot_scene(grid, title=f"{grid.name}: {args.scenario}"), out / "map.png")
    fig = plot_scene(grid, ep.positions[-1], ep.goals, config.robot_size, trajectories=[ep.positions[:, 0], ep.positions[:, 1]],
                     goal_tolerance=config.goal_tolerance,
                     title=f"{args.policy} policy, {args.scenario}, seed {args.seed}: {ep.steps} steps")
    save_figure(fig, out / "episode.png")
    save_gif(ep.frames[:: args.gif_every], out / "episode.gif", fps=10 / args.gif_every)
    print(f"episode      {args.policy} policy on {grid.name} / {args.scenario}, seed {args.seed}")
    print(f"steps        {ep.steps} ({elapsed:.2f} s including frames)")
    print(f"reached      robot 0: {bool(ep.reached[0])}, robot 1: {bool(ep.reached[1])}")
    print(f"path length  {ep.path_lengths[0]:.2f} m, {ep.path_lengths[1]:.2f} m")
    print(f"collisions   {ep.collision_count} blocked moves")
    print(f"wrote        {out / 'map.png'}, {out / 'episode.png'}, {out / 'episode.gif'}")
    return 0


def _cmd_episode(args: argparse.Namespace) -> int:
    return _episode(args, Path(args.out))


def _cmd_plan(args: argparse.Namespace) -> int:
    from narrowpass.envs.render import plot_scene, save_figure, save_gif
    from narrowpass.planning import PlanningProblem, time_parameterize
    from narrowpass.world.problems import draw_problem
    from narrowpass.world.sim import SimConfig

    check_number("time", args.time, positive=True, unit="seconds")  # Planner.solve's rule, before the draw
    config = SimConfig(absorbing_goal=False)
    if args.scenario is None:  # --starts/--goals, or a map other than the built-in one: a random draw
        given = args.starts is not None or args.goals is not None
        args.scenario = "swap" if args.map.removeprefix("builtin:") == "narrow_passage" and not given else "random"
    drawn = draw_problem(args.map, args.scenario, args.seed, robot_size=config.robot_size, margin=config.margin,
                         goal_tolerance=config.goal_tolerance, map_kwargs=_map_kwargs(args), starts=args.starts,
                         goals=args.goals)
    grid, starts, goals = drawn.grid, drawn.starts, drawn.goals
    problem = PlanningProblem(grid, starts, goals, robot_size=config.robot_size)
    [planner] = _make_planners(args, [args.planner], "planner", "--planner policy",
                               scaled_limit=args.map.removeprefix("builtin:") != "narrow_passage")
    result = planner.solve(problem, time_budget=args.time, seed=args.seed)
    print(f"problem      {grid.name} / {args.scenario}, seed {args.seed}")
    print(f"             robot 0 {np.round(starts[0], 3).tolist()} -> {np.round(goals[0], 3).tolist()}, "
          f"robot 1 {np.round(starts[1], 3).tolist()} -> {np.round(goals[1], 3).tolist()}")
    print(f"planner      {result.planner} (budget {args.time:g} s)")
    print(f"status       {result.status.value}{': ' + result.message if result.message else ''}")
    print(f"timings      first solution {result.time_to_first_solution:.3f} s; "
          f"whole solve() {result.planning_time:.3f} s"
          f"{' (smoothing included)' if planner.simplify else ''}; "
          f"map preparation {result.preparation_time:.3f} s (once per map); "
          f"iterations {result.iterations}")
    if result.path is None:
        return 3
    steps = time_parameterize(result.path, config.step_length)
    print(f"cost         {result.cost:.3f} m (sum of both robots' path lengths)")
    print(f"waypoints    {len(result.path)}; executable steps of {config.dt:g} s: {len(steps) - 1} "
          f"(makespan {(len(steps) - 1) * config.dt:.1f} s)")
    if "blocked_moves" in result.stats:  # a policy rollout: the moves the simulator refused
        print(f"refused      {result.stats['blocked_moves']:.0f} moves")
    if args.plot or args.gif:
        from narrowpass.envs.pettingzoo import NarrowPassParallelEnv
        from narrowpass.envs.rollout import execute_joint_path

        # the replay runs to the end of the plan, however long: a plan has no step limit
        replay = replace(config, max_steps=max(config.max_steps, len(steps) + 1))
        env = NarrowPassParallelEnv(map=grid, scenario=drawn.scenario, config=replay, render_mode="rgb_array")
        record = execute_joint_path(env, steps, goals, record_frames=bool(args.gif))
        bad = record.collision_count
        print(f"executed     {record.steps} env steps, {bad} blocked moves, reached {record.reached.tolist()}")
        if result.solved and not record.reached.all():
            print("warning      the replay fell short of the plan's end: the pictures do not show a finished plan")
        if args.plot:
            title = f"{result.planner}: {result.status.value}, cost {result.cost:.2f} m, {result.planning_time:.2f} s"
            fig = plot_scene(grid, record.positions[-1], goals, config.robot_size,
                             trajectories=[steps[:, :2], steps[:, 2:]], goal_tolerance=config.goal_tolerance, title=title)
            save_figure(fig, args.plot)
            print(f"wrote        {args.plot}")
        if args.gif:
            save_gif(record.frames[:: args.gif_every], args.gif, fps=10 / args.gif_every)
            print(f"wrote        {args.gif}")
    return 0 if result.solved else 3


def _add_episode_args(p: argparse.ArgumentParser, default_out: str) -> None:
    _add_map_args(p)
    p.add_argument("--scenario", default="swap", choices=["swap", "follow", "random"],
                   help="start/goal scenario: swap or follow (on maps other than narrow_passage: robots crossing a "
                        "single-lane place in opposite or the same direction) or random (default swap)")
    p.add_argument("--policy", default="random", choices=["random", "greedy"],
                   help="random: uniform velocities; greedy: straight at the goal (default random)")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of the start/goal draw and the random policy (default 0)")
    p.add_argument("--steps", type=int, default=400, help="episode limit in steps of 0.1 s (default 400)")
    p.add_argument("--collision", default="block", choices=["block", "terminate"],
                   help="a colliding move is blocked, or ends the episode (default block)")
    p.add_argument("--gif-every", type=_positive_int, default=2, help="keep every k-th frame in the GIF (default 2)")
    p.add_argument("--out", default=default_out, help=f"output folder (default {default_out})")


def _cmd_demos(args: argparse.Namespace) -> int:
    from narrowpass.demos import GenerationSpec, generate
    from narrowpass.demos.dataset import sim_config_to_dict
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.world.sim import SimConfig

    expert = ExpertConfig(mode=args.mode, beta=args.beta, candidates=args.candidates, planner=args.planner,
                          time_budget=args.time, iterations=args.iterations,
                          cost=ExpertCost(w_clearance=args.w_clearance, w_proximity=args.w_proximity))
    spec = GenerationSpec(map=args.map, map_kwargs=_map_kwargs(args), scenario=args.scenario, n=args.n, seed=args.seed,
                          chunk_size=args.chunk, expert=expert.to_dict(), sim_config=sim_config_to_dict(SimConfig()),
                          store_observations=args.store_observations)
    t0 = time.perf_counter()
    ds = generate(spec, args.out, backend=args.backend, workers=args.workers, address=args.address,
                  overwrite=args.overwrite)
    elapsed = time.perf_counter() - t0
    size = Path(args.out).stat().st_size
    steps = sum(len(e.actions) for e in ds.episodes)
    print(f"dataset      {args.out}: {len(ds)} demonstrations, {steps} steps, {len(ds.skipped)} problems skipped")
    for i, reason in ds.skipped[:5]:
        print(f"  skipped    problem {i}: {reason}")
    print(f"time         {elapsed:.1f} s: {60 * len(ds) / elapsed:.1f} demonstrations/min with {args.workers} "
          f"worker(s) ({args.backend}), {len(ds.skipped)} skipped")
    print(f"size         {size / 1024:.1f} KiB ({size / max(len(ds), 1) / 1024:.1f} KiB per demonstration)")
    if args.minari:
        from narrowpass.demos.minari_export import export_minari

        dataset_id = export_minari(ds, args.minari)
        print(f"minari       wrote dataset {dataset_id!r}")
    return 0


def _cmd_irl(args: argparse.Namespace) -> int:
    from narrowpass.demos import load_dataset
    from narrowpass.envs.render import save_figure
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.irl.checkpoint import load_checkpoint
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.maxent import resumable_checkpoint, train
    from narrowpass.irl.metrics import spearman, true_returns
    from narrowpass.irl.samples import build_problems
    from narrowpass.world.geometry import CollisionModel

    ds = load_dataset(args.demos, load_observations=False)
    candidates = args.choice_candidates or int(ExpertConfig.from_dict(ds.expert).candidates)
    config = IRLConfig(horizon=args.horizon, samples_per_problem=args.samples, paths_per_problem=args.paths,
                       iterations=args.iterations, estimator=args.estimator, proposal=args.proposal,
                       architecture=args.architecture, pin_shaping=args.pin_shaping, hidden=args.hidden,
                       choice_candidates=candidates, lr=args.lr, weight_decay=args.weight_decay,
                       demo_rollouts=args.demo_rollouts, seed=args.seed)
    n = len(ds)
    if not 0 <= args.holdout < 1:
        raise ConfigError("holdout", f"must be in [0, 1), got {args.holdout!r}")
    n_test = min(n - 1, max(1, int(round(args.holdout * n)))) if args.holdout > 0 and n > 1 else 0
    order = np.random.default_rng(args.seed).permutation(n)
    test_ids, train_ids = sorted(order[:n_test].tolist()), sorted(order[n_test:].tolist())
    if not 0 <= args.validation < 1:
        raise ConfigError("validation", f"must be in [0, 1), got {args.validation!r}")
    n_val = int(round(args.validation * len(train_ids)))
    if args.validation > 0 and not 1 <= n_val < len(train_ids):
        raise ConfigError("validation", f"{args.validation} of {len(train_ids)} training problems leaves no validation "
                                        f"or no training problem")
    val_ids = sorted(order[n_test:n_test + n_val].tolist())
    train_ids = sorted(order[n_test + n_val:].tolist())
    meta = {"demos": str(args.demos), "train": train_ids, "validation": val_ids, "test": test_ids}
    resumable_checkpoint(args.out, config, meta)  # an --out that cannot be resumed is refused before the samples
    t0 = time.perf_counter()
    def samples(ids: list[int]) -> ProblemSet | None:
        return build_problems(ds, config, ids, workers=args.workers, cache=args.sample_cache) if ids else None

    problems, held_out, validation = samples(train_ids), samples(test_ids), samples(val_ids)
    t_build = time.perf_counter() - t0
    result = train(problems, config, args.out, validation=validation, meta=meta)
    last = result.history[-1]
    secs = np.median([h["seconds"] for h in result.history])
    print(f"reward       {args.out} ({config.estimator} estimator, {len(train_ids)} training problems x "
          f"{config.samples_per_problem} samples, {config.iterations} updates)")
    print(f"time         samples and features {t_build:.1f} s; {secs:.3f} s per update")
    print(f"final        loss {last['loss']:.3f}, effective sample size mean {last['ess_mean']:.2f}, min {last['ess_min']:.2f}")
    if validation is not None:
        best = load_checkpoint(args.out)["best"]
        print(f"early stop   best validation loss {best['val_loss']:.3f} after {best['iteration']} updates "
              f"({len(val_ids)} validation problems); that state is the reward")
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    cost = ExpertConfig.from_dict(ds.expert).cost
    import torch

    from narrowpass.irl.loss import trajectory_reward

    for name, ps in (("training", problems), ("held-out", held_out)):
        if ps is not None:
            with torch.no_grad():
                r = trajectory_reward(result.net, torch.as_tensor(ps.sample_feats)).numpy()
            sp = spearman(r, true_returns(ps.sample_positions, ps.goals, model, cost, ds.sim_config.goal_tolerance))
            print(f"{name:<12} Spearman(R, -c*) pooled {sp['pooled']:.3f}, per problem {sp['per_problem']:.3f}")
    if args.plot:
        from narrowpass.irl.plots import plot_reward

        ep = ds.episodes[train_ids[0]]
        fig = plot_reward(result.net, ds.grid, ds.sim_config, ep.goals[0], ep.starts[1], cost,
                          title=f"learned reward g(f) of robot 0 ({config.estimator})", safety_radius=config.safety_radius)
        save_figure(fig, args.plot)
        print(f"wrote        {args.plot}")
        if config.architecture == "additive":
            from narrowpass.irl.plots import plot_additive_terms

            terms = Path(args.plot).with_name(Path(args.plot).stem + "_terms" + Path(args.plot).suffix)
            save_figure(plot_additive_terms(result.net, cost, ds.sim_config, ExpertConfig.from_dict(ds.expert).beta,
                                            safety_radius=config.safety_radius), terms)
            print(f"wrote        {terms}")
    return 0


def _cmd_irl_eval(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import torch

    from narrowpass.demos import load_dataset
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.irl.checkpoint import load_checkpoint, load_reward
    from narrowpass.irl.config import estimator_label
    from narrowpass.irl.evaluate import format_rows, validation_rows
    from narrowpass.irl.features import NUM_FEATURES
    from narrowpass.irl.loss import random_choice_sets
    from narrowpass.irl.networks import reward_network
    from narrowpass.irl.samples import build_problems
    from narrowpass.world.geometry import CollisionModel

    ds = load_dataset(args.demos, load_observations=False)
    first = load_checkpoint(args.rewards[0])
    config = first["config"]
    if args.all_problems:  # a dataset none of the rewards was trained on: every problem is held out
        trained_on = {str(Path(load_checkpoint(p)["meta"].get("demos", "")).resolve()) for p in args.rewards}
        if str(Path(args.demos).resolve()) in trained_on:
            raise ConfigError("all_problems", f"{args.demos} is a dataset the rewards were trained on; --all-problems "
                                              "is for a fresh dataset (without it: the held-out split)")
        test_ids = list(range(len(ds)))
    else:
        test_ids = first["meta"].get("test") or []
    if not test_ids:
        raise ConfigError("rewards", f"{args.rewards[0]} was trained without held-out problems (--holdout 0)")
    names = [Path(p).name for p in args.rewards]
    labels: dict[str, str] = {}
    for path in args.rewards:  # before the samples are drawn: a checkpoint given twice is refused at once
        shown = Path(path).name if names.count(Path(path).name) == 1 else str(path)  # e.g. several runs' reward.pt
        ck = load_checkpoint(path)
        label = f"{shown} ({ck['meta'].get('algo', estimator_label(ck['config']))})"
        if label in labels.values():
            raise ConfigError("rewards", f"{path} is given twice")
        labels[path] = label
    # held-out samples as drawn: a reward fitted to tilted (resampled) draws is judged on the draws
    problems = build_problems(ds, replace(config, proposal_tilt=0.0), test_ids, workers=args.workers,
                              cache=args.sample_cache)
    rewards: dict[str, object] = {}
    for path, label in labels.items():
        rewards[label] = load_reward(path)[0]
    torch.manual_seed(args.seed)
    rewards["random network"] = reward_network(NUM_FEATURES, config.hidden, config.architecture).eval()
    rewards["true reward -c*"] = None
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    expert = ExpertConfig.from_dict(ds.expert)
    rows = validation_rows(problems, rewards, model, ds.sim_config, expert.cost, config.safety_radius, seed=args.seed,
                           beta=expert.beta, estimator=config.estimator, choice_sets=random_choice_sets(config))
    print(f"{len(test_ids)} held-out problems{' (all)' if args.all_problems else ''} x {config.samples_per_problem} "
          f"proposal samples of {args.demos}; "
          f"log-likelihood under the first checkpoint's model ({estimator_label(config)})")
    print(format_rows(rows))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    """``narrowpass train``: the masked policy, by PPO (:mod:`narrowpass.rl.fast_ppo`), behaviour cloning
    (:func:`narrowpass.rl.bc.train_bc`) or DAgger (:mod:`narrowpass.rl.dagger`)."""
    from narrowpass.rl.masked_policy import MaskedPolicyConfig

    command = args.command_line  # recorded in the checkpoint
    if args.disc_reward != "log_d" and args.reward not in ("gail", "airl"):
        raise ConfigError("disc_reward", "--disc-reward is the reward form of --reward gail or airl")
    if args.more_demos and args.algo != "bc":
        raise ConfigError("more_demos", "--more-demos adds datasets to behaviour cloning: --algo bc")
    if args.reward in ("gail", "airl") and args.goal_bonus == "auto":
        raise ConfigError("goal_bonus", f"--goal-bonus auto calibrates on a fixed reward; {args.reward.upper()}'s "
                                        "changes as its discriminator learns: give a number (0: none)")
    policy = MaskedPolicyConfig(view_pixels=args.view_pixels or 25, encoder=args.encoder or "small",
                                mask_rule=args.mask_rule or "any", guidance=args.guidance)
    if args.algo in ("bc", "dagger") and not args.demos:
        raise ConfigError("demos", f"--algo {args.algo} needs --demos")
    if args.algo in ("bc", "dagger"):  # imitation: the PPO options would be ignored, so they are refused
        ppo_only = (("demo_resets", "--demo-resets", 0.0), ("goal_bonus", "--goal-bonus", 0.0),
                    ("time_penalty", "--time-penalty", 0.0), ("normalize_reward", "--normalize-reward", False),
                    ("critic_warmup", "--critic-warmup", 0), ("init_policy", "--init-policy", None),
                    ("shaping", "--shaping", 1.0), ("progress", "--progress", 1.0),
                    ("all_actions", "--all-actions", False), ("maps", "--maps", "reference"),
                    ("guidance", "--guidance", False))
        for name, option, default in ppo_only:
            if getattr(args, name) != default:
                raise ConfigError(name, f"{option} is a PPO option, not one of --algo {args.algo}")
    if args.algo == "dagger":
        from narrowpass.rl.dagger import DAggerConfig, train_dagger

        if args.encoder not in (None, "small"):
            raise ConfigError("encoder", "DAgger trains the small encoder")
        rounds = args.dagger_iterations
        config = DAggerConfig(demos=args.demos, iterations=rounds, rollout_steps=-(-(args.timesteps or 98_304) // rounds),
                              num_worlds=args.worlds or 16, bc_epochs=args.bc_epochs, seed=args.seed,
                              scenario=args.scenario or "both", policy=policy)
        out = train_dagger(config, args.out, command=command)
    elif args.algo == "bc":
        from narrowpass.rl.bc import BCConfig, train_bc

        out = train_bc([args.demos, *(args.more_demos or [])], BCConfig(epochs=args.bc_epochs, seed=args.seed), args.out,
                       policy, command=command)
    else:
        from narrowpass.rl.adversarial import DiscriminatorConfig
        from narrowpass.rl.airl import AIRLReward
        from narrowpass.rl.fast_ppo import FastPPOConfig, train_fast_ppo
        from narrowpass.rl.gail import GAILReward
        from narrowpass.rl.map_mix import MapMix

        bonus = _auto_goal_bonus(args) if args.goal_bonus == "auto" else float(args.goal_bonus)
        config = FastPPOConfig(reward=args.reward, reward_checkpoint=args.reward_checkpoint or "", goal_bonus=bonus,
                               time_penalty=args.time_penalty,
                               normalize_reward=args.normalize_reward, scenario=args.scenario or "both",
                               valid_actions_only=not args.all_actions, total_timesteps=args.timesteps or 3_000_000,
                               geodesic_shaping=args.shaping, init_policy=args.init_policy or "",
                               critic_warmup=args.critic_warmup, maps=args.maps, straight_progress=args.progress,
                               map_mix=MapMix(tuple(args.map_seeds), args.reference_fraction, args.episodes_per_map),
                               demo_resets=args.demo_resets,
                               demos=(args.demos or "") if args.demo_resets or args.reward in ("gail", "airl") else "",
                               discriminator=DiscriminatorConfig(reward_form=args.disc_reward),
                               num_worlds=args.worlds or 32, seed=args.seed, policy=policy)
        hooks = {"gail": GAILReward.for_training, "airl": AIRLReward.for_training}
        out = train_fast_ppo(config, args.out, command=command, reward_hook=hooks.get(config.reward))
    print(f"policy       {out}")
    return 0


def _auto_goal_bonus(args: argparse.Namespace) -> float:
    """``--goal-bonus auto``: calibrated on ``--demos`` or the learned reward's own demonstrations."""
    from narrowpass.rl.fast_ppo import FastPPOConfig
    from narrowpass.rl.reward import calibrated_goal_bonus

    demos = args.demos or (_reward_demos(args.reward_checkpoint) if args.reward == "learned" else "")
    if not demos:
        raise ConfigError("goal_bonus", "--goal-bonus auto calibrates on demonstrations: pass --demos")
    bonus = round(calibrated_goal_bonus(args.reward, args.reward_checkpoint or "", demos, FastPPOConfig().gamma), 3)
    print(f"goal bonus   {bonus:g} per arriving robot (calibrated on {demos})")
    return bonus


def _reward_demos(checkpoint: str | None) -> str:
    """The demonstrations file an IRL reward checkpoint was trained on ("" when unknown)."""
    from narrowpass.irl.checkpoint import load_checkpoint

    if not checkpoint:
        raise ConfigError("reward_checkpoint", "--reward learned needs --reward-checkpoint")
    return str(load_checkpoint(checkpoint)["meta"].get("demos", ""))


def _int_at_least(low: int, words: str) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= low``, refused as "must be a <words> integer, got '-1'"."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"must be a {words} integer, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1, "positive")
_non_negative_int = _int_at_least(0, "non-negative")  # counts where 0 means none


def _seed(text: str) -> int:
    """An argparse ``type``: a seed, as :func:`narrowpass.core.errors.check_seed` takes it."""
    try:
        value = int(text)
        check_seed("seed", value)
    except (ValueError, ConfigError):
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63), got {text!r}") from None
    return value


def _bonus(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number or 'auto', got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a non-negative number or 'auto', got {text!r}")
    return value


def _cmd_rl_irl(args: argparse.Namespace) -> int:
    from narrowpass.pipelines.rl_irl_loop import LoopConfig, rl_irl_loop
    from narrowpass.rl.fast_ppo import FastPPOConfig
    from narrowpass.rl.masked_policy import MaskedPolicyConfig

    command = args.command_line  # recorded in the loop's log
    auto = args.goal_bonus == "auto"
    config = LoopConfig(demos=args.demos, init_reward=args.reward_checkpoint, init_policy=args.init_policy or "",
                        rounds=args.rounds, policy_samples=args.policy_samples, irl_updates=args.irl_updates,
                        trust_region=args.trust_region, ppo_timesteps=args.ppo_timesteps, calibrate_goal_bonus=auto,
                        eval_queries=args.eval_queries, eval_first_seed=args.eval_first_seed,
                        select_queries=args.select_queries, select_first_seed=args.select_first_seed, seed=args.seed)
    # the fast learner's recipe (docs/learning.md); the loop sets the reward, start, steps, seed and bonus per round
    ppo = FastPPOConfig(reward="learned", reward_checkpoint=args.reward_checkpoint, geodesic_shaping=args.shaping,
                        goal_bonus=0.0 if auto else float(args.goal_bonus), normalize_reward=args.normalize_reward,
                        policy=MaskedPolicyConfig(guidance=args.guidance), demo_resets=args.demo_resets,
                        demos=args.demos if args.demo_resets else "", num_worlds=args.worlds)
    out = rl_irl_loop(config, args.out, ppo, command=command, workers=args.workers, sample_cache=args.sample_cache,
                      expert_cache=args.expert_cache)
    log = json.loads((Path(args.out) / "loop.json").read_text())
    for rec in log["rounds"]:
        line = (f"round {rec['round']}: held-out Spearman(R, -c*) {rec['spearman_pooled']:.3f} pooled, "
                f"DARD {rec['dard']:.3f}")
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


def _add_policy_planner_args(p: argparse.ArgumentParser, prefix: str) -> None:
    """The policy planner's options (:class:`~narrowpass.pipelines.policy_planner.PolicyPlanner`)."""
    p.add_argument("--no-mask", action="store_true",
                   help=prefix + "run the policy without its valid-action mask: its moves may then be refused")
    p.add_argument("--policy-steps", type=_positive_int, default=None, metavar="N",
                   help=prefix + "the policy's step limit (default: 400 steps on the reference map, 100 + 4 x the "
                                 "longer shortest path in steps elsewhere); a search planner's plan has no limit")


def _make_planners(args: argparse.Namespace, names: list[str], field: str, owner: str, scaled_limit: bool = False) -> list:
    """The planners ``names``; the policy options (``_add_policy_planner_args``) go to the policy
    planner and are refused, as ``field``'s error, when ``names`` has none (``owner`` says what takes them).
    ``scaled_limit``: the policy's step limit scales with the problem (maps other than the reference)."""
    from narrowpass.planning import make_planner

    params = {}
    if args.no_mask:
        params["mask"] = False
    if args.policy_steps is not None:
        params["max_steps"] = args.policy_steps
    if "policy" not in names and (args.policy or any(v for v in params.values() if v is not False) or args.no_mask):
        raise ConfigError(field, f"--policy, --policy-steps and --no-mask are options of {owner}")
    if "policy" in names:
        import torch

        # One intra-op thread: a rollout's batch of two observations gains nothing from more, and on a
        # busy machine the extra threads made each rollout ~6 x slower (measured on 2 cores).
        torch.set_num_threads(1)
    if scaled_limit and args.policy_steps is None:  # a limit given is the limit
        params["scaled_limit"] = True
    return [make_planner(name, **({"checkpoint": args.policy, **params} if name == "policy" else {})) for name in names]


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from narrowpass.pipelines.evaluate import (
        evaluate_method,
        expert_reference,
        format_summary,
        geodesic_reference,
        held_out_problems,
        summarize,
    )
    from narrowpass.planning import PLANNERS

    check_number("time", args.time, positive=True, unit="seconds")  # Planner.solve's rule, before the first query
    names = args.methods.split(",")
    unknown = [name for name in names if name not in PLANNERS]
    if unknown:
        raise ConfigError("methods", f"unknown method(s) {unknown}; choose among {sorted(PLANNERS)}")
    # every method is made (and every option checked) before the first query runs
    reference_map = args.map.removeprefix("builtin:") == "narrow_passage"
    planners = _make_planners(args, names, "methods", "the policy method; add policy to --methods",
                              scaled_limit=not reference_map)
    problems = held_out_problems(args.scenario, args.instances, args.first_seed, args.map, _map_kwargs(args))
    # the expert's length on the reference map; elsewhere (large maps, where the expert is slow) the robots' own shortest paths
    # (and its true cost c*, which is defined against the expert's path)
    reference, costs = expert_reference(problems, with_costs=True) if reference_map else (geodesic_reference(problems), None)
    summaries = [summarize(evaluate_method(planner, problems, reference, args.time, expert_costs=costs))
                 for planner in planners]
    print(f"{args.instances} {args.scenario} queries on {problems[0].grid.name} (seeds {args.first_seed}.."
          f"{args.first_seed + args.instances - 1}), budget {args.time:g} s")
    print(format_summary(summaries, "expert" if reference_map else "own shortest"))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, with each refusal on one line that points to ``--help`` instead of printing the usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="narrowpass",
        description="Two square robots pass a narrow corridor that fits only one of them: simulator, maps and tools.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    from narrowpass.envs.render import FIGURE_SUFFIXES, GIF_SUFFIXES
    from narrowpass.planning import PLANNERS


    p = sub.add_parser("plan", help="plan both robots' paths with a planner, print status/cost/times, draw them",
                       description="Sample a start/goal problem (or give --starts/--goals), plan it with a dual-robot "
                                   "planner, print status, cost and times, and optionally draw the paths on the map "
                                   "(--plot) and animate their execution in the simulator (--gif).")
    _add_map_args(p)
    p.add_argument("--scenario", default=None, choices=["swap", "follow", "random"],
                   help="start/goal scenario: swap or follow (on maps other than narrow_passage: robots crossing a "
                        "single-lane place in opposite or the same direction) or random; default swap on "
                        "narrow_passage, random on other maps and with --starts/--goals, which replace the drawn "
                        "starts/goals")
    p.add_argument("--planner", default="rrtstar", choices=sorted(PLANNERS),
                   help="rrt, rrtconnect, rrtstar (ours), astar (joint grid), prioritized (space-time A*), "
                        "ompl-* (OMPL's, with our validity checker; needs the ompl extra), policy (the trained "
                        "policy, each robot on its own observation; needs the rl extra). Default rrtstar")
    p.add_argument("--policy", default=None, help="policy checkpoint for --planner policy (default: the shipped one)")
    _add_policy_planner_args(p, "--planner policy: ")
    p.add_argument("--time", type=float, default=5.0, help="time budget in seconds (default 5)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the problem draw and the planner (default 0)")
    p.add_argument("--starts", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), help="override the starts")
    p.add_argument("--goals", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), help="override the goals")
    p.add_argument("--plot", default=None, help="write a PNG of the paths on the map here")
    p.add_argument("--gif", default=None, help="write a GIF of the plan executed in the simulator here")
    p.add_argument("--gif-every", type=_positive_int, default=2, help="keep every k-th frame in the GIF (default 2)")
    p.set_defaults(func=_cmd_plan, outputs={"plot": FIGURE_SUFFIXES, "gif": GIF_SUFFIXES})

    p = sub.add_parser("demos", help="generate expert demonstrations (parallel, resumable) into an HDF5 dataset",
                       description="Sample --n problems, plan each with a known-cost expert (Boltzmann or best of "
                                   "--candidates planner solutions), execute the chosen path in the simulator and store "
                                   "positions and actions. Runs on local processes or Ray; an interrupted run continues "
                                   "where it stopped when restarted with the same arguments.")
    _add_map_args(p)
    p.add_argument("--scenario", default="swap", choices=["swap", "follow", "random"], help="start/goal scenario (default swap)")
    p.add_argument("--n", type=int, default=200, help="number of problems (default 200)")
    p.add_argument("--out", default="results/demos.h5", help="dataset file (default results/demos.h5)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the whole dataset (default 0)")
    p.add_argument("--workers", type=_positive_int, default=1, help="parallel workers (default 1)")
    p.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="local processes or Ray tasks (needs the ray extra; default local)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--chunk", type=int, default=10, help="problems per job and per checkpoint (default 10)")
    p.add_argument("--mode", default="boltzmann", choices=["boltzmann", "best"],
                   help="sample the demo with probability exp(-beta c*) among the candidates, or take the best")
    p.add_argument("--beta", type=float, default=2.0, help="inverse temperature per metre of cost (default 2)")
    p.add_argument("--candidates", type=int, default=8, help="planner solutions per problem (default 8)")
    p.add_argument("--planner", default="rrtconnect", help="planner that proposes candidates (default rrtconnect)")
    p.add_argument("--time", type=float, default=2.0, help="planning budget per candidate in seconds (default 2)")
    p.add_argument("--iterations", type=_positive_int, default=None,
                   help="an iteration budget per candidate instead of --time (rrt, rrtconnect, rrtstar): the same "
                        "dataset on any machine and under any load")
    p.add_argument("--w-clearance", type=float, default=20.0, help="weight of the clearance penalty in c* (default 20)")
    p.add_argument("--w-proximity", type=float, default=20.0, help="weight of the robot-proximity penalty in c* (default 20)")
    p.add_argument("--store-observations", action="store_true", help="store rendered observations (large) in the file")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--minari", default=None, metavar="DATASET_ID",
                   help="also export to Minari under this id, e.g. narrowpass/swap-v0 (needs the minari extra)")
    p.set_defaults(func=_cmd_demos, outputs={"out": None})

    p = sub.add_parser("irl", help="learn a reward from demonstrations with MaxEnt deep IRL (needs the irl extra)",
                       description="Fit the per-robot reward network g(f) by maximum-entropy IRL, with the partition "
                                   "function estimated per problem by importance sampling from noisy path-tracking "
                                   "proposals or from draws of the expert's planner (or the seed's unweighted softmax). "
                                   "Checkpoints to --out and resumes from it; prints the Spearman correlation of the "
                                   "learned return with the expert's known cost on training and held-out problems. "
                                   "Measured against the known cost by "
                                   "benchmarks/irl_quality.py (figures in docs/results/irl-quality.md). "
                                   "Needs the irl extra: pip install 'narrowpass[irl]'.")
    p.add_argument("--demos", required=True, help="dataset written by 'narrowpass demos'")
    p.add_argument("--out", default="results/reward.pt", help="reward checkpoint (default results/reward.pt)")
    p.add_argument("--samples", type=int, default=64, help="proposal samples per problem (default 64)")
    p.add_argument("--paths", type=int, default=8, help="planner paths per problem for the proposal (default 8)")
    p.add_argument("--iterations", type=int, default=300, help="gradient updates (default 300)")
    p.add_argument("--horizon", type=int, default=300, help="fixed horizon in steps (default 300)")
    p.add_argument("--estimator", default="importance", choices=["importance", "unweighted", "choice"],
                   help="importance-sampled partition function, the seed's unweighted softmax, or the expert's "
                        "Boltzmann choice among K planner candidates (needs --proposal planner)")
    p.add_argument("--choice-candidates", type=_positive_int, default=None, metavar="K",
                   help="candidates per choice for --estimator choice (default: the dataset's expert setting)")
    p.add_argument("--architecture", default="mlp", choices=["mlp", "additive"],
                   help="reward network: one MLP over all features, or one small MLP per feature, summed")
    p.add_argument("--pin-shaping", action="store_true",
                   help="additive reward: remove the linear trend of its goal-progress term, the shaping direction "
                        "that goal-reaching samples cannot identify (shifts whole problems against each other)")
    p.add_argument("--hidden", type=int, default=32, help="hidden units of the reward network (default 32)")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (default 3e-3)")
    p.add_argument("--weight-decay", type=float, default=1e-4, help="Adam weight decay (default 1e-4)")
    p.add_argument("--proposal", default="trackers", choices=["trackers", "planner"],
                   help="samples: noisy path trackers with exact densities, or fresh draws of the expert's planner "
                        "(MaxEnt relative to the planner's distribution; see narrowpass.irl.maxent)")
    p.add_argument("--demo-rollouts", type=int, default=0,
                   help="noisy tracker executions of each demonstrated path that stand in for it (default 0: none)")
    p.add_argument("--workers", type=_positive_int, default=1, help="processes drawing the samples (default 1)")
    p.add_argument("--holdout", type=float, default=0.2, help="fraction of problems held out for testing (default 0.2)")
    p.add_argument("--validation", type=float, default=0.0,
                   help="fraction of the other problems kept for early stopping on their loss (default 0: none)")
    p.add_argument("--sample-cache", default=None, metavar="DIR",
                   help="keep each problem's samples in DIR and reuse them (resumes an interrupted draw)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the split, the samples and the network (default 0)")
    p.add_argument("--plot", default=None, help="write a heat map of the learned reward next to the true cost")
    p.set_defaults(func=_cmd_irl, outputs={"out": None, "plot": FIGURE_SUFFIXES, "sample_cache": FOLDER})

    p = sub.add_parser("train", help="train the shared per-robot policy: behaviour cloning or PPO (needs the rl extra)",
                       description="Trains the masked policy (narrowpass.rl.fast_ppo: valid actions only, each "
                                   "robot's own mask, 25 x 25 views and a small encoder, swap and follow mixed). "
                                   "--algo ppo trains it with PPO on the hand-written reward, the true (expert cost), "
                                   "a learned IRL reward or GAIL's or AIRL's discriminator; --algo bc fits it to "
                                   "--demos; --algo dagger goes on from there with the planner expert. Checkpoints in "
                                   "--out; Ctrl-C writes one; rerun the same command to resume. Needs the rl extra: "
                                   "pip install 'narrowpass[rl]'.")
    p.add_argument("--algo", default="ppo", choices=["ppo", "bc", "dagger"],
                   help="ppo (default), bc (behaviour cloning on --demos) or dagger (behaviour cloning, "
                        "then --dagger-iterations rounds of the policy's own states labelled by the planner expert, "
                        "--timesteps environment steps in all)")
    p.add_argument("--dagger-iterations", type=_positive_int, default=6,
                   help="--algo dagger: rollout-and-label rounds after behaviour cloning (default 6)")
    p.add_argument("--reward", default="learned", choices=["hand", "true", "learned", "airl", "gail"],
                   help="PPO reward (default learned); airl (narrowpass.rl.airl) and gail (narrowpass.rl.gail) "
                        "learn theirs adversarially from --demos")
    p.add_argument("--reward-checkpoint", default=None, help="IRL reward for --reward learned (from 'narrowpass irl')")
    p.add_argument("--disc-reward", "--gail-reward", dest="disc_reward", default="log_d", choices=["log_d", "logit"],
                   help="--reward gail or airl: the policy's reward from the discriminator, log D "
                        "(default; a cost) or the logit log D - log(1 - D) (narrowpass.rl.gail, narrowpass.rl.airl)")
    p.add_argument("--demos", default=None, help="demonstrations for behaviour cloning and DAgger, GAIL's and AIRL's "
                                                 "discriminators, --demo-resets and --goal-bonus auto")
    p.add_argument("--more-demos", nargs="+", default=None, metavar="DEMOS",
                   help="--algo bc: further datasets of the same map, simulator and expert, cloned "
                        "together with --demos (e.g. follow demonstrations beside swap ones)")
    p.add_argument("--init-policy", default=None, help="start PPO from this masked-policy checkpoint (e.g. --algo bc's)")
    p.add_argument("--bc-epochs", type=int, default=6, help="behaviour-cloning epochs of --algo bc and dagger (default 6)")
    p.add_argument("--timesteps", type=_positive_int, default=None,
                   help="PPO agent steps (default 3000000); DAgger's rollout steps in all (default 98304)")
    p.add_argument("--worlds", type=_positive_int, default=None,
                   help="two-robot worlds stepped together (default 32; DAgger 16)")
    p.add_argument("--view-pixels", type=int, default=None, choices=[100, 50, 25],
                   help="pixels per side of each robot's view (default 25, area-averaged)")
    p.add_argument("--encoder", default=None, choices=["small", "nature"],
                   help="the view encoder (default small; nature, the Nature DQN CNN, for 50 or 100 pixel views)")
    p.add_argument("--mask-rule", default=None, choices=["any", "standing"],
                   help="each robot's valid moves keep clear of any move of the other robot (default "
                        "any) or only of it standing where it is")
    p.add_argument("--shaping", type=float, default=1.0, metavar="W",
                   help="weight of the potential-based geodesic progress term (default 1; 0 = off)")
    p.add_argument("--all-actions", action="store_true",
                   help="sample every action, not only the valid ones (the simulator refuses the "
                        "invalid ones; for comparison)")
    p.add_argument("--goal-bonus", type=_bonus, default=0.0,
                   help="reward on arrival added to a swapped-in reward (the true cost has no goal term; default 0); "
                        "'auto': 1.5 x the smallest bonus under which every demonstrated robot beats standing still "
                        "(on --demos, or the learned reward's own demonstrations)")
    p.add_argument("--time-penalty", type=float, default=0.0, metavar="C",
                   help="subtract C from a swapped-in reward on every step of a robot not yet at its goal "
                        "(default 0; not policy-invariant: it trades the reward for time)")
    p.add_argument("--normalize-reward", action="store_true",
                   help="divide a swapped-in reward by the running std of the discounted return")
    p.add_argument("--critic-warmup", type=int, default=0, metavar="STEPS",
                   help="first agent steps in which only the value function learns (for --init-policy trained on "
                        "another reward; default 0)")
    p.add_argument("--demo-resets", type=float, default=0.0, metavar="P",
                   help="probability that an episode starts from a state along one of --demos instead of a fresh "
                        "problem (a curriculum through the passage, on the reference map; default 0)")
    p.add_argument("--scenario", default=None, choices=["both", "swap", "follow", "random"],
                   help="training problems (default both = swap and follow mixed)")
    p.add_argument("--maps", default="reference", choices=["reference", "mix"],
                   help="train on the reference map (default) or across maps: generated maps and the "
                        "reference map, each world on its own map, redrawn every few episodes (narrowpass.rl.map_mix)")
    p.add_argument("--map-seeds", type=_non_negative_int, nargs=2, default=(0, 400), metavar=("FIRST", "END"),
                   help="--maps mix: generated maps from seeds FIRST..END-1 (default 0 400)")
    p.add_argument("--reference-fraction", type=float, default=0.25,
                   help="--maps mix: probability that a world's next map is the reference map (default 0.25)")
    p.add_argument("--episodes-per-map", type=_positive_int, default=4,
                   help="--maps mix: episodes a world plays on a map before it draws the next (default 4)")
    p.add_argument("--progress", type=float, default=1.0, metavar="W",
                   help="--reward hand: weight of its straight-line progress term (default 1; 0 leaves "
                        "progress to the geodesic shaping, for maps where the way to the goal leaves the straight line)")
    p.add_argument("--guidance", action="store_true",
                   help="each robot also observes the direction of its own shortest path to its goal "
                        "(narrowpass.world.geodesic; an --init-policy without it is widened to read the guidance where it "
                        "read the straight goal direction, masked_policy.with_guidance)")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--out", default="results/policy", help="output folder (default results/policy)")
    p.set_defaults(func=_cmd_train, outputs={"out": FOLDER})

    p = sub.add_parser("rl-irl", help="the RL-IRL loop: the expert chooses among the policy's rollouts, the reward is "
                                      "refitted, PPO on the learned reward (needs the rl extra)",
                       description="Each round trains the fast learner on the current reward from the previous policy, "
                                   "rolls the policy out on the reward's problems, offers the reaching rollouts with "
                                   "planner draws to the expert, who chooses one (exp(-beta c*)), and refits the reward "
                                   "(choice estimator, near the previous one) on the demonstrations and every round's "
                                   "choices. Writes <out>/round_<r>/ and <out>/loop.json with per-round figures; rerun "
                                   "the same command to resume. Needs the rl extra: pip install 'narrowpass[rl]'.")
    p.add_argument("--demos", required=True, help="the dataset the reward was trained on")
    p.add_argument("--reward-checkpoint", required=True,
                   help="starting reward, from 'narrowpass irl --estimator choice' (with --holdout > 0)")
    p.add_argument("--init-policy", default=None, help="masked policy to start from (default: a random initialization)")
    p.add_argument("--rounds", type=_positive_int, default=3)
    p.add_argument("--policy-samples", type=_positive_int, default=4,
                   help="rollouts per problem and round offered to the expert (default 4)")
    p.add_argument("--irl-updates", type=_positive_int, default=300, help="reward updates per round (default 300)")
    p.add_argument("--trust-region", type=float, default=1.0,
                   help="weight of |theta - theta_prev|^2 in the reward updates (default 1; 0 = none)")
    p.add_argument("--ppo-timesteps", type=_positive_int, default=500_000, help="agent steps per round (default 500000)")
    p.add_argument("--shaping", type=float, default=10.0, help="geodesic progress shaping (default 10, the recipe)")
    p.add_argument("--goal-bonus", type=_bonus, default="auto",
                   help="reward on arrival: a number, or 'auto' (default): calibrated on --demos for each round's reward")
    p.add_argument("--normalize-reward", action=argparse.BooleanOptionalAction, default=True,
                   help="scale rewards by a running return std (default on)")
    p.add_argument("--guidance", action=argparse.BooleanOptionalAction, default=True,
                   help="each robot observes its own shortest-path direction (default on)")
    p.add_argument("--demo-resets", type=float, default=0.5,
                   help="fraction of episodes started from a state along a demonstration (default 0.5)")
    p.add_argument("--worlds", type=_positive_int, default=32, help="two-robot worlds stepped together (default 32)")
    p.add_argument("--eval-queries", type=_positive_int, default=100,
                   help="held-out queries per scenario for each round's policy figures (default 100)")
    p.add_argument("--eval-first-seed", type=_seed, default=300_000)
    p.add_argument("--select-queries", type=_non_negative_int, default=0,
                   help="validation queries per scenario on which a round's new policy must solve no fewer than "
                        "the previous one (both scenarios pooled) to replace it (default 0: always replace)")
    p.add_argument("--select-first-seed", type=_seed, default=10_000,
                   help="seed of the first validation query of --select-queries (default 10000)")
    p.add_argument("--sample-cache", default=None, help="the IRL sample cache folder (as for narrowpass irl)")
    p.add_argument("--expert-cache", default=None, help="folder keeping the expert's costs of the evaluation queries")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--workers", type=_positive_int, default=1, help="processes drawing the IRL samples (default 1)")
    p.add_argument("--out", default="results/rl/loop", help="output folder (default results/rl/loop)")
    p.set_defaults(func=_cmd_rl_irl, outputs={"out": FOLDER})

    p = sub.add_parser("evaluate", help="planners and policies on the same seeded queries: success, length, time",
                       description="Answer --instances seeded queries of the reference map (or of --map: a file or "
                                   "generated:SEED) with each method and print success rate, collisions, path length "
                                   "relative to the expert (on other maps: to the robots' own shortest paths), makespan "
                                   "and planning time. On other maps the policy's step limit scales with the problem.")
    p.add_argument("--methods", default="rrtconnect,rrtstar,policy",
                   help="comma-separated planner names: those of 'narrowpass plan --planner' (policy needs the rl "
                        "extra, ompl-* the ompl extra)")
    p.add_argument("--policy", default=None, help="policy checkpoint (default: the shipped one)")
    _add_policy_planner_args(p, "policy: ")
    _add_map_args(p)
    p.add_argument("--scenario", default="swap", choices=["swap", "follow", "random"],
                   help="swap or follow (on other maps than narrow_passage: robots crossing a single-lane place in "
                        "opposite or the same direction, narrowpass.world.scenarios.CrossingScenario) or random (default swap)")
    p.add_argument("--instances", type=int, default=20)
    p.add_argument("--first-seed", type=_seed, default=10_000,
                   help="seed of the first query (default 10000, held out)")
    p.add_argument("--time", type=float, default=5.0, help="planners' time budget per query (default 5)")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("irl-eval", help="validation table of learned rewards against the expert's known cost "
                                        "(needs the irl extra)",
                       description="On the held-out problems of the first checkpoint: Spearman correlation of returns "
                                   "with -c*, EPIC and DARD distances to the true reward, held-out demonstration log-likelihood, "
                                   "effective sample size, and a permutation test that demonstrations score higher "
                                   "than samples; for each checkpoint, a random network and the true reward. "
                                   "Needs the irl extra: pip install 'narrowpass[irl]'.")
    p.add_argument("--demos", required=True,
                   help="the dataset the rewards were trained on (its held-out split is used), or with --all-problems "
                        "a fresh one")
    p.add_argument("--all-problems", action="store_true",
                   help="evaluate on every problem of --demos, a dataset none of the rewards was trained on")
    p.add_argument("--rewards", nargs="+", required=True, help="reward checkpoints written by 'narrowpass irl'")
    p.add_argument("--sample-cache", default=None, metavar="DIR",
                   help="keep each problem's samples in DIR and reuse them (resumes an interrupted draw)")
    p.add_argument("--workers", type=_positive_int, default=1, help="processes drawing the samples (default 1)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the random network and the tests (default 0)")
    p.set_defaults(func=_cmd_irl_eval, outputs={"sample_cache": FOLDER})

    p = sub.add_parser("episode", help="run one episode of a simple policy on any map and save PNG + GIF",
                       description="Run one episode of a simple controller (random or greedy) on a map and scenario and "
                                   "save map.png, episode.png and episode.gif.")
    _add_episode_args(p, "results/episode")
    p.set_defaults(func=_cmd_episode, outputs={"out": FOLDER})

    p = sub.add_parser("map", help="load a map, print its size, occupancy and fingerprint, optionally plot it",
                       description="Load a map (built-in or file), print what it is, and optionally plot it.")
    _add_map_args(p, positional=True)
    p.add_argument("--plot", default=None, help="write a PNG of the map here")
    p.set_defaults(func=_cmd_map, outputs={"plot": FIGURE_SUFFIXES})
    return parser


RESUMABLE = {"demos": "run the same command again to resume",
             "irl": "run the same command again to resume from the last checkpoint in --out",
             "train": "run the same command again to resume from the last checkpoint in --out",
             "rl-irl": "run the same command again to resume from the last finished round in --out"}
"""What to tell a user who pressed Ctrl-C in these commands (followed by the command line)."""

OPTIONAL_MODULES = {"torch": "rl", "stable_baselines3": "sb3", "ompl": "ompl", "ray": "ray", "minari": "minari"}
"""The extra that installs each optional dependency (torch alone: ``irl`` for ``irl`` and ``irl-eval``)."""


def _extras_needed(args: argparse.Namespace) -> list[tuple[str, str, tuple[str, ...]]]:
    """``(what, extra, modules)`` for each optional dependency this command line needs."""
    command, needs = args.command, []
    if command in ("irl", "irl-eval"):
        needs.append((f"narrowpass {command}", "irl", ("torch",)))
    if command in ("train", "rl-irl"):
        needs.append((f"narrowpass {command}", "rl", ("torch",)))
    planners = {"plan": [getattr(args, "planner", "")], "demos": [getattr(args, "planner", "")],
                "evaluate": getattr(args, "methods", "").split(",")}.get(command, [])
    if "policy" in planners:
        needs.append(("the policy planner (policy)", "rl", ("torch",)))
    if any(name.startswith("ompl-") for name in planners):
        needs.append(("each OMPL planner (ompl-*)", "ompl", ("ompl",)))
    if getattr(args, "backend", None) == "ray":
        needs.append(("--backend ray", "ray", ("ray",)))
    if getattr(args, "minari", None):
        needs.append(("--minari", "minari", ("minari",)))
    return needs


def main(argv: list[str] | None = None) -> int:
    """Run the command in ``argv`` (default: the process's arguments); every bad input ends in one
    line on stderr and exit status 1 (2 for what argparse refuses), Ctrl-C in exit status 130."""
    import shlex
    import warnings

    parser = build_parser()
    words = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(words)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    args.command_line = "narrowpass " + shlex.join(words)
    name = f"narrowpass {args.command}"

    def one_line(message: Warning | str, *_args: Any, **_kwargs: Any) -> None:
        print(f"{name}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = one_line
        try:
            for what, extra, modules in _extras_needed(args):
                require(what, extra, *modules)
            _check_outputs(args)
            return int(args.func(args))
        except ConfigError as exc:
            print(f"{name}: error: {_in_option_terms(exc, parser, args.command)}", file=sys.stderr)
            return 1
        except WorkerError as exc:  # what the workers finished is kept: say how to go on
            hint = f"; {RESUMABLE[args.command]}: {args.command_line}" if args.command in RESUMABLE else ""
            print(f"{name}: error: {exc}{hint}", file=sys.stderr)
            return 1
        except (NarrowpassError, FileNotFoundError) as exc:
            print(f"{name}: error: {exc}", file=sys.stderr)
            return 1
        except ModuleNotFoundError as exc:  # an optional dependency that no up-front check asked for
            module = (exc.name or "").partition(".")[0]
            if module not in OPTIONAL_MODULES:
                raise
            extra = "irl" if module == "torch" and args.command in ("irl", "irl-eval") else OPTIONAL_MODULES[module]
            print(f"{name}: error: {MissingDependencyError('this command', module, extra)}", file=sys.stderr)
            return 1
        except KeyboardInterrupt as exc:
            kept = f": {exc}" if isinstance(exc, Interrupted) and str(exc) else ""
            hint = f"; {RESUMABLE[args.command]}: {args.command_line}" if args.command in RESUMABLE else ""
            print(f"{name}: interrupted{kept}{hint}", file=sys.stderr)
            return 130


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before any work, an output option (``outputs`` of the command's defaults) that
    cannot be written: see :func:`~narrowpass.core.fileio.check_output_path`."""
    from narrowpass.core.fileio import check_output_path

    for dest, kind in getattr(args, "outputs", {}).items():
        value = getattr(args, dest)
        if value:
            check_output_path(dest, value, suffixes=None if kind == FOLDER else kind, folder=kind == FOLDER)


FIELD_OPTIONS = {"time_budget": "time", "max_steps": "steps", "chunk_size": "chunk", "samples_per_problem": "samples",
                 "paths_per_problem": "paths", "total_timesteps": "timesteps", "num_worlds": "worlds",
                 "bc.epochs": "bc_epochs", "reward_form": "disc_reward", "seeds": "map_seeds"}
"""Library fields whose option has another name (``time_budget=`` is ``--time``); a nested field
(``cost.w_clearance``) is also tried by its last part."""


def _in_option_terms(exc: ConfigError, parser: argparse.ArgumentParser, command: str) -> str:
    """``exc``'s message with the fields that are options of ``command`` written as the user typed them
    (``demo_resets: ... set time_penalty`` -> ``--demo-resets: ... set --time-penalty``)."""
    import re

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    options = {o for action in sub._actions for o in action.option_strings}

    def option(word: str) -> str | None:
        for name in (word, word.rpartition(".")[2]):
            flag = "--" + FIELD_OPTIONS.get(name, name).replace("_", "-")
            if flag in options:
                return flag
        return None

    message = str(exc)
    head = f"{exc.field}: "
    if message.startswith(head) and option(exc.field):
        message = f"{option(exc.field)}: {message[len(head):]}"
    # a bare snake_case word only: not a quoted value, nor part of a path or a file name
    bare = r"(?<![\w'\"/.-])[a-z][a-z0-9]*(?:_[a-z0-9]+)+(?![\w'\"/-]|\.\w)"
    return re.sub(bare, lambda m: option(m.group()) or m.group(), message)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
