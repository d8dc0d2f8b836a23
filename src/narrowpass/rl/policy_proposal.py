"""The shared per-robot policy as a proposal of MaxEnt IRL (docs/irl.md, third proposal).

Its rollouts have the exact squashed-Gaussian density of the IRL proposals
(:func:`~narrowpass.irl.proposals.squashed_gaussian_log_density`), and they enter the estimator
as their own stratum (:func:`narrowpass.irl.samples.with_samples`), so no cross densities are
needed. The RL-IRL loop (:mod:`narrowpass.rl.loop`) draws them each round.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from narrowpass.irl.proposals import TrajectorySamples, squashed_gaussian_log_density
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.rl.masked_policy import MaskedPolicy
from narrowpass.rl.policy import SquashedGaussianPolicy, observation_tensors, uses_proprioception
from narrowpass.sim import SimConfig, TwoRobotSim


class PolicyProposal:
    """The shared per-robot policy (:class:`~narrowpass.rl.policy.SquashedGaussianPolicy`) as a
    proposal (docs/irl.md, third proposal): each running robot draws ``u ~ N(mu(o), sigma(o)^2)`` on
    its own observation ``o`` and acts ``a = vmax tanh(u)``, so the joint density of a sequence is
    the product of both robots' :func:`squashed_gaussian_log_density` over their running steps.
    The Gaussian noise comes from ``rng``, so samples are reproducible by seed.

    A rollout of a half-trained policy need not reach the goals; with the fixed horizon and the
    absorbing goal it is still a valid (low-reward) sample of the same space.
    """

    def __init__(self, policy: SquashedGaussianPolicy, config: SimConfig) -> None:
        self.policy = policy
        self.config = config

    def sample(self, grid: OccupancyGrid, starts: np.ndarray, goals: np.ndarray, n: int, horizon: int,
               rng: np.random.Generator) -> TrajectorySamples:
        """``n`` rollouts for each of the problems ``starts``/``goals`` ``(P, 2, 2)``, stacked problem-major (``P * n``)."""
        cfg = replace(self.config, absorbing_goal=True, collision="block", max_steps=horizon + 1)
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 2, 2)
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2, 2)
        m = len(starts) * n
        sim = TwoRobotSim(grid, cfg, num_envs=m)
        sim.reset(np.repeat(starts, n, axis=0), np.repeat(goals, n, axis=0))
        positions = np.empty((m, horizon + 1, 2, 2))
        positions[:, 0] = sim.positions
        u_all = np.zeros((m, horizon, 2, 2))
        active = np.zeros((m, horizon, 2), dtype=bool)
        log_q = np.zeros(m)
        images = np.empty((m, 2, 4, cfg.view_pixels, cfg.view_pixels), np.uint8)
        goal_vec = np.empty((m, 2, 3), np.float32)
        proprioception = uses_proprioception(self.policy)
        for t in range(horizon):
            active[:, t] = sim.active
            if sim.active.any():
                sim.observe(images, goal_vec)
                run = np.flatnonzero(sim.active.reshape(-1))  # running robot slots 2 w + i
                obs = observation_tensors(images.reshape(2 * m, *images.shape[2:])[run], goal_vec.reshape(2 * m, 3)[run],
                                          sim.motion.reshape(2 * m, 3)[run] if proprioception else None)
                with torch.no_grad():
                    gauss = self.policy.get_distribution(obs).distribution
                    mu, sigma = gauss.mean.numpy().astype(np.float64), gauss.stddev.numpy().astype(np.float64)
                u = mu + sigma * rng.normal(size=mu.shape)
                u_flat = np.zeros((2 * m, 2))
                u_flat[run] = u
                lp = squashed_gaussian_log_density(u, mu, sigma, cfg.vmax).sum(axis=-1)
                np.add.at(log_q, run // 2, lp)
                u_all[:, t] = u_flat.reshape(m, 2, 2)
                sim.step(cfg.vmax * np.tanh(u_all[:, t]))
            positions[:, t + 1] = sim.positions
        return TrajectorySamples(positions, u_all, active, np.full(m, -1), log_q)


class MaskedPolicyRollouts:
    """Rollouts of the fast learner's masked policy (:class:`~narrowpass.rl.masked_policy.MaskedPolicy`)
    on fixed problems, each with the exact probability of its action sequence.

    Each running robot draws its action from ``pi(a | o, M)`` on its own observation ``o`` (with
    the guidance input when the policy takes it) and its own valid-action mask ``M``, the
    distribution the fast learner trains and the ``policy`` planner executes; a robot at its goal
    is parked (absorbing). ``log_q`` is ``sum_t sum_i log pi(a_t^i | o_t^i, M_t^i)`` over the
    running robots' steps: a probability (a density relative to counting measure on the action
    lattice), not a density relative to Lebesgue measure on velocities as the squashed-Gaussian
    policy's (:class:`PolicyProposal`) and the trackers' are. Draws come from ``rng``, so
    rollouts are reproducible by seed.
    """

    def __init__(self, policy: MaskedPolicy, config: SimConfig) -> None:
        from narrowpass.rl.masked_policy import MaskedPolicyController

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
            from narrowpass.geodesic import guidance_distance
            from narrowpass.geometry import CollisionModel

            geodesic = guidance_distance(CollisionModel(grid, self.config.robot_size, self.config.margin))
            chunk = min(chunk, max(1, geodesic.CAPACITY // 2))
        parts = [self._sample(grid, starts[i:i + chunk], goals[i:i + chunk], n, horizon, rng)
                 for i in range(0, len(starts), chunk)]
        return tuple(np.concatenate(x) for x in zip(*parts))

    CHUNK = 64  # problems rolled out together (fewer where the guidance's cache holds fewer goals)

    def _sample(self, grid: OccupancyGrid, starts: np.ndarray, goals: np.ndarray, n: int, horizon: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from narrowpass.actions import valid_action_mask
        from narrowpass.geodesic import guidance_distance

        cfg = replace(self.config, absorbing_goal=True, collision="block", max_steps=horizon + 1)
        m = len(starts) * n
        sim = TwoRobotSim(grid, cfg, num_envs=m)
        sim.reset(np.repeat(starts, n, axis=0), np.repeat(goals, n, axis=0))
        guided = self.policy_config.guidance
        geodesic = guidance_distance(sim.collision_model) if guided else None
        actions = self.policy_config.actions
        positions = np.empty((m, horizon + 1, 2, 2))
        positions[:, 0] = sim.positions
        log_q = np.zeros(m)
        images = np.empty((m, 2, 4, cfg.view_pixels, cfg.view_pixels), np.uint8)
        goal3 = np.empty((m, 2, 3), np.float32)
        goal = np.empty((m, 2, 5 if guided else 3), np.float32)
        for t in range(horizon):
            active = sim.active.copy()
            if active.any():
                sim.observe(images, goal3)
                goal[..., :3] = goal3
                if guided:
                    goal[..., 3:] = geodesic.guide(sim.positions.reshape(-1, 2), sim.goals.reshape(-1, 2)).reshape(m, 2, 2)
                mask = valid_action_mask(sim.collision_model, sim.positions, active, actions, cfg.step_length,
                                         self.policy_config.mask_rule)
                index, lp = self.controller.act(images, goal, mask, rng)
                log_q += np.where(active, lp, 0.0).sum(axis=1)
                sim.step(actions.velocities[index] * cfg.vmax)
            positions[:, t + 1] = sim.positions
        reached = (np.linalg.norm(positions[:, -1] - np.repeat(goals, n, axis=0), axis=-1) <= cfg.goal_tolerance).all(-1)
        return positions, log_q, reached
