"""Families of seeded procedural maps that teach corridors (issue 31; docs/world.md#map-families).

Today's generator (:mod:`narrowpass.world.generated_maps`, walls crossed by single-lane passages)
teaches a policy to go *through* a narrow place, never to back out of one: two robots that meet
in a passage there always have open floor a few metres behind them. The families here put the
meeting where only a convention, a wait or a detour resolves it:

* ``walls``: :func:`~narrowpass.world.generated_maps.generate_map`, unchanged (the same seed, the
  same bits: training draws it);
* ``corridors``: a maze on a coarse lattice of junctions (a perfect maze, then a few more openings
  for loops), each corridor carved at its own width (0.45-1.0 m: single lane below two robots),
  a few 2 x 2 blocks of junctions opened into small rooms; dead ends and loops;
* ``rooms``: a grid of rooms of drawn sizes joined by single-robot doors through thick walls,
  a random spanning tree of doors plus a few more (loops), some rooms with one door (dead ends);
* ``warehouse``: parallel shelf rows with two-lane and single-lane aisles, single-lane cross aisles
  through the rows, some aisles closed at one end; rows along x or y;
* ``puzzle``: a small map (about 3-8 m a side) of one room and ONE single-lane dead end, ONE
  single-lane loop, or one single-lane connector to a second room (MovingAI's puzzles tunnel,
  loop-chain, connector): a swap there needs one robot to back out or to go round.

Each family has a frozen config of its ranges (validated, :func:`~narrowpass.world.generated_maps.check_ranges`),
draws with ``numpy.random.default_rng(seed)``, rasterizes cells by centre (6 cm by default) and
checks every draw (:func:`check_family_map`), drawing again from the same stream when the check
fails, so every seed gives a checked map. The check: the positions where a 0.40 m robot fits are
one connected component (:func:`free_space_topology`), the family's dead ends and loops are there,
every corridor or door drawn single lane (:class:`Lane`) leaves less than two robots of free run
across it, and both a ``swap`` and a ``follow`` crossing can be drawn
(:func:`~narrowpass.world.scenarios.sample_crossing_problem`).

A map is named on the command line as ``generated:FAMILY:SEED`` (``generated:SEED`` is the walls
family), with optional config overrides ``generated:FAMILY:SEED:key=value,key=lo-hi``
(:func:`parse_map_source`, :func:`family_map_source`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from scipy import ndimage

from narrowpass.core.errors import ConfigError, InvalidStateError, check_choice, check_number, check_seed
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.generated_maps import (
    GeneratedMap,
    MapGeneratorConfig,
    Rect,
    _free_run,
    _rasterize,
    check_ranges,
    generate_map,
)
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.reachability import PositionLattice
from narrowpass.world.scenarios import CrossingScenario, sample_crossing_problem

Node = tuple[int, int]
"""A junction of a lattice family: ``(row, column)``."""


# --- the configs ----------------------------------------------------------------------------------

def _check_common(cfg: Any, *, integer: tuple[str, ...] = (), least_side: tuple[float, str] | None = None) -> None:
    """What every family's config asks: its ranges, a positive resolution and robot, some attempts;
    with ``least_side = (metres, what)``, a ``width`` and ``height`` whose low ends hold ``what``."""
    check_ranges(cfg, integer)
    check_number("resolution", cfg.resolution, positive=True)
    check_number("robot_size", cfg.robot_size, positive=True)
    check_number("max_attempts", cfg.max_attempts, positive=True, integer=True)
    for name in ("width", "height") if least_side else ():
        if getattr(cfg, name)[0] < least_side[0]:
            raise ConfigError(name, f"low {getattr(cfg, name)[0]} m holds fewer than {least_side[1]}")


def _check_lane_width(cfg: Any, name: str, *, single: bool) -> None:
    """A width range ``name`` where one robot fits (low >= robot_size) and, ``single``, two side by side do not."""
    lo, hi = getattr(cfg, name)
    if lo < cfg.robot_size:
        raise ConfigError(name, f"low {lo} m is narrower than the {cfg.robot_size} m robot")
    if single and hi >= 2 * cfg.robot_size:
        raise ConfigError(name, f"high {hi} m fits two {cfg.robot_size} m robots side by side; a single lane "
                                f"is below 2 robot_size = {2 * cfg.robot_size} m")


@dataclass(frozen=True)
class _SizedConfig:
    """What the families of 8-30 m maps share: the map's size ranges, its cells, the robot, the redraws."""

    width: tuple[float, float] = (8.0, 30.0)
    height: tuple[float, float] = (8.0, 30.0)
    resolution: float = 0.06
    robot_size: float = 0.40
    max_attempts: int = 30


@dataclass(frozen=True)
class CorridorsConfig(_SizedConfig):
    """Ranges ``(low, high)`` of the ``corridors`` family, drawn uniformly (integers inclusive)."""

    pitch: tuple[float, float] = (1.3, 2.2)  # distance between neighbouring junctions of the maze's lattice
    corridor_width: tuple[float, float] = (0.45, 1.0)  # per corridor; single lane below 2 robot_size
    loops: tuple[float, float] = (0.04, 0.12)  # share of the perfect maze's closed edges opened afterwards
    rooms: tuple[int, int] = (0, 3)  # 2 x 2 blocks of junctions opened into one room each

    def __post_init__(self) -> None:
        _check_common(self, integer=("rooms",), least_side=(2 * self.pitch[1], f"2 junctions at pitch {self.pitch[1]} m"))
        _check_lane_width(self, "corridor_width", single=False)
        check_number("loops", self.loops[1], at_most=1.0)
        if self.pitch[0] < self.corridor_width[1] + 0.3:
            raise ConfigError("pitch", f"low {self.pitch[0]} m leaves less than 0.3 m of wall between two "
                                       f"{self.corridor_width[1]} m corridors")


@dataclass(frozen=True)
class RoomsConfig(_SizedConfig):
    """Ranges ``(low, high)`` of the ``rooms`` family, drawn uniformly (integers inclusive)."""

    room_size: tuple[float, float] = (2.5, 6.0)  # centre to centre of the walls around a room
    wall_thickness: tuple[float, float] = (0.6, 1.0)  # the length of a door: a single-lane stretch
    door_width: tuple[float, float] = (0.45, 0.75)
    extra_doors: tuple[int, int] = (0, 3)  # beyond a random spanning tree of the rooms: loops

    def __post_init__(self) -> None:
        _check_common(self, integer=("extra_doors",),
                      least_side=(2 * self.room_size[0], f"2 rooms of {self.room_size[0]} m"))
        _check_lane_width(self, "door_width", single=True)
        if self.room_size[0] < self.wall_thickness[1] + 1.2:
            raise ConfigError("room_size", f"low {self.room_size[0]} m leaves less than 1.2 m of floor (two robots "
                                           f"passing) inside {self.wall_thickness[1]} m walls")
        if self.room_size[0] < self.door_width[1] + 0.6 + self.wall_thickness[1]:
            raise ConfigError("room_size", f"low {self.room_size[0]} m cannot hold a {self.door_width[1]} m door "
                                           "0.3 m from the room's corners")


@dataclass(frozen=True)
class WarehouseConfig(_SizedConfig):
    """Ranges ``(low, high)`` of the ``warehouse`` family, drawn uniformly (integers inclusive)."""

    shelf_depth: tuple[float, float] = (0.6, 1.2)  # across a row: the length of a cross aisle
    aisle_width: tuple[float, float] = (0.9, 1.6)  # a two-lane aisle between rows
    narrow_share: tuple[float, float] = (0.2, 0.5)  # probability that an inner aisle is single lane instead
    narrow_aisle_width: tuple[float, float] = (0.45, 0.75)
    cross_aisle_width: tuple[float, float] = (0.45, 0.75)
    block_length: tuple[float, float] = (1.5, 5.0)  # a shelf block between two cross aisles
    end_aisle_width: tuple[float, float] = (1.0, 2.0)  # the open aisles at both ends of the rows
    closed_aisles: tuple[int, int] = (0, 2)  # inner aisles closed at one end (dead ends)

    def __post_init__(self) -> None:
        _check_common(self, integer=("closed_aisles",))
        for name in ("narrow_aisle_width", "cross_aisle_width"):
            _check_lane_width(self, name, single=True)
        _check_lane_width(self, "aisle_width", single=False)
        _check_lane_width(self, "end_aisle_width", single=False)
        check_number("narrow_share", self.narrow_share[1], at_most=1.0)
        if self.block_length[0] < self.shelf_depth[1] + 0.3:
            raise ConfigError("block_length", f"low {self.block_length[0]} m is shorter than a closed aisle's cap "
                                              f"({self.shelf_depth[1]} m) and 0.3 m")
        need = 2 * self.end_aisle_width[1] + self.block_length[0]
        if self.width[0] < need:
            raise ConfigError("width", f"low {self.width[0]} m cannot hold two end aisles and a shelf block "
                                       f"({need} m)")
        if self.height[0] < 2 * self.aisle_width[1] + self.shelf_depth[1]:
            raise ConfigError("height", f"low {self.height[0]} m cannot hold one row between two aisles")


PUZZLE_KINDS = ("dead_end", "loop", "connector")


@dataclass(frozen=True)
class PuzzleConfig:
    """Ranges ``(low, high)`` of the ``puzzle`` family; ``kind`` is one of :data:`PUZZLE_KINDS` or ``"any"``
    (each drawn with equal probability)."""

    size: tuple[float, float] = (3.0, 8.0)  # each side, drawn apart (rounded to whole junctions)
    resolution: float = 0.06
    kind: str = "any"
    pitch: tuple[float, float] = (0.9, 1.3)
    corridor_width: tuple[float, float] = (0.45, 0.75)
    robot_size: float = 0.40
    max_attempts: int = 60

    def __post_init__(self) -> None:
        _check_common(self)
        check_choice("kind", self.kind, ("any", *PUZZLE_KINDS))
        _check_lane_width(self, "corridor_width", single=True)
        if self.pitch[0] < self.corridor_width[1] + 0.15:
            raise ConfigError("pitch", f"low {self.pitch[0]} m leaves less than 0.15 m of wall between two "
                                       f"{self.corridor_width[1]} m corridors")
        if self.size[1] < 4 * self.pitch[0]:
            raise ConfigError("size", f"high {self.size[1]} m holds fewer than 4 junctions at pitch {self.pitch[0]} m")


# --- the result and its check ---------------------------------------------------------------------

@dataclass(frozen=True)
class Lane:
    """A stretch drawn single lane: the free rectangle ``rect`` of a corridor, door or aisle that runs
    along ``axis`` (``"x"`` or ``"y"``) and is narrower than two robots across it (junctions excluded)."""

    rect: Rect
    axis: str


@dataclass(frozen=True, eq=False)
class FamilyMap:
    """A checked map of a family other than ``walls``: the grid, its single-lane stretches, its dead
    ends (as drawn: a corridor's blind end, a room with one door, an aisle closed at one end) and
    loops (measured: holes in the robot's free space, :func:`free_space_topology`)."""

    grid: OccupancyGrid
    family: str
    seed: int
    kind: str  # the layout drawn: a puzzle's kind, a warehouse's row direction, else the family
    lanes: tuple[Lane, ...]
    dead_ends: int
    loops: int
    attempts: int

    @property
    def fingerprint(self) -> str:
        return self.grid.fingerprint()


def free_space_topology(grid: OccupancyGrid, robot_size: float = 0.40) -> tuple[int, int]:
    """``(components, holes)`` of the places where a robot of ``robot_size`` fits, on the lattice of
    cell centres (4-neighbour, :class:`~narrowpass.world.reachability.PositionLattice`, a sound test):
    one component is a map every robot can cross; each hole (a component of the blocked nodes,
    8-neighbour, that does not touch the map's border) is one independent loop a robot can go round."""
    lattice = PositionLattice(CollisionModel(grid, robot_size), step=grid.resolution)
    blocked, n = ndimage.label(lattice.labels == 0, structure=np.ones((3, 3), dtype=bool))
    border = np.unique(np.concatenate([blocked[0], blocked[-1], blocked[:, 0], blocked[:, -1]]))
    return int(lattice.count), int(n - np.count_nonzero(border))


def lane_problems(grid: OccupancyGrid, lanes: tuple[Lane, ...], robot_size: float = 0.40) -> list[str]:
    """The lanes of ``lanes`` that fit two robots side by side somewhere: across each cell line of a
    lane, the free run through its centre must be shorter than ``2 robot_size``."""
    res = grid.resolution
    problems = []
    for n, lane in enumerate(lanes):
        x0, x1, y0, y1 = lane.rect
        along, across = ((x0, x1), (y0 + y1) / 2) if lane.axis == "x" else ((y0, y1), (x0 + x1) / 2)
        centre = int(across / res)
        for k in range(math.ceil(along[0] / res - 0.5), math.floor(along[1] / res - 0.5) + 1):
            line = grid.occupied[:, k] if lane.axis == "x" else grid.occupied[k, :]
            if _free_run(line, centre) * res >= 2 * robot_size - 1e-9:
                problems.append(f"lane {n} along {lane.axis} fits two robots side by side at {(k + 0.5) * res:.2f} m")
                break
    return problems


def check_family_map(fmap: FamilyMap, robot_size: float = 0.40) -> list[str]:
    """What is wrong with ``fmap`` (empty list: nothing); see the module docstring. The crossings are
    drawn with ``numpy.random.default_rng(fmap.seed)``: each scenario once, on a puzzle five times
    (a small map can hold so few crossings that the sampler, which gives up after 200 tries, misses
    them with another generator: five draws refuse most such maps)."""
    return _problems(fmap, robot_size, free_space_topology(fmap.grid, robot_size))


def _problems(fmap: FamilyMap, robot_size: float, topology: tuple[int, int]) -> list[str]:
    """:func:`check_family_map` with the map's :func:`free_space_topology` already computed."""
    grid = fmap.grid
    problems = []
    components, holes = topology
    if components != 1:
        problems.append(f"the robot's free space has {components} components, not 1")
    least_dead, least_loops, most_loops = _STRUCTURE.get((fmap.family, fmap.kind), _STRUCTURE.get(fmap.family))
    if fmap.dead_ends < least_dead:
        problems.append(f"{fmap.dead_ends} dead end(s), fewer than {least_dead}")
    if not least_loops <= holes <= most_loops:
        problems.append(f"{holes} loop(s), not {least_loops}-{most_loops}")
    problems += lane_problems(grid, fmap.lanes, robot_size)
    if components == 1:  # a crossing needs a connected map; its fields are the guidance's, cached per map
        model = CollisionModel(grid, robot_size)
        geodesic = guidance_distance(model)
        rng = np.random.default_rng(fmap.seed)
        for name in ("swap", "follow") * (5 if fmap.family == "puzzle" else 1):
            try:
                sample_crossing_problem(model, CrossingScenario(name), rng, geodesic)
            except InvalidStateError as exc:
                problems.append(str(exc))
                break
    return problems


_STRUCTURE: dict[Any, tuple[int, int, float]] = {  # (least dead ends, least loops, most loops)
    "corridors": (1, 1, math.inf),
    "rooms": (1, 0, math.inf),
    "warehouse": (0, 1, math.inf),
    ("puzzle", "dead_end"): (1, 0, 0),
    ("puzzle", "loop"): (0, 1, 1),
    ("puzzle", "connector"): (0, 0, 0),
}


# --- drawing helpers --------------------------------------------------------------------------------

def _span(centre: float, size: float, res: float) -> tuple[float, float]:
    """``[lo, hi]`` of about ``size`` metres round ``centre`` on cell boundaries: by-centre rasterization
    then gives exactly ``round(size / res)`` cells, so a lane's width is known before it is drawn."""
    n = max(1, round(size / res))
    lo = math.floor(centre / res - n / 2 + 0.5)
    return lo * res, (lo + n) * res


def _snap(x: float, res: float) -> float:
    return round(x / res) * res


def _occupied(width: float, height: float, res: float, free: list[Rect]) -> np.ndarray:
    """The occupancy of a ``width x height`` map solid except ``free``."""
    shape = (round(height / res), round(width / res))
    return ~_rasterize(shape, res, free)


@dataclass(frozen=True)
class _Lattice:
    """A coarse lattice of junctions ``ny x nx`` at pitch ``(px, py)``, junction ``(i, j)`` at
    ``((j + 0.5) px, (i + 0.5) py)``, and what is carved on it: corridors (``edges``: node pair -> width)
    and rooms (``rooms``: blocks ``(i0, j0, i1, j1)`` of junctions, inclusive)."""

    nx: int
    ny: int
    px: float
    py: float
    edges: dict[tuple[Node, Node], float]
    rooms: tuple[tuple[int, int, int, int], ...]

    def carve(self, res: float, robot_size: float) -> tuple[np.ndarray, tuple[Lane, ...], int]:
        """``(occupied, lanes, dead ends)``: junction squares as wide as their widest corridor, each
        corridor at its own width, each room a rectangle over its block reaching 0.15 m short of half
        a pitch beyond it; a corridor narrower than two robots is a lane between its two ends."""
        def x(j: int) -> float:
            return (j + 0.5) * self.px

        def y(i: int) -> float:
            return (i + 0.5) * self.py

        in_room = {(i, j): k for k, (i0, j0, i1, j1) in enumerate(self.rooms)
                   for i in range(i0, i1 + 1) for j in range(j0, j1 + 1)}
        room_rects = [(_snap(x(j0) - self.px / 2 + 0.15, res), _snap(x(j1) + self.px / 2 - 0.15, res),
                       _snap(y(i0) - self.py / 2 + 0.15, res), _snap(y(i1) + self.py / 2 - 0.15, res))
                      for i0, j0, i1, j1 in self.rooms]
        widest: dict[Node, float] = {}
        degree: dict[Node, int] = {}
        for (a, b), w in self.edges.items():
            for n in (a, b):
                widest[n] = max(widest.get(n, 0.0), w)
                degree[n] = degree.get(n, 0) + 1
        square = {n: (*_span(x(n[1]), w, res), *_span(y(n[0]), w, res)) for n, w in widest.items() if n not in in_room}
        end = {n: room_rects[in_room[n]] if n in in_room else square[n] for n in widest}
        free = list(room_rects) + list(square.values())
        lanes = []
        for (a, b), w in self.edges.items():
            horizontal = a[0] == b[0]
            if horizontal:
                lo, hi = _span(y(a[0]), w, res)
                rect = (x(a[1]), x(b[1]), lo, hi)
                lane = (end[a][1], end[b][0], lo, hi)
            else:
                lo, hi = _span(x(a[1]), w, res)
                rect = (lo, hi, y(a[0]), y(b[0]))
                lane = (lo, hi, end[a][3], end[b][2])
            free.append(rect)
            if (hi - lo) < 2 * robot_size - 1e-9 and (lane[1] - lane[0] if horizontal else lane[3] - lane[2]) > res:
                lanes.append(Lane(lane, "x" if horizontal else "y"))
        dead = sum(1 for n, d in degree.items() if d == 1 and n not in in_room)
        return _occupied(self.nx * self.px, self.ny * self.py, res, free), tuple(lanes), dead


def _lattice_size(rng: np.random.Generator, extent: tuple[float, float], pitch: tuple[float, float], res: float,
                  least: int = 2) -> tuple[int, float]:
    """Junctions along one side of a map drawn ``extent`` long (at least ``least``, and never shorter than
    ``extent[0]``), and the pitch that fills it on whole cells."""
    length = float(rng.uniform(*extent))
    p = float(rng.uniform(*pitch))
    n = max(least, math.ceil(extent[0] / p - 1e-9), int(length // p))
    return n, _snap(n * p, res) / n


def _edge(a: Node, b: Node) -> tuple[Node, Node]:
    return (a, b) if a < b else (b, a)


def _neighbours(n: Node, nx: int, ny: int) -> list[Node]:
    i, j = n
    return [(a, b) for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)) if 0 <= a < ny and 0 <= b < nx]


# --- the families -----------------------------------------------------------------------------------

def _draw_corridors(rng: np.random.Generator, cfg: CorridorsConfig) -> tuple[np.ndarray, tuple[Lane, ...], int, str]:
    """A perfect maze (randomized depth-first search) on the junction lattice, then a share of its
    closed edges opened (loops), then up to ``rooms`` 2 x 2 blocks opened into rooms."""
    nx, px = _lattice_size(rng, cfg.width, cfg.pitch, cfg.resolution)
    ny, py = _lattice_size(rng, cfg.height, (px, px), cfg.resolution)
    start = (int(rng.integers(ny)), int(rng.integers(nx)))
    seen, stack, open_edges = {start}, [start], set()
    while stack:
        options = [m for m in _neighbours(stack[-1], nx, ny) if m not in seen]
        if not options:
            stack.pop()
            continue
        m = options[int(rng.integers(len(options)))]
        open_edges.add(_edge(stack[-1], m))
        seen.add(m)
        stack.append(m)
    closed = sorted({_edge((i, j), m) for i in range(ny) for j in range(nx)
                     for m in _neighbours((i, j), nx, ny)} - open_edges)
    extra = max(1, round(float(rng.uniform(*cfg.loops)) * len(closed)))
    for k in rng.choice(len(closed), size=min(extra, len(closed)), replace=False):
        open_edges.add(closed[int(k)])
    rooms: list[tuple[int, int, int, int]] = []
    for _ in range(int(rng.integers(cfg.rooms[0], cfg.rooms[1] + 1))):
        i0, j0 = int(rng.integers(ny - 1)), int(rng.integers(nx - 1))
        if all(i0 > b[2] + 1 or b[0] > i0 + 2 or j0 > b[3] + 1 or b[1] > j0 + 2 for b in rooms):  # apart
            rooms.append((i0, j0, i0 + 1, j0 + 1))
    inside = {(i, j) for i0, j0, i1, j1 in rooms for i in range(i0, i1 + 1) for j in range(j0, j1 + 1)}
    widths = {e: float(rng.uniform(*cfg.corridor_width)) for e in sorted(open_edges)}
    edges = {e: w for e, w in widths.items() if not (e[0] in inside and e[1] in inside)}
    occupied, lanes, dead = _Lattice(nx, ny, px, py, edges, tuple(rooms)).carve(cfg.resolution, cfg.robot_size)
    return occupied, lanes, dead, "corridors"


def _split(rng: np.random.Generator, length: float, size: tuple[float, float]) -> np.ndarray:
    """Boundaries ``0 = b0 < ... < bn = length`` of ``n`` pieces, each at least ``size[0]``, ``n`` drawn so
    that they average at most ``size[1]``."""
    most = max(1, int(length // size[0]))
    n = int(rng.integers(min(most, max(2, math.ceil(length / size[1]))), most + 1))
    pieces = size[0] + (length - n * size[0]) * rng.dirichlet(np.full(n, 2.0))
    return np.concatenate([[0.0], np.cumsum(pieces)])


def _draw_rooms(rng: np.random.Generator, cfg: RoomsConfig) -> tuple[np.ndarray, tuple[Lane, ...], int, str]:
    """A grid of rooms (column widths and row heights drawn apart), walls ``t`` thick between them,
    doors on a random spanning tree of the rooms' adjacency plus ``extra_doors`` more."""
    res = cfg.resolution
    width, height = _snap(float(rng.uniform(*cfg.width)), res), _snap(float(rng.uniform(*cfg.height)), res)
    xs, ys = _split(rng, width, cfg.room_size), _split(rng, height, cfg.room_size)
    t = float(rng.uniform(*cfg.wall_thickness))
    walls: list[Rect] = [(*_span(float(b), t, res), 0.0, height) for b in xs[1:-1]]
    walls += [(0.0, width, *_span(float(b), t, res)) for b in ys[1:-1]]
    nc, nr = len(xs) - 1, len(ys) - 1
    pairs = [_edge((r, c), m) for r in range(nr) for c in range(nc) for m in _neighbours((r, c), nc, nr)]
    pairs = sorted(set(pairs))
    order = rng.permutation(len(pairs))
    parent = {(r, c): (r, c) for r in range(nr) for c in range(nc)}

    def root(n: Node) -> Node:
        while parent[n] != n:
            n = parent[n]
        return n

    doors, rest = [], []
    for k in order:  # random Kruskal: a uniformly shuffled spanning tree
        a, b = pairs[int(k)]
        if root(a) != root(b):
            parent[root(a)] = root(b)
            doors.append((a, b))
        else:
            rest.append((a, b))
    doors += rest[:int(rng.integers(cfg.extra_doors[0], cfg.extra_doors[1] + 1))]
    free, lanes = [], []
    degree = dict.fromkeys(parent, 0)
    for a, b in doors:
        degree[a] += 1
        degree[b] += 1
        d = float(rng.uniform(*cfg.door_width))
        vertical_wall = a[0] == b[0]  # side by side: the wall between them runs along y
        if vertical_wall:
            lo, hi = float(ys[a[0]]) + t / 2 + 0.3 + d / 2, float(ys[a[0] + 1]) - t / 2 - 0.3 - d / 2
            rect = (*_span(float(xs[b[1]]), t, res), *_span(float(rng.uniform(lo, hi)), d, res))
        else:
            lo, hi = float(xs[a[1]]) + t / 2 + 0.3 + d / 2, float(xs[a[1] + 1]) - t / 2 - 0.3 - d / 2
            rect = (*_span(float(rng.uniform(lo, hi)), d, res), *_span(float(ys[b[0]]), t, res))
        free.append(rect)
        lanes.append(Lane(rect, "x" if vertical_wall else "y"))
    shape = (round(height / res), round(width / res))
    occupied = _rasterize(shape, res, walls) & ~_rasterize(shape, res, free)
    return occupied, tuple(lanes), sum(d == 1 for d in degree.values()), "rooms"


def _draw_warehouse(rng: np.random.Generator, cfg: WarehouseConfig) -> tuple[np.ndarray, tuple[Lane, ...], int, str]:
    """Rows of shelves along x between two end aisles, stacked in y with an aisle below, between and
    above them (inner aisles single lane with probability ``narrow_share``), each row cut into blocks
    by single-lane cross aisles, some inner aisles closed at one end by a cap; then, with probability
    1/2, the whole map transposed (rows along y)."""
    res = cfg.resolution
    width, height = _snap(float(rng.uniform(*cfg.width)), res), _snap(float(rng.uniform(*cfg.height)), res)
    left = _snap(float(rng.uniform(*cfg.end_aisle_width)), res)
    right = width - _snap(float(rng.uniform(*cfg.end_aisle_width)), res)
    share = float(rng.uniform(*cfg.narrow_share))
    aisles = [(0.0, _snap(float(rng.uniform(*cfg.aisle_width)), res))]  # (y0, y1), bottom first
    rows: list[tuple[float, float]] = []  # rows[k] lies between aisles[k] and aisles[k + 1]
    while True:
        depth = float(rng.uniform(*cfg.shelf_depth))
        narrow = rng.random() < share
        aisle = float(rng.uniform(*(cfg.narrow_aisle_width if narrow else cfg.aisle_width)))
        y0 = aisles[-1][1]
        if y0 + depth + aisle + cfg.aisle_width[1] > height:  # no room for this row, its aisle and more
            break
        rows.append((y0, _snap(y0 + depth, res)))
        aisles.append((rows[-1][1], _snap(rows[-1][1] + aisle, res)))
    if not rows:
        raise InvalidStateError(f"no shelf row fits in {height:g} m")
    aisles[-1] = (aisles[-1][0], height)  # the top aisle takes what is left: at least a two-lane aisle
    shelves: list[Rect] = []
    cuts: list[list[tuple[float, float]]] = []  # each row's cross aisles (x0, x1)
    lanes: list[Lane] = []
    for y0, y1 in rows:
        x, row_cuts = left, []
        while True:
            x_end = _snap(x + float(rng.uniform(*cfg.block_length)), res)
            cw = _snap(float(rng.uniform(*cfg.cross_aisle_width)), res)
            if x_end + cw + cfg.block_length[0] > right:
                shelves.append((x, right, y0, y1))
                break
            shelves.append((x, x_end, y0, y1))
            row_cuts.append((x_end, x_end + cw))
            lanes.append(Lane((x_end, x_end + cw, y0, y1), "y"))
            x = x_end + cw
        cuts.append(row_cuts)
    inner = list(range(1, len(aisles) - 1))
    closed = rng.choice(inner, size=min(len(inner), int(rng.integers(cfg.closed_aisles[0], cfg.closed_aisles[1] + 1))),
                        replace=False) if inner else []
    caps = {}
    for k in closed:
        cap = _snap(float(rng.uniform(*cfg.shelf_depth)), res)
        caps[int(k)] = (left, left + cap) if rng.random() < 0.5 else (right - cap, right)
        shelves.append((*caps[int(k)], *aisles[int(k)]))
    for k in inner:
        a0, a1 = aisles[k]
        if a1 - a0 >= 2 * cfg.robot_size - 1e-9:
            continue
        blocked = sorted([*cuts[k - 1], *cuts[k], *([caps[k]] if k in caps else [])])
        x = left
        for c0, c1 in [*blocked, (right, right)]:
            if c0 - res > x + res:
                lanes.append(Lane((x + res, c0 - res, a0, a1), "x"))
            x = max(x, c1)
    occupied = _rasterize((round(height / res), round(width / res)), res, shelves)
    if rng.random() < 0.5:
        return occupied.T.copy(), tuple(Lane((y0, y1, x0, x1), "y" if lane.axis == "x" else "x")
                                        for lane in lanes for x0, x1, y0, y1 in [lane.rect]), len(caps), "rows along y"
    return occupied, tuple(lanes), len(caps), "rows along x"


def _walk(rng: np.random.Generator, start: Node, taken: set[Node], nx: int, ny: int, length: int) -> list[Node]:
    """A random self-avoiding walk of at most ``length`` steps from ``start`` through junctions not in ``taken``."""
    path = [start]
    while len(path) <= length:
        options = [m for m in _neighbours(path[-1], nx, ny) if m not in taken and m not in path]
        if not options:
            break
        path.append(options[int(rng.integers(len(options)))])
    return path


def _draw_puzzle(rng: np.random.Generator, cfg: PuzzleConfig) -> tuple[np.ndarray, tuple[Lane, ...], int, str]:
    """One room (a 2 x 2 block of junctions) and single-lane corridors: ``dead_end``, a blind corridor
    walked from the room; ``loop``, a ring of junctions round a solid block, joined to the room by
    one corridor; ``connector``, a corridor walked from the room to a second room."""
    kind = cfg.kind if cfg.kind != "any" else PUZZLE_KINDS[int(rng.integers(len(PUZZLE_KINDS)))]
    nx, px = _lattice_size(rng, cfg.size, cfg.pitch, cfg.resolution, least={"dead_end": 3, "loop": 4}.get(kind, 5))
    ny, py = _lattice_size(rng, cfg.size, (px, px), cfg.resolution, least=3)
    top = int(rng.integers(ny - 1))
    room = (top, 0, top + 1, 1)
    taken = {(top, 0), (top, 1), (top + 1, 0), (top + 1, 1)}
    rooms = [room]
    chain: list[list[Node]] = []
    door = (top + int(rng.integers(2)), 1)  # the room's junction a corridor leaves from
    if kind == "dead_end":
        first = (door[0], 2)
        chain.append([door, *_walk(rng, first, taken, nx, ny, int(rng.integers(3, nx * ny)))])
    elif kind == "loop":
        i0 = int(rng.integers(0, min(door[0], ny - 2) + 1))
        i1 = int(rng.integers(max(door[0], i0 + 1), ny))
        j1 = int(rng.integers(3, nx))
        ring = ([(i0, j) for j in range(2, j1 + 1)] + [(i, j1) for i in range(i0 + 1, i1 + 1)]
                + [(i1, j) for j in range(j1 - 1, 1, -1)] + [(i, 2) for i in range(i1 - 1, i0, -1)])
        chain += [[door, (door[0], 2)], [*ring, ring[0]]]
    else:
        far = [(i, j) for i in range(ny - 1) for j in range(3, nx - 1)]
        if not far:
            raise InvalidStateError("no room for a second room")
        i, j = far[int(rng.integers(len(far)))]
        rooms.append((i, j, i + 1, j + 1))
        goal = {(i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1)}
        path = [door, (door[0], 2)]
        while path[-1] not in goal:  # a random monotone staircase towards the second room
            (a, b), (gi, gj) = path[-1], min(goal, key=lambda g: abs(g[0] - path[-1][0]) + abs(g[1] - path[-1][1]))
            steps = [(a + np.sign(gi - a), b)] * (a != gi) + [(a, b + np.sign(gj - b))] * (b != gj)
            path.append(tuple(int(v) for v in steps[int(rng.integers(len(steps)))]))
        chain.append(path)
    edges = {_edge(a, b): float(rng.uniform(*cfg.corridor_width)) for path in chain for a, b in zip(path, path[1:])}
    occupied, lanes, dead = _Lattice(nx, ny, px, py, edges, tuple(rooms)).carve(cfg.resolution, cfg.robot_size)
    return occupied, lanes, dead, kind


# --- generation, the registry, sources ----------------------------------------------------------------

def _generate(family: str, draw: Callable[[np.random.Generator, Any], tuple[np.ndarray, tuple[Lane, ...], int, str]],
              seed: int, config: Any) -> FamilyMap:
    """The checked map of ``seed`` (``numpy.random.default_rng(seed)``): draws until one passes
    :func:`check_family_map`, or :class:`ConfigError` after ``max_attempts``."""
    check_seed("seed", seed)
    rng = np.random.default_rng(seed)
    last: list[str] = []
    for attempt in range(1, config.max_attempts + 1):
        try:
            occupied, lanes, dead_ends, kind = draw(rng, config)
        except InvalidStateError as exc:  # a layout that does not fit the drawn size
            last = [str(exc)]
            continue
        grid = OccupancyGrid(occupied, config.resolution, name=f"generated-{family}-{seed}")
        topology = free_space_topology(grid, config.robot_size)
        fmap = FamilyMap(grid, family, int(seed), kind, lanes, dead_ends, topology[1], attempt)
        last = _problems(fmap, config.robot_size, topology)
        if not last:
            return fmap
    raise ConfigError("seed", f"no valid {family} map for seed {seed} in {config.max_attempts} attempts "
                              f"(last: {'; '.join(last)})")


@dataclass(frozen=True)
class MapFamily:
    """A family: its config class (every field an option of its map source) and its generator."""

    name: str
    config: type
    generate: Callable[[int, Any], GeneratedMap | FamilyMap]
    summary: str


MAP_FAMILIES: dict[str, MapFamily] = {
    "walls": MapFamily("walls", MapGeneratorConfig, generate_map,
                       "walls crossed by single-lane passages with bends and chambers (generated_maps)"),
    "corridors": MapFamily("corridors", CorridorsConfig, functools.partial(_generate, "corridors", _draw_corridors),
                           "a maze of 0.45-1.0 m corridors with dead ends, loops and small rooms"),
    "rooms": MapFamily("rooms", RoomsConfig, functools.partial(_generate, "rooms", _draw_rooms),
                       "rooms joined by single-robot doors, some rooms with one door"),
    "warehouse": MapFamily("warehouse", WarehouseConfig, functools.partial(_generate, "warehouse", _draw_warehouse),
                           "shelf rows with two-lane and single-lane aisles and single-lane cross aisles"),
    "puzzle": MapFamily("puzzle", PuzzleConfig, functools.partial(_generate, "puzzle", _draw_puzzle),
                        "a 3-8 m map of one dead end, one loop or one connector"),
}
"""The map families by name; ``walls`` is :func:`~narrowpass.world.generated_maps.generate_map`."""


def map_family(name: str, field: str = "family") -> MapFamily:
    """The family ``name`` of :data:`MAP_FAMILIES`, or :class:`ConfigError` naming ``field`` and the families."""
    if name not in MAP_FAMILIES:
        raise ConfigError(field, f"unknown map family {name!r}; choose one of {', '.join(MAP_FAMILIES)} (a generated "
                                 "map is 'generated:SEED', the walls family, or 'generated:FAMILY:SEED')")
    return MAP_FAMILIES[name]


def generate_family_map(family: str, seed: int, config: Any = None) -> GeneratedMap | FamilyMap:
    """The checked map of ``seed`` in ``family`` (:data:`MAP_FAMILIES`), with ``config`` (the family's
    config class; default its defaults): a :class:`~narrowpass.world.generated_maps.GeneratedMap`
    for ``walls``, else a :class:`FamilyMap`; both have ``.grid`` and ``.fingerprint``."""
    spec = map_family(family)
    config = spec.config() if config is None else config
    if not isinstance(config, spec.config):
        raise ConfigError("config", f"the {family} family takes a {spec.config.__name__}, got {type(config).__name__}")
    return spec.generate(seed, config)


def map_group(name: str) -> str:
    """The family of a generated map from its grid's name (``generated-FAMILY-SEED``; ``generated-SEED`` is
    today's ``walls``); any other map's own name (rows of results grouped per family)."""
    parts = name.split("-")
    if parts[0] == "generated" and parts[-1].isdigit():
        family = "-".join(parts[1:-1]) or "walls"
        if family in MAP_FAMILIES:
            return family
    return name


def family_map_source(family: str, seed: int, overrides: Mapping[str, Any] | None = None) -> str:
    """The map source naming ``generate_family_map(family, seed, config)``, with ``config`` the family's
    defaults replaced by ``overrides`` (field -> value; a range as a ``(low, high)`` pair):
    ``"generated:rooms:12"``, ``"generated:puzzle:3:kind=loop,size=4.0-6.0"``."""
    spec = map_family(family)
    check_seed("seed", seed)
    text = f"generated:{family}:{int(seed)}"
    if overrides:
        replace(spec.config(), **_checked_overrides(spec, overrides))  # refuse what the source would
        parts = [f"{k}={'-'.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in overrides.items()]
        text += ":" + ",".join(parts)
    return text


def _checked_overrides(spec: MapFamily, overrides: Mapping[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(spec.config)}
    for key in overrides:
        if key not in names:
            raise ConfigError(key, f"not a setting of the {spec.name} family; its settings: {', '.join(sorted(names))}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


def _parse_value(spec: MapFamily, key: str, text: str) -> Any:
    """``text`` as the type of ``key``'s default: ``lo-hi`` (or one value, ``lo = hi``) for a range."""
    default = getattr(spec.config(), key)
    kind = type(default[0]) if isinstance(default, tuple) else type(default)
    try:
        if isinstance(default, tuple):
            lo, sep, hi = text.partition("-")
            return (kind(lo), kind(hi if sep else lo))
        return kind(text)
    except ValueError:
        what = f"a range lo-hi of {kind.__name__}s" if isinstance(default, tuple) else f"a {kind.__name__}"
        raise ConfigError(key, f"{text!r} is not {what}") from None


def parse_map_source(source: str) -> tuple[str, int, dict[str, Any]]:
    """``(family, seed, overrides)`` of ``"generated:SEED"`` (the walls family) or
    ``"generated:FAMILY:SEED[:key=value,key=lo-hi,...]"``; :class:`ConfigError` naming what is wrong."""
    syntax = (f"a generated map is 'generated:SEED' or 'generated:FAMILY:SEED[:key=value,key=lo-hi,...]' with SEED "
              f"an integer in [0, 2**63) and FAMILY one of {', '.join(MAP_FAMILIES)}")
    parts = source.removeprefix("generated:").split(":")
    if parts[0].lstrip("-").isdigit():
        parts.insert(0, "walls")
    if len(parts) not in (2, 3):
        raise ConfigError("map", f"{source!r}: {syntax}")
    spec = map_family(parts[0], field="map")
    try:
        seed = int(parts[1])
        check_seed("seed", seed)
    except (ValueError, ConfigError):
        raise ConfigError("map", f"{source!r}: {syntax}") from None
    overrides: dict[str, Any] = {}
    for item in parts[2].split(",") if len(parts) == 3 else []:
        key, sep, value = (part.strip() for part in item.partition("="))
        if not sep:
            raise ConfigError("map", f"{source!r}: options are key=value or key=lo-hi, got {item!r}")
        _checked_overrides(spec, {key: value})
        overrides[key] = _parse_value(spec, key, value)
    replace(spec.config(), **overrides)  # the config's own checks, naming the field
    return spec.name, seed, overrides


def map_from_source(source: str) -> GeneratedMap | FamilyMap:
    """The checked map a ``generated:...`` source names (:func:`parse_map_source`)."""
    family, seed, overrides = parse_map_source(source)
    spec = MAP_FAMILIES[family]
    return generate_family_map(family, seed, replace(spec.config(), **overrides) if overrides else None)
