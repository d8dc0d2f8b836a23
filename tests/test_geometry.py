"""Property tests of :mod:`narrowpass.world.geometry` against independent shapely oracles.

Every check of :class:`CollisionModel` is compared with a geometric oracle built from shapely
polygons in *world* coordinates (cell boxes, robot squares, convex hulls of swept squares), never
with the module's own cell arithmetic.

Contact convention under test: shapes that only touch (shared boundary, zero area) do not
collide; overlaps thinner than ``1e-9`` cells (robot-obstacle) or ``1e-9`` m (robot-robot) count
as touching. Two kinds of inputs are used:

* *dyadic* inputs (resolutions 1/8, 1/4, 1/2; coordinates multiples of 1/64 m; sizes multiples of
  1/32 m): every coordinate, difference and area is exact in binary floating point, so the oracle
  and the model see the same numbers and must agree on every draw, touching cases included;
* *random float* inputs: draws whose answer depends on the rounding of a contact (an edge within
  a few 1e-9 cells of a decision boundary, or a positive overlap thinner than about 1e-9 cells)
  are ambiguous by design and are skipped (per position; ``assume`` when a whole draw is).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, event, given, settings, target
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from shapely.geometry import LineString, Point, box
from shapely.ops import unary_union

from narrowpass.core.errors import ConfigError
from narrowpass.maps import narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geometry import CollisionModel, h2h_collision

# --- tolerances -----------------------------------------------------------------------------
AMBIG_CELLS = 4e-9
"""An edge closer than this (in cells) to a decision line makes a random-float draw ambiguous."""
AREA_TOL = 1e-12
"""Overlap area (cells^2) above which the oracle calls an overlap positive."""
AREA_AMBIG = 1e-9
"""Positive overlaps (cells^2) at most this large are ambiguous for random-float draws."""
H2H_AMBIG = 4e-9
"""Robot-robot ambiguity band (m); the model treats overlaps under 1e-9 m as touching."""

COMMON = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])

DYADIC_RES = (0.125, 0.25, 0.5)


# --- oracle geometry (shapely, world coordinates) -------------------------------------------
def cell_box(grid: OccupancyGrid, i: int, j: int):
    x0, y0 = grid.origin
    r = grid.resolution
    return box(x0 + j * r, y0 + i * r, x0 + (j + 1) * r, y0 + (i + 1) * r)


def occupied_union(grid: OccupancyGrid):
    cells = [cell_box(grid, i, j) for i, j in zip(*np.nonzero(np.asarray(grid.occupied)))]
    return unary_union(cells) if cells else shapely.Polygon()


def map_rect(grid: OccupancyGrid):
    x0, y0 = grid.origin
    r = grid.resolution
    h, w = np.asarray(grid.occupied).shape
    return box(x0, y0, x0 + w * r, y0 + h * r)


def squares(pts: np.ndarray, size: float):
    """Robot footprints (shapely polygons) of side ``size`` centred at ``pts`` (N, 2)."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    half = size / 2
    return shapely.box(pts[:, 0] - half, pts[:, 1] - half, pts[:, 0] + half, pts[:, 1] + half)


def corners(pts: np.ndarray, size: float) -> np.ndarray:
    """(N, 4, 2) corners of the footprints."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    half = size / 2
    offs = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    return pts[:, None, :] + offs[None]


def swept_hulls(p0: np.ndarray, p1: np.ndarray, size: float):
    """Convex hull of the two end footprints = region swept by the translating square."""
    pts = np.concatenate([corners(p0, size), corners(p1, size)], axis=1)  # (N, 8, 2)
    return shapely.convex_hull(shapely.multipoints(pts))


def overlap_cells2(polys, union, res: float) -> np.ndarray:
    """Area (in cells^2) of each polygon's intersection with ``union``."""
    return shapely.area(shapely.intersection(polys, union)) / (res * res)


def interiors_meet(a, b) -> np.ndarray:
    """Exact predicate: the interiors intersect (= positive-area overlap for polygons)."""
    return np.asarray(shapely.relate_pattern(a, b, "T********"), dtype=bool)


def grid_line_distance(coord: np.ndarray, origin: float, res: float) -> np.ndarray:
    """Distance (in cells) from ``coord`` to the nearest grid line ``origin + k * res``."""
    e = (np.asarray(coord, dtype=float) - origin) / res
    return np.abs(e - np.round(e))


def edges_near_grid_lines(grid: OccupancyGrid, pts: np.ndarray, size: float) -> np.ndarray:
    """(N,): whether some footprint edge lies within AMBIG_CELLS of a grid line (random floats)."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    x0, y0 = grid.origin
    r = grid.resolution
    half = size / 2
    d = np.stack([
        grid_line_distance(pts[:, 0] - half, x0, r), grid_line_distance(pts[:, 0] + half, x0, r),
        grid_line_distance(pts[:, 1] - half, y0, r), grid_line_distance(pts[:, 1] + half, y0, r),
    ])
    return (d < AMBIG_CELLS).any(axis=0)


def edges_near_map_edge(grid: OccupancyGrid, pts: np.ndarray, size: float) -> np.ndarray:
    """(N,): whether a footprint edge lies within AMBIG_CELLS cells of the map boundary line."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    half = size / 2
    tol = AMBIG_CELLS * grid.resolution
    return (
        (np.abs(pts[:, 0] - half - xmin) < tol) | (np.abs(pts[:, 0] + half - xmax) < tol)
        | (np.abs(pts[:, 1] - half - ymin) < tol) | (np.abs(pts[:, 1] + half - ymax) < tol)
    )


def oracle_wall(grid: OccupancyGrid, pts: np.ndarray, size: float) -> np.ndarray:
    """Footprint not covered by the closed map rectangle (touching its edge is fine)."""
    return ~np.asarray(shapely.covers(map_rect(grid), squares(pts, size)), dtype=bool)


def oracle_sweep_obs(grid, union, p0, p1, size):
    """(collides, ambiguous) of the swept hull against the occupied union."""
    res = grid.resolution
    area = overlap_cells2(swept_hulls(p0, p1, size), union, res)
    coll = area > AREA_TOL
    grow = interiors_meet(swept_hulls(p0, p1, size + 2 * AMBIG_CELLS * res), union)
    shrink = interiors_meet(swept_hulls(p0, p1, max(size - 2 * AMBIG_CELLS * res, 0.0)), union)
    amb = (grow != shrink) | (coll & (area <= AREA_AMBIG))
    return coll, amb


def oracle_relative(a0, a1, b0, b1, reach):
    """Robots moving a0->a1, b0->b1 in lockstep overlap iff the relative segment
    d(t) = (a0 - b0) + t ((a1 - a0) - (b1 - b0)) enters the open square (-reach, reach)^2."""
    d0 = tuple(np.subtract(a0, b0))
    d1 = tuple(np.subtract(a1, b1))
    seg = Point(d0) if d0 == d1 else LineString([d0, d1])
    sq = box(-reach, -reach, reach, reach)
    return bool(seg.intersects(sq) and not seg.touches(sq))


def describe(grid: OccupancyGrid, size: float, **extra) -> str:
    occ = np.asarray(grid.occupied).astype(int)
    lines = [
        f"grid shape={occ.shape} res={grid.resolution!r} origin={grid.origin!r} robot_size={size!r}",
        "occupied rows (row 0 = bottom): " + repr(occ.tolist()),
    ]
    lines += [f"{k} = {v!r}" for k, v in extra.items()]
    return "\n".join(lines)


# --- strategies -----------------------------------------------------------------------------
def occupancies(h: int, w: int):
    """Hypothesis-built arrays (structured, shrink well) or seeded Bernoulli grids of any density
    (scattered cells, which hypothesis's own arrays rarely produce)."""
    return st.one_of(
        arrays(np.bool_, (h, w), elements=st.booleans()),
        st.tuples(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0)).map(
            lambda sd: np.random.default_rng(sd[0]).random((h, w)) < sd[1]),
    )


@st.composite
def random_grids(draw, max_side: int = 15):
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    occ = draw(occupancies(h, w))
    res = draw(st.one_of(st.sampled_from([0.06, 0.05, 0.1, 1 / 3, 1.0]), st.floats(0.01, 2.0)))
    # no origins within 1e-100 of zero but zero itself: GEOS, the reference, gets intersections wrong
    # near the subnormal range (boxes from y = 1.1e-308 or from the smallest normal float, 2.2e-308,
    # meet an overlapping square in area 0), while our model is right
    x0, y0 = (draw(st.floats(-10, 10, allow_subnormal=False).map(lambda v: v if abs(v) > 1e-100 else 0.0))
              for _ in range(2))
    return OccupancyGrid(occ, res, (x0, y0))


@st.composite
def robot_sizes(draw, grid: OccupancyGrid):
    """Sizes from 1/20 of a cell to a few cells more than the grid."""
    cells = draw(st.one_of(st.floats(0.05, 1.0), st.floats(0.05, max(grid.shape) + 3.0)))
    return cells * grid.resolution


def coords(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)


@st.composite
def positions(draw, grid: OccupancyGrid, size: float, max_n: int = 8, slack: float | None = None):
    """Points whose footprints may lie inside, across or outside the map."""
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    s = size if slack is None else slack
    pts = draw(st.lists(st.tuples(coords(xmin - s, xmax + s), coords(ymin - s, ymax + s)),
                        min_size=1, max_size=max_n))
    return np.array(pts, dtype=float)


@st.composite
def motion_sizes(draw, grid: OccupancyGrid):
    """Robot sizes for motion tests: mostly a fraction of the map, so that motions inside it exist."""
    return draw(st.one_of(st.floats(0.05, max(0.06, min(3.0, 0.7 * max(grid.shape)))).map(lambda c: c * grid.resolution),
                          robot_sizes(grid)))


@st.composite
def inner_positions(draw, grid: OccupancyGrid, size: float, max_n: int = 8, n: int | None = None):
    """Centres whose footprints are inside the map (or, in a quarter of the draws, stick out by at
    most half a cell)."""
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    # (-1e-6 cells: hypothesis likes interval ends, and an edge exactly on the map edge is an
    # ambiguous draw with random floats; exact contact is covered by the dyadic tests)
    e = draw(st.sampled_from([-1e-6, -1e-6, -1e-6, 0.5])) * grid.resolution
    xs = sorted((xmin + size / 2 - e, xmax - size / 2 + e))
    ys = sorted((ymin + size / 2 - e, ymax - size / 2 + e))
    k = n if n is not None else draw(st.integers(1, max_n))
    pts = draw(st.lists(st.tuples(coords(*xs), coords(*ys)), min_size=k, max_size=k))
    return np.array(pts, dtype=float)


@st.composite
def dyadic_grids(draw, max_side: int = 10):
    h = draw(st.integers(1, max_side))
    w = draw(st.integers(1, max_side))
    occ = draw(occupancies(h, w))
    res = draw(st.sampled_from(DYADIC_RES))
    x0 = draw(st.integers(-128, 128)) / 64
    y0 = draw(st.integers(-128, 128)) / 64
    return OccupancyGrid(occ, res, (x0, y0))


@st.composite
def dyadic_sizes(draw, grid: OccupancyGrid):
    kmax = int(32 * (max(grid.shape) + 2) * grid.resolution)
    return draw(st.integers(1, kmax)) / 32


@st.composite
def dyadic_coord(draw, lo: float, hi: float, origin: float, res: float, half: float):
    """A multiple of 1/64 in [lo, hi]; often one that puts a footprint edge on a grid line."""
    if draw(st.booleans()):
        k = draw(st.integers(math.floor((lo - origin) / res) - 1, math.ceil((hi - origin) / res) + 1))
        return origin + k * res + draw(st.sampled_from([-half, half]))
    return draw(st.integers(math.floor(lo * 64), math.ceil(hi * 64))) / 64


@st.composite
def dyadic_positions(draw, grid: OccupancyGrid, size: float, max_n: int = 8):
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    x0, y0 = grid.origin
    r = grid.resolution
    n = draw(st.integers(1, max_n))
    pts = [
        (draw(dyadic_coord(xmin - size, xmax + size, x0, r, size / 2)),
         draw(dyadic_coord(ymin - size, ymax + size, y0, r, size / 2)))
        for _ in range(n)
    ]
    return np.array(pts, dtype=float)


# ============================================================================================
# 1. obs_collision vs shapely on random grids
# ============================================================================================
@settings(max_examples=300, **COMMON)
@given(data=st.data())
def test_obs_collision_matches_shapely_random_grids(data):
    grid = data.draw(random_grids(), label="grid")
    size = data.draw(robot_sizes(grid), label="size")
    pts = data.draw(positions(grid, size), label="pts")
    model = CollisionModel(grid, size)
    got = model.obs_collision(pts)
    assert got.shape == (len(pts),) and got.dtype == np.bool_

    area = overlap_cells2(squares(pts, size), occupied_union(grid), grid.resolution)
    expect = area > AREA_TOL
    amb = edges_near_grid_lines(grid, pts, size) | (expect & (area <= AREA_AMBIG))
    if amb.any():
        event("some positions ambiguous (contact within ~1e-9 cells)")
    assume(not amb.all())
    bad = np.nonzero(~amb & (got != expect))[0]
    assert bad.size == 0, describe(
        grid, size, positions=pts[bad].tolist(), model=got[bad].tolist(), shapely_overlap_cells2=area[bad].tolist()
    )


# ============================================================================================
# 2. thin obstacle strictly between the footprint's corners
# ============================================================================================
@settings(max_examples=150, **COMMON)
@given(
    res=st.one_of(st.sampled_from([0.06, 0.1, 0.25]), st.floats(0.02, 1.0)),
    origin=st.tuples(coords(-5, 5), coords(-5, 5)),
    cell=st.tuples(st.integers(12, 18), st.integers(12, 18)),
    size_cells=st.floats(3.0, 10.0),
    where=st.sampled_from(["centre", "left", "right", "bottom", "top"]),
    depth=st.floats(0.01, 0.99),
)
def test_thin_obstacle_between_corners_collides(res, origin, cell, size_cells, where, depth):
    occ = np.zeros((31, 31), dtype=bool)
    occ[cell] = True
    grid = OccupancyGrid(occ, res, origin)
    size = size_cells * res
    i, j = cell
    cx = origin[0] + (j + 0.5) * res
    cy = origin[1] + (i + 0.5) * res
    half = size / 2
    # Place the footprint so that the cell is under its centre or under the middle of one edge,
    # the edge crossing the cell at `depth` (fraction of a cell inside the footprint).
    lo_x, lo_y = origin[0] + j * res, origin[1] + i * res
    if where == "centre":
        p = (cx, cy)
    elif where == "left":  # left edge crosses the cell
        p = (lo_x + (1 - depth) * res + half, cy)
    elif where == "right":
        p = (lo_x + depth * res - half, cy)
    elif where == "bottom":
        p = (cx, lo_y + (1 - depth) * res + half)
    else:
        p = (cx, lo_y + depth * res - half)
    pt = np.array([p])
    msg = describe(grid, size, position=p, where=where, depth=depth)

    # Corner-only checks miss it: no corner of the footprint is in the occupied cell.
    cs = corners(pt, size)[0]
    assert not grid.occupied_at(cs).any(), msg
    # shapely and the model both see the cell under the footprint.
    assert overlap_cells2(squares(pt, size), occupied_union(grid), res)[0] > 0.009, msg
    model = CollisionModel(grid, size)
    assert model.obs_collision(pt)[0], msg
    assert model.footprint_collides(pt)[0], msg
    assert model.sweep_collides(pt, pt)[0], msg


# ============================================================================================
# 3. footprint edges exactly on grid lines (dyadic, exact)
# ============================================================================================
@settings(max_examples=300, **COMMON)
@given(data=st.data())
def test_obs_collision_exact_on_dyadic_lattice(data):
    grid = data.draw(dyadic_grids(), label="grid")
    size = data.draw(dyadic_sizes(grid), label="size")
    pts = data.draw(dyadic_positions(grid, size), label="pts")
    got = CollisionModel(grid, size).obs_collision(pts)
    area = overlap_cells2(squares(pts, size), occupied_union(grid), grid.resolution)
    expect = area > 0  # exact: all coordinates and areas are dyadic
    aligned = ~edges_near_grid_lines(grid, pts, size)
    event("some footprint edge on a grid line" if (~aligned).any() else "no edge on a grid line")
    bad = np.nonzero(got != expect)[0]
    assert bad.size == 0, describe(
        grid, size, positions=pts[bad].tolist(), model=got[bad].tolist(), shapely_overlap_cells2=area[bad].tolist()
    )


@pytest.mark.parametrize("res", DYADIC_RES)
@pytest.mark.parametrize("size_cells", [0.5, 1, 2, 3.5])
@pytest.mark.parametrize("side", ["left", "right", "below", "above"])
def test_touching_an_occupied_cell_is_free_overlapping_one_cell_collides(res, size_cells, side):
    occ = np.zeros((12, 12), dtype=bool)
    occ[6, 6] = True
    x0, y0 = -0.5, 0.25  # dyadic origin
    grid = OccupancyGrid(occ, res, (x0, y0))
    model = CollisionModel(grid, size_cells * res)
    s = size_cells * res
    cx0, cx1 = x0 + 6 * res, x0 + 7 * res  # the cell's x range
    cy0, cy1 = y0 + 6 * res, y0 + 7 * res
    mid_x, mid_y = (cx0 + cx1) / 2, (cy0 + cy1) / 2
    step = {"left": (-1, 0), "right": (1, 0), "below": (0, -1), "above": (0, 1)}[side]
    # footprint edge exactly on the cell's boundary line, on the given side
    touch = {
        "left": (cx0 - s / 2, mid_y), "right": (cx1 + s / 2, mid_y),
        "below": (mid_x, cy0 - s / 2), "above": (mid_x, cy1 + s / 2),
    }[side]
    into = (touch[0] - step[0] * res, touch[1] - step[1] * res)  # one cell deeper
    corner = (cx0 - s / 2, cy0 - s / 2)  # touching the cell's corner only
    union = occupied_union(grid)
    for p, expect in ((touch, False), (into, True), (corner, False)):
        pt = np.array([p])
        area = overlap_cells2(squares(pt, s), union, res)[0]
        assert (area > 0) == expect, f"oracle sanity: {p} area {area}"
        assert model.obs_collision(pt)[0] == expect, describe(grid, s, position=p, expected=expect)
        assert model.sweep_collides(pt, pt)[0] == expect, describe(grid, s, position=p, expected=expect)


# ============================================================================================
# 4. wall_collision vs shapely
# ============================================================================================
@settings(max_examples=300, **COMMON)
@given(data=st.data())
def test_wall_collision_matches_shapely(data):
    grid = data.draw(random_grids(), label="grid")
    size = data.draw(robot_sizes(grid), label="size")
    pts = data.draw(positions(grid, size), label="pts")
    got = CollisionModel(grid, size).wall_collision(pts)
    assert got.shape == (len(pts),)
    expect = oracle_wall(grid, pts, size)
    amb = edges_near_map_edge(grid, pts, size)
    assume(not amb.all())
    bad = np.nonzero(~amb & (got != expect))[0]
    assert bad.size == 0, describe(grid, size, positions=pts[bad].tolist(), model=got[bad].tolist())


@settings(max_examples=200, **COMMON)
@given(data=st.data())
def test_wall_collision_exact_on_dyadic_lattice(data):
    grid = data.draw(dyadic_grids(), label="grid")
    size = data.draw(dyadic_sizes(grid), label="size")
    pts = data.draw(dyadic_positions(grid, size), label="pts")
    got = CollisionModel(grid, size).wall_collision(pts)
    expect = oracle_wall(grid, pts, size)
    bad = np.nonzero(got != expect)[0]
    assert bad.size == 0, describe(grid, size, positions=pts[bad].tolist(), model=got[bad].tolist())


@pytest.mark.parametrize("res", DYADIC_RES)
def test_robot_touching_the_map_edge_is_free(res):
    grid = OccupancyGrid(np.zeros((8, 6), dtype=bool), res, (0.25, -0.5))
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    s = 2 * res
    model = CollisionModel(grid, s)
    h = s / 2
    touching = np.array([
        [xmin + h, ymin + 3 * res], [xmax - h, ymin + 3 * res], [xmin + 3 * res, ymin + h], [xmin + 3 * res, ymax - h],
        [xmin + h, ymin + h], [xmax - h, ymax - h], [xmin + h, ymax - h], [xmax - h, ymin + h],
    ])
    out = 1 / 64
    outward = touching + np.array([[-out, 0], [out, 0], [0, -out], [0, out],
                                   [-out, 0], [0, out], [0, out], [out, 0]])
    assert not oracle_wall(grid, touching, s).any()
    assert oracle_wall(grid, outward, s).all()
    assert not model.wall_collision(touching).any(), model.wall_collision(touching)
    assert model.wall_collision(outward).all(), model.wall_collision(outward)
    assert not model.footprint_collides(touching).any()
    # A robot exactly as large as the map fits it exactly.
    square_grid = OccupancyGrid(np.zeros((4, 4), dtype=bool), res, (0.0, 0.0))
    big = CollisionModel(square_grid, 4 * res)
    assert not big.footprint_collides([[2 * res, 2 * res]])[0]
    assert big.footprint_collides([[2 * res + out, 2 * res]])[0]


# ============================================================================================
# 5. h2h_collision vs shapely
# ============================================================================================
def _h2h_oracle(a, b, size, margin):
    """Squares enlarged by margin/2 per side overlap with positive area; plus ambiguity."""
    side = size + margin
    A, B = squares(a, side), squares(b, side)
    area = shapely.area(shapely.intersection(A, B))
    coll = area > AREA_TOL * side * side
    grow = interiors_meet(squares(a, side + H2H_AMBIG), squares(b, side + H2H_AMBIG))
    shrink = interiors_meet(squares(a, max(side - H2H_AMBIG, 0.0)), squares(b, max(side - H2H_AMBIG, 0.0)))
    return coll, grow != shrink


@settings(max_examples=300, **COMMON)
@given(
    size=st.floats(0.01, 3.0),
    margin=st.one_of(st.just(0.0), st.floats(0.0, 1.0)),
    pairs=st.lists(st.tuples(coords(-5, 5), coords(-5, 5), coords(-3, 3), coords(-3, 3)), min_size=1, max_size=10),
)
def test_h2h_collision_matches_shapely(size, margin, pairs):
    p = np.array(pairs)
    a = p[:, :2]
    b = a + p[:, 2:]
    grid = OccupancyGrid(np.zeros((2, 2), dtype=bool), 1.0)
    got = CollisionModel(grid, size, margin).h2h_collision(a, b)
    assert got.shape == (len(a),)
    np.testing.assert_array_equal(got, h2h_collision(a, b, size, margin))
    expect, amb = _h2h_oracle(a, b, size, margin)
    assume(not amb.all())
    bad = np.nonzero(~amb & (got != expect))[0]
    assert bad.size == 0, f"size={size!r} margin={margin!r} a={a[bad].tolist()} b={b[bad].tolist()} model={got[bad]}"
    # symmetric
    np.testing.assert_array_equal(got, CollisionModel(grid, size, margin).h2h_collision(b, a))


@settings(max_examples=200, **COMMON)
@given(
    size_k=st.integers(1, 64),
    margin_k=st.integers(0, 32),
    a=st.tuples(st.integers(-256, 256), st.integers(-256, 256)),
    off=st.tuples(st.integers(-1, 1), st.integers(-128, 128)),
    swap=st.booleans(),
    nudge=st.integers(-2, 2),
)
def test_h2h_collision_exact_touching_dyadic(size_k, margin_k, a, off, swap, nudge):
    size, margin = size_k / 32, margin_k / 32
    side = size + margin
    ax, ay = a[0] / 64, a[1] / 64
    # b at distance side + nudge/64 along one axis (sign off[0]), arbitrary offset along the other
    dx = (side + nudge / 64) * (off[0] if off[0] else 1)
    dy = off[1] / 64
    if swap:
        dx, dy = dy, dx
    A = np.array([[ax, ay]])
    B = np.array([[ax + dx, ay + dy]])
    grid = OccupancyGrid(np.zeros((1, 1), dtype=bool), 1.0)
    got = CollisionModel(grid, size, margin).h2h_collision(A, B)[0]
    area = shapely.area(shapely.intersection(squares(A, side), squares(B, side)))[0]
    assert got == (area > 0), f"size={size} margin={margin} a={A.tolist()} b={B.tolist()} area={area} model={got}"


# ============================================================================================
# 6. sweep_collides vs the convex hull of the two end footprints
# ============================================================================================
@st.composite
def sweep_scenes(draw):
    grid = draw(random_grids(max_side=12))
    size = draw(motion_sizes(grid))
    p0 = draw(inner_positions(grid, size, max_n=6))
    kind = draw(st.sampled_from(["free", "stationary", "short"]))
    if kind == "free":
        p1 = draw(inner_positions(grid, size, n=len(p0)))
    elif kind == "stationary":
        p1 = p0.copy()
    else:
        d = draw(st.tuples(st.floats(-2, 2), st.floats(-2, 2)))
        p1 = p0 + np.array(d) * grid.resolution
    return grid, size, p0, p1


@settings(max_examples=250, **COMMON)
@given(scene=sweep_scenes())
def test_sweep_collides_matches_convex_hull_oracle_and_dense_sampling(scene):
    grid, size, p0, p1 = scene
    res = grid.resolution
    model = CollisionModel(grid, size)
    got = model.sweep_collides(p0, p1)
    assert got.shape == (len(p0),)
    union = occupied_union(grid)
    obs, amb = oracle_sweep_obs(grid, union, p0, p1, size)
    wall = oracle_wall(grid, p0, size) | oracle_wall(grid, p1, size)
    amb = amb | edges_near_map_edge(grid, p0, size) | edges_near_map_edge(grid, p1, size)
    expect = obs | wall
    assume(not amb.all())
    ok = ~amb
    event(f"rows: obstacle-only hit={bool((ok & obs & ~wall).any())}, free={bool((ok & ~expect).any())}")
    bad = np.nonzero(~amb & (got != expect))[0]
    assert bad.size == 0, describe(
        grid, size, p0=p0[bad].tolist(), p1=p1[bad].tolist(), model=got[bad].tolist(),
        oracle_obs=obs[bad].tolist(), oracle_wall=wall[bad].tolist(),
    )
    # Dense brute force (steps of 1/20 cell, the model's own static check at each sample) never
    # finds a collision that the exact sweep misses.
    for k in np.nonzero(~amb)[0]:
        length = float(np.hypot(*(p1[k] - p0[k])))
        n = max(2, math.ceil(length / (res / 20)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        samples = p0[k] + t * (p1[k] - p0[k])
        dense = bool(model.footprint_collides(samples).any())
        assert not dense or got[k], describe(grid, size, p0=p0[k].tolist(), p1=p1[k].tolist(), dense=dense)
        if got[k] and not dense:
            event("exact sweep found a collision that 1/20-cell sampling missed")


def _single_cell_grid(res=0.25, cell=(2, 2), shape=(6, 6), origin=(0.0, 0.0)):
    occ = np.zeros(shape, dtype=bool)
    occ[cell] = True
    return OccupancyGrid(occ, res, origin)


def test_sweep_corner_cut_is_caught():
    # Cell (2, 2) covers [0.5, 0.75]^2 (res 0.25). Robot of one cell moves diagonally past its
    # top-left corner: both end footprints are free, the swept hull cuts the corner.
    res = 0.25
    grid = _single_cell_grid(res)
    s = res
    model = CollisionModel(grid, s)
    p0 = np.array([[1.25 * res, 3.0 * res]])  # footprint [0.75,1.75] x [2.5,3.5] cells
    p1 = np.array([[2.75 * res, 4.25 * res]])  # footprint [2.25,3.25] x [3.75,4.75] cells
    assert not model.footprint_collides(p0)[0] and not model.footprint_collides(p1)[0]
    union = occupied_union(grid)
    obs, amb = oracle_sweep_obs(grid, union, p0, p1, s)
    assert obs[0] and not amb[0]
    assert model.sweep_collides(p0, p1)[0], "endpoint-only check would say free; the exact sweep must not"
    assert model.sweep_collides(p1, p0)[0]  # and backwards
    assert not model.joint_motion_valid(np.hstack([p0, [[5.0 * res, 0.5 * res]]]),
                                        np.hstack([p1, [[5.0 * res, 0.5 * res]]]))[0]


@pytest.mark.parametrize("reverse", [False, True])
def test_sweep_grazing_a_cell_corner_or_edge_is_free(reverse):
    res = 0.25
    grid = _single_cell_grid(res)  # cell covers [2, 3]^2 in cell units
    s = res
    model = CollisionModel(grid, s)
    union = occupied_union(grid)
    # The robot's lower-right corner moves along y = x + 1 (cell units) through the cell's
    # top-left corner (2, 3): the hull touches the cell at one point only.
    cases_free = [
        ((1.0, 3.0), (2.0, 4.0)),        # corner graze, diagonal
        ((0.5, 3.5), (5.5, 3.5)),        # bottom edge slides along the cell's top edge
        ((1.5, 0.5), (1.5, 5.5)),        # right edge slides along the cell's left edge
        ((3.0, 4.0), (4.0, 3.0)),        # lower-left corner along x + y = 6 through the top-right corner (3, 3)
        ((0.5, 2.5), (2.5, 4.5)),        # lower-right corner along y = x + 1 through (2, 3)
    ]
    cases_hit = [
        ((1.0, 3.0 - 1 / 64), (2.0, 4.0 - 1 / 64)),  # the same diagonal moved 1/64 cell into the cell
        ((0.5, 3.5 - 1 / 64), (5.5, 3.5 - 1 / 64)),
    ]
    for (a, b), expect in [(c, False) for c in cases_free] + [(c, True) for c in cases_hit]:
        p0 = np.array([a]) * res
        p1 = np.array([b]) * res
        if reverse:
            p0, p1 = p1, p0
        obs, _ = oracle_sweep_obs(grid, union, p0, p1, s)  # exact here: dyadic coordinates
        assert obs[0] == expect, f"oracle sanity {a}->{b}"
        if not expect:
            assert not model.footprint_collides(p0)[0] and not model.footprint_collides(p1)[0]
        assert model.sweep_collides(p0, p1)[0] == expect, describe(grid, s, p0=p0.tolist(), p1=p1.tolist(), expected=expect)


# ============================================================================================
# 7. h2h_sweep_collides / joint_motion_valid / path_valid
# ============================================================================================
@settings(max_examples=200, **COMMON)
@given(
    size=st.floats(0.05, 2.0),
    margin=st.one_of(st.just(0.0), st.floats(0.0, 0.5)),
    rows=st.lists(st.lists(coords(-4, 4), min_size=8, max_size=8), min_size=1, max_size=6),
    lockstep=st.booleans(),
)
def test_h2h_sweep_matches_relative_motion_oracle_and_sampling(size, margin, rows, lockstep):
    r = np.array(rows)
    a0, a1, b0, b1 = r[:, 0:2], r[:, 2:4], r[:, 4:6], r[:, 6:8]
    if lockstep:  # both robots translate by the same vector: relative position constant
        b1 = b0 + (a1 - a0)
    grid = OccupancyGrid(np.zeros((1, 1), dtype=bool), 1.0)
    model = CollisionModel(grid, size, margin)
    got = model.h2h_sweep_collides(a0, a1, b0, b1)
    assert got.shape == (len(r),)
    S = size + margin
    t = np.linspace(0.0, 1.0, 2000)[:, None]
    checked = 0
    for k in range(len(r)):
        expect = oracle_relative(a0[k], a1[k], b0[k], b1[k], S)
        hi = oracle_relative(a0[k], a1[k], b0[k], b1[k], S + H2H_AMBIG)
        lo = oracle_relative(a0[k], a1[k], b0[k], b1[k], max(S - H2H_AMBIG, 0.0))
        if hi != lo:
            continue
        checked += 1
        case = f"size={size!r} margin={margin!r} a0={a0[k].tolist()} a1={a1[k].tolist()} b0={b0[k].tolist()} b1={b1[k].tolist()}"
        assert got[k] == expect, case + f" model={got[k]} oracle={expect}"
        sampled = h2h_collision(a0[k] + t * (a1[k] - a0[k]), b0[k] + t * (b1[k] - b0[k]), size, margin).any()
        assert not sampled or got[k], case + " sampling found a collision the exact check missed"
        if got[k] and not sampled:
            event("exact h2h sweep found a collision that 2000-point sampling missed")
    assume(checked > 0)


@settings(max_examples=150, **COMMON)
@given(data=st.data())
def test_joint_motion_valid_decomposes_and_matches_oracles(data):
    grid = data.draw(random_grids(max_side=10), label="grid")
    size = data.draw(motion_sizes(grid), label="size")
    margin = data.draw(st.one_of(st.just(0.0), st.floats(0.0, 2.0)).map(lambda m: m * grid.resolution), label="margin")
    a0 = data.draw(inner_positions(grid, size, max_n=5), label="a0")
    n = len(a0)
    a1 = data.draw(inner_positions(grid, size, n=n), label="a1")
    b0 = data.draw(inner_positions(grid, size, n=n), label="b0")
    b1 = data.draw(inner_positions(grid, size, n=n), label="b1")
    model = CollisionModel(grid, size, margin)
    q0, q1 = np.hstack([a0, b0]), np.hstack([a1, b1])
    got = model.joint_motion_valid(q0, q1)
    assert got.shape == (n,) and got.dtype == np.bool_
    parts = model.sweep_collides(a0, a1) | model.sweep_collides(b0, b1) | model.h2h_sweep_collides(a0, a1, b0, b1)
    np.testing.assert_array_equal(got, ~parts)

    union = occupied_union(grid)
    S = size + margin
    for k in range(n):
        ok_parts, amb = [], False
        for p0, p1 in ((a0[k:k + 1], a1[k:k + 1]), (b0[k:k + 1], b1[k:k + 1])):
            obs, amb_o = oracle_sweep_obs(grid, union, p0, p1, size)
            wall = oracle_wall(grid, p0, size) | oracle_wall(grid, p1, size)
            amb |= bool(amb_o[0] or edges_near_map_edge(grid, p0, size)[0] or edges_near_map_edge(grid, p1, size)[0])
            ok_parts.append(not (obs[0] or wall[0]))
        rel = oracle_relative(a0[k], a1[k], b0[k], b1[k], S)
        amb |= rel != oracle_relative(a0[k], a1[k], b0[k], b1[k], S + H2H_AMBIG)
        amb |= rel != oracle_relative(a0[k], a1[k], b0[k], b1[k], max(S - H2H_AMBIG, 0.0))
        if amb:
            continue
        expect = ok_parts[0] and ok_parts[1] and not rel
        event("joint motion: " + ("valid" if expect else "robot-robot only" if all(ok_parts) else "obstacle/wall"))
        assert got[k] == expect, describe(grid, size, margin=margin, q0=q0[k].tolist(), q1=q1[k].tolist(),
                                          model=got[k], oracle_robot_ok=ok_parts, oracle_h2h=rel)


@settings(max_examples=200, **COMMON)
@given(data=st.data())
def test_state_valid_matches_oracles_random(data):
    grid = data.draw(random_grids(max_side=10), label="grid")
    size = data.draw(motion_sizes(grid), label="size")
    margin = data.draw(st.one_of(st.just(0.0), st.floats(0.0, 2.0)).map(lambda m: m * grid.resolution), label="margin")
    a = data.draw(inner_positions(grid, size, max_n=8), label="a")
    b = data.draw(inner_positions(grid, size, n=len(a)), label="b")
    near = data.draw(st.lists(st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)), min_size=len(a), max_size=len(a)),
                     label="b_near_a")
    b = np.where(np.arange(len(a))[:, None] % 2 == 0, b, a + np.array(near) * (size + margin))  # half the pairs close
    model = CollisionModel(grid, size, margin)
    sv = model.state_valid(np.hstack([a, b]))
    assert sv.shape == (len(a),) and sv.dtype == np.bool_
    static = ~(model.footprint_collides(a) | model.footprint_collides(b) | model.h2h_collision(a, b))
    union = occupied_union(grid)
    res = grid.resolution
    amb = np.zeros(len(a), dtype=bool)
    hit = np.zeros(len(a), dtype=bool)
    for p in (a, b):
        area = overlap_cells2(squares(p, size), union, res)
        hit |= (area > AREA_TOL) | oracle_wall(grid, p, size)
        amb |= edges_near_grid_lines(grid, p, size) | edges_near_map_edge(grid, p, size)
        amb |= (area > AREA_TOL) & (area <= AREA_AMBIG)
    h2h, amb_h = _h2h_oracle(a, b, size, margin)
    expect = ~(hit | h2h)
    amb |= amb_h
    assume(not amb.all())
    bad = np.nonzero(~amb & ((sv != expect) | (sv != static)))[0]
    assert bad.size == 0, describe(grid, size, margin=margin, a=a[bad].tolist(), b=b[bad].tolist(),
                                   state_valid=sv[bad].tolist(), static=static[bad].tolist(), oracle=expect[bad].tolist())


def _oracle_state_valid(grid, union, q, size, margin):
    a, b = q[None, :2], q[None, 2:]
    hit_a = overlap_cells2(squares(a, size), union, grid.resolution)[0] > 0 or oracle_wall(grid, a, size)[0]
    hit_b = overlap_cells2(squares(b, size), union, grid.resolution)[0] > 0 or oracle_wall(grid, b, size)[0]
    side = size + margin
    h2h = shapely.area(shapely.intersection(squares(a, side), squares(b, side)))[0] > 0
    return not (hit_a or hit_b or h2h)


@settings(max_examples=120, **COMMON)
@given(data=st.data())
def test_path_valid_matches_segment_oracles_dyadic(data):
    grid = data.draw(dyadic_grids(max_side=8), label="grid")
    size = data.draw(dyadic_sizes(grid), label="size")
    margin = data.draw(st.integers(0, 16), label="margin_k") / 32
    T = data.draw(st.integers(1, 5), label="T")
    half = size / 2
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    # Mostly inside the map (so that collisions are with cells and between robots).
    def lattice(lo, hi):
        lo, hi = sorted((math.floor(lo * 64) - 4, math.ceil(hi * 64) + 4))
        return st.integers(lo, hi).map(lambda k: k / 64)

    cx = lattice(xmin + half, xmax - half)
    cy = lattice(ymin + half, ymax - half)
    path = np.array(data.draw(st.lists(st.tuples(cx, cy, cx, cy), min_size=T, max_size=T), label="path"), dtype=float)
    model = CollisionModel(grid, size, margin)
    union = occupied_union(grid)
    # state_valid (compiled) == the static numpy checks == the shapely oracle, for every state
    a, b = path[:, :2], path[:, 2:]
    sv = model.state_valid(path)
    np.testing.assert_array_equal(
        sv, ~(model.footprint_collides(a) | model.footprint_collides(b) | model.h2h_collision(a, b)))
    assert sv.tolist() == [_oracle_state_valid(grid, union, q, size, margin) for q in path], describe(
        grid, size, margin=margin, path=path.tolist(), model=sv.tolist())
    got = model.path_valid(path)
    assert isinstance(got, bool)
    if T == 1:
        expect = _oracle_state_valid(grid, union, path[0], size, margin)
        assert got == bool(model.state_valid(path)[0])
    else:
        seg_ok = []
        for k in range(T - 1):
            ok = True
            for c in (slice(0, 2), slice(2, 4)):
                p0, p1 = path[k:k + 1, c], path[k + 1:k + 2, c]
                area = overlap_cells2(swept_hulls(p0, p1, size), union, grid.resolution)[0]
                ok &= not (area > AREA_TOL or oracle_wall(grid, p0, size)[0] or oracle_wall(grid, p1, size)[0])
            ok &= not oracle_relative(path[k, :2], path[k + 1, :2], path[k, 2:], path[k + 1, 2:], size + margin)
            seg_ok.append(ok)
        expect = all(seg_ok)
        jmv = model.joint_motion_valid(path[:-1], path[1:])
        assert jmv.tolist() == seg_ok, describe(grid, size, margin=margin, path=path.tolist(),
                                                model=jmv.tolist(), oracle=seg_ok)
        # A valid motion has valid end states.
        sv = model.state_valid(path)
        assert not np.any(jmv & ~(sv[:-1] & sv[1:])), describe(grid, size, margin=margin, path=path.tolist())
    assert got == expect, describe(grid, size, margin=margin, path=path.tolist(), model=got, oracle=expect)


# ============================================================================================
# 8. clearance vs shapely distance
# ============================================================================================
CLEARANCE_WORST: dict = {"err_cells": 0.0, "case": None}
CLEARANCE_POINTS = 2000


def _true_clearance(grid: OccupancyGrid, pts: np.ndarray) -> np.ndarray:
    """Distance to the occupied cells or to the outside of the map (0 outside the map)."""
    rect = map_rect(grid)
    union = occupied_union(grid)
    P = shapely.points(pts)
    d_occ = shapely.distance(union, P) if not union.is_empty else np.full(len(pts), np.inf)
    d_edge = shapely.distance(rect.exterior, P)
    inside = np.asarray(shapely.covers(rect, P), dtype=bool)
    return np.where(inside, np.minimum(d_occ, d_edge), 0.0)


@st.composite
def clearance_grids(draw):
    """Random grids, half of them scattered cells of density 5-30 % (where the transform's
    candidate choice errs most often, about once per 15000 random points)."""
    if draw(st.booleans()):
        return draw(random_grids())
    h = draw(st.integers(5, 15))
    w = draw(st.integers(5, 15))
    seed = draw(st.integers(0, 2**32 - 1))
    density = draw(st.floats(0.05, 0.30))
    occ = np.random.default_rng(seed).random((h, w)) < density
    res = draw(st.one_of(st.sampled_from([0.06, 0.05, 0.1, 1.0]), st.floats(0.01, 2.0)))
    return OccupancyGrid(occ, res, (draw(st.floats(-10, 10)), draw(st.floats(-10, 10))))


@settings(max_examples=300, **COMMON)
@given(data=st.data())
def _clearance_property(data):
    grid = data.draw(clearance_grids(), label="grid")
    res = grid.resolution
    pts = data.draw(positions(grid, 0.0, max_n=12, slack=res), label="pts")
    # plus many seeded random points, each coordinate snapped to within 1e-6 cells of a cell line
    # with probability 1/4 (the worst overestimates found sit next to a cell line)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1), label="seed"))
    h, w = grid.shape
    u = rng.uniform([-1.0, -1.0], [w + 1.0, h + 1.0], size=(CLEARANCE_POINTS, 2))
    snap = rng.random(u.shape) < 0.25
    u = np.where(snap, np.round(u) + rng.choice([-1e-6, 0.0, 1e-6], size=u.shape), u)
    pts = np.concatenate([pts, np.asarray(grid.origin) + u * res])
    got = CollisionModel(grid, 0.4 * res).clearance(pts)
    assert got.shape == (len(pts),)
    true = _true_clearance(grid, pts)
    err = (got - true) / res
    k = int(np.argmax(err))
    target(float(err[k]), label="clearance overestimate (cells)")
    if err[k] > CLEARANCE_WORST["err_cells"]:
        CLEARANCE_WORST.update(err_cells=float(err[k]), case=describe(
            grid, 0.4 * res, point=pts[k].tolist(), clearance=float(got[k]), true=float(true[k])))
    low = np.nonzero(got < true - 1e-9)[0]
    assert low.size == 0, describe(grid, 0.4 * res, points=pts[low].tolist(), clearance=got[low].tolist(),
                                   true=true[low].tolist())
    high = np.nonzero(got > true + 0.25 * res)[0]
    assert high.size == 0, describe(grid, 0.4 * res, points=pts[high].tolist(), clearance=got[high].tolist(),
                                    true=true[high].tolist())


@pytest.mark.slow
def test_clearance_matches_shapely_within_quarter_cell(record_property):
    CLEARANCE_WORST.update(err_cells=0.0, case=None)
    _clearance_property()
    record_property("worst_clearance_overestimate_cells", CLEARANCE_WORST["err_cells"])
    print(f"\nworst clearance overestimate: {CLEARANCE_WORST['err_cells']:.4f} cells\n{CLEARANCE_WORST['case']}")


def test_clearance_known_hard_case():
    # Found by a search for the worst overestimate (about 0.219 cells): three occupied cells; the
    # point sits just left of the line x = 3 at y = 4.75; the true nearest cell is (5, 4) at
    # hypot(1, 0.25) = 1.031 cells, none of the 9 transform candidates is that cell.
    res = 0.06
    occ = np.zeros((9, 9), dtype=bool)
    occ[3, 4] = occ[5, 4] = occ[6, 3] = True
    grid = OccupancyGrid(occ, res, (0.0, 0.0))
    pts = np.array([[(3 - 1e-7) * res, 4.75 * res], [3 * res, 4.75 * res], [2.5 * res, 4.5 * res]])
    got = CollisionModel(grid, 0.4).clearance(pts)
    true = _true_clearance(grid, pts)
    assert np.all(got >= true - 1e-9), (got, true)
    assert np.all(got <= true + 0.25 * res), ((got - true) / res, got, true)


@settings(max_examples=150, **COMMON)
@given(data=st.data())
def test_clearance_zero_inside_occupied_cells_and_outside(data):
    grid = data.draw(random_grids(), label="grid")
    occ = np.argwhere(np.asarray(grid.occupied))
    assume(len(occ) > 0)
    res = grid.resolution
    x0, y0 = grid.origin
    idx = data.draw(st.lists(st.integers(0, len(occ) - 1), min_size=1, max_size=8), label="cells")
    fr = data.draw(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=len(idx), max_size=len(idx)),
                   label="fractions")
    pts = np.array([[x0 + (occ[c][1] + fx) * res, y0 + (occ[c][0] + fy) * res] for c, (fx, fy) in zip(idx, fr)])
    model = CollisionModel(grid, res)
    c = model.clearance(pts)
    assert np.all(np.abs(c) <= 1e-9 * max(1.0, res)), describe(grid, res, points=pts.tolist(), clearance=c.tolist())
    xmin, ymin, xmax, ymax = map_rect(grid).bounds
    outside = np.array([[xmin - 0.3 * res, (ymin + ymax) / 2], [xmax + 2.5 * res, ymin], [xmin, ymax + 7 * res]])
    assert np.all(model.clearance(outside) == 0.0)


# ============================================================================================
# 9. batch semantics and validation
# ============================================================================================
@pytest.fixture(scope="module")
def small_model():
    occ = np.zeros((6, 8), dtype=bool)
    occ[2, 3] = True
    return CollisionModel(OccupancyGrid(occ, 0.25, (0.0, 0.0)), 0.3, 0.05)


@pytest.mark.parametrize("n", [0, 1, 7])
def test_batch_shapes(small_model, n):
    m = small_model
    rng = np.random.default_rng(n)
    xy = rng.uniform(-0.5, 2.5, (n, 2))
    xy2 = rng.uniform(-0.5, 2.5, (n, 2))
    q0 = np.hstack([xy, xy2])
    q1 = q0[::-1].copy()
    for name, out in [
        ("obs_collision", m.obs_collision(xy)), ("wall_collision", m.wall_collision(xy)),
        ("footprint_collides", m.footprint_collides(xy)), ("h2h_collision", m.h2h_collision(xy, xy2)),
        ("state_valid", m.state_valid(q0)), ("sweep_collides", m.sweep_collides(xy, xy2)),
        ("h2h_sweep_collides", m.h2h_sweep_collides(xy, xy2, xy2, xy)),
        ("joint_motion_valid", m.joint_motion_valid(q0, q1)),
    ]:
        assert out.shape == (n,), (name, out.shape)
        assert out.dtype == np.bool_, (name, out.dtype)
    c = m.clearance(xy)
    assert c.shape == (n,) and c.dtype == np.float64
    # row k of a batch equals the single query of row k
    for k in range(n):
        assert m.obs_collision(xy[k:k + 1])[0] == m.obs_collision(xy)[k]
        assert m.joint_motion_valid(q0[k:k + 1], q1[k:k + 1])[0] == m.joint_motion_valid(q0, q1)[k]


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((4, 3)), np.zeros((2, 2, 2)), np.float64(1.0), np.zeros((0,))])
def test_bad_point_shapes_raise(small_model, bad):
    m = small_model
    ok = np.zeros((1, 2))
    for call in (m.obs_collision, m.wall_collision, m.footprint_collides, m.clearance):
        with pytest.raises(ValueError):
            call(bad)
    with pytest.raises(ValueError):
        m.h2h_collision(bad, ok)
    with pytest.raises(ValueError):
        m.sweep_collides(bad, ok)
    with pytest.raises(ValueError):
        m.h2h_sweep_collides(ok, ok, bad, ok)


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((2, 2)), np.zeros((3, 5)), np.zeros((1, 4, 1))])
def test_bad_joint_shapes_raise(small_model, bad):
    m = small_model
    with pytest.raises(ValueError):
        m.state_valid(bad)
    with pytest.raises(ValueError):
        m.joint_motion_valid(bad, np.zeros((1, 4)))
    with pytest.raises(ValueError):
        m.path_valid(bad)


def test_mismatched_batches_raise(small_model):
    m = small_model
    with pytest.raises(ValueError):
        m.sweep_collides(np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError):
        m.joint_motion_valid(np.zeros((3, 4)), np.zeros((2, 4)))


def test_h2h_sweep_mismatched_batches_raise(small_model):
    # (Found while writing these tests: without this check the compiled kernel read b0/b1 out of
    # bounds and returned garbage.)
    m = small_model
    with pytest.raises(ValueError):
        m.h2h_sweep_collides(np.zeros((5, 2)), np.zeros((5, 2)), np.full((1, 2), 10.0), np.full((1, 2), 10.0))
    with pytest.raises(ValueError):
        m.h2h_sweep_collides(np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((2, 2)))


@pytest.mark.parametrize("size,margin", [(0.0, 0.0), (-0.1, 0.0), (float("nan"), 0.0), (float("inf"), 0.0),
                                         (0.4, -0.01), (0.4, float("nan")), (0.4, float("inf"))])
def test_invalid_model_parameters_raise_config_error(size, margin):
    grid = OccupancyGrid(np.zeros((2, 2), dtype=bool), 0.5)
    with pytest.raises(ConfigError) as info:
        CollisionModel(grid, size, margin)
    assert isinstance(info.value, ValueError)
    assert info.value.field == ("robot_size" if not (size > 0 and math.isfinite(size)) else "margin")


# ============================================================================================
# 10. the reference narrow-passage map
# ============================================================================================
@pytest.fixture(scope="module")
def reference():
    grid = narrow_passage()
    return grid, CollisionModel(grid, 0.40), occupied_union(grid)


def _free_run_rows(grid, x, y):
    """(ylo, yhi) of the free run of cells in the column under x that contains y."""
    col = int(math.floor((x - grid.origin[0]) / grid.resolution))
    row = int(math.floor((y - grid.origin[1]) / grid.resolution))
    occ = np.asarray(grid.occupied)[:, col]
    assert not occ[row]
    lo = row
    while lo > 0 and not occ[lo - 1]:
        lo -= 1
    hi = row
    while hi < len(occ) - 1 and not occ[hi + 1]:
        hi += 1
    r = grid.resolution
    return grid.origin[1] + lo * r, grid.origin[1] + (hi + 1) * r


CORRIDOR_X = (2.8, 3.8)  # inside the left corridor (wall starts at 2.5, chamber at 4.1)
CHAMBER_X = (4.4, 5.6)


def test_reference_corridor_geometry(reference):
    grid, _, _ = reference
    for x in np.linspace(*CORRIDOR_X, 7):
        lo, hi = _free_run_rows(grid, x, 3.48)
        assert lo == pytest.approx(3.18, abs=1e-9) and hi == pytest.approx(3.78, abs=1e-9), (x, lo, hi)
    for x in np.linspace(*CHAMBER_X, 7):
        lo, hi = _free_run_rows(grid, x, 3.48)
        assert hi - lo >= 0.80 + 1e-9, (x, lo, hi)


def test_reference_one_robot_passes_the_corridor(reference):
    grid, model, union = reference
    xs = np.linspace(CORRIDOR_X[0], CORRIDOR_X[1], 41)
    pts = np.column_stack([xs, np.full_like(xs, 3.48)])
    assert not model.footprint_collides(pts).any()
    # the whole passage, left open area -> chamber -> right open area, at y = 3.48
    assert not model.sweep_collides([[1.0, 3.48]], [[9.0, 3.48]])[0]
    # the corridor is 0.60 m: 0.10 m of play each way, a cell more hits the wall
    assert not model.sweep_collides([[3.0, 3.38]], [[3.0, 3.58]])[0]
    assert model.footprint_collides([[3.0, 3.48 + 0.16]])[0]
    assert model.footprint_collides([[3.0, 3.48 - 0.16]])[0]
    # the shapely oracle agrees at the centre line and 0.16 m off it
    assert overlap_cells2(squares(pts, 0.40), union, grid.resolution).max() == 0
    assert overlap_cells2(squares(np.array([[3.0, 3.64]]), 0.40), union, grid.resolution)[0] > 0.1


@settings(max_examples=200, **COMMON)
@given(x=st.floats(*CORRIDOR_X), y1=st.floats(0.0, 7.0), y2=st.floats(0.0, 7.0), dx=st.floats(-0.05, 0.05))
def test_reference_two_robots_do_not_fit_side_by_side_in_corridor(reference, x, y1, y2, dx):
    _, model, _ = reference
    q = np.array([[x, y1, x + dx, y2]])
    a, b = q[:, :2], q[:, 2:]
    wall_or_obs = model.footprint_collides(a)[0] or model.footprint_collides(b)[0]
    robots = model.h2h_collision(a, b)[0]
    assert wall_or_obs or robots, f"two robots fit side by side at x={x}: y1={y1} y2={y2} dx={dx}"
    assert not model.state_valid(q)[0]


@settings(max_examples=100, **COMMON)
@given(x=st.floats(*CHAMBER_X), y=st.floats(3.03, 3.93), gap=st.floats(0.0, 0.10))
def test_reference_two_robots_fit_side_by_side_in_chamber(reference, x, y, gap):
    grid, model, union = reference
    # lower robot at y, upper robot at y + 0.40 + gap; both within the chamber rows [2.58, 4.38]
    y_lo = min(y, 4.38 - 0.2 - 0.40 - gap - 1e-6)
    y_lo = max(y_lo, 2.58 + 0.2 + 1e-6)
    q = np.array([[x, y_lo, x, y_lo + 0.40 + gap]])
    assert model.state_valid(q)[0], f"q={q.tolist()}"
    assert overlap_cells2(squares(q[:, :2], 0.4), union, grid.resolution)[0] == 0
    assert overlap_cells2(squares(q[:, 2:], 0.4), union, grid.resolution)[0] == 0
    # and they can slide past each other along the chamber
    q1 = q + np.array([[0.3, 0.0, -0.3, 0.0]])
    if CHAMBER_X[0] <= q1[0, 0] <= CHAMBER_X[1] and CHAMBER_X[0] <= q1[0, 2] <= CHAMBER_X[1]:
        assert model.joint_motion_valid(q, q1)[0], f"q0={q.tolist()} q1={q1.tolist()}"
