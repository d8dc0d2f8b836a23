"""The field a policy's guidance follows (``MaskedPolicyConfig.guidance_field``): the shrunk robot's guidance
lattice (the default, every policy before it) or the real robot's snapped one; every place that builds a
policy's inputs follows the policy's own choice."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.pipelines.policy_planner import DEFAULT_POLICY, PolicyDecision, PolicyPlanner
from narrowpass.planning.space import PlanningProblem
from narrowpass.rl.config import MapMix, MaskedPolicyConfig
from narrowpass.rl.map_mix import MapMixVecEnv
from narrowpass.rl.masked_policy import load_masked_policy, save_masked_policy
from narrowpass.world.geodesic import guidance_distance, guidance_geodesic, real_robot_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig, TwoRobotSim


def gap_map() -> OccupancyGrid:
    """A wall with a 0.35 m gap: the shrunk robot's field goes through it, the real 0.4 m robot's round the wall."""
    res = 0.05
    occ = np.zeros((80, 240), dtype=bool)
    y = (np.arange(80) + 0.5) * res
    x = (np.arange(240) + 0.5) * res
    occ[np.ix_((y > 1.9) & (y < 2.1), x < 8.0)] = True
    occ[np.ix_((y > 1.9) & (y < 2.1), (x > 1.0) & (x < 1.35))] = False
    return OccupancyGrid(occ, res, name="gap")


START, GOAL = np.array([1.175, 1.0]), np.array([1.175, 3.0])


def test_the_field_is_checked_by_name_and_older_policies_follow_the_shrunk_one() -> None:
    with pytest.raises(ConfigError, match="guidance_field"):
        MaskedPolicyConfig(guidance=True, guidance_field="exact")
    with pytest.raises(ConfigError, match="guidance_field"):
        guidance_geodesic(CollisionModel(gap_map(), 0.4), "exact")
    policy, _ = load_masked_policy(DEFAULT_POLICY)  # its checkpoint's config predates the field
    assert policy.config.guidance_field == "shrunk"


def test_the_real_field_leads_round_the_gap_the_shrunk_one_leads_through() -> None:
    model = CollisionModel(gap_map(), 0.4)
    shrunk, real = guidance_geodesic(model, "shrunk"), guidance_geodesic(model, "real")
    assert shrunk is guidance_distance(model)
    assert shrunk(START, GOAL)[0] < 2.5 < 12.0 < real(START, GOAL)[0]
    at = np.array([[1.175, 1.6]])  # below the gap
    assert shrunk.guide(at, GOAL[None])[0, 1] > 0.9  # straight up into the gap
    away = real.guide(at, GOAL[None])[0]
    assert away[0] > 0.5  # towards the wall's end at x = 8
    np.testing.assert_array_equal(away, real_robot_distance(model).guide(at, GOAL[None])[0])  # the real robot's field


def test_a_real_field_policy_reads_the_real_field_in_the_planner_and_in_the_training_env(tmp_path) -> None:
    policy, meta = load_masked_policy(DEFAULT_POLICY)
    policy.config = dataclasses.replace(policy.config, guidance_field="real")
    path = tmp_path / "real.pt"
    save_masked_policy(path, policy, meta)
    grid = gap_map()
    problem = PlanningProblem(grid, np.array([START, [11.5, 0.5]]), np.array([GOAL, [11.5, 3.5]]))
    planner = PolicyPlanner(path)
    model = CollisionModel(grid, 0.4)
    sim = TwoRobotSim(grid, dataclasses.replace(planner.config, robot_size=0.4))
    sim.reset(problem.starts[None], problem.goals[None])
    decide = PolicyDecision(planner.masked, sim, guidance_geodesic(model, "real"))
    decide(np.random.default_rng(0))
    want = guidance_geodesic(model, "real").guide(sim.positions[0], sim.goals[0])
    np.testing.assert_allclose(decide.inputs[0, :, 3:], want.astype(np.float32))
    runs = []
    for fused in (True, False):  # the planner picks the policy's field itself, on both paths
        planner = PolicyPlanner(path, max_steps=60)
        planner.FUSED = fused
        runs.append(planner.solve(problem, 30.0, seed=3).path)
    np.testing.assert_array_equal(*runs)
    shipped = PolicyPlanner(max_steps=60).solve(problem, 30.0, seed=3).path
    assert not np.array_equal(shipped, runs[0])  # the same weights on the shrunk field move otherwise

    mix = MapMix(seeds=(3, 5), reference_fraction=0.0, episodes_per_map=1, families=("corridors",))
    envs = {field: MapMixVecEnv(mix, SimConfig(view_pixels=25, max_steps=40), num_worlds=2, seed=0,
                                guidance_field=field) for field in ("shrunk", "real")}
    for field, env in envs.items():
        obs = env.reset()
        for w in range(2):
            world = env._maps[int(env.map_of[w])]
            want = guidance_geodesic(world.model, field).guide(env.sim.positions[w], env.sim.goals[w])
            np.testing.assert_allclose(obs["goal"][2 * w: 2 * w + 2, 3:], want.astype(np.float32))
