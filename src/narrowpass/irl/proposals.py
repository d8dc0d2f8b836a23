"""Sampling distributions with exact densities for the importance-sampled partition function.

The MaxEnt model is a density over each problem's *action sequences* (both robots, every step
while a robot is still running; a robot at its goal is parked, absorbing, and has no action):
``P(a) ∝ exp(R(zeta(a)))`` with the states ``zeta(a)`` given by the simulator (deterministic,
blocked moves included). A proposal therefore only needs the density of the actions it drew.

:class:`PathTrackerMixture` (docs/irl.md, first proposal): ``K`` time-parameterized planner paths
for the same problem; component ``k`` steers each running robot towards the next waypoint
``w_k(n + 1)`` of path ``k`` with a tanh-squashed Gaussian:

``u ~ N(mu_k(s_t), sigma^2 I),  a = vmax tanh(u),
mu_k = atanh(clip((w_k(n_t + 1) - p(t)) / (vmax dt), -0.995, 0.995))``

The waypoint index ``n_t`` is *shared by both robots* and advances only when both are within
``advance_radius`` (per axis, default half a step) of the next waypoint, so the robots keep the path's coordination
(who waits where) even when noise or a blocked move makes one fall behind; a time-indexed target
loses it and deadlocks in the corridor. ``n_t`` is a deterministic function of the past states,
so the density stays exact, and it is recomputed for every component along every trajectory.

so ``log q_k(a | s_t) = sum_axes [log N(u; mu_k, sigma^2) - log(vmax (1 - tanh(u)^2))]`` exactly,
and the mixture ``q = sum_k alpha_k q_k`` of a whole sequence is a log-sum-exp over components of
per-step sums. Samples are goal-reaching by construction (the target stays at the goal) and
cover the passing orders and waiting places of the K paths. Samples keep ``u`` (not ``a``), which
avoids ``atanh`` of saturated actions when another component's density is evaluated.

The third proposal of docs/irl.md, rollouts of the shared PPO policy with the same exact
squashed-Gaussian density, lives with the policy in the RL layer (``PolicyProposal``, which uses
:func:`squashed_gaussian_log_density` and :class:`TrajectorySamples` from here); its samples
enter the estimator as their own stratum (:func:`narrowpass.irl.samples.with_samples`), so no
cross densities are needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import logsumexp

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.sim import SimConfig, TwoRobotSim

_CLIP = 0.995
_LOG_2PI = math.log(2 * math.pi)


@dataclass
class TrajectorySamples:
    """``J`` sampled trajectories of one problem, padded to the horizon."""

    positions: np.ndarray  # (J, T + 1, 2, 2)
    u: np.ndarray  # (J, T, 2, 2) pre-squash actions
    active: np.ndarray  # (J, T, 2) bool: robot running at that step (its action counts)
    component: np.ndarray  # (J,) component drawn from
    log_q: np.ndarray  # (J,) log density of the action sequence under the mixture


def squashed_gaussian_log_density(u: np.ndarray, mu: np.ndarray, sigma: float | np.ndarray, vmax: float) -> np.ndarray:
    """Per-axis ``log N(u; mu, sigma^2) - log(vmax (1 - tanh(u)^2))``: the density of ``a = vmax tanh(u)``."""
    a = np.abs(u)
    jac = np.log(vmax) + 2.0 * (np.log(2.0) - a - np.logaddexp(0.0, -2.0 * a))  # log(vmax (1 - tanh(u)^2)), stable
    z = (u - mu) / sigma
    return -0.5 * z**2 - np.log(sigma) - 0.5 * _LOG_2PI - jac


class PathTrackerMixture:
    """Noisy path-tracking controllers around ``paths`` (each ``(K_k + 1, 4)`` steps), equal weights."""

    def __init__(self, paths: list[np.ndarray], config: SimConfig, sigma: float = 0.3,
                 advance_radius: float | None = None) -> None:
        if not paths:
            raise ConfigError("paths", "a path-tracker mixture needs at least one path")
        if not (sigma > 0 and math.isfinite(sigma)):
            raise ConfigError("sigma", f"must be a positive number, got {sigma!r}")
        self.paths = [np.asarray(p, dtype=np.float64).reshape(-1, 2, 2) for p in paths]
        self.config = config
        self.sigma = float(sigma)
        # Half a step: a trajectory that follows a path exactly aims at the very next waypoint.
        self.advance_radius = float(advance_radius if advance_radius is not None else 0.5 * config.step_length)
        self.log_alpha = np.full(len(paths), -math.log(len(paths)))

    @property
    def num_components(self) -> int:
        return len(self.paths)

    def _advance(self, k: int, index: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Advance the shared waypoint indices ``(J,)`` while both robots are near the next waypoint."""
        path = self.paths[k]
        last = len(path) - 1
        for _ in range(4):  # a few waypoints per step at most
            nxt = path[np.minimum(index + 1, last)]
            near = (np.abs(positions - nxt).max(axis=(-1, -2)) <= self.advance_radius) & (index < last)
            if not near.any():
                break
            index = index + near
        return index

    def _means(self, k: int, positions: np.ndarray) -> np.ndarray:
        """``mu_k (J, T, 2, 2)`` along trajectories ``positions (J, T + 1, 2, 2)``."""
        cfg = self.config
        path = self.paths[k]
        last = len(path) - 1
        j, t1 = positions.shape[:2]
        index = np.zeros(j, dtype=np.int64)
        mu = np.empty((j, t1 - 1, 2, 2))
        for t in range(t1 - 1):
            index = self._advance(k, index, positions[:, t])
            v = (path[np.minimum(index + 1, last)] - positions[:, t]) / (cfg.vmax * cfg.dt)
            mu[:, t] = np.arctanh(np.clip(v, -_CLIP, _CLIP))
        return mu

    def component_log_density(self, positions: np.ndarray, u: np.ndarray, active: np.ndarray) -> np.ndarray:
        """``(J, K)``: log density of each sample's running actions under each component."""
        out = np.empty((u.shape[0], self.num_components))
        for k in range(self.num_components):
            lp = squashed_gaussian_log_density(u, self._means(k, positions), self.sigma, self.config.vmax)
            out[:, k] = (lp.sum(axis=-1) * active).sum(axis=(1, 2))
        return out

    def log_density(self, positions: np.ndarray, u: np.ndarray, active: np.ndarray) -> np.ndarray:
        """``(J,)``: log density of each sample's running actions under the mixture."""
        return logsumexp(self.component_log_density(positions, u, active) + self.log_alpha, axis=1)

    def sample(self, grid: OccupancyGrid, starts: np.ndarray, goals: np.ndarray, n: int, horizon: int,
               rng: np.random.Generator, component: int | None = None) -> TrajectorySamples:
        """Draw ``n`` trajectories of ``horizon`` steps in the simulator (absorbing goals, blocked moves).

        ``component`` draws from that component only (``log_q`` is still the mixture's density).
        """
        cfg = replace(self.config, absorbing_goal=True, collision="block", max_steps=horizon + 1)
        sim = TwoRobotSim(grid, cfg, num_envs=n)
        sim.reset(np.broadcast_to(starts, (n, 2, 2)), np.broadcast_to(goals, (n, 2, 2)))
        if component is None:
            comp = rng.choice(self.num_components, size=n, p=np.exp(self.log_alpha))
        elif 0 <= component < self.num_components:
            comp = np.full(n, component)
        else:
            raise ConfigError("component", f"must be in [0, {self.num_components}), got {component!r}")
        positions = np.empty((n, horizon + 1, 2, 2))
        u_all = np.zeros((n, horizon, 2, 2))
        active = np.zeros((n, horizon, 2), dtype=bool)
        positions[:, 0] = sim.positions
        index = np.zeros(n, dtype=np.int64)
        lasts = np.array([len(p) - 1 for p in self.paths])
        for t in range(horizon):
            active[:, t] = sim.active
            for k in range(self.num_components):
                sel = comp == k
                if sel.any():
                    index[sel] = self._advance(k, index[sel], sim.positions[sel])
            nxt = np.stack([self.paths[c][min(i + 1, lasts[c])] for c, i in zip(comp, index)])
            mu = np.arctanh(np.clip((nxt - sim.positions) / (cfg.vmax * cfg.dt), -_CLIP, _CLIP))
            u = mu + self.sigma * rng.normal(size=mu.shape)
            u_all[:, t] = u
            sim.step(cfg.vmax * np.tanh(u))
            positions[:, t + 1] = sim.positions
        u_all *= active[..., None]  # parked robots have no action
        log_q = self.log_density(positions, u_all, active)
        return TrajectorySamples(positions, u_all, active, comp, log_q)
