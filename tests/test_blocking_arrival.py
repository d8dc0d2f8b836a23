"""A robot whose arrival cuts the other's way (issue 31): the lattice test against an independent graph
search, and the charge of the across-maps env (``--blocking-arrival-penalty``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from narrowpass.core.errors import ConfigError
from narrowpass.maps.builtin import narrow_passage
from narrowpass.rl.config import FastPPOConfig, MapMix, MaskedPolicyConfig
from narrowpass.rl.map_mix import MapMixVecEnv, WorldRewards
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig

REACH = 0.4 - 0.05  # the robots' contact distance less half the guidance lattice's step


@pytest.fixture(scope="module")
def field():
    return guidance_distance(CollisionModel(narrow_passage(), 0.4))


def cut_by_components(geo, position, goal, obstacle, reach):
    """The same question by connected components of the lattice less the obstacle's nodes (scipy)."""
    lat = geo.lattice
    inside = np.all(np.abs(lat.positions - obstacle) < reach, axis=1)
    start, _ = geo._nodes(np.asarray(position, dtype=float)[None], np.array([geo._row(np.asarray(goal, dtype=float))]))
    inside[start[0]] = False
    keep = ~inside[lat.edge_src] & ~inside[lat.edge_dst]
    graph = lat.graph.copy()
    graph.data[~keep[np.argsort(np.lexsort((lat.edge_dst, lat.edge_src)))]] = 0.0  # csr holds edges in (src, dst) order
    graph.eliminate_zeros()
    _, label = connected_components(graph, directed=False)
    targets, _ = lat.attach(np.asarray(goal, dtype=float))
    return not any(label[t] == label[start[0]] and not inside[t] for t in targets)


def test_a_robot_in_the_corridor_cuts_the_way_and_one_in_the_open_does_not(field):
    left, right = np.array([1.0, 3.5]), np.array([9.0, 3.5])
    assert field.cut_by(left, right, np.array([3.3, 3.5]), REACH)
    assert field.cut_by(right, left, np.array([6.8, 3.5]), REACH)
    assert not field.cut_by(left, right, np.array([1.0, 1.0]), REACH)
    assert not field.cut_by(left, right, np.array([5.0, 4.2]), REACH)  # in the chamber: room to pass
    assert not field.cut_by(left, np.array([2.0, 5.0]), np.array([3.3, 3.5]), REACH)  # a goal on its own side


def test_the_cut_agrees_with_connected_components(field):
    rng = np.random.default_rng(5)
    free = field.lattice.positions[field.lattice.free]
    answers = []
    for _ in range(60):
        position, goal, obstacle = free[rng.integers(len(free), size=3)]
        if np.all(np.abs(position - obstacle) < 0.45) or np.all(np.abs(goal - obstacle) < 0.45):
            continue
        want = cut_by_components(field, position, goal, obstacle, REACH)
        assert field.cut_by(position, goal, obstacle, REACH) == want
        answers.append(want)
    assert 0 < sum(answers) < len(answers)  # both answers were tested


def test_no_way_at_all_is_no_cut(field):
    assert not field.cut_by(np.array([1.0, 3.5]), np.array([5.0, 0.5]), np.array([1.0, 1.0]), REACH)  # a goal in the wall


def _env(penalty: float) -> MapMixVecEnv:
    env = MapMixVecEnv(MapMix(reference_fraction=1.0), SimConfig(view_pixels=25), num_worlds=2, seed=0, guidance=True,
                       rewards=WorldRewards(shaping=1.0, blocking_arrival=penalty))
    env.reset()
    # world 0: robot 0 one step from its goal in the corridor, robot 1 in the left room bound for the right one;
    # world 1: the same arrival, robot 1 bound for a goal on the left, which the parked robot leaves open
    for w, goal1 in ((0, (9.0, 3.5)), (1, (1.0, 1.5))):
        env.sim.reset(np.array([[3.15, 3.5], [1.0, 3.5]]), np.array([[3.3, 3.5], goal1]), env_index=w)
        env._limit[w] = 400
        env._set_slots(w, env._maps[int(env.map_of[w])], env.sim.goals[w])
    env._potential = env.geodesics.distance(env.sim.positions.reshape(-1, 2))
    return env


def test_the_env_charges_the_arrival_that_cuts_the_way():
    actions = np.zeros((4, 2))
    actions[[0, 2], 0] = 1.0  # robot 0 of each world moves 0.1 m, to within 0.05 m of its goal; robot 1 stands
    free, charged = _env(0.0), _env(7.0)
    for env in (free, charged):
        env.step_async(actions)
    (_, r_free, _, _), (_, r_charged, _, infos) = free.step_wait(), charged.step_wait()
    assert not charged.sim.active[:, 0].any() and charged.sim.active[:, 1].all()  # both robots 0 parked
    np.testing.assert_allclose(r_free - r_charged, [7.0, 0.0, 0.0, 0.0], atol=1e-5)
    assert [i["blocking_arrival"] for i in infos] == [True, False, False, False]
    assert charged._blocked.tolist() == [True, False, False, False]
    state = charged.state()
    again = _env(7.0)
    again.set_state(state)
    assert again._blocked.tolist() == [True, False, False, False]


def test_the_charge_is_refused_where_no_robot_parks_or_no_mix():
    with pytest.raises(ConfigError, match="blocking_arrival_penalty.*maps='mix'"):
        FastPPOConfig(reward="hand", blocking_arrival_penalty=5.0)
    with pytest.raises(ConfigError, match="blocking_arrival_penalty.*parked_at_goal"):
        FastPPOConfig(reward="hand", maps="mix", blocking_arrival_penalty=5.0,
                      policy=MaskedPolicyConfig(parked_at_goal=False))
    with pytest.raises(ConfigError, match="blocking_arrival_penalty"):
        FastPPOConfig(reward="hand", maps="mix", blocking_arrival_penalty=-1.0)
