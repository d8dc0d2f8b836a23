"""What the PettingZoo and Gymnasium adapters share: seeded problem sampling (maps and scenarios
resolved by :mod:`narrowpass.world.problems`), each robot's observation (with the guidance input
when asked) and valid-action mask, trails and frames, all over one
:class:`~narrowpass.world.sim.TwoRobotSim` (``num_envs=1``).

A map or a simulator configuration can also be given as plain JSON values, so that a Gymnasium
``EnvSpec`` holding them serializes (Minari records it, :mod:`narrowpass.demos.minari_export`): the
configuration as :func:`~narrowpass.world.sim.sim_config_to_dict` writes it, a map by name or as
:func:`embedded_map`'s dict.
"""

from __future__ import annotations

import base64
import binascii
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from narrowpass.core.errors import ConfigError, check_choice
from narrowpass.envs.render import render_rgb
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.actions import OTHER_ROBOT, ActionSet, valid_action_mask
from narrowpass.world.geodesic import guidance_geodesic
from narrowpass.world.problems import resolve_map, resolve_scenario
from narrowpass.world.scenarios import Scenario, sample_problem
from narrowpass.world.sim import COLLISION_NAMES, NUM_CHANNELS, SimConfig, StepOutcome, TwoRobotSim, sim_config_from_dict

MASK_ACTIONS = ActionSet()
"""The velocities ``info["action_mask"]`` is over (``velocities * vmax``, m/s): the 25 of the shipped policy."""
MASK_RULE = "any"
"""What each robot's mask assumes of the other robot's move by default (:data:`narrowpass.world.actions.OTHER_ROBOT`;
an env's ``mask_rule`` chooses another: a policy's own is ``MaskedPolicyConfig.mask_rule``)."""
EMBEDDED_MAP_FIELDS = ("occupied", "shape", "resolution", "origin", "name")


def check_render_mode(render_mode: str | None, metadata: dict[str, Any]) -> str | None:
    """``render_mode`` if the env supports it (``None`` always is), else a ValueError."""
    if render_mode is not None and render_mode not in metadata["render_modes"]:
        raise ValueError(f"render_mode must be None or one of {metadata['render_modes']}, got {render_mode!r}")
    return render_mode


def robot_observation_space(config: SimConfig, max_distance: float, guidance: bool = False) -> spaces.Dict:
    """One robot's observation space: ``image`` uint8 (4, P, P), ``P = config.view_pixels`` (100: values
    0 or 255; 50 or 25: each pixel's occupied fraction x 255, :mod:`narrowpass.world.sim`); ``goal`` float32 (3,);
    with ``guidance``, ``goal`` is (5,): the robot's own guidance direction
    (:meth:`narrowpass.world.geodesic.GeodesicDistance.guide`) appended.

    ``max_distance`` bounds the goal distance (the map's diagonal).
    """
    p = config.view_pixels
    return spaces.Dict({
        "image": spaces.Box(0, 255, (NUM_CHANNELS, p, p), dtype=np.uint8),
        "goal": spaces.Box(np.array([-1.0, -1.0, 0.0] + [-1.0, -1.0] * guidance, dtype=np.float32),
                           np.array([1.0, 1.0, max_distance] + [1.0, 1.0] * guidance, dtype=np.float32), dtype=np.float32),
    })


def embedded_map(grid: OccupancyGrid) -> dict[str, Any]:
    """``grid`` as JSON values that :class:`World` (and so ``gymnasium.make``) accepts as its map:
    the cells bit-packed, zlib-compressed and base64-encoded, with the shape, resolution, origin and name."""
    packed = zlib.compress(np.packbits(grid.occupied).tobytes(), 9)
    return {"occupied": base64.b64encode(packed).decode("ascii"), "shape": list(grid.shape),
            "resolution": grid.resolution, "origin": list(grid.origin), "name": grid.name}


def grid_from_embedded(d: Mapping[str, Any]) -> OccupancyGrid:
    """The grid of :func:`embedded_map`'s dict; anything malformed is a :class:`ConfigError` naming ``map``."""
    missing = [k for k in EMBEDDED_MAP_FIELDS if k not in d]
    if missing or set(d) - set(EMBEDDED_MAP_FIELDS):
        raise ConfigError("map", f"an embedded map has exactly the fields {list(EMBEDDED_MAP_FIELDS)}, got {sorted(d)}")
    try:
        rows, cols = (int(v) for v in d["shape"])
        bits = np.frombuffer(zlib.decompress(base64.b64decode(d["occupied"], validate=True)), dtype=np.uint8)
    except (TypeError, ValueError, binascii.Error, zlib.error) as exc:
        raise ConfigError("map", f"unreadable embedded map: {exc}") from exc
    if rows < 1 or cols < 1 or len(bits) != -(-rows * cols // 8):
        raise ConfigError("map", f"the embedded cells do not fill its shape {rows} x {cols}")
    occupied = np.unpackbits(bits, count=rows * cols).reshape(rows, cols).astype(bool)
    return OccupancyGrid(occupied, d["resolution"], tuple(d["origin"]), name=str(d["name"]))


class World:
    """One two-robot world with seeded resets, each robot's observation and mask, trails and RGB frames.

    ``guidance=True`` appends each robot's own guidance direction to its ``goal`` observation (the
    map's guidance lattice is built here, once per map and robot size), along ``guidance_field``
    (:func:`~narrowpass.world.geodesic.guidance_geodesic`). ``mask_rule`` is the rule of
    :meth:`action_mask` (:data:`narrowpass.world.actions.OTHER_ROBOT`)."""

    def __init__(self, map_: str | Path | OccupancyGrid | NarrowPassageSpec | Mapping[str, Any] = "narrow_passage",
                 scenario: str | Scenario = "swap", config: SimConfig | Mapping[str, Any] | None = None,
                 map_kwargs: dict[str, Any] | None = None, guidance: bool = False, mask_rule: str = MASK_RULE,
                 guidance_field: str = "shrunk") -> None:
        if not isinstance(guidance, bool):
            raise ConfigError("guidance", f"must be True or False, got {guidance!r}")
        check_choice("mask_rule", mask_rule, OTHER_ROBOT)
        self.mask_rule = mask_rule
        if isinstance(config, Mapping):
            config = sim_config_from_dict(config)
        elif config is not None and not isinstance(config, SimConfig):
            raise ConfigError("config", f"must be a SimConfig or a dict of its fields, got {type(config).__name__}")
        if isinstance(map_, Mapping):
            if map_kwargs:
                raise ConfigError(sorted(map_kwargs)[0], "not used by an embedded map; do not pass it")
            map_ = grid_from_embedded(map_)
        grid, spec = resolve_map(map_, **(map_kwargs or {}))
        self.sim = TwoRobotSim(grid, config or SimConfig(), num_envs=1)
        self.scenario = resolve_scenario(scenario, self.sim.collision_model, spec)
        self.guidance = guidance
        self.geodesic = guidance_geodesic(self.sim.collision_model, guidance_field) if guidance else None
        self.trails: list[list[np.ndarray]] = [[], []]

    @property
    def config(self) -> SimConfig:
        return self.sim.config

    @property
    def max_distance(self) -> float:
        """Largest possible robot-goal distance: the map's diagonal (bounds the ``goal`` observation)."""
        return float(np.hypot(*self.grid.size_m))

    @property
    def grid(self) -> OccupancyGrid:
        return self.sim.grid

    def reset(self, rng: np.random.Generator, options: dict[str, Any] | None = None) -> None:
        """Sample a problem with ``rng`` unless ``options`` gives ``starts`` and ``goals`` ((2, 2) each)."""
        options = options or {}
        if "starts" in options or "goals" in options:
            if "starts" not in options or "goals" not in options:
                raise ConfigError("options", "give both 'starts' and 'goals', or neither")
            starts = np.asarray(options["starts"], dtype=np.float64)
            goals = np.asarray(options["goals"], dtype=np.float64)
        else:
            starts, goals = sample_problem(self.sim.collision_model, self.scenario, rng, self.config.goal_tolerance)
        self.sim.reset(starts[None], goals[None])
        self.trails = [[self.sim.positions[0, i].copy()] for i in range(2)]

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Each robot's observation: ``image uint8 (2, 4, P, P)`` and ``goal float32 (2, 3)``, or
        ``(2, 5)`` with the robot's own guidance direction appended (``guidance=True``)."""
        images, goal = self.sim.observe()
        if self.geodesic is not None:
            guide = self.geodesic.guide(self.sim.positions[0], self.sim.goals[0]).astype(np.float32)
            return images[0], np.concatenate([goal[0], guide], axis=-1)
        return images[0], goal[0]

    def action_mask(self) -> np.ndarray:
        """``bool (2, 25)``: each robot's own valid actions among :data:`MASK_ACTIONS` (rule :attr:`mask_rule`,
        :func:`narrowpass.world.actions.valid_action_mask`); a robot that has stopped has only standing still."""
        s = self.sim
        return valid_action_mask(s.collision_model, s.positions, s.active, MASK_ACTIONS, self.config.step_length,
                                 self.mask_rule)[0]

    def record(self) -> None:
        for i in range(2):
            self.trails[i].append(self.sim.positions[0, i].copy())

    def frame(self) -> np.ndarray:
        return render_rgb(self.grid, self.sim.positions[0], self.sim.goals[0], self.config.robot_size,
                          trails=[np.asarray(t) for t in self.trails])

    def step_info(self, outcome: StepOutcome, i: int) -> dict[str, Any]:
        pos = self.sim.positions[0, i]
        return {
            "collision": COLLISION_NAMES[int(outcome.collisions[0, i])],
            "at_goal": bool(outcome.reached[0, i]),
            "position": pos.copy(),
            "distance_to_goal": float(np.linalg.norm(self.sim.goals[0, i] - pos)),
            "env_reward": float(outcome.rewards[0, i]),
            "step": int(self.sim.steps[0]),
        }
