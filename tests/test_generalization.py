"""Tests of generalization across maps: the procedural map generator (against an independent
morphological check), crossing scenarios on any map, the geodesic guidance (a descent property
against the exact lattice distance), scaled step limits, the map-mixing VecEnv (seeded, exact
resume), the guided policy (widening keeps its function) and evaluation on any map."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from narrowpass.core.errors import ConfigError, InvalidStateError
from narrowpass.maps import narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.generated_maps import MapGeneratorConfig, check_generated_map, generate_map
from narrowpass.world.geodesic import GeodesicDistance, guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.scenarios import CrossingScenario, sample_problem, scaled_step_limit

SEEDS = [0, 3, 6, 11]


def _robot_fits(occupied: np.ndarray, rows: int, cols: int | None = None) -> np.ndarray:
    """Cells where a free ``rows x cols`` block of cells is centred (ndimage's erosion): an independent,
    cell-aligned configuration space (a 0.40 m robot fits in 7 x 7 cells of 0.06 m)."""
    return ndimage.binary_erosion(~occupied, structure=np.ones((rows, cols or rows), bool), border_value=0)


@pytest.mark.parametrize("seed", SEEDS)
def test_generated_maps_are_seeded_within_their_ranges_and_pass_an_independent_check(seed):
    cfg = MapGeneratorConfig()
    a, b = generate_map(seed), generate_map(seed)
    assert a.fingerprint == b.fingerprint and a.grid == b.grid
    assert generate_map(seed + 1000).fingerprint != a.fingerprint
    w, h = a.grid.size_m
    assert cfg.width[0] <= w <= cfg.width[1] + cfg.resolution and cfg.height[0] <= h <= cfg.height[1] + cfg.resolution
    assert cfg.walls[0] <= len(a.walls) <= cfg.walls[1]
    for k in range(len(a.walls)):
        assert cfg.passages_per_wall[0] <= sum(p.wall == k for p in a.passages) <= cfg.passages_per_wall[1]
    assert all(cfg.corridor_width[0] <= p.width <= cfg.corridor_width[1] for p in a.passages)
    assert check_generated_map(a) == []
    # independently: one robot (7 x 7 free cells) gets from every mouth to every other through free space
    fits = _robot_fits(a.grid.occupied, 7)
    labels, _ = ndimage.label(fits)
    mouths = [m for p in a.passages for m in (p.left_mouth, p.right_mouth)]
    res = a.grid.resolution
    ids = set()
    for x, y in mouths:  # the block's centre cell near the mouth
        i0, j0 = int(y / res), int(x / res)
        window = labels[max(0, i0 - 2): i0 + 3, max(0, j0 - 2): j0 + 3]
        ids.add(int(window.max()))
    assert 0 not in ids and len(ids) == 1
    # and no passage fits two robots one above the other (a 14 x 7 cell block, 0.84 x 0.42 m) outside its chambers
    two = _robot_fits(a.grid.occupied, 14, 7)
    for p in a.passages:
        x0, x1 = a.walls[p.wall]
        for rx0, rx1, ry0, ry1 in p.rects:
            if ry1 - ry0 > p.width + 1e-9:
                continue
            wide = [r for r in p.rects if r[3] - r[2] > p.width + 1e-9] + list(p.chambers)
            for c in range(int(max(rx0, x0) / res) + 1, int(min(rx1, x1) / res) - 1):
                xc = (c + 0.5) * res
                if any(q[0] - 0.9 <= xc <= q[1] + 0.1 for q in wide):
                    continue
                i0, i1 = int((ry0 - 1.0) / res), int((ry1 + 1.0) / res)
                assert not two[max(0, i0):i1, c].any(), (seed, xc)


def test_the_generator_refuses_bad_settings_by_name():
    with pytest.raises(ConfigError, match="corridor_width"):
        MapGeneratorConfig(corridor_width=(0.45, 0.85))  # two robots would pass side by side
    with pytest.raises(ConfigError, match="walls"):
        MapGeneratorConfig(walls=(3, 1))
    with pytest.raises(ConfigError, match="chamber_height"):
        MapGeneratorConfig(chamber_height=(0.5, 1.0))
    with pytest.raises(ConfigError, match="seed"):
        generate_map(-1)
    small = MapGeneratorConfig(width=(10.0, 10.0), height=(7.0, 7.0), walls=(1, 1), clutter=(0, 0))
    m = generate_map(5, small)
    assert m.grid.size_m == pytest.approx((10.02, 7.02), abs=0.07) and len(m.walls) == 1 and not m.clutter


def _field_distance(geo: GeodesicDistance, p: np.ndarray, goal: np.ndarray) -> float:
    return float(geo(p[None], goal[None])[0])


@settings(max_examples=40, deadline=None)
@given(st.floats(0.4, 9.6), st.floats(0.4, 6.6))
def test_following_the_guidance_shortens_the_exact_geodesic_distance(x, y):
    """From any free point of the reference map, a step along the guidance lowers the distance to a
    goal behind the wall (the exact, real-robot field), where the straight goal direction often does not."""
    grid = narrow_passage()
    model = CollisionModel(grid, 0.4)
    p = np.array([x, y])
    if model.footprint_collides(p)[0]:
        return
    guide = guidance_distance(model)
    exact = _EXACT.setdefault("ref", GeodesicDistance(model))
    goal = np.array([9.0, 1.0])
    d0 = _field_distance(exact, p, goal)
    if not math.isfinite(d0) or d0 < 0.5:
        return
    g = guide.guide(p[None], goal[None])[0]
    assert abs(np.linalg.norm(g) - 1) < 1e-9
    q = p + 0.4 * g  # the field's lookup is exact to a few cm: a step long enough to measure
    if model.footprint_collides(q)[0] or model.sweep_collides(p, q)[0]:
        return  # a guidance step may graze a wall corner: the mask keeps the robot out
    drop = d0 - _field_distance(exact, q, goal)
    assert drop > 0.05  # a descent direction (near a corner it may be a shallow one)
    if not CollisionModel(grid, 1.6).footprint_collides(p)[0] and d0 > 1.5:
        assert drop > 0.3  # in the open, close to the steepest descent (0.4 m)


_EXACT: dict = {}


def test_successors_follow_the_shortest_path_tree():
    geo = GeodesicDistance(CollisionModel(narrow_passage(), 0.4), clearance_slack=0.12, exact=False)
    (field, succ), lat = geo.tree(np.array([9.0, 3.5])), geo.lattice
    moved = np.flatnonzero((succ != np.arange(len(succ))) & np.isfinite(field))
    assert len(moved) > 0.9 * np.isfinite(field).sum()
    step = np.linalg.norm(lat.positions[succ[moved]] - lat.positions[moved], axis=1)
    assert np.allclose(field[succ[moved]] + step, field[moved], atol=1e-9)  # an edge of a shortest path
    assert np.all(step <= math.sqrt(2) * lat.step + 1e-9)


@pytest.mark.parametrize("name", ["swap", "follow"])
def test_crossing_problems_on_a_generated_map(name):
    gmap = generate_map(6)
    model = CollisionModel(gmap.grid, 0.4)
    sc = CrossingScenario(name)
    starts, goals = sample_problem(model, sc, np.random.default_rng(3))
    again = sample_problem(model, sc, np.random.default_rng(3))
    assert np.array_equal(starts, again[0]) and np.array_equal(goals, again[1])
    assert not model.footprint_collides(np.concatenate([starts, goals])).any()
    assert not model.h2h_collision(starts[0], starts[1])[0] and not model.h2h_collision(goals[0], goals[1])[0]
    geo = guidance_distance(model)
    assert geo(starts[:1], goals[:1])[0] >= sc.min_distance
    partner_start, partner_goal = (goals[0], starts[0]) if name == "swap" else (starts[0], goals[0])
    assert np.abs(starts[1] - partner_start).max() <= sc.partner_radius + 1e-9
    assert np.abs(goals[1] - partner_goal).max() <= sc.partner_radius + 1e-9
    from narrowpass.world.reachability import surely_reachable

    assert all(surely_reachable(model, starts[i], goals[i]) for i in range(2))


def test_a_map_without_a_single_lane_place_has_no_crossing():
    room = OccupancyGrid(np.zeros((100, 100), bool), 0.06, name="room")
    with pytest.raises(InvalidStateError, match="no 'swap' crossing found on map 'room'"):
        sample_problem(CollisionModel(room, 0.4), CrossingScenario("swap"), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="scenario"):
        CrossingScenario("circle")


def test_scaled_step_limit():
    assert scaled_step_limit(np.array([3.0, 7.0]), 0.1) == 100 + 280
    with pytest.raises(InvalidStateError, match="unreachable"):
        scaled_step_limit(np.array([1.0, np.inf]), 0.1)


torch = pytest.importorskip("torch")


def test_guided_observations_and_the_scaled_limit_in_the_vec_env():
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.world.sim import SimConfig

    grid = generate_map(6).grid
    env = RobotSlotVecEnv(map=grid, scenario=("swap", "follow"), config=SimConfig(view_pixels=25, max_steps=10**9),
                          num_worlds=2, seed=1, guidance=True, scaled_limit=True)
    obs = env.reset()
    assert obs["goal"].shape == (4, 5) and env.observation_space["goal"].shape == (5,)
    assert np.allclose(np.linalg.norm(obs["goal"][:, 3:], axis=1), 1.0)
    geo = guidance_distance(env.sim.collision_model)
    limit = scaled_step_limit(geo(env.sim.positions[0], env.sim.goals[0]), 0.1)
    assert env._limit[0] == limit
    for t in range(limit):  # standing still: the world is cut at its own limit, as a truncation
        _, _, dones, infos = env.step(np.zeros((4, 2)))
        if t < limit - 1:
            assert not dones[0]
    assert dones[0] and infos[0]["TimeLimit.truncated"] and infos[0]["episode"]["l"] == limit


def _mix_env(seed=0, **kw):
    from narrowpass.rl.config import MapMix
    from narrowpass.rl.map_mix import MapMixVecEnv
    from narrowpass.world.sim import SimConfig

    mix = MapMix(seeds=(3, 7), reference_fraction=0.5, episodes_per_map=1)
    return MapMixVecEnv(mix, SimConfig(view_pixels=25, max_steps=40), num_worlds=3, seed=seed, **kw)


def _rollout(env, steps, rng_seed=0):
    from narrowpass.world.actions import ActionSet

    acts = ActionSet(5)
    rng = np.random.default_rng(rng_seed)
    out, maps = [], []
    for _ in range(steps):
        mask = env.action_masks(acts)
        a = np.array([rng.choice(np.flatnonzero(m)) for m in mask])
        obs, r, d, infos = env.step(acts.velocities[a])
        out.append((obs["goal"].copy(), r.copy(), d.copy()))
        maps += [i["episode"]["map"] for i in infos if "episode" in i]
    return out, maps


def test_map_mix_is_seeded_changes_maps_and_resumes_exactly():
    a, b = _mix_env(), _mix_env()
    a.reset(), b.reset()
    ra, maps = _rollout(a, 60)
    rb, _ = _rollout(b, 60)
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(ra, rb, strict=True))
    assert a.maps_drawn.sum() > a.num_worlds and maps  # worlds finished episodes and moved on to new maps
    assert (a.map_of >= 0).any() and len(set(maps) | {f"generated-{m}" for m in a.map_of if m >= 0}) > 1
    saved = a.state()
    later, _ = _rollout(a, 40, rng_seed=5)
    c = _mix_env(seed=9)  # another seed: everything comes from the saved state
    c.reset()
    c.set_state(saved)
    again, _ = _rollout(c, 40, rng_seed=5)
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(later, again, strict=True))


def test_with_guidance_keeps_the_policys_function():
    from narrowpass.rl.config import MaskedPolicyConfig
    from narrowpass.rl.masked_policy import MaskedPolicy, NumpyForward, with_guidance

    torch.manual_seed(0)
    base = MaskedPolicy(MaskedPolicyConfig())
    wide = with_guidance(base, start="ignore")
    images = torch.randint(0, 256, (6, 4, 25, 25), dtype=torch.uint8)
    goal = torch.randn(6, 3)
    guided = torch.cat([goal, torch.randn(6, 2)], dim=1)
    with torch.no_grad():
        la, va = base(images, goal)
        lb, vb = wide(images, guided)
    assert torch.allclose(la, lb, atol=1e-6) and torch.allclose(va, vb, atol=1e-6)
    # "follow": acting on the guidance as the original on the goal direction, whatever the goal direction
    follow = with_guidance(base)
    elsewhere = torch.cat([torch.randn(6, 2), goal[:, 2:], goal[:, :2]], dim=1)
    with torch.no_grad():
        lc, vc = follow(images, elsewhere)
    assert torch.allclose(la, lc, atol=1e-5) and torch.allclose(va, vc, atol=1e-5)
    with torch.no_grad():  # give the guidance weight, then the NumPy pass must follow the torch one
        wide.actor[0].weight[:, -2:].normal_()
        logits, _ = wide(images, guided)
    np.testing.assert_allclose(NumpyForward(wide)(images.numpy(), guided.numpy()), logits.numpy(), atol=1e-4)
    with pytest.raises(ConfigError, match="already"):
        with_guidance(wide)


def test_fast_ppo_across_maps_trains_resumes_and_plans(tmp_path):
    from dataclasses import replace

    from narrowpass.planning import PlanningProblem, make_planner
    from narrowpass.rl.config import FastPPOConfig, MapMix, MaskedPolicyConfig
    from narrowpass.rl.fast_ppo import train_fast_ppo
    from narrowpass.rl.masked_policy import load_masked_policy

    cfg = FastPPOConfig(num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=1, max_steps=30, checkpoint_every=32,
                        total_timesteps=32, maps="mix", policy=MaskedPolicyConfig(guidance=True),
                        map_mix=MapMix(seeds=(3, 5), reference_fraction=0.5, episodes_per_map=1))
    train_fast_ppo(replace(cfg, total_timesteps=64), tmp_path / "once", progress=False)
    train_fast_ppo(cfg, tmp_path / "twice", progress=False)
    train_fast_ppo(replace(cfg, total_timesteps=64), tmp_path / "twice", progress=False)
    a, _ = load_masked_policy(tmp_path / "once" / "policy.pt")
    b, _ = load_masked_policy(tmp_path / "twice" / "policy.pt")
    assert a.config.guidance
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    grid = generate_map(6).grid
    problem = PlanningProblem(grid, *sample_problem(CollisionModel(grid, 0.4), CrossingScenario("swap"),
                                                    np.random.default_rng(0)))
    planner = make_planner("policy", checkpoint=tmp_path / "once" / "policy.pt", scaled_limit=True)
    result = planner.solve(problem, 5.0, seed=0)
    limit = scaled_step_limit(guidance_distance(CollisionModel(grid, 0.4))(problem.starts, problem.goals), 0.1)
    assert result.stats["step_limit"] == limit and result.stats["steps"] <= limit
    assert json.loads((tmp_path / "once" / "curve.json").read_text())


def test_evaluate_on_a_generated_map_from_the_command_line(capsys):
    from narrowpass.cli import main

    assert main(["evaluate", "--map", "generated:6", "--scenario", "follow", "--methods", "rrtconnect",
                 "--instances", "2", "--time", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 follow queries on generated-6" in out and "length / own shortest" in out
    assert main(["evaluate", "--map", "generated:six", "--methods", "rrtconnect"]) == 1
    assert "generated:SEED" in capsys.readouterr().err
    assert main(["train", "--maps", "mix", "--map-seeds", "5", "5", "--out", "unused"]) == 1
    assert "--map-seeds: must be a range (first, end) of map seeds with first < end" in capsys.readouterr().err


def test_prioritized_planning_says_when_a_robot_misses_its_lattice():
    """On generated map 1,000,000 the follow query of seed 400,017 puts robot 0 where the 0.1 m
    lattice has no way through a 0.45 m corridor: the planner says so instead of failing."""
    from narrowpass.pipelines.evaluate import held_out_problems
    from narrowpass.planning import make_planner

    problem = held_out_problems("follow", 1, 400_017, generate_map(1_000_000).grid)[0]
    result = make_planner("prioritized").solve(problem, 5.0, seed=0)
    assert not result.solved and "robot 0's goal is not reachable on the 0.1 m lattice" in result.message


def test_the_shipped_policy_runs_in_the_pettingzoo_env_with_guidance():
    """Each agent's own observation from the env (its view, goal vector and guidance) and its own
    mask are all the shipped policy needs: it solves the reference swap of seed 0 there too."""
    from narrowpass.envs.pettingzoo import AGENTS, NarrowPassParallelEnv
    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY
    from narrowpass.rl.masked_policy import MaskedPolicyController, load_masked_policy
    from narrowpass.world.actions import valid_action_mask
    from narrowpass.world.sim import SimConfig

    policy, _ = load_masked_policy(DEFAULT_POLICY)
    assert policy.config.guidance
    env = NarrowPassParallelEnv(config=SimConfig(view_pixels=25), guidance=True)
    obs, _ = env.reset(seed=0)
    assert obs["robot_0"]["goal"].shape == env.observation_space("robot_0")["goal"].shape == (5,)
    geo = guidance_distance(env.sim.collision_model)
    np.testing.assert_allclose(obs["robot_1"]["goal"][3:], geo.guide(env.sim.positions[0], env.sim.goals[0])[1], atol=1e-6)
    controller, rng = MaskedPolicyController(policy), np.random.default_rng(0)
    for _ in range(400):
        images = np.stack([obs[a]["image"] if a in obs else np.zeros((4, 25, 25), np.uint8) for a in AGENTS])[None]
        goals = np.stack([obs[a]["goal"] if a in obs else np.zeros(5, np.float32) for a in AGENTS])[None]
        own = valid_action_mask(env.sim.collision_model, env.sim.positions, env.sim.active, controller.actions, 0.1)
        act = controller.velocities[controller(images, goals, own, rng)][0]
        obs, _, _, _, infos = env.step({a: act[i] for i, a in enumerate(AGENTS) if a in env.agents})
        if not env.agents:
            break
    assert not env.agents and np.all(np.linalg.norm(env.sim.positions[0] - env.sim.goals[0], axis=1) <= 0.1)
