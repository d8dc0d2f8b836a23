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
from numpy.typing import ArrayLike

from narrowpass.core.errors import ConfigError, check_memory, check_seed
from narrowpass.maps.builtin import NarrowPassageSpec, tiled_narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.maps.io import load_map
from narrowpass.world.geodesic import guidance_bytes
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_families import MAP_FAMILIES, map_from_source
from narrowpass.world.reachability import lattice_bytes
from narrowpass.world.scenarios import (
    CrossingScenario,
    Scenario,
    check_robot_fits,
    narrow_passage_scenario,
    random_scenario,
    reach_step,
    sample_problem,
)

MapSource = str | Path | OccupancyGrid | NarrowPassageSpec
"""A map: ``"narrow_passage"`` (or ``"builtin:narrow_passage"``), ``"generated:SEED"``
(:func:`narrowpass.world.generated_maps.generate_map`), ``"generated:FAMILY:SEED[:key=value,key=lo-hi]"``
(a map family, :func:`narrowpass.world.map_families.map_from_source`), ``"tiled:CxR"`` (``C x R``
copies of the reference map, :func:`narrowpass.maps.builtin.tiled_narrow_passage`), a map file, a grid
or a spec."""
MAP_HELP = ("map: 'narrow_passage' (built-in reference map), 'generated:SEED' (walls with passages, "
            "narrowpass.world.generated_maps), 'generated:FAMILY:SEED' with FAMILY one of " + ", ".join(MAP_FAMILIES)
            + " and optional settings 'generated:FAMILY:SEED:key=value,key=lo-hi' (the family's config fields; "
            "docs/world.md#map-families), a ROS map_server .yaml, a MovingAI .map of type octile (needs --cell-size), "
            "an image (.png/.pgm; needs --resolution; grey >= 128 is free: give a ROS map's .yaml, not its .pgm, "
            "which warns) or a .npy grid (needs --resolution)")
"""A map source by name, as the command line's ``--map`` takes it."""


def resolve_map(map_: MapSource, **load_kwargs: Any) -> tuple[OccupancyGrid, NarrowPassageSpec | None]:
    """The grid for ``map_`` and, for the built-in map, its spec (needed by ``swap``/``follow``)."""
    if isinstance(map_, OccupancyGrid):
        return map_, None
    if isinstance(map_, NarrowPassageSpec):
        return map_.build(), map_
    if isinstance(map_, str) and map_.startswith("generated:"):
        if load_kwargs:
            raise ConfigError(sorted(load_kwargs)[0], "not used by generated maps; do not pass it")
        return map_from_source(map_).grid, None
    if isinstance(map_, str) and map_.startswith("tiled:"):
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
    return load_map(map_, **load_kwargs), None


def resolve_scenario(scenario: str | Scenario | CrossingScenario, model: CollisionModel,
                     spec: NarrowPassageSpec | None) -> Scenario | CrossingScenario:
    """The scenario named ``scenario`` for the robots of ``model`` on its map: on the built-in map
    (``spec`` given) ``swap`` and ``follow`` are its boxes (docs/world.md), on any other map the
    :class:`~narrowpass.world.scenarios.CrossingScenario` of that name; ``random`` is anywhere. A map on
    which the robots fit nowhere is refused first (:func:`~narrowpass.world.scenarios.check_robot_fits`)."""
    check_robot_fits(model)
    if isinstance(scenario, (Scenario, CrossingScenario)):
        resolved = scenario
    elif scenario == "random":
        resolved = random_scenario(model)
    elif scenario in ("swap", "follow"):  # on any other map: the same crossing, found on the map (CrossingScenario)
        resolved = (CrossingScenario(scenario) if spec is None
                    else narrow_passage_scenario(scenario, spec, robot_size=model.robot_size))
    else:
        raise ConfigError("scenario", f"unknown scenario {scenario!r}; choose 'swap', 'follow', 'random' or pass a "
                                      "Scenario")
    _check_draw_memory(model, resolved)
    return resolved


def _check_draw_memory(model: CollisionModel, scenario: Scenario | CrossingScenario) -> None:
    """Refuse, before the first draw, a scenario whose draws would build lattices or fields larger than
    the memory available (:func:`~narrowpass.core.errors.check_memory`): the reachability lattice of a
    scenario that checks reachability, the guidance fields and the reachability lattice of a crossing."""
    grid = model.grid
    if isinstance(scenario, CrossingScenario):
        what = "the guidance fields and the reachability lattice"
        needed = guidance_bytes(model) + lattice_bytes(model, step=reach_step(grid.resolution))
    elif scenario.check_reachable:
        what, needed = "the reachability lattice", lattice_bytes(model)
    else:
        return
    w, h = grid.size_m
    check_memory(f"{what} of map {grid.name!r} ({w:g} m x {h:g} m at {grid.resolution:g} m/cell) that "
                 f"{scenario.name!r} problems are drawn with", needed)


@dataclass(frozen=True)
class StartGoalProblem:
    """One drawn problem: the grid, the scenario it was drawn from, and both robots' starts and goals ``(2, 2)``."""

    grid: OccupancyGrid
    scenario: Scenario
    starts: np.ndarray
    goals: np.ndarray


def draw_problem(map_: MapSource, scenario: str | Scenario, seed: int | None, *, robot_size: float = 0.4,
                 margin: float = 0.0, goal_tolerance: float = 0.1, map_kwargs: dict[str, Any] | None = None,
                 starts: ArrayLike | None = None, goals: ArrayLike | None = None) -> StartGoalProblem:
    """Resolve ``map_`` and ``scenario`` and draw starts and goals with ``np.random.default_rng(seed)``:
    the problem that ``reset(seed=seed)`` of the environments over the same map, scenario and robot
    (``SimConfig``'s ``robot_size``, ``margin`` and ``goal_tolerance``) starts from.

    ``starts`` or ``goals`` (both robots' ``(x, y)``, four numbers) replace the drawn ones (nothing is
    drawn when both are given); a :class:`~narrowpass.core.errors.ConfigError` naming them refuses
    positions that are not valid for the robots on the map."""
    if seed is not None:
        check_seed("seed", seed)
    grid, spec = resolve_map(map_, **(map_kwargs or {}))
    model = CollisionModel(grid, robot_size, margin)
    resolved = resolve_scenario(scenario, model, spec)
    given = {name: _given_positions(name, value, model) for name, value in (("starts", starts), ("goals", goals))
             if value is not None}
    if len(given) < 2:
        drawn_starts, drawn_goals = sample_problem(model, resolved, np.random.default_rng(seed), goal_tolerance)
        given.setdefault("starts", drawn_starts)
        given.setdefault("goals", drawn_goals)
    return StartGoalProblem(grid, resolved, given["starts"], given["goals"])


def _given_positions(name: str, value: ArrayLike, model: CollisionModel) -> np.ndarray:
    """``value`` as both robots' positions ``(2, 2)`` if they are a valid joint state of ``model``,
    else :class:`~narrowpass.core.errors.ConfigError` naming ``name`` (``"starts"`` or ``"goals"``)."""
    try:
        positions = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        positions = np.full(0, np.nan)
    if positions.size != 4 or not np.isfinite(positions).all():
        raise ConfigError(name, f"must be four finite numbers x0 y0 x1 y1, got {np.asarray(value).tolist()!r}")
    positions = positions.reshape(2, 2)
    why = model.why_invalid(positions, name[:-1])
    if why is not None:
        raise ConfigError(name, f"{why} (map {model.grid.name!r}, {model.robot_size:g} m robots)")
    return positions


def map_memory(grid: OccupancyGrid, robot_size: float = 0.4, margin: float = 0.0) -> dict[str, int]:
    """Estimated peak memory (bytes) of the per-map structures that queries build on ``grid`` for
    robots of ``robot_size``: ``"reachability"``, the two reachability lattices that every random draw
    and every planner's proof builds (:func:`narrowpass.world.reachability.lattice_bytes`), and
    ``"guidance"``, the guidance fields of crossing scenarios, the policy and the evaluation on maps
    other than the reference (:func:`narrowpass.world.geodesic.guidance_bytes`)."""
    model = CollisionModel(grid, robot_size, margin)
    return {"reachability": lattice_bytes(model, outer=False) + lattice_bytes(model, outer=True),
            "guidance": guidance_bytes(model)}


def check_map(grid: OccupancyGrid, robot_size: float = 0.4, margin: float = 0.0) -> dict[str, int]:
    """:func:`map_memory` of a map that queries can use; refused, in one line naming the map, when
    the robots fit nowhere on it (:func:`~narrowpass.world.scenarios.check_robot_fits`) or when its
    reachability lattices would not fit in the memory available (:func:`~narrowpass.core.errors.check_memory`)."""
    check_robot_fits(CollisionModel(grid, robot_size, margin))
    needs = map_memory(grid, robot_size, margin)
    w, h = grid.size_m
    check_memory(f"the reachability lattices of map {grid.name!r} ({w:g} m x {h:g} m at {grid.resolution:g} m/cell, "
                 f"{robot_size:g} m robots), which every query builds", needs["reachability"])
    return needs
