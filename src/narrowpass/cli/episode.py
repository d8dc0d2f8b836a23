"""``narrowpass episode``: one episode of a simple controller (random or greedy) in the PettingZoo
env, saved as map.png, episode.png and episode.gif."""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

from narrowpass.cli.common import FOLDER, SCENARIO_HELP, add_map_options, map_kwargs
from narrowpass.core.errors import check_seed
from narrowpass.core.options import add_options, build, option, parse_seed, positive_int
from narrowpass.envs import rollout
from narrowpass.envs.pettingzoo import NarrowPassParallelEnv
from narrowpass.envs.render import plot_scene, save_figure, save_gif
from narrowpass.world.sim import SimConfig

DESCRIPTION = ("Run one episode of a simple controller (random or greedy) on a map and scenario and save map.png, "
               "episode.png and episode.gif.")


@dataclass(frozen=True)
class EpisodeRun:
    """The episode ``narrowpass episode`` runs; the simulator's limits are :class:`~narrowpass.world.sim.SimConfig`'s."""

    scenario: str = option("swap", SCENARIO_HELP, choices=("swap", "follow", "random"))
    policy: str = option("random", "random: uniform velocities; greedy: straight at the goal", choices=("random", "greedy"))
    seed: int = option(0, "seed of the start/goal draw and the random policy", parse=parse_seed)

    def __post_init__(self) -> None:
        check_seed("seed", self.seed)


CONFIGS = (EpisodeRun, SimConfig)
OUTPUTS = {"out": FOLDER}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_options(p)
    add_options(p, *CONFIGS)
    p.add_argument("--gif-every", type=positive_int, default=2, help="keep every k-th frame in the GIF (default 2)")
    p.add_argument("--out", default="results/episode", help="output folder (default results/episode)")


def run(args: argparse.Namespace) -> int:
    episode = build(EpisodeRun, args)
    config = build(SimConfig, args)
    out = Path(args.out)
    env = NarrowPassParallelEnv(map=args.map, scenario=episode.scenario, config=config, render_mode="rgb_array",
                                map_kwargs=map_kwargs(args))
    policy = (rollout.RandomPolicy(config.vmax, seed=episode.seed) if episode.policy == "random"
              else rollout.GreedyPolicy(config.vmax, config.dt))
    t0 = time.perf_counter()
    ep = rollout.run_episode(env, policy, seed=episode.seed, record_frames=True)
    elapsed = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    grid = env.world.grid
    save_figure(plot_scene(grid, title=f"{grid.name}: {episode.scenario}"), out / "map.png")
    fig = plot_scene(grid, ep.positions[-1], ep.goals, config.robot_size, trajectories=[ep.positions[:, 0], ep.positions[:, 1]],
                     goal_tolerance=config.goal_tolerance,
                     title=f"{episode.policy} policy, {episode.scenario}, seed {episode.seed}: {ep.steps} steps")
    save_figure(fig, out / "episode.png")
    save_gif(ep.frames[:: args.gif_every], out / "episode.gif", fps=10 / args.gif_every)
    print(f"episode      {episode.policy} policy on {grid.name} / {episode.scenario}, seed {episode.seed}")
    print(f"steps        {ep.steps} ({elapsed:.2f} s including frames)")
    print(f"reached      robot 0: {bool(ep.reached[0])}, robot 1: {bool(ep.reached[1])}")
    print(f"path length  {ep.path_lengths[0]:.2f} m, {ep.path_lengths[1]:.2f} m")
    print(f"collisions   {ep.collision_count} blocked moves")
    print(f"wrote        {out / 'map.png'}, {out / 'episode.png'}, {out / 'episode.gif'}")
    return 0
