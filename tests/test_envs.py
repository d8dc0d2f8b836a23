"""PettingZoo and Gymnasium adapters: official API checkers, determinism, spaces, rendering."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from pettingzoo.utils import parallel_to_aec

import narrowpass  # noqa: F401  (registers the Gymnasium id)
from narrowpass.core.errors import ConfigError
from narrowpass.envs.gymnasium import NarrowPassEnv
from narrowpass.envs.pettingzoo import AGENTS, NarrowPassParallelEnv
from narrowpass.envs.registration import ENV_ID
from narrowpass.envs.world import MASK_ACTIONS, embedded_map
from narrowpass.world.actions import valid_action_mask
from narrowpass.world.sim import COLLISION_NAMES, SimConfig, sim_config_to_dict

SHARED_MAPS = Path(__file__).resolve().parents[2] / "shared" / "maps"


def test_parallel_api_test():
    parallel_api_test(NarrowPassParallelEnv(config=SimConfig(max_steps=120)), num_cycles=200)


def test_aec_api_test_checks_observations_in_spaces():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Dict observations draw "should be Box" advice
        api_test(parallel_to_aec(NarrowPassParallelEnv(config=SimConfig(max_steps=80))), num_cycles=100)


def test_parallel_seed_test():
    parallel_seed_test(lambda: NarrowPassParallelEnv(config=SimConfig(max_steps=50)))


def test_gymnasium_check_env():
    check_env(gym.make(ENV_ID, config=SimConfig(max_steps=50), render_mode="rgb_array").unwrapped, skip_render_check=False)


def test_gymnasium_make_by_id():
    env = gym.make(ENV_ID, scenario="follow", render_mode="rgb_array")
    obs, info = env.reset(seed=1)
    assert obs["image"].shape == (8, 100, 100) and obs["goal"].shape == (6,)
    assert env.render().shape[2] == 3
    env.close()


# --- the Gymnasium env: guidance, info, JSON arguments, the shipped policy (issue 34) ----------
def test_gymnasium_check_env_with_guidance():
    env = gym.make(ENV_ID, config=SimConfig(max_steps=50, view_pixels=25), guidance=True)
    assert env.observation_space["goal"].shape == (10,)
    check_env(env.unwrapped)


def test_gymnasium_observation_is_both_pettingzoo_observations_guidance_included():
    """The joint observation is robot 0's PettingZoo observation then robot 1's, step by step."""
    cfg = SimConfig(view_pixels=25, absorbing_goal=False, max_steps=40)
    joint = NarrowPassEnv(scenario="follow", config=cfg, guidance=True)
    apart = NarrowPassParallelEnv(scenario="follow", config=cfg, guidance=True)
    options = {"starts": [[1.5, 2.0], [0.8, 4.9]], "goals": [[8.5, 1.6], [9.0, 5.3]]}
    obs, _ = joint.reset(options=options)
    per_agent, _ = apart.reset(options=options)
    rng = np.random.default_rng(1)
    for _ in range(40):
        for key in ("image", "goal"):
            np.testing.assert_array_equal(obs[key], np.concatenate([per_agent[a][key] for a in AGENTS]))
        assert joint.observation_space.contains(obs)
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        obs, *_ = joint.step(action)
        per_agent, *_ = apart.step({a: action[2 * i: 2 * i + 2] for i, a in enumerate(AGENTS)})
    assert not np.array_equal(obs["goal"][3:5], obs["goal"][:2])  # the guidance is not the straight direction


def test_gymnasium_info_has_the_same_arrays_after_reset_and_every_step():
    env = NarrowPassEnv(config=SimConfig(view_pixels=25, max_steps=30))
    _, first = env.reset(seed=4)
    shapes = {"positions": (2, 2), "goals": (2, 2), "at_goal": (2,), "rewards": (2,), "collisions": (2,),
              "action_mask": (2, MASK_ACTIONS.size)}
    rng = np.random.default_rng(0)
    info, done, seen_collision = first, False, False
    while not done:
        assert info.keys() == first.keys() == {*shapes, "step"}
        for key, shape in shapes.items():
            assert np.asarray(info[key]).shape == shape, key
        s = env.sim
        np.testing.assert_array_equal(info["action_mask"], valid_action_mask(
            s.collision_model, s.positions, s.active, MASK_ACTIONS, s.config.step_length, "any")[0])
        np.testing.assert_array_equal(info["positions"], s.positions[0])
        _, reward, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert reward == pytest.approx(info["rewards"].sum())
        seen_collision |= bool(info["collisions"].any())
        done = term or trunc
    assert seen_collision and COLLISION_NAMES[int(info["collisions"].max())] in ("obstacle", "wall", "robot")
    assert first["step"] == 0 and not first["rewards"].any() and info["step"] == 30
    # another mask rule is the env's option: robot 1 (to the right on the reference swap) has the way
    ruled = NarrowPassEnv(config=SimConfig(view_pixels=25), mask_rule="convention")
    starts = np.array([[4.6, 3.5], [5.1, 3.5]])
    _, info = ruled.reset(options={"starts": starts, "goals": starts[::-1]})
    s = ruled.sim
    for rule, robot in (("convention", slice(None)), ("standing", 1), ("any", 0)):
        np.testing.assert_array_equal(info["action_mask"][robot], valid_action_mask(
            s.collision_model, s.positions, s.active, MASK_ACTIONS, s.config.step_length, rule)[0, robot])
    assert not np.array_equal(info["action_mask"][1], valid_action_mask(
        s.collision_model, s.positions, s.active, MASK_ACTIONS, s.config.step_length, "any")[0, 1])
    with pytest.raises(ConfigError, match="mask_rule"):
        NarrowPassEnv(mask_rule="polite")


def test_gymnasium_takes_a_json_config_and_an_embedded_map():
    """What Minari records of an env: its spec serializes, and the env it makes is the same env."""
    cfg = SimConfig(view_pixels=25, max_steps=20)
    grid = NarrowPassEnv().world.grid
    by_json = gym.make(ENV_ID, map=embedded_map(grid), scenario="random", config=sim_config_to_dict(cfg), guidance=True)
    direct = NarrowPassEnv(map=grid, scenario="random", config=cfg, guidance=True)
    assert gym.spec(ENV_ID).kwargs == {}
    assert json.loads(by_json.spec.to_json())["kwargs"]["map"]["shape"] == list(grid.shape)
    assert by_json.unwrapped.world.grid == grid and by_json.unwrapped.world.config == cfg
    (a, _), (b, _) = by_json.reset(seed=3), direct.reset(seed=3)
    assert_same(a, b)
    with pytest.raises(ConfigError, match="reward.bonus: is not a field of RewardConfig"):
        NarrowPassEnv(config={"reward": {"bonus": 1.0}})
    with pytest.raises(ConfigError, match="^vmx: is not a field of SimConfig"):
        NarrowPassEnv(config={"vmx": 1.0})
    with pytest.raises(ConfigError, match="^map: the embedded cells do not fill its shape"):
        NarrowPassEnv(map={**embedded_map(grid), "shape": [3, 3]})
    with pytest.raises(ConfigError, match="^map: an embedded map has exactly the fields"):
        NarrowPassEnv(map={"shape": [3, 3]})
    with pytest.raises(ConfigError, match="^guidance: must be True or False"):
        NarrowPassEnv(guidance="yes")


def test_shipped_policy_solves_the_reference_swap_through_gymnasium_make():
    """The shipped (guided) policy through ``gymnasium.make``: each robot's half of the observation, its
    mask from ``info`` under the policy's own mask rule, actions drawn as the policy planner draws them
    (seed 0). The planner's reference figures are 111 steps and 24.451 m, which counts the tiny last move onto the exact goals
    that the planner appends to a solved rollout (the env's robots park within the goal tolerance)."""
    pytest.importorskip("torch")
    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY
    from narrowpass.rl.masked_policy import MaskedPolicyController, load_masked_policy
    from narrowpass.world.problems import draw_problem

    policy, _ = load_masked_policy(DEFAULT_POLICY)
    controller, rng = MaskedPolicyController(policy), np.random.default_rng(0)
    cfg = SimConfig(view_pixels=policy.config.view_pixels)
    drawn = draw_problem("narrow_passage", "swap", 0, robot_size=cfg.robot_size, margin=cfg.margin,
                         goal_tolerance=cfg.goal_tolerance)
    env = gym.make(ENV_ID, map="narrow_passage", scenario="swap", config=cfg, guidance=True,
                   mask_rule=policy.config.mask_rule)
    obs, info = env.reset(options={"starts": drawn.starts, "goals": drawn.goals})
    trail, done, p = [info["positions"]], False, cfg.view_pixels
    while not done:
        index = controller(obs["image"].reshape(1, 2, 4, p, p), obs["goal"].reshape(1, 2, -1), info["action_mask"][None], rng)
        obs, _, terminated, truncated, info = env.step((controller.velocities[index[0]] * cfg.vmax).reshape(4))
        trail.append(info["positions"])
        done = terminated or truncated
    trail = np.asarray(trail)
    assert terminated and not truncated and info["at_goal"].all()
    assert len(trail) - 1 == 111
    last_move = np.linalg.norm(drawn.goals - trail[-1], axis=1).sum()
    assert round(np.linalg.norm(np.diff(trail, axis=0), axis=-1).sum() + last_move, 3) == 24.451


def run_parallel_episode(seed: int, action_seed: int, scenario: str = "swap", **cfg):
    env = NarrowPassParallelEnv(scenario=scenario, config=SimConfig(**cfg))
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    trace = [obs]
    while env.agents:
        acts = {a: rng.uniform(-1, 1, 2) for a in env.agents}
        obs, rew, term, trunc, info = env.step(acts)
        trace.append((obs, rew, term, trunc, {a: (i["collision"], i["position"]) for a, i in info.items()}))
    return trace


def assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("scenario", ["swap", "follow"])
def test_whole_episode_determinism_pettingzoo(scenario):
    t1 = run_parallel_episode(5, 9, scenario, max_steps=150)
    t2 = run_parallel_episode(5, 9, scenario, max_steps=150)
    assert len(t1) == 151
    assert_same(t1, t2)
    t3 = run_parallel_episode(6, 9, scenario, max_steps=150)
    assert not np.array_equal(t1[0]["robot_0"]["goal"], t3[0]["robot_0"]["goal"])


def test_whole_episode_determinism_gymnasium():
    def run(seed):
        env = NarrowPassEnv(config=SimConfig(max_steps=100))
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            out.append((obs, r, term, trunc, info["positions"]))
            done = term or trunc
        return out

    assert_same(run(3), run(3))


def test_reset_without_seed_continues_the_seeded_stream():
    env = NarrowPassParallelEnv()
    env.reset(seed=0)
    first = env.state()
    env.reset()
    second = env.state()
    env.reset(seed=0)
    assert np.array_equal(env.state(), first)
    env.reset()
    assert np.array_equal(env.state(), second)


def test_spaces_are_cached_and_observations_lie_in_them():
    env = NarrowPassParallelEnv(config=SimConfig(max_steps=60))
    assert env.observation_space("robot_0") is env.observation_space("robot_0")
    assert env.action_space("robot_1") is env.action_space("robot_1")
    obs, _ = env.reset(seed=2)
    while env.agents:
        for a in obs:
            assert env.observation_space(a).contains(obs[a]), a
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    space = env.observation_space("robot_0")["image"]
    assert space.dtype == np.uint8 and space.low.min() == 0 and space.high.max() == 255  # an SB3 image


def test_agent_leaves_when_it_reaches_its_goal():
    env = NarrowPassParallelEnv()
    env.reset(options={"starts": [[1.0, 1.0], [1.0, 5.0]], "goals": [[1.15, 1.0], [9.0, 1.0]]})
    obs, rew, term, trunc, info = env.step({"robot_0": np.array([1.0, 0.0]), "robot_1": np.zeros(2)})
    assert term == {"robot_0": True, "robot_1": False}
    assert info["robot_0"]["at_goal"]
    assert env.agents == ["robot_1"]
    obs, rew, term, trunc, info = env.step({"robot_1": np.zeros(2)})
    assert set(obs) == {"robot_1"}


def test_collision_is_reported_in_info():
    env = NarrowPassParallelEnv()
    env.reset(options={"starts": [[2.29, 1.0], [1.0, 5.0]], "goals": [[9.0, 6.0], [9.0, 1.0]]})
    _, _, _, _, info = env.step({"robot_0": np.array([1.0, 0.0]), "robot_1": np.zeros(2)})
    assert info["robot_0"]["collision"] == "obstacle" and info["robot_1"]["collision"] is None


def test_step_after_episode_end_and_unknown_agent_raise():
    env = NarrowPassParallelEnv(config=SimConfig(max_steps=1))
    env.reset(seed=0)
    with pytest.raises(KeyError, match="robot_7"):
        env.step({"robot_7": np.zeros(2)})
    env.step({a: np.zeros(2) for a in env.agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_frame_shows_walls_robots_and_goals_where_they_are():
    wall, free = (64, 64, 64), (255, 255, 255)
    colours = ((31, 119, 180), (255, 127, 14))  # robot 0 blue, robot 1 orange
    env = NarrowPassParallelEnv(render_mode="rgb_array")
    starts, goals = np.array([[1.0, 1.0], [9.0, 6.0]]), np.array([[9.0, 1.0], [1.0, 6.0]])
    env.reset(seed=0, options={"starts": starts, "goals": goals})
    frame = env.render()
    # 3 pixels per 6 cm cell (about 500 px wide): 50 px per metre, row 0 at the top (y = 7.02 m)
    assert frame.dtype == np.uint8 and frame.shape == (117 * 3, 167 * 3, 3)

    def square(xy, grow=0):  # the pixels of a 0.40 m (20 px) square centred at xy
        col, row = int(xy[0] * 50), frame.shape[0] - int(xy[1] * 50)
        return slice(row - 10 - grow, row + 10 + grow), slice(col - 10 - grow, col + 10 + grow)

    drawn = np.zeros(frame.shape[:2], dtype=bool)
    for i, colour in enumerate(colours):
        assert (frame[square(starts[i])] == colour).all()  # the robot: filled with its colour
        goal = frame[square(goals[i])]
        outline = np.ones((20, 20), dtype=bool)
        outline[1:-1, 1:-1] = False
        assert (goal[outline] == colour).all() and (goal[~outline] == free).all()  # the goal: outlined
        for xy in (starts[i], goals[i]):
            drawn[square(xy, grow=1)] = True
    # everywhere else the map: the wall band dark (cells 42..124 outside the passage), the rest free
    cells = np.where(env.world.grid.occupied[::-1, :, None], np.uint8(wall), np.uint8(free))
    expected = np.repeat(np.repeat(cells, 3, axis=0), 3, axis=1)
    np.testing.assert_array_equal(frame[~drawn], expected[~drawn])
    assert (frame[[0, -1], 42 * 3: 125 * 3] == wall).all()
    assert (frame[:, : 42 * 3][~drawn[:, : 42 * 3]] == free).all()
    for colour in colours:
        assert (frame == colour).all(axis=-1).sum() == 400 + 76  # the robot's square and the goal's outline only


def test_render_modes():
    env = NarrowPassParallelEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    quiet = NarrowPassParallelEnv()
    quiet.reset(seed=0)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        assert quiet.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        NarrowPassParallelEnv(render_mode="human")


def test_scenario_validation():
    with pytest.raises(ConfigError, match="scenario"):
        NarrowPassParallelEnv(scenario="circle")
    grid = NarrowPassParallelEnv().world.grid
    crossing = NarrowPassParallelEnv(map=grid, scenario="swap")  # a grid without its spec: a crossing of the map
    crossing.reset(seed=0)
    assert crossing.world.scenario.name == "swap"
    with pytest.raises(ConfigError, match="both 'starts' and 'goals'"):
        NarrowPassParallelEnv().reset(options={"starts": [[1, 1], [1, 5]]})


@pytest.mark.skipif(not SHARED_MAPS.exists(), reason="shared/maps not beside the repository")
@pytest.mark.parametrize("name", ["maze-32-32-2.map", "room-32-32-4.map"])
def test_random_scenario_on_real_movingai_maps(name):
    env = NarrowPassParallelEnv(map=str(SHARED_MAPS / "movingai" / name), scenario="random",
                                map_kwargs={"cell_size": 0.25}, config=SimConfig(max_steps=30))
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        while env.agents:
            obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert env.sim.collision_model.state_valid(env.sim.positions[0].reshape(1, 4))[0]


# --- view resolution (issue 17, item 1) -------------------------------------------------------
def test_parallel_and_aec_api_tests_at_25_pixels():
    env = NarrowPassParallelEnv(config=SimConfig(max_steps=120, view_pixels=25))
    assert env.observation_space("robot_0")["image"].shape == (4, 25, 25)
    parallel_api_test(env, num_cycles=200)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Dict observations draw "should be Box" advice
        api_test(parallel_to_aec(NarrowPassParallelEnv(config=SimConfig(max_steps=80, view_pixels=25))), num_cycles=100)
    parallel_seed_test(lambda: NarrowPassParallelEnv(config=SimConfig(max_steps=50, view_pixels=25)))


@pytest.mark.parametrize("view_pixels", [50, 25])
def test_gymnasium_check_env_at_coarse_views(view_pixels):
    env = gym.make(ENV_ID, config=SimConfig(max_steps=50, view_pixels=view_pixels), render_mode="rgb_array")
    assert env.observation_space["image"].shape == (8, view_pixels, view_pixels)
    check_env(env.unwrapped, skip_render_check=False)


def test_coarse_env_observations_are_the_area_average_of_the_fine_ones():
    from narrowpass.world.sim import area_average_view

    fine_env, coarse_env = (NarrowPassParallelEnv(scenario="follow", config=SimConfig(max_steps=60, view_pixels=p))
                            for p in (100, 25))
    fine, _ = fine_env.reset(seed=3)
    coarse, _ = coarse_env.reset(seed=3)
    rng = np.random.default_rng(0)
    partial = False
    while fine_env.agents:
        for a in fine:
            assert coarse_env.observation_space(a).contains(coarse[a])
            np.testing.assert_array_equal(coarse[a]["image"], area_average_view(fine[a]["image"], 25))
            np.testing.assert_array_equal(coarse[a]["goal"], fine[a]["goal"])
            partial |= bool(((coarse[a]["image"] > 0) & (coarse[a]["image"] < 255)).any())
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in fine_env.agents}
        fine, *_ = fine_env.step(actions)
        coarse, *_ = coarse_env.step(actions)
    assert partial and not coarse_env.agents


def test_vec_env_and_demonstration_rerendering_accept_view_pixels():
    from narrowpass.demos.dataset import DemoDataset, Episode
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.world.sim import area_average_view

    fine_env = RobotSlotVecEnv(num_worlds=2, seed=4, config=SimConfig(view_pixels=100))
    coarse_env = RobotSlotVecEnv(num_worlds=2, seed=4, config=SimConfig(view_pixels=25))
    assert coarse_env.observation_space["image"].shape == (4, 25, 25)
    fine, coarse = fine_env.reset(), coarse_env.reset()
    for _ in range(5):
        assert coarse["image"].shape == (4, 4, 25, 25)
        assert coarse_env.observation_space.contains({k: v[0] for k, v in coarse.items()})
        np.testing.assert_array_equal(coarse["image"], area_average_view(fine["image"], 25))
        actions = np.full((4, 2), 0.7, np.float32)
        fine, coarse = fine_env.step(actions)[0], coarse_env.step(actions)[0]

    grid = fine_env.sim.grid
    positions = np.cumsum(np.full((6, 2, 2), 0.05), axis=0) + np.array([[1.0, 3.4], [8.0, 3.5]])
    episode = Episode(problem_index=0, seed=0, starts=positions[0], goals=np.array([[9.0, 3.5], [1.0, 3.5]]),
                      positions=positions, actions=np.full((5, 2, 2), 0.5), cost=1.0, candidate_costs=np.ones(1),
                      chosen=0, planning_time=0.0)
    dataset = DemoDataset(grid, SimConfig(), {}, "swap", 0, [episode])
    fine_img, fine_goal = dataset.robot_observations(0)
    for p in (50, 25):
        img, goal = dataset.robot_observations(0, view_pixels=p)
        assert img.shape == (6, 2, 4, p, p)
        np.testing.assert_array_equal(img, area_average_view(fine_img, p))
        np.testing.assert_array_equal(goal, fine_goal)
    episode.observations = fine_img  # stored at the recorded 100: another resolution is re-rendered
    assert dataset.observations(0) is fine_img
    np.testing.assert_array_equal(dataset.observations(0, view_pixels=25), area_average_view(fine_img, 25))
    with pytest.raises(ConfigError, match="^view_pixels:"):
        dataset.robot_observations(0, view_pixels=30)


# --- Stable-Baselines3 through the adapter (issue 29) --------------------------------------------
def test_the_core_vec_env_imports_without_stable_baselines3():
    import subprocess
    import sys

    pytest.importorskip("torch")
    code = ("import sys; sys.modules['stable_baselines3'] = None\n"  # as if it were not installed
            "from narrowpass.rl.fast_ppo import train_fast_ppo\n"
            "from narrowpass.rl.vec_env import RobotSlotVecEnv\n"
            "RobotSlotVecEnv(num_worlds=1).reset()\n"
            "try:\n"
            "    import narrowpass.rl.sb3\n"
            "except ImportError as exc:\n"
            "    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ("narrowpass.rl.sb3 (the Stable-Baselines3 adapter) needs stable_baselines3, which is not installed: "
                   "pip install 'narrowpass[sb3]'")


def test_stable_baselines3_trains_ppo_on_the_robot_slot_env_through_the_adapter():
    """SB3's own PPO, a few hundred steps on two worlds (four robot slots): seeded through the
    adapter (the same seed, the same weights), episodes cut by their time limit, the env's
    attributes reachable as SB3 asks for them."""
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO

    from narrowpass.rl.reward import GeodesicShaping
    from narrowpass.rl.sb3 import SB3VecEnv, sb3_vec_env
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.world.actions import ActionSet

    def train(seed):
        env = sb3_vec_env(GeodesicShaping(RobotSlotVecEnv(num_worlds=2, config=SimConfig(view_pixels=50, max_steps=20))))
        model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=seed, device="cpu",
                    policy_kwargs={"net_arch": [16]})
        model.learn(256)
        return env, model

    env, model = train(3)
    assert isinstance(env, SB3VecEnv) and model.num_timesteps == 256
    assert len(model.ep_info_buffer) >= 4  # episodes of 20 steps, each robot's slot reporting
    assert env.get_attr("sim")[0] is env.env.sim and env.get_attr("render_mode") == [None] * 4
    assert env.env_method("action_masks", ActionSet(5))[0].shape == (4, 25)
    _, again = train(3)
    for (name, a), b in zip(model.policy.state_dict().items(), again.policy.state_dict().values()):
        assert torch.equal(a, b), name
    _, other = train(4)
    assert not all(torch.equal(a, b) for a, b in zip(model.policy.state_dict().values(),
                                                      other.policy.state_dict().values()))

