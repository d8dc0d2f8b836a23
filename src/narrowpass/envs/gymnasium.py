"""Gymnasium env ``narrowpass/NarrowPass-v0``: one policy controls both robots (joint action).

``import narrowpass`` registers it (:mod:`narrowpass.envs.registration`) without importing this module."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from narrowpass.core.errors import InvalidActionError
from narrowpass.envs.world import World, check_render_mode
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.scenarios import Scenario
from narrowpass.world.sim import NUM_CHANNELS, SimConfig, TwoRobotSim

__all__ = ["NarrowPassEnv"]


class NarrowPassEnv(gymnasium.Env):
    """Both robots as one agent: the joint version of :class:`~narrowpass.envs.pettingzoo.NarrowPassParallelEnv`.

    Action space
        ``Box(-vmax, vmax, (4,), float32)``: ``(vx0, vy0, vx1, vy1)`` in m/s. Clipping, NaN errors
        and collision handling as in :mod:`narrowpass.world.sim`. A parked robot's part is ignored.
    Observation space
        ``Dict(image=Box(0, 255, (8, P, P), uint8), goal=Box((6,), float32))``: robot 0's four
        channels (each robot's view is centred on itself) then robot 1's, ``P = config.view_pixels``
        (100: 0 or 255; 50 or 25: occupied fractions x 255, :mod:`narrowpass.world.sim`); ``goal`` is
        each robot's unit goal vector and distance.
    Reward
        The sum of both robots' hand-written rewards (``info["rewards"]`` has them apart).
    Start state
        Sampled from the scenario by ``reset(seed=...)``; or ``options={"starts", "goals"}``.
    Termination and truncation
        Terminated when neither robot is running any more through termination (both parked at
        their goals, or a collision in ``terminate`` mode); truncated at ``max_steps``.
    Info
        ``collisions`` (per robot), ``at_goal``, ``positions``, ``rewards``, ``step``.

    Parameters are those of the PettingZoo env: ``map``, ``scenario``, ``config``, ``render_mode``
    (``None`` or ``"rgb_array"``), ``map_kwargs``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, map: str | Path | OccupancyGrid | NarrowPassageSpec = "narrow_passage",
                 scenario: str | Scenario = "swap", config: SimConfig | None = None,
                 render_mode: str | None = None, map_kwargs: dict[str, Any] | None = None) -> None:
        self.world = World(map, scenario, config, map_kwargs)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        cfg = self.world.config
        p = cfg.view_pixels
        lo = np.tile(np.array([-1.0, -1.0, 0.0], dtype=np.float32), 2)
        hi = np.tile(np.array([1.0, 1.0, self.world.max_distance], dtype=np.float32), 2)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (2 * NUM_CHANNELS, p, p), dtype=np.uint8),
            "goal": spaces.Box(lo, hi, dtype=np.float32),
        })
        self.action_space = spaces.Box(-cfg.vmax, cfg.vmax, (4,), dtype=np.float32)
        self._done = np.zeros(2, dtype=bool)

    @property
    def sim(self) -> TwoRobotSim:
        return self.world.sim

    def _obs(self) -> dict[str, np.ndarray]:
        images, goal = self.world.sim.observe()
        return {"image": images[0].reshape(2 * NUM_CHANNELS, *images.shape[-2:]), "goal": goal[0].reshape(6)}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        self.world.reset(self.np_random, options)
        self._terminated = ~self.world.sim.active[0].copy()
        s = self.world.sim
        return self._obs(), {"positions": s.positions[0].copy(), "goals": s.goals[0].copy()}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise InvalidActionError(f"action must have shape (4,) = (vx0, vy0, vx1, vy1), got {a.shape}")
        outcome = self.world.sim.step(a.reshape(1, 2, 2))
        self.world.record()
        self._terminated |= outcome.terminated[0]
        truncated = bool(outcome.truncated[0].any())
        terminated = bool(self._terminated.all())
        info = {
            "collisions": [self.world.step_info(outcome, i)["collision"] for i in range(2)],
            "at_goal": outcome.reached[0].copy(),
            "positions": self.world.sim.positions[0].copy(),
            "rewards": outcome.rewards[0].copy(),
            "step": int(self.world.sim.steps[0]),
        }
        return self._obs(), float(outcome.rewards[0].sum()), terminated, truncated and not terminated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self.world.frame()
