"""Gymnasium env ``narrowpass/NarrowPass-v0``: one policy controls both robots (joint action).

``import narrowpass`` registers it (:mod:`narrowpass.envs.registration`) without importing this module."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from narrowpass.core.errors import InvalidActionError
from narrowpass.envs.world import MASK_RULE, World, check_render_mode, robot_observation_space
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
        ``Dict(image=Box(0, 255, (8, P, P), uint8), goal=Box((6,), float32))``: robot 0's
        PettingZoo observation, then robot 1's. ``image`` is robot 0's four channels (obstacles,
        other robot, own goal, other goal, over the 6 m view centred on that robot) then robot 1's;
        ``P = config.view_pixels`` (100: 0 or 255; 50 or 25: occupied fractions x 255,
        :mod:`narrowpass.world.sim`). ``goal`` is robot 0's ``(ux, uy, d)`` (unit vector to its goal,
        distance in metres) then robot 1's. With ``guidance=True`` it is ``(10,)``: each robot's
        ``(ux, uy, d, gx, gy)``, its own guidance direction appended
        (:meth:`narrowpass.world.geodesic.GeodesicDistance.guide`), as the PettingZoo env's
        ``guidance`` gives it and as the shipped policy takes it. ``image.reshape(2, 4, P, P)`` and
        ``goal.reshape(2, -1)`` are the two robots' own observations.
    Reward
        The sum of both robots' hand-written rewards (``info["rewards"]`` has them apart).
    Start state
        Sampled from the scenario by ``reset(seed=...)``; or ``options={"starts", "goals"}``
        (``(2, 2)`` each, metres).
    Termination and truncation
        Terminated when neither robot is running any more through termination (both parked at
        their goals, or a collision in ``terminate`` mode); truncated at ``max_steps``.
    Info (the same keys after ``reset`` and every ``step``, all arrays, so that recorders such as
    Minari's store them)
        ``positions`` float64 (2, 2) and ``goals`` float64 (2, 2), metres, world frame;
        ``at_goal`` bool (2,); ``rewards`` float64 (2,), each robot's reward of the step (0 after
        reset); ``collisions`` int8 (2,), each robot's refused move of the step as a code
        (``narrowpass.world.sim.COLLISION_NAMES[code]``: None, ``"obstacle"``, ``"wall"``,
        ``"robot"``); ``step``; ``action_mask`` bool (2, 25), each robot's own valid moves
        among the 25 velocities ``narrowpass.envs.world.MASK_ACTIONS.velocities * vmax`` under the
        rule ``mask_rule`` (:func:`narrowpass.world.actions.valid_action_mask`; default ``"any"``;
        the shipped policy masks with its own ``MaskedPolicyConfig.mask_rule``, which its ONNX
        file's ``narrowpass.contract`` metadata also records).

    Parameters are those of the PettingZoo env: ``map`` (also an embedded map,
    :func:`narrowpass.envs.world.embedded_map`), ``scenario``, ``config`` (a
    :class:`~narrowpass.world.sim.SimConfig` or the dict of its fields), ``render_mode`` (``None``
    or ``"rgb_array"``), ``map_kwargs``, ``guidance``, ``guidance_field``; and ``mask_rule``, the rule of
    ``info["action_mask"]`` (:data:`narrowpass.world.actions.OTHER_ROBOT`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, map: str | Path | OccupancyGrid | NarrowPassageSpec | Mapping[str, Any] = "narrow_passage",
                 scenario: str | Scenario = "swap", config: SimConfig | Mapping[str, Any] | None = None,
                 render_mode: str | None = None, map_kwargs: dict[str, Any] | None = None,
                 guidance: bool = False, mask_rule: str = MASK_RULE, guidance_field: str = "shrunk") -> None:
        self.world = World(map, scenario, config, map_kwargs, guidance, mask_rule, guidance_field)
        self.guidance = self.world.guidance
        self.render_mode = check_render_mode(render_mode, self.metadata)
        cfg = self.world.config
        robot = robot_observation_space(cfg, self.world.max_distance, self.guidance)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (2 * NUM_CHANNELS, cfg.view_pixels, cfg.view_pixels), dtype=np.uint8),
            "goal": spaces.Box(np.tile(robot["goal"].low, 2), np.tile(robot["goal"].high, 2), dtype=np.float32),
        })
        self.action_space = spaces.Box(-cfg.vmax, cfg.vmax, (4,), dtype=np.float32)
        self._terminated = np.zeros(2, dtype=bool)

    @property
    def sim(self) -> TwoRobotSim:
        return self.world.sim

    def _obs(self) -> dict[str, np.ndarray]:
        images, goal = self.world.observe()
        return {"image": images.reshape(2 * NUM_CHANNELS, *images.shape[-2:]), "goal": goal.reshape(-1)}

    def _info(self, at_goal: np.ndarray, rewards: np.ndarray, collisions: np.ndarray) -> dict[str, Any]:
        s = self.world.sim
        return {
            "positions": s.positions[0].copy(),
            "goals": s.goals[0].copy(),
            "at_goal": np.asarray(at_goal, dtype=bool).copy(),
            "rewards": np.asarray(rewards, dtype=np.float64).copy(),
            "collisions": np.asarray(collisions, dtype=np.int8).copy(),
            "step": int(s.steps[0]),
            "action_mask": self.world.action_mask(),
        }

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        self.world.reset(self.np_random, options)
        self._terminated = ~self.world.sim.active[0].copy()
        s = self.world.sim
        at_goal = np.linalg.norm(s.positions[0] - s.goals[0], axis=1) <= self.world.config.goal_tolerance
        return self._obs(), self._info(at_goal, np.zeros(2), np.zeros(2))

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise InvalidActionError(f"action must have shape (4,) = (vx0, vy0, vx1, vy1), got {a.shape}")
        outcome = self.world.sim.step(a.reshape(1, 2, 2))
        self.world.record()
        self._terminated |= outcome.terminated[0]
        truncated = bool(outcome.truncated[0].any())
        terminated = bool(self._terminated.all())
        info = self._info(outcome.reached[0], outcome.rewards[0], outcome.collisions[0])
        return self._obs(), float(outcome.rewards[0].sum()), terminated, truncated and not terminated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self.world.frame()
