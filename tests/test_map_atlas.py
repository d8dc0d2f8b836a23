"""Worlds on different maps in one simulator (narrowpass.world.atlas, TwoRobotSim.set_map).

The reference is one single-map simulator per world: the stacked simulator must give each world
exactly (bit for bit) its steps, positions, views and masks, including worlds that change map.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from narrowpass.core.errors import ConfigError, InvalidStateError
from narrowpass.maps.builtin import narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.actions import OTHER_ROBOT, ActionSet, valid_action_mask
from narrowpass.world.atlas import MapAtlas, point_clearance, render_pad
from narrowpass.world.generated_maps import generate_map
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.scenarios import CrossingScenario, sample_problem
from narrowpass.world.sim import SimConfig, TwoRobotSim

ACTIONS = ActionSet()


@pytest.fixture(scope="module")
def maps() -> list[OccupancyGrid]:
    """Five maps: the reference one, three generated ones, the reference one at another resolution,
    and a generated one flipped and moved to another origin."""
    flipped = generate_map(9).grid
    return [narrow_passage(), generate_map(1).grid, generate_map(5).grid, generate_map(9).grid,
            narrow_passage(resolution=0.05),
            OccupancyGrid(flipped.occupied[::-1], flipped.resolution, origin=(-3.0, 2.5), name="flipped-shifted")]


@pytest.fixture(scope="module")
def problems(maps: list[OccupancyGrid]) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Per map, a few valid ``swap`` crossings drawn as the RL environments draw them."""
    out = []
    for grid in maps:
        model = CollisionModel(grid, SimConfig().robot_size)
        geodesic = guidance_distance(model)
        out.append([sample_problem(model, CrossingScenario("swap"), np.random.default_rng(s), geodesic=geodesic)
                    for s in range(4)])
    return out


def draw(rng: np.random.Generator, problems: list, map_index: int, model: CollisionModel) -> tuple[np.ndarray, np.ndarray]:
    """A crossing of the map, sometimes changed so that robots reach and park on their goals within a
    few steps (goals next to the starts) or run into each other (robot 1 starting next to robot 0)."""
    starts, goals = problems[map_index][int(rng.integers(len(problems[map_index])))]
    if rng.random() < 1 / 3:
        near = starts + rng.uniform(-0.3, 0.3, size=(2, 2))
        if model.why_invalid(near, "goal") is None:
            goals = near
    if rng.random() < 1 / 2:
        side = rng.uniform(0.41, 0.6) * rng.choice([-1.0, 1.0], size=2) * (rng.permutation([1.0, rng.random()]))
        beside = np.stack([starts[0], starts[0] + side])
        if model.why_invalid(beside, "start") is None:
            starts, goals = beside, beside[::-1] if rng.random() < 0.5 else goals
    return starts, goals


def actions_for(rng: np.random.Generator, sim: TwoRobotSim) -> np.ndarray:
    """Velocities ``(N, 2, 2)``: per robot, uniformly random (beyond vmax too), one of the policy's
    velocities, or straight at its goal."""
    vmax, n = sim.config.vmax, sim.num_envs
    uniform = rng.uniform(-1.3 * vmax, 1.3 * vmax, size=(n, 2, 2))
    discrete = ACTIONS.velocities[rng.integers(ACTIONS.size, size=(n, 2))] * vmax
    greedy = np.clip((sim.goals - sim.positions) / sim.config.dt, -vmax, vmax)
    kind = rng.integers(3, size=(n, 2, 1))
    return np.where(kind == 0, uniform, np.where(kind == 1, discrete, greedy))


@pytest.mark.parametrize("config", [
    SimConfig(view_pixels=25, max_steps=60),
    SimConfig(view_pixels=100, max_steps=80, collision="terminate", absorbing_goal=False),
], ids=["25px-block", "100px-terminate"])
@pytest.mark.parametrize("seed", [0, 1])
def test_worlds_on_different_maps_are_one_single_map_sim_each(maps, problems, config: SimConfig, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 7
    map_of = [w % len(maps) for w in range(n)]
    stacked = TwoRobotSim(maps[0], config, num_envs=n)
    singles: list[TwoRobotSim] = []

    def place(w: int, m: int) -> None:
        """World ``w`` on map ``m`` with a new problem, in both the stacked sim and its own sim."""
        if len(singles) <= w or map_of[w] != m or rng.random() < 0.5:
            stacked.set_map(w, maps[m])
        single = TwoRobotSim(maps[m], config)
        starts, goals = draw(rng, problems, m, single.collision_model)
        stacked.reset(starts, goals, env_index=w)
        single.reset(starts, goals)
        map_of[w] = m
        if len(singles) <= w:
            singles.append(single)
        singles[w] = single

    for w in range(n):
        place(w, map_of[w])
    switches = 0
    for t in range(150):
        actions = actions_for(rng, stacked)
        outcome = stacked.step(actions)
        images, goal_vec = stacked.observe()
        masks = {other: stacked.valid_action_mask(ACTIONS, other) for other in OTHER_ROBOT}
        for w, single in enumerate(singles):
            assert stacked.grid_of(w) is maps[map_of[w]] or stacked.grid_of(w) == maps[map_of[w]]
            own = single.step(actions[w])
            for name, got, want in zip(outcome._fields, outcome, own, strict=True):
                np.testing.assert_array_equal(got[w], want[0], err_msg=f"{name}, world {w}, step {t}")
            np.testing.assert_array_equal(stacked.positions[w], single.positions[0])
            np.testing.assert_array_equal(stacked.active[w], single.active[0])
            own_images, own_goal = single.observe()
            np.testing.assert_array_equal(images[w], own_images[0], err_msg=f"view of world {w}, step {t}")
            np.testing.assert_array_equal(goal_vec[w], own_goal[0])
            for other, mask in masks.items():
                own_mask = valid_action_mask(single.collision_model, single.positions, single.active, ACTIONS,
                                             config.step_length, other)
                np.testing.assert_array_equal(mask[w], own_mask[0], err_msg=f"mask {other}, world {w}, step {t}")
        for w in np.flatnonzero(stacked.done):
            place(int(w), map_of[w])
        if t % 10 == 9:  # a world moves to another map (or draws its own again) mid-episode
            w = int(rng.integers(n))
            place(w, int(rng.integers(len(maps))))
            switches += 1
        assert stacked.atlas.num_slots <= len(maps)
    assert switches == 15
    assert len(set(map_of)) >= 3


def test_the_atlas_reuses_the_slot_of_a_map_it_has_and_slots_no_world_uses(maps) -> None:
    atlas = MapAtlas(0.4, view_size=6.0)
    a = atlas.acquire(maps[0], 3)
    assert atlas.acquire(maps[0]) == a
    same_cells = OccupancyGrid(maps[0].occupied.copy(), maps[0].resolution, maps[0].origin, name="another name")
    assert atlas.acquire(same_cells) == a  # the fingerprint, not the object or the name
    b = atlas.acquire(maps[1])
    assert b != a and atlas.num_slots == 2
    atlas.release(b)
    assert atlas.acquire(maps[1]) == b  # free, but its map is still there: no rewrite
    atlas.release(b)
    c = atlas.acquire(maps[2])
    assert c == b and atlas.grids[c] is maps[2] and atlas.models[c].grid is maps[2]
    d = atlas.acquire(maps[3])
    assert d == 2 and atlas.num_slots == 3
    assert atlas.users.tolist() == [5, 1, 1]
    with pytest.raises(ValueError, match="cannot release 2"):
        atlas.release(c, 2)


def test_the_stacked_arrays_hold_each_map_at_its_true_shape_padded_with_obstacle(maps) -> None:
    atlas = MapAtlas(0.4, margin=0.05, view_size=6.0)
    slots = [atlas.acquire(g) for g in maps[:5]]
    assert atlas.occupied.dtype == np.uint8 and atlas.padded.dtype == np.uint8
    for m, grid in zip(slots, maps[:5], strict=True):
        rows, cols = grid.shape
        assert atlas.shapes[m].tolist() == [rows, cols]
        np.testing.assert_array_equal(atlas.occupied[m, :rows, :cols], grid.occupied)
        outside = np.ones(atlas.occupied.shape[1:], dtype=bool)
        outside[:rows, :cols] = False
        assert (atlas.occupied[m][outside] == 1).all()
        pad = render_pad(grid.resolution, 6.0)
        expected = np.pad(grid.occupied.astype(np.uint8) * 255, pad, constant_values=255)
        hp, wp = expected.shape
        assert atlas.pads[m] == pad and atlas.padded_shapes[m].tolist() == [hp, wp]
        np.testing.assert_array_equal(atlas.padded[m, :hp, :wp], expected)
        assert (atlas.padded[m, hp:] == 255).all() and (atlas.padded[m, :, wp:] == 255).all()
        model = atlas.models[m]
        assert atlas.origins[m].tolist() == list(grid.origin) and atlas.resolutions[m] == grid.resolution
        assert atlas.half_cells[m] == model._half_cells and atlas.reach == model.kernel_args[5]


def test_grid_and_collision_model_hold_while_every_world_shares_one_map(maps) -> None:
    sim = TwoRobotSim(maps[0], num_envs=3)
    assert sim.grid is maps[0] and sim.collision_model is sim.collision_model_of(2)
    sim.set_map(1, maps[1])
    for what in ("grid", "collision_model"):
        with pytest.raises(InvalidStateError, match=rf"{what} is defined only while every world is on one map; "
                                                   rf"the 3 worlds are on 2 maps: use {what}_of\(env_index\)"):
            getattr(sim, what)
    assert sim.grid_of(1) is maps[1] and sim.grid_of(0) is maps[0]
    assert sim.map_of.tolist() == [0, 1, 0]
    sim.set_map(2, maps[1])
    assert sim.collision_model_of(2) is sim.collision_model_of(1)  # one model per distinct map
    sim.set_map(1, maps[0])
    sim.set_map(2, maps[0])
    assert sim.grid is maps[0] and sim.map_of.tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="read-only"):
        sim.map_of[0] = 1
    with pytest.raises(IndexError, match="env_index must be a world of this simulator, 0 to 2, got 3"):
        sim.set_map(3, maps[0])


def test_a_world_moved_to_another_map_must_be_reset_before_it_runs(maps, problems) -> None:
    big, small = maps[2], maps[0]  # a 25 m map and the 10 x 7 m reference map
    sim = TwoRobotSim(big, SimConfig(view_pixels=25), num_envs=2)
    sim.reset(np.stack([problems[2][0][0]] * 2), np.stack([problems[2][0][1]] * 2))
    state = sim.state()
    sim.set_map(1, small)
    assert sim.done.tolist() == [False, True]
    for call in (lambda: sim.step(np.zeros((2, 2, 2))), sim.observe, lambda: sim.valid_action_mask(ACTIONS)):
        with pytest.raises(InvalidStateError, match=r"world\(s\) \[1\] moved to another map \(set_map\) and were not "
                                                    "reset since"):
            call()
    with pytest.raises(InvalidStateError, match="outside the map"):  # the big map's problem, checked on the small one
        sim.reset(*problems[2][0], env_index=1)
    sim.reset(*problems[0][0], env_index=1)
    sim.step(np.zeros((2, 2, 2)))
    sim.observe()
    sim.set_map(1, big)
    sim.set_state(state)  # restores every world's robots, as a reset does
    sim.observe()


def test_reset_checks_each_problem_on_its_own_worlds_map(maps, problems) -> None:
    sim = TwoRobotSim(maps[2], num_envs=3)
    sim.set_map(2, maps[0])
    big, small = problems[2][0], problems[0][0]
    sim.reset(*big, env_index=slice(0, 2))  # one problem for two worlds on the big map
    with pytest.raises(InvalidStateError, match="outside the map"):
        sim.reset(*big)  # ... and for all three: world 2's map is too small for it
    with pytest.raises(InvalidStateError, match="outside the map"):
        sim.check_problem(*big, env_index=2)
    sim.check_problem(*small, env_index=2)
    with pytest.raises(InvalidStateError, match="use collision_model_of"):
        sim.check_problem(*big)  # no env_index: the one shared map, which there is not
    sim.reset(np.stack([big[0], big[0], small[0]]), np.stack([big[1], big[1], small[1]]))
    with pytest.raises(InvalidStateError, match="reset got 2 starts and 2 goals for 3 worlds"):
        sim.reset(np.stack([big[0]] * 2), np.stack([big[1]] * 2))


def test_the_mask_of_an_atlas_needs_each_worlds_slot(maps) -> None:
    atlas = MapAtlas(0.4)
    atlas.acquire(maps[0])
    positions, active = np.array([[[1.0, 1.0], [9.0, 6.0]]]), np.ones((1, 2), dtype=bool)
    with pytest.raises(ValueError, match="needs map_of"):
        valid_action_mask(atlas, positions, active, ACTIONS, 0.1)
    with pytest.raises(ValueError, match="one slot of the atlas's 1 per world"):
        valid_action_mask(atlas, positions, active, ACTIONS, 0.1, map_of=np.array([1]))
    model = CollisionModel(maps[0], 0.4)
    with pytest.raises(ValueError, match="a CollisionModel has one map"):
        valid_action_mask(model, positions, active, ACTIONS, 0.1, map_of=np.array([0]))
    np.testing.assert_array_equal(valid_action_mask(atlas, positions, active, ACTIONS, 0.1, map_of=np.array([0])),
                                  valid_action_mask(model, positions, active, ACTIONS, 0.1))
    with pytest.raises(ConfigError, match="no render stack"):
        _ = atlas.render_args


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_clearance_of_an_atlas_is_each_maps_own(maps, seed: int) -> None:
    """Points in, around and outside every map, each on its own slot in one call: exactly its map's
    ``CollisionModel.clearance``, also after a slot no world used any more has taken another map."""
    rng = np.random.default_rng(seed)
    atlas = MapAtlas(0.4)
    slots = [atlas.acquire(g) for g in maps[:4]]
    atlas.release(slots[2])
    slots[2] = atlas.acquire(maps[4])  # the freed slot, another map at another resolution
    slots.append(atlas.acquire(maps[5]))
    grids = [atlas.grids[m] for m in slots]
    map_of = rng.choice(slots, 300)
    xy = np.empty((300, 2))
    for m, g in zip(slots, grids, strict=True):
        here = map_of == m
        w, h = g.shape[1] * g.resolution, g.shape[0] * g.resolution
        xy[here] = np.asarray(g.origin) + rng.uniform([-0.6, -0.6], [w + 0.6, h + 0.6], (int(here.sum()), 2))
    got = atlas.clearance(xy, map_of)
    for m in slots:
        np.testing.assert_array_equal(got[map_of == m], atlas.models[m].clearance(xy[map_of == m]))
    np.testing.assert_array_equal(point_clearance(atlas, xy, map_of), got)
    with pytest.raises(ValueError, match="needs map_of"):
        point_clearance(atlas, xy)
    with pytest.raises(ValueError, match="a CollisionModel has one map"):
        point_clearance(atlas.models[slots[0]], xy, map_of)


def test_features_and_rewards_of_worlds_on_many_maps_are_one_call(maps, problems) -> None:
    """The IRL features, the learned reward and the true cost of worlds on different maps, in one call over
    the atlas, are each world's own on its map (what the across-maps learner prices its steps with)."""
    import torch

    from narrowpass.experts.cost import ExpertCost
    from narrowpass.irl.features import robot_features
    from narrowpass.irl.networks import reward_network
    from narrowpass.rl.reward import LearnedReward, TrueCostReward

    cfg = SimConfig()
    atlas = MapAtlas(cfg.robot_size, cfg.margin)
    slots = np.array([atlas.acquire(g) for g in maps])
    prev = np.stack([problems[m][0][0] for m in range(len(maps))])
    rng = np.random.default_rng(3)
    pos = prev + rng.uniform(-0.1, 0.1, prev.shape)
    goals = np.stack([problems[m][0][1] for m in range(len(maps))])
    trajectories = np.stack([prev, pos], axis=1)
    feats = robot_features(atlas, trajectories, goals, cfg.step_length, cfg.goal_tolerance, map_of=slots)
    torch.manual_seed(0)
    net = reward_network(feats.shape[-1], 16, "additive")
    learned = LearnedReward(net, atlas, cfg, 0.6)(prev, pos, goals, slots)
    true = TrueCostReward(ExpertCost(), atlas)(prev, pos, goals, slots)
    for w, m in enumerate(slots):
        model = atlas.models[m]
        np.testing.assert_array_equal(feats[w], robot_features(model, trajectories[w:w + 1], goals[w:w + 1],
                                                               cfg.step_length, cfg.goal_tolerance)[0])
        np.testing.assert_allclose(learned[w], LearnedReward(net, model, cfg, 0.6)(prev[w:w + 1], pos[w:w + 1],
                                                                                   goals[w:w + 1])[0], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(true[w], TrueCostReward(ExpertCost(), model)(prev[w:w + 1], pos[w:w + 1],
                                                                                   goals[w:w + 1])[0])
