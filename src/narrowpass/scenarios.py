"""Start/goal problems: scenarios ``swap`` and ``follow`` on the narrow-passage map, ``random`` anywhere.

A :class:`Scenario` gives, for each robot, a box of allowed *centre* positions for its start and
for its goal. :func:`sample_problem` draws uniformly inside them with a seeded generator and
rejects draws that are in collision, overlap the other robot (starts with starts, goals with
goals), start within the goal tolerance, or (for maps that are not known to be connected) whose
goal is not reachable from the start for a robot alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from narrowpass.errors import ConfigError, InvalidStateError
from narrowpass.geometry import CollisionModel
from narrowpass.maps.builtin import NarrowPassageSpec
from narrowpass.reachability import surely_reachable

if TYPE_CHECKING:
    from collections.abc import Callable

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


def random_scenario(model: CollisionModel) -> Scenario:
    """Starts and goals anywhere in the map (reachability is checked when sampling)."""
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


def sample_problem(model: CollisionModel, scenario: Scenario, rng: np.random.Generator,
                   goal_tolerance: float = 0.1, max_tries: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``(starts, goals)``, each ``(2, 2)``, for ``scenario``; raises after ``max_tries`` rejections.

    Positions are drawn one robot at a time (start 0, start 1, goal 0, goal 1), each uniformly in
    its region among collision-free positions that do not overlap those already drawn for the
    same instant; a goal must also lie farther than ``goal_tolerance`` from its robot's start and
    (when the scenario asks) be reachable from it for a robot alone.
    """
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
