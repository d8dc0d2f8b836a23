"""The fast learner's masked policy as a sampler of the MaxEnt IRL estimators (docs/irl.md): rollouts
on fixed problems with the exact probability of each action sequence. The RL-IRL loop
(:mod:`narrowpass.pipelines.rl_irl_loop`) draws them each round and offers them to the expert with planner draws.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from narrowpass.maps.grid import OccupancyGrid
from narrowpass.rl.frame_stack import FrameStack
from narrowpass.rl.masked_policy import MaskedPolicy, MaskedPolicyController
from narrowpass.world.actions import valid_action_mask
from narrowpass.world.geodesic import guidance_geodesic
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig, TwoRobotSim


class MaskedPolicyRollouts:
    """Rollouts of the fast learner's masked policy (:class:`~narrowpass.rl.masked_policy.MaskedPolicy`)
    on fixed problems, each with the exact probability of its action sequence.

    Each running robot draws its action from ``pi(a | o, M)`` on its own observation ``o`` (with
    the guidance input when the policy takes it) and its own valid-action mask ``M``, the
    distribution the fast learner trains and the ``policy`` planner executes; a robot at its goal
    is parked (absorbing). ``log_q`` is ``sum_t sum_i log pi(a_t^i | o_t^i, M_t^i)`` over the
    running robots' steps: a probability (a density relative to counting measure on the action
    lattice), not a density relative to Lebesgue measure on velocities as the trackers' are. Draws come from ``rng``, so
    rollouts are reproducible by seed. A policy with memory (``frames > 1``) gets each robot's own last views
    (:class:`~narrowpass.rl.frame_stack.FrameStack`, started afresh with each rollout), as in the policy planner.
    """

    def __init__(self, policy: MaskedPolicy, config: SimConfig) -> None:
        self.controller = MaskedPolicyController(policy)
        self.policy_config = policy.config
        self.config = replace(config, view_pixels=policy.config.view_pixels)

    def sample(self, grid: OccupancyGrid, starts: np.ndarray, goals: np.ndarray, n: int, horizon: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` rollouts for each problem ``starts``/``goals`` ``(P, 2, 2)``, problem-major: positions
        ``(P n, T + 1, 2, 2)`` (padded with the last state after both arrive), ``log_q (P n,)`` and
        whether both robots reached their goals ``(P n,)``."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 2, 2)
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2, 2)
        chunk = self.CHUNK
        if self.policy_config.guidance:  # one distance field per goal, two goals a problem, within the cache
            geodesic = guidance_geodesic(CollisionModel(grid, self.config.robot_size, self.config.margin),
                                      self.policy_config.guidance_field)
            chunk = min(chunk, max(1, geodesic.CAPACITY // 2))
        parts = [self._sample(grid, starts[i:i + chunk], goals[i:i + chunk], n, horizon, rng)
                 for i in range(0, len(starts), chunk)]
        return tuple(np.concatenate(x) for x in zip(*parts))

    CHUNK = 64  # problems rolled out together (fewer where the guidance's cache holds fewer goals)

    def _sample(self, grid: OccupancyGrid, starts: np.ndarray, goals: np.ndarray, n: int, horizon: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg = replace(self.config, absorbing_goal=True, collision="block", max_steps=horizon + 1)
        m = len(starts) * n
        sim = TwoRobotSim(grid, cfg, num_envs=m)
        sim.reset(np.repeat(starts, n, axis=0), np.repeat(goals, n, axis=0))
        guided = self.policy_config.guidance
        geodesic = guidance_geodesic(sim.collision_model, self.policy_config.guidance_field) if guided else None
        actions = self.policy_config.actions
        positions = np.empty((m, horizon + 1, 2, 2))
        positions[:, 0] = sim.positions
        log_q = np.zeros(m)
        images = np.empty((m, 2, 4, cfg.view_pixels, cfg.view_pixels), np.uint8)
        goal3 = np.empty((m, 2, 3), np.float32)
        goal = np.empty((m, 2, 5 if guided else 3), np.float32)
        frames = self.policy_config.frames
        stack = FrameStack(2 * m, frames, images.shape[2:]) if frames > 1 else None
        for t in range(horizon):
            active = sim.active.copy()
            if active.any():
                sim.observe(images, goal3)
                views = images
                if stack is not None:  # each robot's own last views, newest first (rl/frame_stack.py)
                    views = stack.push(images.reshape(2 * m, *images.shape[2:])).reshape(m, 2, -1, *images.shape[3:])
                goal[..., :3] = goal3
                if guided:
                    goal[..., 3:] = geodesic.guide(sim.positions.reshape(-1, 2), sim.goals.reshape(-1, 2)).reshape(m, 2, 2)
                mask = valid_action_mask(sim.collision_model, sim.positions, active, actions, cfg.step_length,
                                         self.policy_config.mask_rule)
                index, lp = self.controller.act(views, goal, mask, rng)
                log_q += np.where(active, lp, 0.0).sum(axis=1)
                sim.step(actions.velocities[index] * cfg.vmax)
            positions[:, t + 1] = sim.positions
        reached = (np.linalg.norm(positions[:, -1] - np.repeat(goals, n, axis=0), axis=-1) <= cfg.goal_tolerance).all(-1)
        return positions, log_q, reached
