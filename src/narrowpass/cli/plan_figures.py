"""``narrowpass plan --plot/--gif``: the plan replayed in the simulator, drawn and animated (the
environment is built only here, so that a plain ``plan`` needs none)."""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from narrowpass.envs.pettingzoo import NarrowPassParallelEnv
from narrowpass.envs.render import plot_scene, save_figure, save_gif
from narrowpass.envs.rollout import execute_joint_path
from narrowpass.planning import PlanResult
from narrowpass.world.problems import StartGoalProblem
from narrowpass.world.sim import SimConfig


def draw(args: argparse.Namespace, drawn: StartGoalProblem, result: PlanResult, steps: np.ndarray,
         config: SimConfig) -> None:
    """Replay ``steps`` (the plan, time-parameterized) from ``drawn``'s starts and write ``args.plot``
    and ``args.gif``."""
    grid, goals = drawn.grid, drawn.goals
    # the replay runs to the end of the plan, however long: a plan has no step limit
    replay = replace(config, max_steps=max(config.max_steps, len(steps) + 1))
    env = NarrowPassParallelEnv(map=grid, scenario=drawn.scenario, config=replay, render_mode="rgb_array")
    record = execute_joint_path(env, steps, goals, record_frames=bool(args.gif))
    print(f"executed     {record.steps} env steps, {record.collision_count} blocked moves, reached "
          f"{record.reached.tolist()}")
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
