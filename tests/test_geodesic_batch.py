"""Tests of :class:`~narrowpass.world.geodesic.SlotGeodesics`, the batched geodesic distance and
guidance of robot slots on different maps: bit-for-bit equality (``inf`` included) with each
slot's own :meth:`GeodesicDistance.__call__` and :meth:`GeodesicDistance.guide` on the reference
map and generated maps, for positions anywhere, next to walls (nearest lattice node blocked), at
and near the goal, on rounding ties and off the map; unreachable goals; slots re-set to other
goals and maps; a geodesic whose cache started afresh after ``set_slot``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from narrowpass.core.errors import ConfigError, InvalidStateError
from narrowpass.maps.builtin import narrow_passage
from narrowpass.world.generated_maps import generate_map
from narrowpass.world.geodesic import GUIDE_SLACK, GUIDE_STEP, GeodesicDistance, SlotGeodesics, guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig

GENERATED_SEEDS = (1, 5, 9)


def _model(grid) -> CollisionModel:
    config = SimConfig()
    return CollisionModel(grid, config.robot_size, config.margin)


@pytest.fixture(scope="module")
def geodesics() -> list[GeodesicDistance]:
    """The guidance fields of the reference map and three generated maps, and the real robot's exact
    field of the reference map on a coarser lattice (another lattice origin, step and lookahead hops)."""
    models = [_model(narrow_passage())] + [_model(generate_map(seed).grid) for seed in GENERATED_SEEDS]
    return [guidance_distance(m) for m in models] + [GeodesicDistance(models[0], step=0.15)]


def _wall_nodes(geo: GeodesicDistance) -> np.ndarray:
    """Blocked lattice nodes next to a free one: positions near them round to a blocked node."""
    blocked = ~geo.lattice.free.reshape(geo.lattice.shape)
    return np.flatnonzero(blocked & ndimage.binary_dilation(~blocked, structure=np.ones((3, 3), bool)))


def _free_goal(geo: GeodesicDistance, rng: np.random.Generator) -> np.ndarray:
    lat = geo.lattice
    return lat.positions[rng.choice(np.flatnonzero(lat.free))] + rng.uniform(-0.5, 0.5, 2) * lat.step


def _unreachable_goal(geo: GeodesicDistance) -> np.ndarray:
    """A goal no lattice node attaches to: a node whose 3 x 3 is all blocked, else off the map."""
    lat = geo.lattice
    buried = ndimage.binary_erosion(~lat.free.reshape(lat.shape), structure=np.ones((3, 3), bool))
    ids = np.flatnonzero(buried)
    return lat.positions[ids[len(ids) // 2]] if len(ids) else np.array([-5.0, -5.0])


def _border_positions(geo: GeodesicDistance, rng: np.random.Generator, q: int) -> np.ndarray:
    """Positions between the lattice's outer wall nodes and the map's edge, and beyond it: the
    attachment's unclipped index and the sweep's wall test decide there."""
    lat = geo.lattice
    ny, nx = lat.shape
    rim = np.zeros(lat.shape, bool)
    rim[[0, -1], :] = rim[:, [0, -1]] = True
    ids = np.intersect1d(np.flatnonzero(rim), _wall_nodes(geo))
    ids = ids[rng.integers(len(ids), size=q)]
    i, j = np.divmod(ids, nx)
    outward = np.stack([np.where(j == 0, -1, np.where(j == nx - 1, 1, 0)),
                        np.where(i == 0, -1, np.where(i == ny - 1, 1, 0))], axis=1)
    return (lat.positions[ids] + outward * rng.uniform(0.0, 0.4, (q, 1))
            + (outward == 0) * rng.uniform(-1.5, 1.5, (q, 2)) * lat.step)


def _probe_positions(geo: GeodesicDistance, goal: np.ndarray, rng: np.random.Generator, q: int = 30) -> np.ndarray:
    """``(8 q + 9, 2)`` positions of every kind the lookups treat apart."""
    lat = geo.lattice
    h = lat.step
    xmin, xmax, ymin, ymax = lat.model.grid.extent
    walls = lat.positions[rng.choice(_wall_nodes(geo), q)]
    halves = 0.5 * h * rng.integers(-1, 2, (q, 2))
    rim = 1.5 * h * np.array([(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, 1), (1, -1), (-1, -1)])
    return np.concatenate([
        rng.uniform([xmin - 0.3, ymin - 0.3], [xmax + 0.3, ymax + 0.3], (q, 2)),  # anywhere, a few off the map
        walls + rng.uniform(-0.75 * h, 0.75 * h, (q, 2)),  # at walls: the nearest node is often blocked
        walls + halves,  # half-way from a wall node: attachments exactly 1.5 steps away
        _border_positions(geo, rng, q),
        goal + rng.uniform(-2 * h, 2 * h, (q, 2)),  # near the goal (the 1.5 step rule)
        goal[None], goal + rim,
        lat.positions[rng.choice(lat.num_nodes, q)] + halves,  # on nodes and half-way between them (ties)
        lat.positions[rng.choice(lat.num_nodes, q)],
    ])


def _assert_matches_each_slot(slots: SlotGeodesics, geos: list[GeodesicDistance], goals: np.ndarray,
                              positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both lookups of ``positions (P, N, 2)`` equal to the slots' own geodesics'; returns them."""
    distance = np.stack([slots.distance(p) for p in positions])
    guide = np.stack([slots.guide(p) for p in positions])
    for k, geo in enumerate(geos):
        at, goal = np.ascontiguousarray(positions[:, k]), np.tile(goals[k], (len(positions), 1))
        want = geo(at, goal)
        assert np.array_equal(distance[:, k], want), (k, np.flatnonzero(distance[:, k] != want)[:5])
        want = geo.guide(at, goal, slots.lookahead)
        assert np.array_equal(guide[:, k], want), (k, np.flatnonzero((guide[:, k] != want).any(axis=1))[:5])
    return distance, guide


def _probes_of(geos: list[GeodesicDistance], goals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.stack([_probe_positions(g, goal, rng) for g, goal in zip(geos, goals, strict=True)], axis=1)


def _nearest_node_blocked(geo: GeodesicDistance, p: np.ndarray) -> np.ndarray:
    lat = geo.lattice
    i = np.clip(np.rint((p[:, 1] - lat.y0) / lat.step).astype(np.int64), 0, lat.shape[0] - 1)
    j = np.clip(np.rint((p[:, 0] - lat.x0) / lat.step).astype(np.int64), 0, lat.shape[1] - 1)
    return ~lat.free[i * lat.shape[1] + j]


def test_slots_on_different_maps_equal_their_own_geodesics(geodesics):
    rng = np.random.default_rng(0)
    geos = [geodesics[k % len(geodesics)] for k in range(12)]  # several slots share a map
    goals = np.stack([_free_goal(g, rng) for g in geos])
    goals[5], goals[11] = _unreachable_goal(geos[5]), np.array([-5.0, -5.0])  # buried in a wall; off the map
    slots = SlotGeodesics(len(geos))
    slots.set_slots(np.arange(len(geos)), geos, goals)
    positions = _probes_of(geos, goals, rng)
    distance, _ = _assert_matches_each_slot(slots, geos, goals, positions)
    # The cases the test is for did occur: fallbacks next to walls, found and not, and unreachable goals.
    blocked = np.stack([_nearest_node_blocked(g, positions[:, k]) for k, g in enumerate(geos)], axis=1)
    assert (blocked & np.isfinite(distance)).sum() > 20 and (blocked & np.isinf(distance)).sum() > 10
    for k in (5, 11):  # unreachable: inf, but the straight distance within 1.5 steps of the goal
        near = np.linalg.norm(positions[:, k] - goals[k], axis=1)
        close = near <= 1.5 * geos[k].lattice.step
        assert close.any() and np.isinf(distance[~close, k]).all() and np.array_equal(distance[close, k], near[close])
    assert np.array_equal(slots.goals, goals)
    some = np.array([11, 3, 3, 0])  # a subset of the slots, in any order, repeats allowed
    for p in positions[::7]:
        assert np.array_equal(slots.distance(p[some], slots=some), slots.distance(p)[some])
        assert np.array_equal(slots.guide(p[some], slots=some), slots.guide(p)[some])


@pytest.mark.parametrize("lookahead", [0.3, 2.0])
def test_other_lookaheads_equal_guide_with_that_lookahead(geodesics, lookahead):
    rng = np.random.default_rng(1)
    goals = np.stack([_free_goal(g, rng) for g in geodesics])
    slots = SlotGeodesics(len(geodesics), lookahead=lookahead)
    slots.set_slots(range(len(geodesics)), geodesics, goals)
    _assert_matches_each_slot(slots, geodesics, goals, _probes_of(geodesics, goals, rng))


def test_slots_re_set_to_other_goals_and_maps(geodesics):
    """Rounds of resets of some slots, onto maps larger and smaller than the ones they leave (the
    storage widens; a map's row is reused once no slot is on it)."""
    rng = np.random.default_rng(2)
    n = 6
    slots = SlotGeodesics(n)
    geos = [geodesics[0]] * n  # the smallest map first
    goals = np.stack([_free_goal(g, rng) for g in geos])
    slots.set_slots(range(n), geos, goals)
    for _ in range(6):
        for k in rng.choice(n, rng.integers(1, n + 1), replace=False):
            geos[k] = geodesics[rng.integers(len(geodesics))]
            goals[k] = _free_goal(geos[k], rng)
            slots.set_slot(int(k), geos[k], goals[k])
        _assert_matches_each_slot(slots, geos, goals, _probes_of(geos, goals, rng)[::4])
    for k in range(n):  # every slot on one map, then back: rows are freed and taken again
        slots.set_slot(k, geodesics[3], _free_goal(geodesics[3], rng))
    geos = [geodesics[k % 2] for k in range(n)]
    goals = np.stack([_free_goal(g, rng) for g in geos])
    slots.set_slots(range(n), geos, goals)
    _assert_matches_each_slot(slots, geos, goals, _probes_of(geos, goals, rng)[::4])


def test_a_geodesic_whose_cache_starts_afresh_leaves_the_slots_alone():
    model = _model(narrow_passage())
    small = GeodesicDistance(model, GUIDE_STEP, clearance_slack=GUIDE_SLACK, exact=False, capacity=2)
    fresh = GeodesicDistance(model, GUIDE_STEP, clearance_slack=GUIDE_SLACK, exact=False)
    rng = np.random.default_rng(3)
    goals = np.stack([_free_goal(small, rng) for _ in range(2)])
    slots = SlotGeodesics(2)
    slots.set_slots([0, 1], [small, small], goals)
    kept = small.field(goals[0]).copy()
    for _ in range(3):  # other goals: the cache of two starts afresh and overwrites the slots' rows
        small.field(_free_goal(small, rng))
        small.guide(goals[:1], _free_goal(small, rng)[None])
    assert not np.array_equal(small._fields[0], kept)
    _assert_matches_each_slot(slots, [fresh, fresh], goals, _probes_of([fresh, fresh], goals, rng))


_HYPOTHESIS_SLOTS: dict = {}


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 4), st.integers(0, 2**31), st.booleans(), st.floats(-0.05, 1.05), st.floats(-0.05, 1.05),
       st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
def test_any_position_equals_the_slots_own_geodesic(geodesics, map_index, seed, at_wall, fx, fy, ox, oy):
    """Slot 0 on a drawn map, slot 1 on the reference map; a position anywhere on the map (``at_wall``
    false) or within 1.5 steps of a wall node (true), and the goal it is checked against."""
    rng = np.random.default_rng(seed)
    geos = [geodesics[map_index], geodesics[0]]
    slots = _HYPOTHESIS_SLOTS.setdefault("slots", SlotGeodesics(2))
    goals = np.stack([_free_goal(g, rng) for g in geos])
    slots.set_slots([0, 1], geos, goals)
    positions = np.empty((2, 2, 2))
    for k, geo in enumerate(geos):
        lat = geo.lattice
        xmin, xmax, ymin, ymax = lat.model.grid.extent
        walls = _wall_nodes(geo)
        positions[0, k] = (lat.positions[walls[seed % len(walls)]] + lat.step * np.array([ox, oy]) if at_wall
                           else [xmin + fx * (xmax - xmin), ymin + fy * (ymax - ymin)])
        positions[1, k] = goals[k] + lat.step * np.array([ox, oy])  # near the goal
    _assert_matches_each_slot(slots, geos, goals, positions)


def test_bad_input_is_refused_by_name(geodesics):
    slots = SlotGeodesics(2)
    with pytest.raises(InvalidStateError, match=r"slots \[0, 1\] have no goal"):
        slots.distance(np.zeros((2, 2)))
    slots.set_slot(0, geodesics[0], np.array([1.0, 1.0]))
    with pytest.raises(InvalidStateError, match=r"slots \[1\] have no goal"):
        slots.guide(np.zeros((2, 2)))
    assert slots.distance(np.array([[1.0, 1.0]]), slots=[0]) == 0.0  # the slots asked for are set
    with pytest.raises(ConfigError, match="slots"):
        slots.distance(np.zeros((1, 2)), slots=[2])
    with pytest.raises(ValueError, match=r"shape \(1, 2\)"):
        slots.distance(np.zeros((2, 2)), slots=[0])
    slots.set_slot(1, geodesics[0], np.array([2.0, 1.0]))
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        slots.distance(np.zeros((3, 2)))
    with pytest.raises(InvalidStateError, match="not finite"):
        slots.distance(np.array([[1.0, 1.0], [np.nan, 1.0]]))
    with pytest.raises(ConfigError, match="slot"):
        slots.set_slot(2, geodesics[0], np.array([1.0, 1.0]))
    with pytest.raises(InvalidStateError, match="goal"):
        slots.set_slot(0, geodesics[0], np.array([np.inf, 1.0]))
    with pytest.raises(ValueError, match="as long"):
        slots.set_slots([0, 1], [geodesics[0]], np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="lookahead"):
        SlotGeodesics(2, lookahead=0.0)
    with pytest.raises(ConfigError, match="num_slots"):
        SlotGeodesics(0)


def _successor_reference(lat, field):
    """The steepest-descent successors as the library computed them before its compiled kernel (NumPy)."""
    succ = np.arange(len(field))
    vals = field[lat.edge_dst] + lat.edge_len
    starts = lat.offsets[:-1]
    has = np.flatnonzero(lat.offsets[1:] > starts)
    best = np.minimum.reduceat(vals, starts[has])
    hit = np.flatnonzero(vals <= np.repeat(best, lat.offsets[1:][has] - starts[has]))
    first = hit[np.r_[True, lat.edge_src[hit][1:] != lat.edge_src[hit][:-1]]]
    src = lat.edge_src[first]
    down = field[lat.edge_dst[first]] < field[src] - 1e-12
    succ[src[down]] = lat.edge_dst[first[down]]
    return succ


@pytest.mark.parametrize("seed", [1, 5, 9])
def test_successor_rows_equal_the_numpy_reference(seed):
    geo = guidance_distance(CollisionModel(generate_map(seed).grid, SimConfig().robot_size))
    lat, rng = geo.lattice, np.random.default_rng(seed)
    free = np.flatnonzero(lat.free)
    for goal in lat.positions[free[rng.integers(len(free), size=6)]] + rng.uniform(-0.05, 0.05, (6, 2)):
        row = geo._row(goal)
        assert np.array_equal(geo._successor_row(row), _successor_reference(lat, geo._fields[row]))
