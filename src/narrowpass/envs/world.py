"""What the PettingZoo and Gymnasium adapters share: map and scenario resolution, seeded problem
sampling, trails and frames, all over one :class:`~narrowpass.sim.TwoRobotSim` (``num_envs=1``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from narrowpass.envs.render import render_rgb
from narrowpass.errors import ConfigError
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.scenarios import Scenario, narrow_passage_scenario, random_scenario, sample_problem
from narrowpass.sim import COLLISION_NAMES, SimConfig, TwoRobotSim


def resolve_map(map_: str | Path | OccupancyGrid | NarrowPassageSpec, **load_kwargs: Any) -> tuple[OccupancyGrid, NarrowPassageSpec | None]:
    """The grid for ``map_`` and, for the built-in map, its spec (needed by ``swap``/``follow``)."""
    if isinstance(map_, OccupancyGrid):
        return map_, None
    if isinstance(map_, NarrowPassageSpec):
        return map_.build(), map_
    if isinstance(map_, str) and map_.removeprefix("builtin:") == "narrow_passage":
        spec = NarrowPassageSpec(**load_kwargs)
        return spec.build(), spec
    from narrowpass.maps.io import load_map

    return load_map(map_, **load_kwargs), None


def resolve_scenario(scenario: str | Scenario, sim: TwoRobotSim, spec: NarrowPassageSpec | None) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if scenario == "random":
        return random_scenario(sim.collision_model)
    if scenario in ("swap", "follow"):
        if spec is None:
            raise ConfigError("scenario", f"{scenario!r} is defined for the narrow_passage map only; use 'random' or a Scenario")
        return narrow_passage_scenario(scenario, spec, robot_size=sim.config.robot_size)
    raise ConfigError("scenario", f"unknown scenario {scenario!r}; choose 'swap', 'follow', 'random' or pass a Scenario")


def check_render_mode(render_mode: str | None, metadata: dict[str, Any]) -> str | None:
    """``render_mode`` if the env supports it (``None`` always is), else a ValueError."""
    if render_mode is not None and render_mode not in metadata["render_modes"]:
        raise ValueError(f"render_mode must be None or one of {metadata['render_modes']}, got {render_mode!r}")
    return render_mode


class World:
    """One two-robot world with seeded resets, recorded trails and RGB frames."""

    def __init__(self, map_: str | Path | OccupancyGrid | NarrowPassageSpec = "narrow_passage",
                 scenario: str | Scenario = "swap", config: SimConfig | None = None,
                 map_kwargs: dict[str, Any] | None = None):
        grid, spec = resolve_map(map_, **(map_kwargs or {}))
        self.sim = TwoRobotSim(grid, config or SimConfig(), num_envs=1)
        self.scenario = resolve_scenario(scenario, self.sim, spec)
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

    def record(self) -> None:
        for i in range(2):
            self.trails[i].append(self.sim.positions[0, i].copy())

    def frame(self) -> np.ndarray:
        return render_rgb(self.grid, self.sim.positions[0], self.sim.goals[0], self.config.robot_size,
                          trails=[np.asarray(t) for t in self.trails])

    def step_info(self, outcome, i: int) -> dict[str, Any]:
        pos = self.sim.positions[0, i]
        return {
            "collision": COLLISION_NAMES[int(outcome.collisions[0, i])],
            "at_goal": bool(outcome.reached[0, i]),
            "position": pos.copy(),
            "distance_to_goal": float(np.linalg.norm(self.sim.goals[0, i] - pos)),
            "env_reward": float(outcome.rewards[0, i]),
            "step": int(self.sim.steps[0]),
        }
