"""The snapped search lattice (``snap=True``, :mod:`narrowpass.world.lattice`): a lattice no corridor
falls between. Its nodes against a brute-force footprint test of their own, its connectivity
through corridors barely wider than the robot (where the regular lattice loses them), and the
lattice planners on it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import dijkstra

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.planning import PlanningProblem, make_planner
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.lattice import SNAP_SUBSTEPS, SearchLattice


def corridor(width: float, centre: float, res: float = 0.01) -> OccupancyGrid:
    """A 4 x 2 m map, free only in a horizontal corridor of ``width`` centred at height ``centre``."""
    h, w = int(round(2.0 / res)), int(round(4.0 / res))
    y = (np.arange(h) + 0.5) * res
    free = np.zeros((h, w), bool)
    free[(y > centre - width / 2) & (y < centre + width / 2), :] = True
    return OccupancyGrid(~free, res, name="corridor")


def brute_force_fits(grid: OccupancyGrid, p: np.ndarray, size: float) -> bool:
    """Whether a ``size`` square centred on ``p`` overlaps no occupied cell and stays on the map
    (cells as closed-open boxes; touching is allowed, as the collision model's)."""
    half, res = size / 2, grid.resolution
    xmin, xmax, ymin, ymax = grid.extent
    if p[0] - half < xmin - 1e-9 or p[0] + half > xmax + 1e-9 or p[1] - half < ymin - 1e-9 or p[1] + half > ymax + 1e-9:
        return False
    rows, cols = np.nonzero(grid.occupied)
    x0, y0 = grid.origin
    cx0, cy0 = x0 + cols * res, y0 + rows * res
    overlap = ((cx0 < p[0] + half - 1e-9) & (cx0 + res > p[0] - half + 1e-9)
               & (cy0 < p[1] + half - 1e-9) & (cy0 + res > p[1] - half + 1e-9))
    return not overlap.any()


def ends_connected(lattice: SearchLattice, a: np.ndarray, b: np.ndarray) -> bool:
    ids_a, _ = lattice.attach(a)
    ids_b, _ = lattice.attach(b)
    if len(ids_a) == 0 or len(ids_b) == 0:
        return False
    return bool(np.isfinite(dijkstra(lattice.graph, indices=ids_a[:1])[0, ids_b]).any())


@settings(max_examples=25, deadline=None)
@given(width=st.floats(0.44, 0.5), centre=st.floats(0.5, 1.5), step=st.sampled_from([0.1, 0.25]))
@example(width=0.44, centre=0.9, step=0.25)
def test_a_snapped_lattice_keeps_a_corridor_barely_wider_than_the_robot(width, centre, step):
    grid = corridor(width, centre)
    model = CollisionModel(grid, 0.4)
    lattice = SearchLattice(model, step, snap=True)
    nominal = SearchLattice(model, step)
    assert (np.abs(lattice.positions - nominal.positions) <= step / 2 + 1e-12).all()  # each node stays in its cell
    free_ids = np.flatnonzero(lattice.free)
    for k in np.random.default_rng(0).choice(free_ids, size=min(15, len(free_ids)), replace=False):
        assert brute_force_fits(grid, lattice.positions[k], 0.4)
    assert not model.sweep_collides(lattice.positions[lattice.edge_src], lattice.positions[lattice.edge_dst]).any()
    # the band of centres, width - 0.4 (at least 0.03 m once the 0.01 m cells round a 0.44 m corridor down; a
    # 0.43 m one, centred at 0.9, keeps 0.42 m of free cells), is wider than the trial points' spacing (0.028 m
    # at 0.25 m): the snapped lattice crosses the map along it
    y = centre
    assert ends_connected(lattice, np.array([0.3, y]), np.array([3.7, y]))


def test_the_regular_lattice_loses_the_corridor_the_snapped_one_keeps():
    grid = corridor(0.45, 1.0 + 0.125)  # the band of centres (1.1, 1.15) lies between the 0.25 m rows 1.0 and 1.25
    model = CollisionModel(grid, 0.4)
    a, b = np.array([0.3, 1.125]), np.array([3.7, 1.125])
    assert not ends_connected(SearchLattice(model, 0.25), a, b)
    assert ends_connected(SearchLattice(model, 0.25, snap=True), a, b)
    assert SNAP_SUBSTEPS >= 5


def test_the_lattice_planners_solve_on_a_snapped_lattice_what_the_regular_one_misses():
    """Both robots along a 0.45 m corridor off the 0.25 m rows, one behind the other."""
    grid = corridor(0.45, 1.0 + 0.125)
    p = PlanningProblem(grid, np.array([[0.3, 1.125], [2.3, 1.125]]), np.array([[1.8, 1.125], [3.7, 1.125]]))
    model = CollisionModel(grid, 0.4)
    for name in ("astar", "mstar", "prioritized"):
        snapped = make_planner(name, snap=True).solve(p, 10.0, seed=0)
        assert snapped.solved, (name, snapped.message)
        assert model.path_valid(snapped.path)
        np.testing.assert_allclose(snapped.path[[0, -1]], np.stack([p.q_start, p.q_goal]))
    with pytest.raises(ConfigError, match="snap"):
        make_planner("mstar", snap="yes")


def test_the_solo_drive_s_field_of_the_real_robot_keeps_a_corridor_between_its_rows():
    """The 0.1 m field a robot stuck alone follows (``geodesic.real_robot_distance``) on a snapped
    lattice: a 0.42 m corridor whose 0.02 m band of centres lies between the rows at 1.0 and 1.1 m."""
    from narrowpass.world.geodesic import GeodesicDistance, real_robot_distance

    grid = corridor(0.42, 1.05)
    model = CollisionModel(grid, 0.4)
    a, b = np.array([0.3, 1.05]), np.array([3.7, 1.05])
    assert not np.isfinite(GeodesicDistance(model, 0.1, exact=False)(a, b)[0])
    d = real_robot_distance(model)(a, b)[0]
    assert 3.0 < d < 3.6  # 3.4 m along the corridor, less the attachments left out (exact=False)


@pytest.mark.parametrize("family, seed, step", [("corridors", 2, 0.25), ("puzzle", 4, 0.1), ("rooms", 1, 0.25)])
def test_snapping_never_cuts_a_way_the_regular_lattice_has(family, seed, step):
    """Every component of the regular lattice lies in one component of the snapped one (a ring's move
    that would cut an edge is not made; found on these maps by review, where it once cut 597 of 912)."""
    from scipy.sparse.csgraph import connected_components

    from narrowpass.world.map_families import generate_family_map

    model = CollisionModel(generate_family_map(family, seed).grid, 0.4)
    regular, snapped = SearchLattice(model, step), SearchLattice(model, step, snap=True)
    _, reg = connected_components(regular.graph, directed=False)
    _, snp = connected_components(snapped.graph, directed=False)
    for label in np.unique(reg[regular.free]):
        members = np.flatnonzero((reg == label) & regular.free)
        assert len(np.unique(snp[members])) == 1
