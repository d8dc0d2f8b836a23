"""Seeded procedural narrow-passage maps (docs/world.md#generated-maps, design section 10).

A map is ``width x height`` metres at ``resolution`` m/cell. ``1-3`` walls run from the bottom
edge to the top edge, each ``thickness`` metres thick, with open areas between them and beside
them; each wall is crossed by ``1-3`` passages. A passage is a single-lane corridor (nominal
width ``0.45-0.75 m`` for a ``0.40 m`` robot: one robot fits, two side by side do not) that runs
across the wall horizontally, bends up to ``max_bends`` times (a vertical leg between two
horizontal ones), and holds zero or more *chambers*: rectangles at least ``2 robot_size + 0.1 m``
high and ``chamber_length`` long, off-centre by a random amount, where two robots can pass; at
least 0.5 m of single-lane corridor stays on each side of a chamber.
Optional *clutter*: axis-aligned boxes in the open areas, kept away from the passages' mouths.

Cells are rasterized by centre, as the reference map (:mod:`narrowpass.maps.builtin`): a cell is
occupied when its centre lies in a wall and outside every passage, or in a clutter box.

Every map is checked after rasterization (:func:`check_generated_map`): each passage on its own
(the wall's other passages closed) joins its two mouths for one robot (a sound lattice test,
:class:`~narrowpass.world.reachability.PositionLattice` at the cell size: ``True`` is a proof), no
passage fits two robots side by side outside its chambers, and all mouths of all passages lie in
one connected free space (clutter never cuts an area off). A draw that fails is redrawn from the
same seeded stream, so :func:`generate_map` returns a checked map for every seed. The map's
``fingerprint`` is that of its grid (:meth:`OccupancyGrid.fingerprint`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from narrowpass.core.errors import ConfigError, check_number
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.reachability import PositionLattice

Rect = tuple[float, float, float, float]
"""``(xmin, xmax, ymin, ymax)`` in metres."""


def check_ranges(config: object, integer: tuple[str, ...] = ()) -> None:
    """Raise :class:`ConfigError` naming the field unless every tuple field of the dataclass ``config``
    is a ``(low, high)`` pair of non-negative numbers with ``low <= high`` (whole numbers for the
    fields named in ``integer``): the one rule for the generators' ranges."""
    for f in fields(config):  # type: ignore[arg-type]
        v = getattr(config, f.name)
        if isinstance(v, tuple):
            if len(v) != 2:
                raise ConfigError(f.name, f"must be a (low, high) pair, got {v!r}")
            for x in v:
                check_number(f.name, x, nonnegative=True, integer=f.name in integer)
            if v[0] > v[1]:
                raise ConfigError(f.name, f"low {v[0]} exceeds high {v[1]}")


@dataclass(frozen=True)
class MapGeneratorConfig:
    """Ranges ``(low, high)`` the generator draws from uniformly (integers inclusive)."""

    width: tuple[float, float] = (8.0, 30.0)
    height: tuple[float, float] = (8.0, 30.0)
    resolution: float = 0.06
    walls: tuple[int, int] = (1, 3)
    passages_per_wall: tuple[int, int] = (1, 3)
    corridor_width: tuple[float, float] = (0.45, 0.75)
    thickness: tuple[float, float] = (1.0, 5.0)  # of a wall: the length of its passages
    open_width: float = 1.6  # least width of an open area beside or between walls
    max_bends: int = 2
    bend_probability: float = 0.5  # per possible bend
    bend_offset: tuple[float, float] = (0.6, 2.0)  # vertical leg of a bend
    chambers: tuple[int, int] = (0, 2)  # per passage, where its straight legs are long enough
    chamber_length: tuple[float, float] = (0.7, 2.0)
    chamber_height: tuple[float, float] = (0.9, 1.8)
    clutter: tuple[int, int] = (0, 12)  # boxes in the open areas
    clutter_size: tuple[float, float] = (0.2, 0.8)
    robot_size: float = 0.40
    max_attempts: int = 50

    def __post_init__(self) -> None:
        check_ranges(self, ("walls", "passages_per_wall", "chambers", "clutter"))
        for name in ("resolution", "open_width", "robot_size"):
            check_number(name, getattr(self, name), positive=True)
        check_number("max_bends", self.max_bends, nonnegative=True, integer=True)
        check_number("max_attempts", self.max_attempts, positive=True, integer=True)
        check_number("bend_probability", self.bend_probability, nonnegative=True, at_most=1.0)
        if self.walls[0] < 1 or self.passages_per_wall[0] < 1:
            raise ConfigError("walls" if self.walls[0] < 1 else "passages_per_wall", "needs at least 1")
        lo, hi = self.corridor_width
        if lo < self.robot_size or hi >= 2 * self.robot_size:
            raise ConfigError("corridor_width", f"({lo}, {hi}) m must lie in [robot_size, 2 robot_size) = "
                                                f"[{self.robot_size}, {2 * self.robot_size}) for single-lane passages")
        if self.chamber_height[0] < 2 * self.robot_size + 0.1:
            raise ConfigError("chamber_height", f"{self.chamber_height[0]} m cannot hold two {self.robot_size} m robots "
                                                "side by side (needs 2 robot_size + 0.1 m)")
        if self.width[0] < 2 * self.open_width + self.thickness[0] or self.height[0] < 2.0:
            raise ConfigError("width", f"{self.width[0]} m leaves no room for one wall and two open areas")


@dataclass(frozen=True)
class Passage:
    """One passage through wall ``wall``: its free rectangles and the two mouths (robot centres
    just outside the wall, left and right, where a robot enters it)."""

    wall: int
    width: float
    rects: tuple[Rect, ...]
    chambers: tuple[Rect, ...]
    left_mouth: tuple[float, float]
    right_mouth: tuple[float, float]
    bends: int


@dataclass(frozen=True, eq=False)
class GeneratedMap:
    """A checked generated map: the grid, its walls ``(x0, x1)``, passages, clutter and seed."""

    grid: OccupancyGrid
    seed: int
    walls: tuple[tuple[float, float], ...]
    passages: tuple[Passage, ...]
    clutter: tuple[Rect, ...]
    attempts: int

    @property
    def fingerprint(self) -> str:
        return self.grid.fingerprint()


def _rasterize(shape: tuple[int, int], res: float, rects: list[Rect] | tuple[Rect, ...]) -> np.ndarray:
    """Cells whose centre lies in any of ``rects``."""
    rows, cols = shape
    out = np.zeros(shape, dtype=bool)
    for x0, x1, y0, y1 in rects:
        j0, j1 = max(0, math.ceil(x0 / res - 0.5)), min(cols, math.floor(x1 / res - 0.5) + 1)
        i0, i1 = max(0, math.ceil(y0 / res - 0.5)), min(rows, math.floor(y1 / res - 0.5) + 1)
        if j0 < j1 and i0 < i1:
            out[i0:i1, j0:j1] = True
    return out


def _draw_passage(rng: np.random.Generator, cfg: MapGeneratorConfig, wall: int, x0: float, x1: float,
                  height: float, taken: list[tuple[float, float]]) -> Passage | None:
    """A passage across ``[x0, x1]`` whose vertical band avoids ``taken`` (or None after 30 tries)."""
    w = float(rng.uniform(*cfg.corridor_width))
    thickness = x1 - x0
    for _ in range(30):
        # bends: each needs a 0.6 m straight leg on both sides of its vertical leg
        n_bends = 0
        for _ in range(cfg.max_bends):
            if thickness >= 1.2 * (n_bends + 2) and rng.random() < cfg.bend_probability:
                n_bends += 1
        xs = np.sort(rng.uniform(x0 + 0.6, x1 - 0.6, n_bends)) if n_bends else np.empty(0)
        if n_bends and (np.diff(np.concatenate([[x0], xs, [x1]])) < 0.6).any():
            continue
        y = float(rng.uniform(0.5 + w, height - 0.5 - w))
        ys = [y]
        for _ in range(n_bends):
            ys.append(ys[-1] + float(rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.bend_offset)))
        breaks = [x0 - 0.3, *xs.tolist(), x1 + 0.3]  # legs reach into the open areas, so the mouths are open
        rects: list[Rect] = []
        legs: list[tuple[float, float, float]] = []  # horizontal legs (xa, xb, y)
        for k, yk in enumerate(ys):
            xa = breaks[k] - (w / 2 if k else 0.0)
            xb = breaks[k + 1] + (w / 2 if k < n_bends else 0.0)
            rects.append((xa, xb, yk - w / 2, yk + w / 2))
            legs.append((max(xa, x0), min(xb, x1), yk))
            if k < n_bends:
                lo, hi = sorted((yk, ys[k + 1]))
                rects.append((xs[k] - w / 2, xs[k] + w / 2, lo - w / 2, hi + w / 2))
        chambers: list[Rect] = []
        for _ in range(int(rng.integers(cfg.chambers[0], cfg.chambers[1] + 1))):
            xa, xb, yk = legs[int(rng.integers(len(legs)))]
            length = float(rng.uniform(*cfg.chamber_length))
            if xb - xa < length + 1.0:  # leave single-lane corridor (0.5 m, more than a robot) on both sides of it
                continue
            cx = float(rng.uniform(xa + 0.5 + length / 2, xb - 0.5 - length / 2))
            ch = float(rng.uniform(*cfg.chamber_height))
            off = float(rng.uniform(-(ch - w) / 2, (ch - w) / 2))  # off-centre, the corridor still inside
            c = (cx - length / 2, cx + length / 2, yk + off - ch / 2, yk + off + ch / 2)
            if any(c[0] < o[1] + 0.4 and o[0] < c[1] + 0.4 for o in chambers):
                continue
            chambers.append(c)
        lo = min(r[2] for r in rects + chambers)
        hi = max(r[3] for r in rects + chambers)
        if lo < 0.3 or hi > height - 0.3 or any(lo < b + 0.5 and a < hi + 0.5 for a, b in taken):
            continue
        h = cfg.robot_size / 2
        return Passage(wall, w, tuple(rects), tuple(chambers), (x0 - h - 0.1, ys[0]), (x1 + h + 0.1, ys[-1]), n_bends)
    return None


def _draw(rng: np.random.Generator, cfg: MapGeneratorConfig) -> tuple[float, float, list, list[Passage], list[Rect]]:
    width = float(rng.uniform(*cfg.width))
    height = float(rng.uniform(*cfg.height))
    n_walls = int(rng.integers(cfg.walls[0], cfg.walls[1] + 1))
    while n_walls > 1 and width < (n_walls + 1) * cfg.open_width + n_walls * cfg.thickness[0]:
        n_walls -= 1
    thick = rng.uniform(*cfg.thickness, n_walls)
    spare = width - (n_walls + 1) * cfg.open_width - thick.sum()
    if spare < 0:
        thick *= (width - (n_walls + 1) * cfg.open_width) / thick.sum()
        spare = 0.0
    gaps = cfg.open_width + spare * rng.dirichlet(np.ones(n_walls + 1))
    walls, x = [], 0.0
    for k in range(n_walls):
        x += gaps[k]
        walls.append((x, x + float(thick[k])))
        x += float(thick[k])
    passages: list[Passage] = []
    for k, (x0, x1) in enumerate(walls):
        taken: list[tuple[float, float]] = []
        for _ in range(int(rng.integers(cfg.passages_per_wall[0], cfg.passages_per_wall[1] + 1))):
            p = _draw_passage(rng, cfg, k, x0, x1, height, taken)
            if p is not None:
                passages.append(p)
                taken.append((min(r[2] for r in p.rects + p.chambers), max(r[3] for r in p.rects + p.chambers)))
    clutter: list[Rect] = []
    mouths = [m for p in passages for m in (p.left_mouth, p.right_mouth)]
    for _ in range(int(rng.integers(cfg.clutter[0], cfg.clutter[1] + 1))):
        sx, sy = rng.uniform(*cfg.clutter_size, 2)
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        box = (cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2)
        in_wall = any(box[0] < b + 0.8 and a - 0.8 < box[1] for a, b in walls)  # a robot's room beside walls
        near_mouth = any(abs(mx - cx) < 1.2 + sx / 2 and abs(my - cy) < 1.2 + sy / 2 for mx, my in mouths)
        if not (in_wall or near_mouth):
            clutter.append(box)
    return width, height, walls, passages, clutter


def _occupancy(shape: tuple[int, int], res: float, height: float, walls: list, passages: list[Passage],
               clutter: list[Rect], open_only: int | None = None) -> np.ndarray:
    """The occupancy; with ``open_only = k`` every passage except ``k`` of its wall is closed."""
    wall_cells = _rasterize(shape, res, [(a, b, -1.0, height + 1.0) for a, b in walls])
    keep = [p for n, p in enumerate(passages) if open_only is None or n == open_only
            or p.wall != passages[open_only].wall]
    free = _rasterize(shape, res, [r for p in keep for r in p.rects + p.chambers])
    return (wall_cells & ~free) | _rasterize(shape, res, clutter)


def check_generated_map(gmap: GeneratedMap, robot_size: float = 0.40) -> list[str]:
    """What is wrong with ``gmap`` (empty list: nothing); see the module docstring."""
    grid = gmap.grid
    res = grid.resolution
    height = grid.size_m[1]
    problems = []
    if not gmap.passages or {p.wall for p in gmap.passages} != set(range(len(gmap.walls))):
        problems.append("a wall has no passage")
    lattice = PositionLattice(CollisionModel(grid, robot_size), step=res)
    labels = set()
    for n, p in enumerate(gmap.passages):
        alone = OccupancyGrid(_occupancy(grid.shape, res, height, list(gmap.walls), list(gmap.passages),
                                         list(gmap.clutter), open_only=n), res)
        x_lo, x_hi = gmap.walls[p.wall]
        # only the passage's own wall matters: crop to it and its two mouths
        j0, j1 = max(0, int((x_lo - 1.0) / res)), min(grid.width, int(math.ceil((x_hi + 1.0) / res)))
        crop = OccupancyGrid(alone.occupied[:, j0:j1], res, (j0 * res, 0.0))
        sub = PositionLattice(CollisionModel(crop, robot_size), step=res)
        a, b = np.asarray(p.left_mouth), np.asarray(p.right_mouth)
        la = sub.component(a)
        if la == 0 or la != sub.component(b):
            problems.append(f"passage {n} (wall {p.wall}) does not let one robot through")
        labels.update({lattice.component(a), lattice.component(b)})
        # single lane: outside chambers, every column of a horizontal leg leaves < 2 robots of free run
        wide = [r for r in p.rects if r[3] - r[2] > p.width + 1e-9] + list(p.chambers)  # bends' legs, chambers
        for x0, x1, y0, y1 in p.rects:
            if y1 - y0 > p.width + 1e-9:
                continue
            first, last = math.ceil(max(x0, x_lo) / res - 0.5), math.floor(min(x1, x_hi) / res - 0.5)
            cols = [c for c in range(first, last + 1)
                    if not any(cx0 - res <= (c + 0.5) * res <= cx1 + res for cx0, cx1, _, _ in wide)]
            centre = int((y0 + y1) / 2 / res)
            for c in cols:
                if _free_run(grid.occupied[:, c], centre) * res >= 2 * robot_size:
                    problems.append(f"passage {n} fits two robots side by side at x = {(c + 0.5) * res:.2f} m")
                    break
    if 0 in labels or len(labels) != 1:
        problems.append("the free space is not connected (a mouth is blocked or cut off)")
    return problems


def _free_run(column: np.ndarray, row: int) -> int:
    """Length (cells) of the free run of ``column`` that holds ``row`` (0 if that cell is occupied)."""
    if column[row]:
        return 0
    occupied = np.flatnonzero(column)
    below, above = occupied[occupied < row], occupied[occupied > row]
    return int((above[0] if len(above) else len(column)) - (below[-1] + 1 if len(below) else 0))


def generate_map(seed: int, config: MapGeneratorConfig | None = None) -> GeneratedMap:
    """The checked map of ``seed`` (``numpy.random.default_rng(seed)``; the same seed, the same map)."""
    cfg = config or MapGeneratorConfig()
    check_number("seed", seed, nonnegative=True, integer=True)
    rng = np.random.default_rng(seed)
    last: list[str] = []
    for attempt in range(1, cfg.max_attempts + 1):
        width, height, walls, passages, clutter = _draw(rng, cfg)
        if len({p.wall for p in passages}) != len(walls):
            last = ["a wall got no passage"]
            continue
        shape = (math.ceil(height / cfg.resolution - 1e-9), math.ceil(width / cfg.resolution - 1e-9))
        occ = _occupancy(shape, cfg.resolution, height, walls, passages, clutter)
        grid = OccupancyGrid(occ, cfg.resolution, name=f"generated-{seed}")
        gmap = GeneratedMap(grid, int(seed), tuple(walls), tuple(passages), tuple(clutter), attempt)
        last = check_generated_map(gmap, cfg.robot_size)
        if not last:
            return gmap
    raise ConfigError("seed", f"no valid map for seed {seed} in {cfg.max_attempts} attempts (last: {'; '.join(last)})")
