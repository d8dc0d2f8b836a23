"""Seeded start/goal sampling and the reachability filter."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from narrowpass.core.errors import ConfigError, InvalidStateError
from narrowpass.maps import OccupancyGrid, narrow_passage
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.reachability import surely_reachable as reachable
from narrowpass.world.scenarios import narrow_passage_scenario, random_scenario, sample_problem

MODEL = CollisionModel(narrow_passage(), 0.4)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(["swap", "follow"]))
def test_sampled_problems_are_valid_and_in_their_regions(seed, name):
    starts, goals = sample_problem(MODEL, narrow_passage_scenario(name), np.random.default_rng(seed))
    assert MODEL.state_valid(starts.reshape(1, 4))[0] and MODEL.state_valid(goals.reshape(1, 4))[0]
    assert (np.linalg.norm(starts - goals, axis=1) > 0.1).all()
    if name == "swap":
        assert starts[0, 0] <= 2.2 and goals[0, 0] >= 7.8 and starts[1, 0] >= 7.8 and goals[1, 0] <= 2.2
    else:
        assert (starts[:, 0] <= 2.2).all() and (goals[:, 0] >= 7.8).all()


def test_same_seed_same_problem():
    sc = narrow_passage_scenario("swap")
    a = sample_problem(MODEL, sc, np.random.default_rng(11))
    b = sample_problem(MODEL, sc, np.random.default_rng(11))
    c = sample_problem(MODEL, sc, np.random.default_rng(12))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])


def closed_corridor_model() -> CollisionModel:
    occ = np.zeros((20, 40), dtype=bool)
    occ[:, 19:21] = True  # a wall across the whole map
    return CollisionModel(OccupancyGrid(occ, 0.1), 0.4)


def test_reachable_detects_a_closed_wall():
    m = closed_corridor_model()
    assert reachable(m, np.array([0.5, 1.0]), np.array([1.5, 1.5]))
    assert not reachable(m, np.array([0.5, 1.0]), np.array([3.5, 1.0]))


def test_random_scenario_only_draws_reachable_goals():
    m = closed_corridor_model()
    rng = np.random.default_rng(0)
    for _ in range(20):
        starts, goals = sample_problem(m, random_scenario(m), rng)
        assert ((starts[:, 0] < 1.9) == (goals[:, 0] < 1.9)).all()


def test_impossible_scenario_raises_after_max_tries():
    occ = np.ones((10, 10), dtype=bool)
    occ[4:6, 4:6] = False
    m = CollisionModel(OccupancyGrid(occ, 0.1), 0.15)
    with pytest.raises(InvalidStateError, match="no valid start/goal"):
        sample_problem(m, random_scenario(m), np.random.default_rng(0), max_tries=50)


def test_unknown_scenario_name():
    with pytest.raises(ConfigError, match="scenario"):
        narrow_passage_scenario("zigzag")


def test_surely_unreachable_is_a_proof_and_detects_a_closed_wall():
    from narrowpass.world.reachability import surely_reachable, surely_unreachable

    m = closed_corridor_model()
    a, b, c = np.array([0.5, 1.0]), np.array([1.5, 1.5]), np.array([3.5, 1.0])
    assert surely_unreachable(m, a, c) and not surely_unreachable(m, a, b)
    # On the reference map everything on either side is connected through the corridor.
    rng = np.random.default_rng(1)
    for _ in range(20):
        s, g = sample_problem(MODEL, narrow_passage_scenario("swap"), rng)
        assert surely_reachable(MODEL, s[0], g[0]) and not surely_unreachable(MODEL, s[0], g[0])


def test_outer_lattice_never_contradicts_inner_lattice():
    from narrowpass.world.reachability import surely_reachable, surely_unreachable

    occ = np.random.default_rng(5).random((30, 30)) < 0.3
    m = CollisionModel(OccupancyGrid(occ, 0.1), 0.25)
    rng = np.random.default_rng(6)
    pts = [p for p in rng.uniform(0.15, 2.85, (400, 2)) if not m.footprint_collides(p)[0]][:40]
    for a in pts[:10]:
        for b in pts:
            assert not (surely_reachable(m, a, b) and surely_unreachable(m, a, b)), (a, b)
