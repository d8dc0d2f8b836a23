"""Reward wrappers for :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv`: swap in a learned reward
(the IRL reward network) or the expert's true cost, keeping the simulator's own reward in
``info["env_reward"]`` for logging.

A reward function maps the worlds' step ``(previous_positions, positions, goals)``, each
``(W, 2, 2)``, to per-robot rewards ``(W, 2)``:

- :class:`LearnedReward`: ``r_i = g_theta(f_i(s_t, s_{t+1}))`` of the IRL reward network, the same
  per-robot term that :func:`narrowpass.irl.maxent.trajectory_reward` sums (a robot parked while
  the other still moves keeps receiving its parked-state term; the episode ends when both have
  arrived, where the IRL model's absorbing goal earns nothing);
- :class:`TrueCostReward`: ``r_i = -(step length + state penalties)`` of :class:`ExpertCost`.

Optional ``goal_bonus`` adds a reward on the step a robot arrives (a shaping aid for the
learned reward, off by default).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from narrowpass.demos.expert import ExpertCost
from narrowpass.geometry import CollisionModel
from narrowpass.sim import SimConfig


class LearnedReward:
    """Per-robot rewards of an IRL reward network ``g_theta`` (see :func:`narrowpass.irl.maxent.load_reward`).

    The IRL model sums ``g`` over the steps before both robots have arrived (the absorbing goal
    earns nothing, :func:`narrowpass.irl.maxent.live_steps`), and an RL episode ends when both
    have arrived, so an episode's return is exactly the IRL return ``R_theta`` of its trajectory.
    """

    def __init__(self, net, model: CollisionModel, config: SimConfig, safety_radius: float):
        self.net, self.model, self.config, self.safety_radius = net, model, config, safety_radius

    def __call__(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        from narrowpass.irl.maxent import step_rewards

        return step_rewards(self.net, self.model, self.config, self.safety_radius, previous, positions, goals)


class TrueCostReward:
    """``-c*`` per robot and step (the expert's known cost), for the 'PPO on the true cost' baseline."""

    def __init__(self, cost: ExpertCost, model: CollisionModel):
        self.cost, self.model = cost, model

    def __call__(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        w = len(positions)
        traj = np.stack([previous.reshape(w, 4), positions.reshape(w, 4)], axis=1)
        length = np.linalg.norm(positions - previous, axis=-1)
        return -(length + self.cost.per_robot_state_costs(self.model, traj[:, 1]))


def world_steps(infos: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(previous_positions, positions, goals)``, each ``(W, 2, 2)``, of the worlds behind the slot ``infos``."""
    worlds = range(len(infos) // 2)
    return tuple(np.stack([infos[2 * w][key] for w in worlds]) for key in ("previous_positions", "positions", "goals"))


class RewardSwapVecEnv(VecEnvWrapper):
    """Replace the slots' rewards by ``reward_fn`` of their world's step (module docstring)."""

    def __init__(self, venv, reward_fn, goal_bonus: float = 0.0):
        super().__init__(venv)
        self.reward_fn = reward_fn
        self.goal_bonus = float(goal_bonus)
        self.goal_tolerance = venv.get_attr("sim")[0].config.goal_tolerance

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, env_rewards, dones, infos = self.venv.step_wait()
        prev, pos, goals = world_steps(infos)
        r = self.reward_fn(prev, pos, goals).reshape(-1)
        if self.goal_bonus:
            tol = self.goal_tolerance
            arrived = (np.linalg.norm(pos - goals, axis=-1) <= tol) & (np.linalg.norm(prev - goals, axis=-1) > tol)
            r = r + self.goal_bonus * arrived.reshape(-1)
        for k, info in enumerate(infos):
            info["env_reward"] = float(env_rewards[k])
        return obs, r.astype(np.float32), dones, infos


class GeodesicDistance:
    """Shortest free-space distance (m) from positions to a goal for one robot, on the 8-neighbour
    lattice of :class:`~narrowpass.planning.lattice.SearchLattice` (cached per goal).

    A position is looked up through its nearest free lattice node (plus the straight offset), or
    through :meth:`SearchLattice.attach` when that node is not free; ``inf`` when disconnected.
    """

    def __init__(self, model: CollisionModel, step: float = 0.1):
        from narrowpass.planning.lattice import SearchLattice

        self.lattice = SearchLattice(model, step)
        self._fields: dict[tuple[float, float], np.ndarray] = {}

    def field(self, goal: np.ndarray) -> np.ndarray:
        key = (round(float(goal[0]), 9), round(float(goal[1]), 9))
        if key not in self._fields:
            if len(self._fields) > 256:
                self._fields.clear()
            self._fields[key] = self.lattice.distances_to(np.asarray(goal, dtype=np.float64))
        return self._fields[key]

    def __call__(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N,)`` distances of ``positions (N, 2)`` to their ``goals (N, 2)``."""
        lat = self.lattice
        ny, nx = lat.shape
        out = np.empty(len(positions))
        for k, (p, g) in enumerate(zip(positions, goals)):
            dist = self.field(g)
            i = min(max(int(round((p[1] - lat.y0) / lat.step)), 0), ny - 1)
            j = min(max(int(round((p[0] - lat.x0) / lat.step)), 0), nx - 1)
            node = i * nx + j
            if lat.free[node] and np.isfinite(dist[node]):
                out[k] = dist[node] + float(np.linalg.norm(lat.positions[node] - p))
            else:
                ids, d = lat.attach(p)
                out[k] = float(np.min(dist[ids] + d)) if len(ids) else np.inf
            if np.linalg.norm(p - g) <= 1.5 * lat.step:
                out[k] = min(out[k], float(np.linalg.norm(p - g)))
        return out


class GeodesicShaping(VecEnvWrapper):
    """Add ``weight * (D(s) - D(s'))`` per robot, ``D`` its geodesic distance to its goal: a
    potential-based shaping term (Ng et al. 1999, with potential ``-D``), which leaves the optimal
    policies of the wrapped reward unchanged while telling a robot in a room that the way to a goal
    behind a wall goes through the corridor. Reported as ``info["shaping"]``."""

    def __init__(self, venv, weight: float = 1.0, step: float = 0.1):
        super().__init__(venv)
        sim = venv.get_attr("sim")[0]
        self.distance = GeodesicDistance(CollisionModel(sim.grid, sim.config.robot_size, sim.config.margin), step)
        self.weight = float(weight)

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        prev, pos, goals = (a.reshape(-1, 2) for a in world_steps(infos))
        shaping = self.weight * (self.distance(prev, goals) - self.distance(pos, goals))
        shaping = np.where(np.isfinite(shaping), shaping, 0.0)
        for k, info in enumerate(infos):
            info["shaping"] = float(shaping[k])
        return obs, (rewards + shaping).astype(np.float32), dones, infos
