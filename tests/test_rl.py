"""Tests of the RL stack: the robot-slot VecEnv, reward swapping, the squashed-Gaussian policy and
its checkpoints, behaviour cloning, PPO resume, and the policy as a planner."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from narrowpass.demos.expert import ExpertCost  # noqa: E402
from narrowpass.envs.pettingzoo import robot_observation_space  # noqa: E402
from narrowpass.geometry import CollisionModel  # noqa: E402
from narrowpass.irl.features import NUM_FEATURES, robot_features  # noqa: E402
from narrowpass.irl.maxent import reward_network  # noqa: E402
from narrowpass.rl.policy import PolicyCheckpointError, PolicyController, load_policy, make_policy, save_policy  # noqa: E402
from narrowpass.rl.reward import LearnedReward, RewardSwapVecEnv, TrueCostReward  # noqa: E402
from narrowpass.rl.vec_env import RobotSlotVecEnv  # noqa: E402
from narrowpass.sim import SimConfig  # noqa: E402


def rollout(env, steps: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    obs = env.reset()
    trace = [obs["goal"].copy()]
    infos_all = []
    for _ in range(steps):
        obs, r, d, infos = env.step(rng.uniform(-1, 1, size=(env.num_envs, 2)).astype(np.float32))
        trace.append(obs["goal"].copy())
        infos_all.append((r, d, infos))
    return trace, infos_all


def test_vec_env_spaces_seeding_and_time_limit():
    cfg = SimConfig(max_steps=6)
    env = RobotSlotVecEnv(num_worlds=3, config=cfg, seed=5)
    assert env.num_envs == 6
    obs = env.reset()
    assert env.observation_space.contains({k: v[0] for k, v in obs.items()})
    assert obs["image"].dtype == np.uint8 and set(np.unique(obs["image"])) <= {0, 255}
    env.seed(5)  # restarts the seeded sequence of problems
    trace_a, steps = rollout(env, 13)
    env_b = RobotSlotVecEnv(num_worlds=3, config=cfg, seed=5)
    trace_b, _ = rollout(env_b, 13)
    np.testing.assert_array_equal(np.stack(trace_a), np.stack(trace_b))  # same seed, same episodes
    env_c = RobotSlotVecEnv(num_worlds=3, config=cfg, seed=6)
    trace_c, _ = rollout(env_c, 1)
    assert not np.array_equal(trace_a[0], trace_c[0])
    # Random actions never reach the goals in 6 steps: every world is truncated at step 6 and 12.
    for t, (r, d, infos) in enumerate(steps, start=1):
        assert d.tolist() == [t % 6 == 0] * 6
        for k, info in enumerate(infos):
            assert info["robot"] == k % 2
            if t % 6 == 0:
                assert info["TimeLimit.truncated"] is True and info["episode"]["l"] == 6
                assert not info["episode"]["success"]
                term = info["terminal_observation"]
                assert env.observation_space.contains(term)
                # The terminal observation belongs to the pre-reset world.
                pos = info["positions"][info["robot"]]
                goal = info["goals"][info["robot"]]
                assert term["goal"][2] == pytest.approx(np.linalg.norm(goal - pos), abs=1e-5)
            else:
                assert "terminal_observation" not in info
    # Both slots of a world share one world.
    assert np.array_equal(steps[0][2][0]["positions"], steps[0][2][1]["positions"])


def test_vec_env_episode_ends_when_both_arrive():
    start = np.array([[1.0, 1.0], [1.0, 2.0]])
    goal = start + np.array([[0.45, 0.0], [0.05, 0.0]])
    env = RobotSlotVecEnv(num_worlds=1, problems=[(start, goal)])
    env.reset()
    a = np.array([[1.0, 0.0], [0.5, 0.0]], dtype=np.float32)  # robot 1 starts at its goal: parked throughout
    for _ in range(3):
        _, r, d, infos = env.step(a)
        assert r[1] == 0.0 and not d.any() and infos[1]["at_goal"] and not infos[0]["at_goal"]
        np.testing.assert_allclose(infos[1]["positions"][1], start[1])  # its actions have no effect
    _, r, d, infos = env.step(a)  # robot 0 arrives after 4 steps of 0.1 m
    assert d.all() and infos[0]["episode"]["success"] and not infos[0]["TimeLimit.truncated"]


def test_reward_swaps_match_the_irl_and_expert_definitions():
    cfg = SimConfig(max_steps=50)
    env = RobotSlotVecEnv(num_worlds=2, config=cfg, seed=1)
    model = CollisionModel(env.sim.grid, cfg.robot_size)
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 8).eval()
    learned = RewardSwapVecEnv(env, LearnedReward(net, model, cfg, 0.6))
    learned.reset()
    rng = np.random.default_rng(0)
    _, r, _, infos = learned.step(rng.uniform(-1, 1, size=(4, 2)).astype(np.float32))
    goals = infos[0]["goals"][None]
    traj = np.stack([infos[0]["previous_positions"], infos[0]["positions"]])[None]
    f = robot_features(model, traj, goals, cfg.step_length, cfg.goal_tolerance, 0.6)
    f_goal = robot_features(model, np.stack([goals[0], goals[0]])[None], goals, cfg.step_length, cfg.goal_tolerance, 0.6)
    with torch.no_grad():
        expected = net(torch.as_tensor(f[0, 1])).numpy() - net(torch.as_tensor(f_goal[0, 1])).numpy()
    np.testing.assert_allclose(r[:2], expected, rtol=1e-5, atol=1e-6)
    # Both parked at their goals: exactly zero, so an early end equals the fixed-horizon return.
    fn = LearnedReward(net, model, cfg, 0.6)
    np.testing.assert_allclose(fn(goals, goals, goals), 0.0, atol=1e-7)
    assert "env_reward" in infos[0]

    cost = ExpertCost()
    true = TrueCostReward(cost, model)
    prev, pos = infos[0]["previous_positions"], infos[0]["positions"]
    expected = -cost.per_robot_step_costs(model, np.stack([prev.reshape(4), pos.reshape(4)]))[0]
    np.testing.assert_allclose(true(prev[None], pos[None], infos[0]["goals"][None])[0], expected)


def test_squashed_policy_density_is_exact_and_checkpoints_round_trip(tmp_path):
    space = robot_observation_space(SimConfig(), 20.0)
    torch.manual_seed(0)
    policy = make_policy(space)
    obs = {"image": torch.randint(0, 2, (5, 4, 100, 100)).float() * 255, "goal": torch.rand(5, 3)}
    actions = torch.rand(5, 2) * 1.8 - 0.9
    lp = policy.log_prob(obs, actions).detach().numpy()
    dist = policy.get_distribution(obs).distribution  # the underlying Normal
    u = np.arctanh(actions.numpy().astype(np.float64))
    mu, sd = dist.mean.detach().numpy(), dist.stddev.detach().numpy()
    manual = (-0.5 * ((u - mu) / sd) ** 2 - np.log(sd) - 0.5 * math.log(2 * math.pi) - np.log(1 - np.tanh(u) ** 2)).sum(1)
    np.testing.assert_allclose(lp, manual, rtol=1e-4, atol=1e-4)

    path = tmp_path / "p.pt"
    save_policy(path, policy, {"command": "test", "seed": 0})
    loaded, meta = load_policy(path)
    assert meta == {"command": "test", "seed": 0}
    np.testing.assert_allclose(loaded.log_prob(obs, actions).detach().numpy(), lp, rtol=1e-6)
    ctrl = PolicyController(loaded)
    a = ctrl(np.zeros((3, 2, 4, 100, 100), np.uint8), np.ones((3, 2, 3), np.float32), 1.0)
    assert a.shape == (3, 2, 2) and np.abs(a).max() <= 1.0
    path.with_name("cut.pt").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(PolicyCheckpointError, match="cut.pt"):
        load_policy(path.with_name("cut.pt"))
    with pytest.raises(PolicyCheckpointError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")


@pytest.fixture(scope="module")
def tiny_demos(tmp_path_factory):
    from narrowpass.demos import ExpertConfig, GenerationSpec, generate
    from narrowpass.demos.dataset import sim_config_to_dict

    out = tmp_path_factory.mktemp("rl") / "demos.h5"
    spec = GenerationSpec(n=3, seed=0, chunk_size=3, expert=ExpertConfig(candidates=2, time_budget=1.0).to_dict(),
                          sim_config=sim_config_to_dict(SimConfig()))
    return generate(spec, out, progress=False), out


def test_behaviour_cloning_raises_the_demonstrations_likelihood(tiny_demos):
    from narrowpass.rl.bc import BCConfig, _batch_log_prob, behaviour_cloning, demonstration_pairs

    ds, _ = tiny_demos
    obs, act = demonstration_pairs(ds)
    ep = ds.episodes[0]
    assert len(act) <= 2 * len(ep.actions) * len(ds) and np.abs(act).max() <= 0.95 + 1e-9
    torch.manual_seed(0)
    policy = make_policy(robot_observation_space(ds.sim_config, 20.0))
    idx = np.arange(len(act))
    before = float(_batch_log_prob(policy, obs, act, idx).mean().detach())
    behaviour_cloning(policy, ds, BCConfig(epochs=3, validation=0.0, batch_size=128), progress=False)
    after = float(_batch_log_prob(policy, obs, act, idx).mean().detach())
    assert after > before + 0.5, (before, after)


def test_ppo_trains_checkpoints_and_resumes(tmp_path):
    from narrowpass.errors import ConfigError
    from narrowpass.rl.ppo import PPOConfig, train_ppo

    cfg = PPOConfig(reward="true", total_timesteps=128, num_worlds=1, n_steps=64, batch_size=64, n_epochs=1,
                    checkpoint_every=64)
    out = train_ppo(cfg, tmp_path / "run", progress=False, command="test")
    st = torch.load(tmp_path / "run" / "state.pt", weights_only=True)
    assert st["num_timesteps"] == 128
    policy, meta = load_policy(out)
    assert meta["command"] == "test" and meta["num_timesteps"] == 128
    # Training further from the checkpoint (only the step count may change).
    train_ppo(replace(cfg, total_timesteps=256), tmp_path / "run", progress=False)
    assert torch.load(tmp_path / "run" / "state.pt", weights_only=True)["num_timesteps"] == 256
    with pytest.raises(ConfigError, match="other settings"):
        train_ppo(replace(cfg, lr=1e-3), tmp_path / "run", progress=False)


def test_policy_planner_returns_valid_executed_paths(tmp_path):
    from narrowpass.maps import narrow_passage
    from narrowpass.planning import PlannerStatus, PlanningProblem, ValidityChecker, make_planner

    torch.manual_seed(0)
    path = tmp_path / "p.pt"
    save_policy(path, make_policy(robot_observation_space(SimConfig(), 20.0)), {"command": "untrained"})
    planner = make_planner("policy", checkpoint=path, max_steps=30)
    grid = narrow_passage()
    from narrowpass.scenarios import narrow_passage_scenario, sample_problem

    model = CollisionModel(grid, 0.4)
    problem = PlanningProblem(grid, *sample_problem(model, narrow_passage_scenario("swap"), np.random.default_rng(0)))
    r = planner.solve(problem, 10.0, seed=0)
    assert r.status is PlannerStatus.APPROXIMATE and "did not reach" in r.message  # 30 steps cannot swap
    assert r.path is not None and np.allclose(r.path[0], problem.q_start)
    assert ValidityChecker(model).path_valid(r.path)
    assert r.stats["steps"] == 30
    # Goals within the tolerance of the starts: parked at once, then the exact goal is appended.
    near = PlanningProblem(grid, problem.starts, problem.starts + 0.05)
    r_near = planner.solve(near, 10.0, seed=0)
    assert r_near.solved and np.allclose(r_near.path[-1], near.q_goal) and r_near.stats["steps"] == 0
    r2 = planner.solve(problem, 10.0, seed=0)
    np.testing.assert_array_equal(r.path, r2.path)  # deterministic rollout


def test_geodesic_distance_and_shaping_telescopes():
    from narrowpass.maps import narrow_passage
    from narrowpass.rl.reward import GeodesicDistance, GeodesicShaping

    grid = narrow_passage()
    model = CollisionModel(grid, 0.4)
    geo = GeodesicDistance(model)
    goal = np.array([9.4, 6.2])
    rng = np.random.default_rng(0)
    # Same room, straight line free: between the Euclidean distance and the 8-neighbour lattice bound.
    pts = np.column_stack([rng.uniform(8.0, 9.7, 50), rng.uniform(0.4, 6.6, 50)])
    pts = pts[~model.sweep_collides(pts, np.broadcast_to(goal, pts.shape))]
    d = geo(pts, np.broadcast_to(goal, pts.shape))
    e = np.linalg.norm(pts - goal, axis=1)
    assert np.all(d >= e - 1e-9) and np.all(d <= 1.0824 * e + 0.15)
    # Across the wall: through the corridor (y 3.18-3.78), far longer than the straight line.
    far = geo(np.array([[1.5, 6.2]]), goal[None])[0]
    via = np.hypot(2.5 - 1.5, 3.48 - 6.2) + 5.0 + np.hypot(9.4 - 7.5, 6.2 - 3.48)
    assert far >= via - 0.05 and far > 1.2 * 7.9

    env = GeodesicShaping(RobotSlotVecEnv(num_worlds=1, seed=2, config=SimConfig(max_steps=40)))
    env.reset()
    start = env.venv.sim.positions[0].copy()
    goals = env.venv.sim.goals[0].copy()
    total = np.zeros(2)
    for _ in range(39):
        _, r, d, infos = env.step(rng.uniform(-1, 1, size=(2, 2)).astype(np.float32))
        total += [infos[0]["shaping"], infos[1]["shaping"]]
    end = infos[0]["positions"]
    np.testing.assert_allclose(total, geo(start, goals) - geo(end, goals), atol=1e-6)


def test_ppo_starts_from_a_policy_checkpoint(tmp_path):
    from narrowpass.errors import ConfigError
    from narrowpass.rl.ppo import PPOConfig, train_ppo

    torch.manual_seed(3)
    start = make_policy(robot_observation_space(SimConfig(), 20.0))
    save_policy(tmp_path / "start.pt", start, {"command": "test"})
    cfg = PPOConfig(reward="hand", total_timesteps=128, num_worlds=1, n_steps=64, batch_size=64, n_epochs=1,
                    lr=1e-12, init_policy=str(tmp_path / "start.pt"))
    out, _ = load_policy(train_ppo(cfg, tmp_path / "run", progress=False))
    for (name, a), b in zip(start.state_dict().items(), out.state_dict().values()):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-6, err_msg=name)
    with pytest.raises(ConfigError, match="not both"):
        PPOConfig(init_policy="a.pt", demos="d.h5")
