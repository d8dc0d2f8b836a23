"""PettingZoo ``ParallelEnv`` over the two-robot simulator (agents ``robot_0`` and ``robot_1``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from narrowpass.envs.world import World, check_render_mode, robot_observation_space
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.scenarios import Scenario
from narrowpass.world.sim import SimConfig, TwoRobotSim

AGENTS = ("robot_0", "robot_1")


class NarrowPassParallelEnv(ParallelEnv):
    """Two square robots on an occupancy grid; each acts on its own observation.

    Agents
        ``robot_0`` and ``robot_1``. An agent leaves ``env.agents`` when it terminates (reaches its
        goal in the default absorbing mode, or any collision with ``collision="terminate"``) or is
        truncated; a robot that has left stays parked in the world, still an obstacle.
    Action space (per agent)
        ``Box(-vmax, vmax, (2,), float32)``: velocity ``(vx, vy)`` in m/s, applied for ``dt``.
        Out-of-range values are clipped (``SimConfig.action_bounds="clip"``) or rejected
        (``"error"``); NaN raises :class:`~narrowpass.core.errors.InvalidActionError`.
    Observation space (per agent)
        ``Dict(image=Box(0, 255, (4, P, P), uint8), goal=Box((3,), float32))`` - see
        :mod:`narrowpass.world.sim`: channels obstacles / other robot / own goal / other goal over a
        6 m x 6 m view centred on the robot (row 0 at the bottom). ``P = config.view_pixels``:
        100 (default), values 0 or 255 (a standard image for Stable-Baselines3); 50 or 25, the
        same view area-averaged, each pixel's occupied fraction x 255 as uint8 (the exact
        definition is in :mod:`narrowpass.world.sim`); ``goal`` = unit vector to the goal and distance in metres;
        with ``guidance=True``
        ``goal`` is ``(5,)``: the robot's own guidance direction appended
        (:meth:`narrowpass.world.geodesic.GeodesicDistance.guide`, what a guided policy such as the
        shipped one takes).
    Reward (per agent)
        ``progress * (distance reduced) - time_penalty - collision_penalty * [collided]
        + goal_bonus * [reached]`` (:class:`~narrowpass.world.sim.RewardConfig`).
    Start state
        Sampled by ``reset(seed=...)`` from the scenario: ``swap`` (robot 0 from left to right,
        robot 1 the reverse), ``follow`` (both left to right), or ``random``; collision-free, not
        overlapping, seeded. ``reset(options={"starts": (2, 2), "goals": (2, 2)})`` sets them.
    Termination and truncation
        Terminated on reaching the goal (absorbing) or on collision in ``terminate`` mode;
        truncated after ``max_steps`` (400) steps.
    Info (per agent)
        ``collision`` (None, ``"obstacle"``, ``"wall"`` or ``"robot"``), ``at_goal``, ``position``,
        ``distance_to_goal``, ``env_reward``, ``step``.

    Parameters
    ----------
    map:
        ``"narrow_passage"`` (default), a map file (ROS ``.yaml``, MovingAI ``.map``, image,
        ``.npy``; pass ``map_kwargs`` such as ``cell_size``), an :class:`OccupancyGrid` or a
        :class:`NarrowPassageSpec`.
    scenario:
        ``"swap"`` (default), ``"follow"``, ``"random"`` or a :class:`~narrowpass.world.scenarios.Scenario`.
    config:
        :class:`~narrowpass.world.sim.SimConfig` (robot size, dt, limits, collision mode, view...).
    render_mode:
        ``None`` or ``"rgb_array"`` (``render()`` returns an ``(H, W, 3) uint8`` frame).
    guidance:
        append each robot's own guidance direction to its ``goal`` (the map's guidance lattice is
        built here, once per map).
    guidance_field:
        the field that direction follows, ``"shrunk"`` or ``"real"``
        (:func:`~narrowpass.world.geodesic.guidance_geodesic`; a policy's ``MaskedPolicyConfig.guidance_field``).
    """

    metadata = {"render_modes": ["rgb_array"], "name": "narrowpass_v0", "render_fps": 10, "is_parallelizable": True}

    def __init__(self, map: str | Path | OccupancyGrid | NarrowPassageSpec = "narrow_passage",
                 scenario: str | Scenario = "swap", config: SimConfig | None = None,
                 render_mode: str | None = None, map_kwargs: dict[str, Any] | None = None,
                 guidance: bool = False, guidance_field: str = "shrunk") -> None:
        self.world = World(map, scenario, config, map_kwargs, guidance, guidance_field=guidance_field)
        self.guidance = self.world.guidance
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        cfg = self.world.config
        obs_space = robot_observation_space(cfg, self.world.max_distance, self.guidance)
        self.observation_spaces = {a: obs_space for a in AGENTS}
        act_space = spaces.Box(-cfg.vmax, cfg.vmax, (2,), dtype=np.float32)
        self.action_spaces = {a: act_space for a in AGENTS}
        self._rng = np.random.default_rng()
        self.last_observations: dict[str, dict[str, np.ndarray]] = {}

    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    @property
    def sim(self) -> TwoRobotSim:
        """The underlying :class:`~narrowpass.world.sim.TwoRobotSim` (one world)."""
        return self.world.sim

    def _observations(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        images, goal = self.world.observe()
        return {a: {"image": images[i], "goal": goal[i]} for i, a in enumerate(AGENTS) if a in agents}

    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.world.reset(self._rng, options)
        active = self.world.sim.active[0]
        self.agents = [a for i, a in enumerate(AGENTS) if active[i]]
        infos = {a: {"position": self.world.sim.positions[0, i].copy(), "goal": self.world.sim.goals[0, i].copy()}
                 for i, a in enumerate(AGENTS) if a in self.agents}
        self.last_observations = self._observations(self.agents)
        return self.last_observations, infos

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, float],
                                                            dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        unknown = set(actions) - set(AGENTS)
        if unknown:
            raise KeyError(f"unknown agents in actions: {sorted(unknown)}; agents are {list(AGENTS)}")
        a = np.zeros((1, 2, 2))
        for i, agent in enumerate(AGENTS):
            if agent in self.agents and agent in actions:
                a[0, i] = np.asarray(actions[agent], dtype=np.float64).reshape(2)
        outcome = self.world.sim.step(a)
        self.world.record()
        live = list(self.agents)
        obs = self._observations(live)
        idx = {a: i for i, a in enumerate(AGENTS)}
        rewards = {a: float(outcome.rewards[0, idx[a]]) for a in live}
        terminations = {a: bool(outcome.terminated[0, idx[a]]) for a in live}
        truncations = {a: bool(outcome.truncated[0, idx[a]]) for a in live}
        infos = {a: self.world.step_info(outcome, idx[a]) for a in live}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        self.last_observations = obs
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state ``float32 (8,)``: both positions then both goals (for centralized critics)."""
        s = self.world.sim
        return np.concatenate([s.positions[0].ravel(), s.goals[0].ravel()]).astype(np.float32)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self.world.frame()

    def close(self) -> None:
        pass


def parallel_env(**kwargs: Any) -> NarrowPassParallelEnv:
    """PettingZoo-style constructor: ``narrowpass.envs.pettingzoo.parallel_env(scenario="swap")``."""
    return NarrowPassParallelEnv(**kwargs)
