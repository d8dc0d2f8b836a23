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
