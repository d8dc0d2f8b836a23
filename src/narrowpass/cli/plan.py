"""``narrowpass plan``: one start/goal problem, one planner; status, cost and times, and optionally
the paths drawn (``--plot``) and executed in the simulator (``--gif``, :mod:`narrowpass.cli.plan_figures`,
imported only then: a plain ``plan`` builds no environment)."""

from __future__ import annotations

import argparse
import importlib
from dataclasses import dataclass

import numpy as np

from narrowpass.cli.common import SCENARIO_HELP, add_map_options, is_reference_map, map_kwargs
from narrowpass.cli.planner_options import PolicyPlannerOptions, make_planners, planner_extras
from narrowpass.core.errors import check_number, check_seed
from narrowpass.core.options import add_options, build, option, parse_seed, positive_int
from narrowpass.envs.render import FIGURE_SUFFIXES, GIF_SUFFIXES
from narrowpass.planning import PLANNERS, PlanningProblem, time_parameterize
from narrowpass.world.problems import draw_problem
from narrowpass.world.sim import SimConfig

DESCRIPTION = ("Sample a start/goal problem (or give --starts/--goals), plan it with a dual-robot planner, print status, "
               "cost and times, and optionally draw the paths on the map (--plot) and animate their execution in the "
               "simulator (--gif).")
XY = ("X0", "Y0", "X1", "Y1")


@dataclass(frozen=True)
class PlanQuery:
    """The problem ``narrowpass plan`` draws and the planner that answers it."""

    scenario: str | None = option(None, SCENARIO_HELP + "; none: swap on narrow_passage, random on other maps and "
                                        "with --starts/--goals, which replace the drawn starts/goals",
                                  choices=("swap", "follow", "random"))
    planner: str = option("rrtstar", "rrt, rrtconnect, rrtstar (ours), astar (joint grid), prioritized (space-time A*), "
                                     "ompl-* (OMPL's, with our validity checker; needs the ompl extra), policy (the "
                                     "trained policy, each robot on its own observation; needs the rl extra)",
                          choices=lambda: PLANNERS)
    time_budget: float = option(5.0, "time budget in seconds", flag="--time")
    seed: int = option(0, "seed of the problem draw and the planner", parse=parse_seed)
    starts: tuple[float, float, float, float] | None = option(None, "override the starts", metavar=XY, parse=float)
    goals: tuple[float, float, float, float] | None = option(None, "override the goals", metavar=XY, parse=float)

    def __post_init__(self) -> None:
        check_number("time_budget", self.time_budget, positive=True, unit="seconds")  # Planner.solve's, before the draw
        check_seed("seed", self.seed)


CONFIGS = (PlanQuery, PolicyPlannerOptions)
OUTPUTS = {"plot": FIGURE_SUFFIXES, "gif": GIF_SUFFIXES}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_options(p)
    add_options(p, *CONFIGS)
    p.add_argument("--plot", default=None, help="write a PNG of the paths on the map here")
    p.add_argument("--gif", default=None, help="write a GIF of the plan executed in the simulator here")
    p.add_argument("--gif-every", type=positive_int, default=2, help="keep every k-th frame in the GIF (default 2)")


def extras(args: argparse.Namespace) -> list:
    return planner_extras([args.planner])


def run(args: argparse.Namespace) -> int:
    query = build(PlanQuery, args)
    config = SimConfig(absorbing_goal=False)
    scenario = query.scenario
    if scenario is None:  # --starts/--goals, or a map other than the built-in one: a random draw
        given = query.starts is not None or query.goals is not None
        scenario = "swap" if is_reference_map(args.map) and not given else "random"
    drawn = draw_problem(args.map, scenario, query.seed, robot_size=config.robot_size, margin=config.margin,
                         goal_tolerance=config.goal_tolerance, map_kwargs=map_kwargs(args), starts=query.starts,
                         goals=query.goals)
    grid, starts, goals = drawn.grid, drawn.starts, drawn.goals
    problem = PlanningProblem(grid, starts, goals, robot_size=config.robot_size)
    [planner] = make_planners(args, [query.planner], "planner", "--planner policy",
                              scaled_limit=not is_reference_map(args.map))
    result = planner.solve(problem, time_budget=query.time_budget, seed=query.seed)
    print(f"problem      {grid.name} / {scenario}, seed {query.seed}")
    print(f"             robot 0 {np.round(starts[0], 3).tolist()} -> {np.round(goals[0], 3).tolist()}, "
          f"robot 1 {np.round(starts[1], 3).tolist()} -> {np.round(goals[1], 3).tolist()}")
    print(f"planner      {result.planner} (budget {query.time_budget:g} s)")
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
    if args.plot or args.gif:  # the environment, only for the pictures
        figures = importlib.import_module("narrowpass.cli.plan_figures")
        figures.draw(args, drawn, result, steps, config)
    return 0 if result.solved else 3
