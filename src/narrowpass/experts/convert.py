"""A joint path becomes per-robot state-action sequences by running it through the simulator.

Seed V-B: the path is time-parameterized into synchronized steps of at most ``vmax * dt`` per
axis; each step's action is the displacement from the robot's *current simulated* position to the
next waypoint divided by ``dt`` (clipped to the velocity limit), and it is fed to
:meth:`narrowpass.world.sim.TwoRobotSim.step`. The positions stored are the ones the simulator
produced, so replaying the stored actions from the stored start reproduces them exactly (bit for
bit). A step the simulator blocks (a collision) or a path that ends away from the goals rejects
the demonstration with the reason.

Demonstrations are executed with ``absorbing_goal=False`` so that both robots follow the plan to
its end (a robot may pass near its goal and move on, e.g. to make room); the episode ends when
both are within the goal tolerance.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from narrowpass.core.errors import NarrowpassError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.sim import COLLISION_NAMES, SimConfig, TwoRobotSim


class DemonstrationError(NarrowpassError, ValueError):
    """A path cannot be turned into a demonstration; the message says why."""


def demo_sim_config(config: SimConfig) -> SimConfig:
    """The simulator settings demonstrations are recorded (and replayed) with."""
    return replace(config, absorbing_goal=False, collision="block", max_steps=10**9)


def path_to_steps(steps: np.ndarray, goals: np.ndarray, grid: OccupancyGrid, config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """Run time-parameterized joint steps ``(K, 4)`` in the simulator.

    Returns ``(positions (T + 1, 2, 2), actions (T, 2, 2))`` as simulated. Raises
    :class:`DemonstrationError` if a move is blocked or the robots do not end at their goals.
    """
    steps = np.asarray(steps, dtype=np.float64).reshape(-1, 4)
    cfg = demo_sim_config(config)
    sim = TwoRobotSim(grid, cfg)
    sim.reset(steps[0].reshape(2, 2), np.asarray(goals, dtype=np.float64).reshape(2, 2))
    positions, actions = [sim.positions[0].copy()], []
    for k in range(1, len(steps)):
        if sim.done[0]:
            break
        a = np.clip((steps[k].reshape(2, 2) - sim.positions[0]) / cfg.dt, -cfg.vmax, cfg.vmax)
        out = sim.step(a)
        if out.collisions[0].any():
            kinds = [COLLISION_NAMES[int(c)] for c in out.collisions[0]]
            raise DemonstrationError(f"step {k} is blocked by a collision ({kinds[0]} for robot 0, {kinds[1]} for robot 1)")
        positions.append(sim.positions[0].copy())
        actions.append(a)
    if not sim.done[0]:
        d = np.linalg.norm(sim.positions[0] - sim.goals[0], axis=1)
        raise DemonstrationError(f"the path ends {d.round(3).tolist()} m from the goals (tolerance {cfg.goal_tolerance} m)")
    return np.asarray(positions), np.asarray(actions).reshape(-1, 2, 2)


def replay(grid: OccupancyGrid, config: SimConfig, starts: np.ndarray, goals: np.ndarray,
           actions: np.ndarray) -> np.ndarray:
    """Positions ``(T + 1, 2, 2)`` obtained by replaying ``actions (T, 2, 2)`` from ``starts``."""
    sim = TwoRobotSim(grid, demo_sim_config(config))
    sim.reset(np.asarray(starts, dtype=np.float64).reshape(2, 2), np.asarray(goals, dtype=np.float64).reshape(2, 2))
    out = [sim.positions[0].copy()]
    for a in np.asarray(actions, dtype=np.float64).reshape(-1, 2, 2):
        sim.step(a)
        out.append(sim.positions[0].copy())
    return np.asarray(out)
