"""What the PettingZoo and Gymnasium adapters share: seeded problem sampling (maps and scenarios
resolved by :mod:`narrowpass.world.problems`), trails and frames, all over one
:class:`~narrowpass.world.sim.TwoRobotSim` (``num_envs=1``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.envs.render import render_rgb
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.problems import resolve_map, resolve_scenario
from narrowpass.world.scenarios import Scenario, sample_problem
from narrowpass.world.sim import COLLISION_NAMES, SimConfig, StepOutcome, TwoRobotSim


def check_render_mode(render_mode: str | None, metadata: dict[str, Any]) -> str | None:
    """``render_mode`` if the env supports it (``None`` always is), else a ValueError."""
    if render_mode is not None and render_mode not in metadata["render_modes"]:
        raise ValueError(f"render_mode must be None or one of {metadata['render_modes']}, got {render_mode!r}")
    return render_mode


class World:
    """One two-robot world with seeded resets, recorded trails and RGB frames."""

    def __init__(self, map_: str | Path | OccupancyGrid | NarrowPassageSpec = "narrow_passage",
                 scenario: str | Scenario = "swap", config: SimConfig | None = None,
                 map_kwargs: dict[str, Any] | None = None) -> None:
        grid, spec = resolve_map(map_, **(map_kwargs or {}))
        self.sim = TwoRobotSim(grid, config or SimConfig(), num_envs=1)
        self.scenario = resolve_scenario(scenario, self.sim.collision_model, spec)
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
