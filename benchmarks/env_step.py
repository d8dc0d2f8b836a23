"""Speed of the collision model and the simulator (issue: foundation).

Prints, on one core:
  * footprint checks per second (obstacle + wall, batched over 100,000 positions),
  * exact swept-motion checks per second (batched over 10,000 one-step moves),
  * joint env steps per second with full observations for the pure core (``TwoRobotSim``, one
    world), for the PettingZoo adapter, and for a batch of N worlds stepped together,
  * observation rendering alone (``TwoRobotSim.observe`` into a preallocated buffer, both robots of
    a batch of N worlds) in robot views per second at ``view_pixels`` = 100, 50 and 25,
  * worlds on different maps (``--maps M``, default 32: the reference map and generated ones), 25 px:
    one ``TwoRobotSim`` with world ``k`` on map ``k`` (step + observe + valid-action masks, one
    compiled call each), against ``M`` one-world simulators stepped in a Python loop (what a
    per-map environment does), in microseconds per world-step.

Usage: ``.venv/bin/python benchmarks/env_step.py [--seconds 2] [--batch 64] [--maps 32] [--check]``
``--check`` exits non-zero if the core is below the 20,000 joint steps/s target.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import itertools
import platform
import sys
import time

import numpy as np

from narrowpass.core.errors import InvalidStateError
from narrowpass.envs.pettingzoo import NarrowPassParallelEnv
from narrowpass.maps import narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.actions import ActionSet, valid_action_mask
from narrowpass.world.generated_maps import generate_map
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.scenarios import CrossingScenario, narrow_passage_scenario, sample_problem
from narrowpass.world.sim import SimConfig, TwoRobotSim

TARGET_JOINT_STEPS = 20_000


def rate(fn, seconds: float, per_call: int = 1) -> float:
    """Calls of ``fn`` per second times ``per_call``: best of three timed blocks after a warm-up."""
    fn()
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t0
        if dt > seconds / 10:
            break
        n *= 2
    reps = max(1, int(n * (seconds / 3) / dt))
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = max(best, reps * per_call / (time.perf_counter() - t0))
    return best


def crossings_on_maps(count: int, config: SimConfig) -> list[tuple[OccupancyGrid, list[tuple[np.ndarray, np.ndarray]]]]:
    """``count`` maps (the reference one, then generated ones on which a ``swap`` crossing can be
    drawn), each with 8 crossings drawn as the RL environments draw them."""
    out = []
    for grid in itertools.chain([narrow_passage()], (generate_map(seed).grid for seed in itertools.count())):
        if len(out) == count:
            break
        model = CollisionModel(grid, config.robot_size, config.margin)
        try:
            geodesic = guidance_distance(model)
            out.append((grid, [sample_problem(model, CrossingScenario("swap"), np.random.default_rng(s),
                                              config.goal_tolerance, geodesic=geodesic) for s in range(8)]))
        except InvalidStateError:  # no single-lane stretch on this generated map
            continue
    return out


def mixed_map_rates(count: int, seconds: float) -> tuple[float, float]:
    """World-steps per second of ``count`` worlds, world ``k`` on map ``k`` (25 px, masks with
    ``other="any"``, auto-reset on the world's own map): one simulator, and ``count`` one-world
    simulators in a Python loop."""
    config = SimConfig(view_pixels=25)
    actions = ActionSet()
    maps = crossings_on_maps(count, config)
    rng = np.random.default_rng(1)
    choices = rng.integers(actions.size, size=(64, count, 2))

    stacked = TwoRobotSim(maps[0][0], config, num_envs=count)
    for k, (grid, problems) in enumerate(maps):
        stacked.set_map(k, grid)
        stacked.reset(*problems[0], env_index=k)
    images = np.empty((count, 2, 4, 25, 25), dtype=np.uint8)
    goal_vec = np.empty((count, 2, 3), dtype=np.float32)
    masks = np.empty((count, 2, actions.size), dtype=bool)
    t = [0]

    def stacked_step() -> None:
        t[0] += 1
        stacked.step(actions.velocities[choices[t[0] % 64]] * config.vmax)
        stacked.observe(images, goal_vec)
        stacked.valid_action_mask(actions, "any", masks)
        for k in np.flatnonzero(stacked.done):
            stacked.reset(*maps[k][1][t[0] % 8], env_index=int(k))

    singles = [TwoRobotSim(grid, config) for grid, _ in maps]
    for sim, (_, problems) in zip(singles, maps, strict=True):
        sim.reset(*problems[0])
    bufs = [(np.empty((1, 2, 4, 25, 25), dtype=np.uint8), np.empty((1, 2, 3), dtype=np.float32),
             np.empty((1, 2, actions.size), dtype=bool)) for _ in singles]

    def loop_step() -> None:
        t[0] += 1
        velocities = actions.velocities[choices[t[0] % 64]] * config.vmax
        for k, sim in enumerate(singles):
            sim.step(velocities[k: k + 1])
            sim.observe(bufs[k][0], bufs[k][1])
            valid_action_mask(sim.collision_model, sim.positions, sim.active, actions, config.step_length, "any",
                              bufs[k][2])
            if sim.done[0]:
                sim.reset(*maps[k][1][t[0] % 8])

    return rate(stacked_step, seconds, count), rate(loop_step, seconds, count)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement (default 2)")
    ap.add_argument("--batch", type=int, default=64, help="worlds in the batched measurement (default 64)")
    ap.add_argument("--maps", type=int, default=32, help="worlds, each on its own map, in the mixed-map case (default 32)")
    ap.add_argument("--check", action="store_true", help="fail if the core is below the target")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass

    grid = narrow_passage()
    cfg = SimConfig()
    model = CollisionModel(grid, cfg.robot_size)
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [10, 7], size=(100_000, 2))
    p0 = rng.uniform([0.3, 0.3], [9.7, 6.7], size=(10_000, 2))
    p1 = p0 + rng.uniform(-0.1, 0.1, size=p0.shape)

    rows = []
    rows.append(("footprint checks (obstacle + wall), batch 100k",
                 rate(lambda: model.footprint_collides(xy), args.seconds, len(xy)), "checks/s"))
    rows.append(("exact swept-motion checks, batch 10k",
                 rate(lambda: model.sweep_collides(p0, p1), args.seconds, len(p0)), "checks/s"))

    scenario = narrow_passage_scenario("swap")
    problems = [sample_problem(model, scenario, np.random.default_rng(s)) for s in range(16)]
    actions = rng.uniform(-1, 1, size=(4096, 1, 2, 2))

    def core_runner(sim: TwoRobotSim, acts: np.ndarray):
        k = [0]
        images = np.empty((sim.num_envs, 2, 4, cfg.view_pixels, cfg.view_pixels), dtype=np.uint8)
        goal_vec = np.empty((sim.num_envs, 2, 3), dtype=np.float32)

        def step():
            i = k[0] = (k[0] + 1) % len(acts)
            sim.step(acts[i])
            sim.observe(images, goal_vec)
            done = sim.done
            if done.any():
                for e in np.flatnonzero(done):
                    s, g = problems[(i + e) % len(problems)]
                    sim.reset(s, g, env_index=int(e))
        return step

    sim1 = TwoRobotSim(grid, cfg, num_envs=1)
    sim1.reset(*problems[0])
    core = rate(core_runner(sim1, actions), args.seconds)
    rows.append(("joint env steps + full observations, core (1 world)", core, "steps/s"))

    simn = TwoRobotSim(grid, cfg, num_envs=args.batch)
    simn.reset(np.stack([problems[i % 16][0] for i in range(args.batch)]),
               np.stack([problems[i % 16][1] for i in range(args.batch)]))
    acts_n = rng.uniform(-1, 1, size=(64, args.batch, 2, 2))
    rows.append((f"joint env steps + full observations, batch of {args.batch} worlds",
                 rate(core_runner(simn, acts_n), args.seconds, args.batch), "steps/s"))

    for p in (100, 50, 25):
        simr = TwoRobotSim(grid, SimConfig(view_pixels=p), num_envs=args.batch)
        simr.reset(np.stack([problems[i % 16][0] for i in range(args.batch)]),
                   np.stack([problems[i % 16][1] for i in range(args.batch)]))
        buf = (np.empty((args.batch, 2, 4, p, p), dtype=np.uint8), np.empty((args.batch, 2, 3), dtype=np.float32))
        rows.append((f"observation rendering, view_pixels={p} ({p}x{p}), batch of {args.batch}",
                     rate(lambda simr=simr, buf=buf: simr.observe(*buf), args.seconds, 2 * args.batch), "views/s"))

    env = NarrowPassParallelEnv()
    env.reset(seed=0)
    acts_pz = [{"robot_0": a[0, 0], "robot_1": a[0, 1]} for a in actions[:512]]
    k = [0]

    def pz_step():
        k[0] = (k[0] + 1) % len(acts_pz)
        if not env.agents:
            env.reset()
        env.step({a: acts_pz[k[0]][a] for a in env.agents})
    rows.append(("joint env steps, PettingZoo ParallelEnv (dict API)", rate(pz_step, args.seconds), "steps/s"))

    stacked, loop = mixed_map_rates(args.maps, args.seconds)
    rows.append((f"{args.maps} worlds on {args.maps} maps, 25 px, one sim: step+observe+masks", stacked, "world-steps/s"))
    rows.append((f"{args.maps} worlds on {args.maps} maps, 25 px, {args.maps} one-world sims in a loop", loop,
                 "world-steps/s"))

    print(f"narrowpass env_step benchmark - {platform.processor() or platform.machine()}, "
          f"Python {platform.python_version()}, one core")
    print(f"{'measurement':<64} {'rate':>14}")
    for name, value, unit in rows:
        per_world = f"  ({1e6 / value:.2f} us per world-step)" if unit == "world-steps/s" else ""
        print(f"{name:<64} {value:>14,.0f} {unit}{per_world}")
    obs_bytes = 2 * 4 * cfg.view_pixels ** 2
    print(f"(one joint observation = {obs_bytes:,} bytes; core writes {core * obs_bytes / 1e9:.2f} GB/s of observations)")
    if args.check and core < TARGET_JOINT_STEPS:
        print(f"FAIL: core {core:,.0f} steps/s < target {TARGET_JOINT_STEPS:,}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
