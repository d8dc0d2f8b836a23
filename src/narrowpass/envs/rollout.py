"""Simple decentralized controllers and an episode runner over the PettingZoo env."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from narrowpass.envs.pettingzoo import AGENTS, NarrowPassParallelEnv


class RobotPolicy(Protocol):
    """Maps one robot's observation to its velocity action ``(2,)``."""

    def __call__(self, observation: dict[str, np.ndarray]) -> np.ndarray: ...


class RandomPolicy:
    """Uniform random velocities in ``[-vmax, vmax]`` per axis, from a seeded generator."""

    def __init__(self, vmax: float, seed: int | None = None) -> None:
        self.vmax = vmax
        self.rng = np.random.default_rng(seed)

    def __call__(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return self.rng.uniform(-self.vmax, self.vmax, size=2)


class GreedyPolicy:
    """Straight at the goal at full speed (per-axis clipped); ignores obstacles and the other robot."""

    def __init__(self, vmax: float, dt: float) -> None:
        self.vmax = vmax
        self.dt = dt

    def __call__(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        g = np.asarray(observation["goal"], dtype=np.float64)
        return np.clip(g[:2] * g[2] / self.dt, -self.vmax, self.vmax)


@dataclass
class Episode:
    """One recorded episode: ``positions (T + 1, 2, 2)``, ``actions (T, 2, 2)``, per-step rewards."""

    starts: np.ndarray
    goals: np.ndarray
    positions: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    collisions: list[list[str | None]]
    reached: np.ndarray  # (2,) bool: robot i ended at its goal
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def path_lengths(self) -> np.ndarray:
        return np.linalg.norm(np.diff(self.positions, axis=0), axis=-1).sum(axis=0)

    @property
    def collision_count(self) -> int:
        return sum(c is not None for step in self.collisions for c in step)


def _record(env: NarrowPassParallelEnv, joint_action: Callable[[dict, int], np.ndarray | None],
            record_frames: bool) -> Episode:
    """Step ``env`` (already reset) with ``joint_action(observations, k) -> (2, 2)`` until it ends
    or the callable returns ``None``; record everything."""
    sim = env.sim
    obs = env.last_observations
    starts, goals = sim.positions[0].copy(), sim.goals[0].copy()
    positions, actions, rewards, collisions = [starts.copy()], [], [], []
    frames = [env.world.frame()] if record_frames else []
    k = 0
    while env.agents:
        joint = joint_action(obs, k)
        if joint is None:
            break
        obs, rew, _, _, infos = env.step({a: joint[i] for i, a in enumerate(AGENTS) if a in env.agents})
        positions.append(sim.positions[0].copy())
        actions.append(joint)
        rewards.append([rew.get(a, 0.0) for a in AGENTS])
        collisions.append([infos[a]["collision"] if a in infos else None for a in AGENTS])
        if record_frames:
            frames.append(env.world.frame())
        k += 1
    reached = np.linalg.norm(sim.positions[0] - goals, axis=1) <= sim.config.goal_tolerance
    return Episode(starts, goals, np.asarray(positions), np.asarray(actions).reshape(-1, 2, 2),
                   np.asarray(rewards).reshape(-1, 2), collisions, reached, frames)


def run_episode(env: NarrowPassParallelEnv, policies: dict[str, RobotPolicy] | RobotPolicy, seed: int | None = None,
                record_frames: bool = False) -> Episode:
    """Run one episode; ``policies`` is one shared policy or one per agent (each on its own observation)."""
    if not isinstance(policies, dict):
        policies = {a: policies for a in AGENTS}
    env.reset(seed=seed)

    def joint_action(obs: dict, k: int) -> np.ndarray:
        joint = np.zeros((2, 2))
        for i, a in enumerate(AGENTS):
            if a in obs and a in env.agents:
                joint[i] = policies[a](obs[a])
        return joint

    return _record(env, joint_action, record_frames)


def execute_joint_path(env: NarrowPassParallelEnv, steps: np.ndarray, goals: np.ndarray,
                       record_frames: bool = False) -> Episode:
    """Drive both robots along a time-parameterized joint path ``steps (K, 4)`` in ``env``.

    Each step's action is the displacement divided by ``dt`` (within the velocity limit when
    ``steps`` comes from :func:`narrowpass.planning.time_parameterize`). The episode is reset to
    ``steps[0]`` and ``goals``; it ends when the env ends it or the steps run out.
    """
    steps = np.asarray(steps, dtype=np.float64)
    dt = env.sim.config.dt
    env.reset(options={"starts": steps[0].reshape(2, 2), "goals": np.asarray(goals).reshape(2, 2)})

    def joint_action(obs: dict, k: int) -> np.ndarray | None:
        if k + 1 >= len(steps):
            return None
        return ((steps[k + 1] - env.sim.positions[0].reshape(4)) / dt).reshape(2, 2)

    return _record(env, joint_action, record_frames)
