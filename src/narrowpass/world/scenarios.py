"""Start/goal problems: scenarios ``swap`` and ``follow`` on the narrow-passage map, ``random`` anywhere,
and ``swap``/``follow``-like crossings on any map (:class:`CrossingScenario`).

A :class:`Scenario` gives, for each robot, a box of allowed *centre* positions for its start and
for its goal. :func:`sample_problem` draws uniformly inside them with a seeded generator and
rejects draws that are in collision, overlap the other robot (starts with starts, goals with
goals), start within the goal tolerance, or (for maps that are not known to be connected) whose
goal is not reachable from the start for a robot alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from narrowpass.core.errors import ConfigError, InvalidStateError, check_choice, check_number
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import EPS, CollisionModel
from narrowpass.world.reachability import free_placement_fraction, surely_reachable

if TYPE_CHECKING:
    from collections.abc import Callable

    from narrowpass.world.geodesic import GeodesicDistance

SCENARIOS = ("swap", "follow", "random")


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``[xmin, xmax] x [ymin, ymax]`` in metres."""

    xmin: float
    xmax: float
    ymin: float
    ymax: float

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.uniform(self.xmin, self.xmax), rng.uniform(self.ymin, self.ymax)])


@dataclass(frozen=True)
class Scenario:
    """Per-robot start and goal regions (boxes of centre positions)."""

    name: str
    start_regions: tuple[Box, Box]
    goal_regions: tuple[Box, Box]
    check_reachable: bool = True


def narrow_passage_scenario(name: str, spec: NarrowPassageSpec | None = None, robot_size: float = 0.4,
                            gap: float = 0.3) -> Scenario:
    """``swap`` or ``follow`` on the narrow-passage map: starts and goals at least ``gap`` from the wall.

    With the defaults, left centres have ``x < 2.2`` and right centres ``x > 7.8`` (docs/world.md).
    """
    spec = spec or NarrowPassageSpec()
    h = robot_size / 2
    rows, cols = spec.shape()
    width, height = cols * spec.resolution, rows * spec.resolution
    left = Box(h, spec.wall_x0 - gap, h, height - h)
    right = Box(spec.wall_x1 + gap, width - h, h, height - h)
    if left.xmin >= left.xmax or right.xmin >= right.xmax:
        raise ConfigError("gap", f"{gap} m leaves no room for a robot beside the wall")
    if name == "swap":
        return Scenario("swap", (left, right), (right, left), check_reachable=False)
    if name == "follow":
        return Scenario("follow", (left, left), (right, right), check_reachable=False)
    raise ConfigError("scenario", f"unknown narrow-passage scenario {name!r}; choose 'swap' or 'follow'")


def check_robot_fits(model: CollisionModel) -> None:
    """Raise :class:`InvalidStateError` naming the map and the robot unless a robot of ``model``
    fits somewhere on the map (:func:`~narrowpass.world.reachability.free_placement_fraction`)."""
    if free_placement_fraction(model) > 0:
        return
    grid = model.grid
    w, h = grid.size_m
    why = ("the map is smaller than the robot" if model.robot_size > min(w, h) + EPS * grid.resolution
           else "every place the size of the robot holds an occupied cell")
    raise InvalidStateError(f"the {model.robot_size:g} m robots fit nowhere on map {grid.name!r} ({w:g} m x {h:g} m at "
                            f"{grid.resolution:g} m/cell): {why}")


def random_scenario(model: CollisionModel) -> Scenario:
    """Starts and goals anywhere in the map (reachability is checked when sampling); the robot must
    fit on the map (:func:`check_robot_fits`)."""
    check_robot_fits(model)
    xmin, xmax, ymin, ymax = model.grid.extent
    h = model.robot_size / 2
    box = Box(xmin + h, xmax - h, ymin + h, ymax - h)
    return Scenario("random", (box, box), (box, box), check_reachable=True)


def _sample_free(model: CollisionModel, region: Box, rng: np.random.Generator, others: list[np.ndarray],
                 max_tries: int, accept: Callable[[np.ndarray], bool] | None = None) -> np.ndarray | None:
    """A uniform draw in ``region``: collision-free, not overlapping ``others``, and ``accept(p)``."""
    for _ in range(max_tries):
        p = region.sample(rng)
        if model.footprint_collides(p)[0]:
            continue
        if any(model.h2h_collision(p, o)[0] for o in others):
            continue
        if accept is not None and not accept(p):
            continue
        return p
    return None


def sample_problem(model: CollisionModel, scenario: Scenario | CrossingScenario, rng: np.random.Generator,
                   goal_tolerance: float = 0.1, max_tries: int = 10_000,
                   geodesic: GeodesicDistance | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``(starts, goals)``, each ``(2, 2)``, for ``scenario``; raises after ``max_tries`` rejections.

    A :class:`CrossingScenario` is drawn by :func:`sample_crossing_problem` (``geodesic``: the map's
    field, by default :func:`narrowpass.world.geodesic.guidance_distance`).

    Positions are drawn one robot at a time (start 0, start 1, goal 0, goal 1), each uniformly in
    its region among collision-free positions that do not overlap those already drawn for the
    same instant; a goal must also lie farther than ``goal_tolerance`` from its robot's start and
    (when the scenario asks) be reachable from it for a robot alone.
    """
    if isinstance(scenario, CrossingScenario):
        if geodesic is None:
            geodesic = guidance_distance(model)
        return sample_crossing_problem(model, scenario, rng, geodesic, goal_tolerance)
    starts: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    for points, regions in ((starts, scenario.start_regions), (goals, scenario.goal_regions)):
        for i in range(2):
            accept = None
            if points is goals:
                start = starts[i]

                def accept(p: np.ndarray, start: np.ndarray = start) -> bool:
                    if np.linalg.norm(p - start) <= goal_tolerance:
                        return False
                    return not scenario.check_reachable or surely_reachable(model, start, p)

            p = _sample_free(model, regions[i], rng, points, max_tries, accept)
            if p is None:
                what = "start" if points is starts else "goal"
                raise InvalidStateError(
                    f"no valid start/goal pair found for scenario {scenario.name!r} on map {model.grid.name!r}: "
                    f"no collision-free{' reachable' if what == 'goal' and scenario.check_reachable else ''} {what} "
                    f"for robot {i} in {regions[i]} after {max_tries} draws"
                )
            points.append(p)
    return np.stack(starts), np.stack(goals)


# --- scenarios on any map ---------------------------------------------------------------------

def reach_step(grid_resolution: float) -> float:
    """The lattice step of reachability checks on any map: the cell split into pieces of at most
    6 cm, so that a corridor at least one piece wider than the robot holds a lattice node, at a
    fraction of the default lattice's cost on large maps."""
    return grid_resolution / math.ceil(grid_resolution / 0.06 - 1e-9)


@dataclass(frozen=True)
class CrossingScenario:
    """``swap``-like or ``follow``-like problems on any map (design section 10).

    Robot 0 goes from a start ``p`` anywhere to a goal ``q`` at least ``min_distance`` metres away
    along its own shortest path, and that path runs at least ``min_crossing`` metres through
    *single-lane* cells, whose free run along x or along y is shorter than two robots (a passage,
    a door; ``min_crossing`` above a robot's length leaves out most gaps between clutter).
    Robot 1 makes the same crossing: ``swap``: from within ``partner_radius`` of ``q`` to within it
    of ``p`` (opposite directions); ``follow``: from near ``p`` to near ``q`` (the same direction).
    The geodesic field is that of :class:`~narrowpass.world.geodesic.GeodesicDistance`; every start/goal
    pair is also checked reachable for the real robot alone (:func:`reach_step`).
    """

    name: str
    min_distance: float = 3.0
    partner_radius: float = 1.5
    min_crossing: float = 0.5

    def __post_init__(self) -> None:
        check_choice("scenario", self.name, ("swap", "follow"))
        check_number("min_distance", self.min_distance, positive=True)
        check_number("min_crossing", self.min_crossing, nonnegative=True)
        check_number("partner_radius", self.partner_radius, positive=True)


def single_lane_cells(occupied: np.ndarray, resolution: float, robot_size: float) -> np.ndarray:
    """``bool`` per cell: free, with a free run along x or along y shorter than ``2 robot_size``."""
    free = ~np.asarray(occupied, dtype=bool)

    def runs(a: np.ndarray) -> np.ndarray:  # length of the free run through each cell, along axis 1
        out = np.zeros(a.shape, dtype=np.int64)
        for r in range(a.shape[0]):
            row = a[r]
            edges = np.flatnonzero(np.diff(np.r_[0, row.astype(np.int8), 0]))
            for s, e in zip(edges[::2], edges[1::2], strict=True):
                out[r, s:e] = e - s
        return out

    shortest = np.minimum(runs(free), runs(free.T).T) * resolution
    return free & (shortest < 2 * robot_size)


_SINGLE_LANE: dict[tuple, np.ndarray] = {}


def _single_lane_nodes(model: CollisionModel, geodesic: GeodesicDistance) -> np.ndarray:
    """:func:`single_lane_cells` at each node of ``geodesic``'s lattice, computed once per map and
    robot (18 ms on a 30 x 21 m map, ``benchmarks/guidance.py``: too much for every episode's draw)."""
    grid, lat = model.grid, geodesic.lattice
    key = (grid.fingerprint(), model.robot_size, lat.step, lat.x0, lat.y0, lat.shape)
    nodes = _SINGLE_LANE.get(key)
    if nodes is None:
        cells = grid.world_to_cell(lat.positions)
        nodes = single_lane_cells(grid.occupied, grid.resolution, model.robot_size)[
            np.clip(cells[:, 0], 0, grid.height - 1), np.clip(cells[:, 1], 0, grid.width - 1)]
        if len(_SINGLE_LANE) >= 64:
            _SINGLE_LANE.pop(next(iter(_SINGLE_LANE)))
        _SINGLE_LANE[key] = nodes
    return nodes


@numba.njit(cache=True)
def _crossing_kernel(order: np.ndarray, succ: np.ndarray, narrow: np.ndarray, step_lengths: np.ndarray) -> np.ndarray:
    """The longest single-lane stretch (m) on each node's descent path to the field's source."""
    run = np.zeros(len(succ))
    longest = np.zeros(len(succ))
    for n in order:  # nearest first: a node's successor is settled before it
        m = succ[n]
        if m == n:
            run[n] = 0.0
            longest[n] = 0.0
            continue
        run[n] = run[m] + step_lengths[n] if narrow[n] else 0.0
        longest[n] = max(longest[m], run[n])
    return longest


def sample_crossing_problem(model: CollisionModel, scenario: CrossingScenario, rng: np.random.Generator,
                            geodesic: GeodesicDistance, goal_tolerance: float = 0.1,
                            max_tries: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``(starts, goals)`` of ``scenario`` (see :class:`CrossingScenario`) with ``rng``.

    ``geodesic`` is the map's :class:`~narrowpass.world.geodesic.GeodesicDistance` (its lattice and
    fields are reused). Raises :class:`InvalidStateError` after ``max_tries`` draws of ``p``.
    """
    grid = model.grid
    lat = geodesic.lattice
    step = reach_step(grid.resolution)
    narrow = _single_lane_nodes(model, geodesic)
    xmin, xmax, ymin, ymax = grid.extent
    h = model.robot_size / 2
    box = Box(xmin + h, xmax - h, ymin + h, ymax - h)
    swap = scenario.name == "swap"
    r = scenario.partner_radius

    def near(centre: np.ndarray, others: list[np.ndarray], accept: Callable[[np.ndarray], bool]) -> np.ndarray | None:
        region = Box(max(box.xmin, centre[0] - r), min(box.xmax, centre[0] + r),
                     max(box.ymin, centre[1] - r), min(box.ymax, centre[1] + r))
        return _sample_free(model, region, rng, others, 100, accept)

    for _ in range(max_tries):
        p = _sample_free(model, box, rng, [], 1000)
        if p is None:
            break
        field, succ = geodesic.tree(p)
        finite = np.isfinite(field)
        order = np.flatnonzero(finite)[np.argsort(field[finite], kind="stable")]
        stretch = _crossing_kernel(order, succ, narrow, np.linalg.norm(lat.positions[succ] - lat.positions, axis=1))
        candidates = np.flatnonzero(finite & (stretch >= scenario.min_crossing) & (field >= scenario.min_distance))
        if not len(candidates):
            continue
        q = lat.positions[int(rng.choice(candidates))] + rng.uniform(-lat.step / 2, lat.step / 2, 2)
        if model.footprint_collides(q)[0] or not surely_reachable(model, p, q, step):
            continue
        s1 = near(q if swap else p, [p], lambda s, p=p: surely_reachable(model, p, s, step))
        if s1 is None:
            continue
        g1 = near(p if swap else q, [q], lambda g, s1=s1: np.linalg.norm(g - s1) > goal_tolerance
                  and surely_reachable(model, s1, g, step))
        if g1 is None:
            continue
        return np.stack([p, s1]), np.stack([q, g1])
    raise InvalidStateError(f"no {scenario.name!r} crossing found on map {grid.name!r} after {max_tries} draws: "
                            f"no {scenario.min_crossing} m single-lane stretch on a robot's shortest path of at least "
                            f"{scenario.min_distance} m")


def scaled_step_limit(distances: np.ndarray, step_length: float, slack: float = 4.0, base: int = 100) -> int:
    """An episode's step limit that grows with the problem: ``base + ceil(slack * max(distances) /
    step_length)`` (``distances``: each robot's geodesic distance to its goal, metres)."""
    d = float(np.max(distances))
    if not np.isfinite(d):
        raise InvalidStateError("a robot's goal is unreachable on the lattice: no step limit can be scaled to it")
    return int(base + math.ceil(slack * d / step_length))
