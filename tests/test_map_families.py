"""Tests of the map families (narrowpass.world.map_families): seeded and checked maps of every
family, against independent references (a morphological configuration space for connectivity and
loops, the collision model for the single-lane property), crossings on every map, the
``generated:FAMILY:SEED`` sources and their errors, and the walls family bit-identical to today's
generator."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world import map_families
from narrowpass.world.generated_maps import generate_map
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_families import (
    MAP_FAMILIES,
    PUZZLE_KINDS,
    CorridorsConfig,
    FamilyMap,
    Lane,
    PuzzleConfig,
    RoomsConfig,
    WarehouseConfig,
    check_family_map,
    family_map_source,
    generate_family_map,
    lane_problems,
    map_from_source,
    parse_map_source,
)
from narrowpass.world.problems import resolve_map
from narrowpass.world.reachability import surely_reachable
from narrowpass.world.scenarios import CrossingScenario, sample_crossing_problem

FAMILIES = [f for f in MAP_FAMILIES if f != "walls"]
SEEDS = range(30)  # development map seeds
ROBOT = 0.4


@functools.cache
def _map(family: str, seed: int) -> FamilyMap:
    return generate_family_map(family, seed)


def _configuration_space(occupied: np.ndarray) -> np.ndarray:
    """Cells where a free 7 x 7 block of cells (a 0.40 m robot at 0.06 m cells) is centred: scipy's
    erosion, independent of the collision model and the reachability lattice."""
    return ndimage.binary_erosion(~occupied, structure=np.ones((7, 7), bool), border_value=0)


def test_the_walls_family_is_todays_generator_bit_for_bit():
    # fingerprints of generate_map before the families existed (commit 81af327; training draws these maps)
    before = {0: "025606087ba4a69127d50389e048c3ca4ebe0d8152eaa6af754b30430856deae",
              7: "9199369dfceb6c6b3f5225f89682cc8f01379116fede9a62362a03416d9f9bd6"}
    for seed, fingerprint in before.items():
        gmap = generate_family_map("walls", seed)
        assert gmap.fingerprint == fingerprint == generate_map(seed).fingerprint
        for source in (f"generated:{seed}", f"generated:walls:{seed}", family_map_source("walls", seed)):
            assert resolve_map(source)[0] == gmap.grid


@pytest.mark.parametrize("family", FAMILIES)
def test_a_seed_gives_one_map_and_seeds_differ(family):
    a = _map(family, 0)
    again = generate_family_map(family, 0)
    assert a.fingerprint == again.fingerprint and a.grid == again.grid and a.lanes == again.lanes
    assert len({_map(family, s).fingerprint for s in range(5)}) == 5
    assert a.grid.name == f"generated-{family}-0" and a.grid.resolution == 0.06


@pytest.mark.parametrize("family", FAMILIES)
def test_every_map_is_checked_connected_and_holds_both_crossings(family):
    for seed in SEEDS:
        fmap = _map(family, seed)
        assert check_family_map(fmap) == [], (family, seed)
        # independently: the robot's free cells are one 4-connected component, its holes are the loops
        fits = _configuration_space(fmap.grid.occupied)
        labels, count = ndimage.label(fits)
        assert count == 1, (family, seed, count)
        blocked, n = ndimage.label(~fits, structure=np.ones((3, 3), bool))
        touching = np.unique(np.concatenate([blocked[0], blocked[-1], blocked[:, 0], blocked[:, -1]]))
        assert fmap.loops == n - np.count_nonzero(touching), (family, seed)
        # crossings with a generator other than the check's
        model = CollisionModel(fmap.grid, ROBOT)
        for k, name in enumerate(("swap", "follow")):
            starts, goals = sample_crossing_problem(model, CrossingScenario(name), np.random.default_rng(10_000 + 2 * seed + k),
                                                    guidance_distance(model))
            assert not model.footprint_collides(np.concatenate([starts, goals])).any()
            assert all(surely_reachable(model, starts[i], goals[i]) for i in range(2))


def test_each_family_has_its_dead_ends_and_loops():
    for seed in SEEDS:
        corridors, rooms, warehouse = _map("corridors", seed), _map("rooms", seed), _map("warehouse", seed)
        assert corridors.dead_ends >= 1 and corridors.loops >= 1
        assert rooms.dead_ends >= 1
        assert warehouse.loops >= 1 and warehouse.lanes  # the cross aisles at least
    aisles = [lane for s in SEEDS for lane in _map("warehouse", s).lanes
              if max(lane.rect[1] - lane.rect[0], lane.rect[3] - lane.rect[2]) > 1.5]
    assert aisles  # single-lane aisles along the rows, not only cross aisles
    kinds = {_map("puzzle", s).kind for s in SEEDS}
    assert kinds == set(PUZZLE_KINDS)
    for seed in range(8):
        for kind, (dead, loops) in {"dead_end": (1, 0), "loop": (0, 1), "connector": (0, 0)}.items():
            fmap = generate_family_map("puzzle", seed, PuzzleConfig(kind=kind))
            assert (fmap.kind, fmap.dead_ends, fmap.loops) == (kind, dead, loops)
            w, h = fmap.grid.size_m
            assert 3.0 - 0.03 <= min(w, h) and max(w, h) <= 8.0 + 0.03, (kind, seed, w, h)


def _side_by_side(model: CollisionModel, lane: Lane) -> bool:
    """Whether two robots fit side by side in ``lane`` (collision model): robot A wholly within the
    lane's length, robot B beside it (centres within 0.38 m along the lane, so their extents along it
    overlap), both anywhere across, both collision-free and not overlapping each other."""
    x0, x1, y0, y1 = lane.rect
    (a0, a1), (c0, c1) = ((x0, x1), (y0, y1)) if lane.axis == "x" else ((y0, y1), (x0, x1))
    if a1 - a0 < ROBOT:
        return False
    along = np.linspace(a0 + ROBOT / 2, a1 - ROBOT / 2, 4)  # robot A
    shifts = np.linspace(-0.38, 0.38, 9)  # robot B, along the lane from A
    across = np.arange(c0 - 0.6, c1 + 0.6, 0.02)

    def points(s: np.ndarray, u: np.ndarray) -> np.ndarray:
        pts = np.stack(np.broadcast_arrays(s, u), axis=-1)
        return pts if lane.axis == "x" else pts[..., ::-1]

    a = points(along[:, None, None, None], across[None, None, :, None])  # (s, 1, u_a, 1, 2)
    b = points((along[:, None] + shifts)[:, :, None, None], across[None, None, None, :])  # (s, d, 1, u_b, 2)
    a_free = ~model.footprint_collides(a.reshape(-1, 2)).reshape(a.shape[:-1])
    b_free = ~model.footprint_collides(b.reshape(-1, 2)).reshape(b.shape[:-1])
    a, b = np.broadcast_arrays(a, b)
    apart = ~model.h2h_collision(a.reshape(-1, 2), b.reshape(-1, 2)).reshape(a.shape[:-1])
    return bool((a_free & b_free & apart).any())


@pytest.mark.parametrize("family", FAMILIES)
def test_drawn_single_lanes_never_fit_two_robots_side_by_side(family):
    for seed in range(3):
        fmap = _map(family, seed)
        model = CollisionModel(fmap.grid, ROBOT)
        assert fmap.lanes
        for lane in fmap.lanes[:25]:
            x0, x1, y0, y1 = lane.rect
            width = (y1 - y0) if lane.axis == "x" else (x1 - x0)
            assert ROBOT <= width < 2 * ROBOT, (family, seed, lane)
            assert not _side_by_side(model, lane), (family, seed, lane)
    # the same test, and the check, find two robots side by side in a corridor 0.90 m wide, not in one of 0.78 m
    for cells, two in ((15, True), (13, False)):
        occupied = np.ones((100, 100), bool)
        occupied[35:35 + cells, 10:90] = False
        grid = OccupancyGrid(occupied, 0.06, name=f"{cells} cells")
        lane = Lane((0.6, 5.4, 2.1, 2.1 + cells * 0.06), "x")
        assert _side_by_side(CollisionModel(grid, ROBOT), lane) == two
        assert bool(lane_problems(grid, (lane,))) == two


def test_overrides_reach_the_config():
    assert parse_map_source("generated:5") == ("walls", 5, {})
    assert parse_map_source("generated:walls:5:walls=2-2") == ("walls", 5, {"walls": (2, 2)})
    family, seed, overrides = parse_map_source("generated:rooms:4:door_width=0.5-0.5, extra_doors=0")
    assert (family, seed, overrides) == ("rooms", 4, {"door_width": (0.5, 0.5), "extra_doors": (0, 0)})
    rooms = map_from_source("generated:rooms:4:door_width=0.5-0.5,extra_doors=0")
    assert rooms.loops == 0  # a spanning tree of doors: no loop
    assert {round(min(x1 - x0, y1 - y0), 6) for (x0, x1, y0, y1) in (lane.rect for lane in rooms.lanes)} <= {0.48}
    assert map_from_source("generated:puzzle:2:kind=loop").kind == "loop"
    assert len(generate_map(3, MAP_FAMILIES["walls"].config(walls=(2, 2))).walls) == 2
    assert resolve_map("generated:puzzle:2")[0] == _map("puzzle", 2).grid
    with pytest.raises(ConfigError, match="cell_size"):
        resolve_map("generated:puzzle:2", cell_size=0.5)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(list(MAP_FAMILIES)), st.integers(0, 2**63 - 1), st.data())
def test_sources_round_trip(family, seed, data):
    cfg = MAP_FAMILIES[family].config()
    ranges = [f for f in vars(cfg) if isinstance(getattr(cfg, f), tuple)]
    key = data.draw(st.sampled_from(ranges))
    lo, hi = getattr(cfg, key)
    value = (lo, lo + (hi - lo) / 2) if isinstance(lo, float) else (lo, hi)
    source = family_map_source(family, seed, {key: value})
    assert parse_map_source(source) == (family, seed, {key: value})
    assert parse_map_source(family_map_source(family, seed)) == (family, seed, {})


@pytest.mark.parametrize(("source", "field", "message"), [
    ("generated:x", "map", "a generated map is 'generated:SEED'"),
    ("generated:-1", "map", r"SEED an integer in \[0, 2\*\*63\)"),
    ("generated:corridors", "map", "'generated:FAMILY:SEED"),
    ("generated:corridors:1.5", "map", "SEED an integer"),
    (f"generated:rooms:{2**63}", "map", "SEED an integer"),
    ("generated:caves:3", "map", "unknown map family 'caves'; choose one of walls, corridors, rooms"),
    ("generated:rooms:3:doors=2", "doors", "not a setting of the rooms family"),
    ("generated:rooms:3:door_width", "map", "options are key=value"),
    ("generated:rooms:3:extra_doors=1.5-2", "extra_doors", "not a range lo-hi of ints"),
    ("generated:rooms:3:door_width=wide", "door_width", "not a range lo-hi of floats"),
    ("generated:rooms:3:door_width=0.7-0.5", "door_width", "low 0.7 exceeds high 0.5"),
    ("generated:rooms:3:door_width=0.5-0.9", "door_width", "fits two 0.4 m robots side by side"),
    ("generated:puzzle:3:kind=spiral", "kind", "must be 'any', 'dead_end', 'loop' or 'connector'"),
    ("generated:1:corridor_width=0.3-0.5", "corridor_width", "robot_size"),
])
def test_bad_sources_are_refused_by_name(source, field, message):
    with pytest.raises(ConfigError, match=message) as info:
        parse_map_source(source)
    assert info.value.field == field
    with pytest.raises(ConfigError, match=message):
        resolve_map(source)


def test_configs_and_calls_are_refused_by_name(monkeypatch):
    for make, field in ((lambda: CorridorsConfig(pitch=(1.0, 2.0)), "pitch"),
                        (lambda: CorridorsConfig(loops=(0.1, 1.5)), "loops"),
                        (lambda: CorridorsConfig(width=(3.0, 30.0)), "width"),
                        (lambda: RoomsConfig(room_size=(1.5, 6.0)), "room_size"),
                        (lambda: RoomsConfig(wall_thickness=(0.6,)), "wall_thickness"),
                        (lambda: WarehouseConfig(cross_aisle_width=(0.45, 0.8)), "cross_aisle_width"),
                        (lambda: WarehouseConfig(aisle_width=(0.3, 1.6)), "aisle_width"),
                        (lambda: WarehouseConfig(block_length=(1.0, 5.0)), "block_length"),
                        (lambda: PuzzleConfig(max_attempts=0), "max_attempts"),
                        (lambda: PuzzleConfig(resolution=-0.06), "resolution")):
        with pytest.raises(ConfigError) as info:
            make()
        assert info.value.field == field
    with pytest.raises(ConfigError, match="family: unknown map family 'caves'"):
        generate_family_map("caves", 1)
    with pytest.raises(ConfigError, match="the rooms family takes a RoomsConfig, got PuzzleConfig"):
        generate_family_map("rooms", 1, PuzzleConfig())
    with pytest.raises(ConfigError, match="seed"):
        generate_family_map("puzzle", -3)
    with pytest.raises(ConfigError, match="kind"):
        family_map_source("puzzle", 3, {"kind": "spiral"})
    # a check no draw passes: the generator redraws max_attempts times, then says why
    monkeypatch.setitem(map_families._STRUCTURE, ("puzzle", "loop"), (0, 2, 2))
    with pytest.raises(ConfigError, match=r"no valid puzzle map for seed 1 in 3 attempts \(last: 1 loop\(s\), not 2-2"):
        generate_family_map("puzzle", 1, PuzzleConfig(kind="loop", max_attempts=3))
