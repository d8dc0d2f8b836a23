"""Problems from their names: a map and a scenario resolved into a grid, start/goal regions and a
seeded start/goal draw.

This is the layer below the environments (:mod:`narrowpass.envs`, :mod:`narrowpass.rl.vec_env`)
and the planners' command line: it needs the map, the collision model and the scenarios, never
the simulator, so ``narrowpass plan`` gets its problem without building an environment.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.geometry import CollisionModel
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.scenarios import CrossingScenario, Scenario, narrow_passage_scenario, random_scenario, sample_problem

MapSource = str | Path | OccupancyGrid | NarrowPassageSpec
"""A map: ``"narrow_passage"`` (or ``"builtin:narrow_passage"``), ``"generated:SEED"``
(:func:`narrowpass.maps.generate.generate_map`), ``"tiled:CxR"`` (``C x R`` copies of the
reference map, :func:`narrowpass.maps.builtin.tiled_narrow_passage`), a map file, a grid or a spec."""


def resolve_map(map_: MapSource, **load_kwargs: Any) -> tuple[OccupancyGrid, NarrowPassageSpec | None]:
    """The grid for ``map_`` and, for the built-in map, its spec (needed by ``swap``/``follow``)."""
    if isinstance(map_, OccupancyGrid):
        return map_, None
    if isinstance(map_, NarrowPassageSpec):
        return map_.build(), map_
    if isinstance(map_, str) and map_.startswith("generated:"):
        from narrowpass.maps.generate import generate_map

        try:
            seed = int(map_.removeprefix("generated:"))
        except ValueError:
            raise ConfigError("map", f"{map_!r}: a generated map is 'generated:SEED' with SEED an integer") from None
        if load_kwargs:
            raise ConfigError(sorted(load_kwargs)[0], "not used by generated maps; do not pass it")
        return generate_map(seed).grid, None
    if isinstance(map_, str) and map_.startswith("tiled:"):
        from narrowpass.maps.builtin import tiled_narrow_passage

        cols, sep, rows = map_.removeprefix("tiled:").partition("x")
        if not (sep and cols.isdigit() and rows.isdigit()):
            raise ConfigError("map", f"{map_!r}: a tiled map is 'tiled:CxR' with C and R whole numbers, e.g. 'tiled:3x3'")
        if load_kwargs:
            raise ConfigError(sorted(load_kwargs)[0], "not used by tiled maps; do not pass it")
        return tiled_narrow_passage(int(cols), int(rows)), None
    if isinstance(map_, str) and map_.removeprefix("builtin:") == "narrow_passage":
        unknown = sorted(set(load_kwargs) - {f.name for f in fields(NarrowPassageSpec)})
        if unknown:  # e.g. cell_size, which is for MovingAI files
            raise ConfigError(unknown[0], "not used by the built-in map narrow_passage; do not pass it")
        spec = NarrowPassageSpec(**load_kwargs)
        return spec.build(), spec
    from narrowpass.maps.io import load_map

    return load_map(map_, **load_kwargs), None


def resolve_scenario(scenario: str | Scenario | CrossingScenario, model: CollisionModel,
                     spec: NarrowPassageSpec | None) -> Scenario | CrossingScenario:
    """The scenario named ``scenario`` for the robots of ``model`` on its map: on the built-in map
    (``spec`` given) ``swap`` and ``follow`` are its boxes (docs/world.md), on any other map the
    :class:`~narrowpass.scenarios.CrossingScenario` of that name; ``random`` is anywhere."""
    if isinstance(scenario, (Scenario, CrossingScenario)):
        return scenario
    if scenario == "random":
        return random_scenario(model)
    if scenario in ("swap", "follow"):
        if spec is None:  # any other map: the same crossing, found on the map (CrossingScenario)
            return CrossingScenario(scenario)
        return narrow_passage_scenario(scenario, spec, robot_size=model.robot_size)
    raise ConfigError("scenario", f"unknown scenario {scenario!r}; choose 'swap', 'follow', 'random' or pass a Scenario")


@dataclass(frozen=True)
class StartGoalProblem:
    """One drawn problem: the grid, the scenario it was drawn from, and both robots' starts and goals ``(2, 2)``."""

    grid: OccupancyGrid
    scenario: Scenario
    starts: np.ndarray
    goals: np.ndarray


def draw_problem(map_: MapSource, scenario: str | Scenario, seed: int | None, *, robot_size: float = 0.4,
                 margin: float = 0.0, goal_tolerance: float = 0.1,
                 map_kwargs: dict[str, Any] | None = None) -> StartGoalProblem:
    """Resolve ``map_`` and ``scenario`` and draw starts and goals with ``np.random.default_rng(seed)``:
    the problem that ``reset(seed=seed)`` of the environments over the same map, scenario and robot
    (``SimConfig``'s ``robot_size``, ``margin`` and ``goal_tolerance``) starts from."""
    grid, spec = resolve_map(map_, **(map_kwargs or {}))
    model = CollisionModel(grid, robot_size, margin)
    resolved = resolve_scenario(scenario, model, spec)
    starts, goals = sample_problem(model, resolved, np.random.default_rng(seed), goal_tolerance)
    return StartGoalProblem(grid, resolved, starts, goals)
