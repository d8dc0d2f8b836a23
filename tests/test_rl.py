"""Tests of the RL stack: the robot-slot VecEnv, reward swapping, the squashed-Gaussian policy and
its checkpoints, behaviour cloning, PPO resume, and the policy as a planner."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from narrowpass.cost import ExpertCost  # noqa: E402
from narrowpass.envs.pettingzoo import robot_observation_space  # noqa: E402
from narrowpass.geometry import CollisionModel  # noqa: E402
from narrowpass.irl.features import NUM_FEATURES, robot_features  # noqa: E402
from narrowpass.irl.networks import reward_network  # noqa: E402
from narrowpass.rl import register_planners  # noqa: E402
from narrowpass.rl.policy import PolicyCheckpointError, PolicyController, load_policy, make_policy, save_policy  # noqa: E402
from narrowpass.rl.reward import LearnedReward, RewardSwapVecEnv, TrueCostReward  # noqa: E402
from narrowpass.rl.vec_env import RobotSlotVecEnv  # noqa: E402
from narrowpass.sim import SimConfig  # noqa: E402

register_planners()  # make_planner("policy")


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
    for t, (_r, d, infos) in enumerate(steps, start=1):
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


def test_demonstration_states_stop_where_both_robots_have_arrived():
    from types import SimpleNamespace

    from narrowpass.rl.vec_env import demonstration_states

    # robot 0 arrives after 3 steps, robot 1 after 5; the episode is recorded for 7 steps
    pos = np.zeros((8, 2, 2))
    pos[:, 0, 0] = np.minimum(np.arange(8), 3) * 0.1
    pos[:, 1, 1] = np.minimum(np.arange(8), 5) * 0.1
    goals = np.array([[0.3, 0.0], [0.0, 0.5]])
    states = demonstration_states([SimpleNamespace(positions=pos, goals=goals)], goal_tolerance=0.05)
    assert len(states) == 5  # steps 0..4: step 5 has both robots at their goals
    for t, (q, g) in enumerate(states):
        np.testing.assert_array_equal(q, pos[t])
        np.testing.assert_array_equal(g, goals)


def test_vec_env_resets_to_given_states_seeded():
    from narrowpass.errors import ConfigError
    cfg = SimConfig(max_steps=3)
    plain = RobotSlotVecEnv(num_worlds=4, config=cfg, seed=7)
    # two valid states in the passage: robot 0 in the chamber, robot 1 in the left corridor
    states = [(np.array([[5.0, 3.5], [3.0, 3.5]]), np.array([[9.0, 3.0], [1.0, 3.0]])),
              (np.array([[4.5, 3.0], [6.5, 3.5]]), np.array([[9.0, 5.0], [1.0, 2.0]]))]
    always = RobotSlotVecEnv(num_worlds=4, config=cfg, seed=7, reset_states=states, reset_state_prob=1.0)
    always.reset()
    for w in range(4):
        assert any(np.array_equal(always.sim.positions[w], q) and np.array_equal(always.sim.goals[w], g)
                   for q, g in states)
    # probability 0 leaves the seeded problem sequence exactly as without reset states
    never = RobotSlotVecEnv(num_worlds=4, config=cfg, seed=7, reset_states=states, reset_state_prob=0.0)
    np.testing.assert_array_equal(never.reset()["goal"], plain.reset()["goal"])
    # a mixture: the flag tells which episodes started from a given state; the same seed, the same draws
    flags = []
    for _run in range(2):
        env = RobotSlotVecEnv(num_worlds=4, config=cfg, seed=7, reset_states=states, reset_state_prob=0.5)
        env.reset()
        run_flags = []
        for _ in range(30):
            _, _, done, infos = env.step(np.zeros((8, 2), np.float32))
            for w in np.flatnonzero(done[::2]):
                ep = infos[2 * w]["episode"]
                start = infos[2 * w]["positions"]  # zero actions: the robots stayed at their start
                assert ep["demo_start"] == any(np.array_equal(start, q) for q, _ in states)
                run_flags.append(ep["demo_start"])
        flags.append(run_flags)
    assert flags[0] == flags[1] and len(flags[0]) == 40 and 8 <= sum(flags[0]) <= 32
    with pytest.raises(ConfigError, match="reset_state_prob"):
        RobotSlotVecEnv(num_worlds=1, reset_states=states, reset_state_prob=1.5)
    with pytest.raises(ConfigError, match="reset_states"):
        RobotSlotVecEnv(num_worlds=1, reset_state_prob=0.5)
    with pytest.raises(ConfigError, match="exclude"):
        RobotSlotVecEnv(num_worlds=1, problems=states, reset_states=states, reset_state_prob=0.5)
    inside_wall = [(np.array([[3.0, 2.0], [1.0, 1.0]]), np.array([[9.0, 3.0], [1.0, 3.0]]))]
    with pytest.raises(ConfigError, match="state 2 is not valid"):
        RobotSlotVecEnv(num_worlds=1, reset_states=states + inside_wall, reset_state_prob=0.5)


def test_widened_policy_acts_exactly_like_its_source_until_it_learns():
    from narrowpass.rl.policy import load_widened

    torch.manual_seed(0)
    old = make_policy(robot_observation_space(SimConfig(), 20.0)).eval()
    new = make_policy(robot_observation_space(SimConfig(), 20.0, proprioception=True)).eval()
    load_widened(new, old.state_dict())
    rng = np.random.default_rng(0)
    img = (rng.random((3, 2, 4, 100, 100)) < 0.2).astype(np.uint8) * 255
    goal = rng.normal(size=(3, 2, 3)).astype(np.float32)
    motion = rng.uniform(-1, 1, (3, 2, 3)).astype(np.float32)
    # Equal to float rounding, not bit for bit: the widened layer's extra (zero-weight) inputs change
    # how the matrix product blocks its sums, and with it the last bits (1.4e-9 seen on 2 threads).
    np.testing.assert_allclose(PolicyController(new)(img, goal, 1.0, motion), PolicyController(old)(img, goal, 1.0),
                               rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="motion"):
        PolicyController(new)(img, goal, 1.0)
    with pytest.raises(PolicyCheckpointError, match="does not fit"):
        load_widened(old, new.state_dict())  # narrowing would drop inputs
    small = make_policy(robot_observation_space(SimConfig(view_pixels=50), 20.0)).state_dict()
    with pytest.raises(PolicyCheckpointError, match="does not fit"):
        load_widened(new, small)  # another view size is not a missing motion input


def test_proprioceptive_policy_checkpoint_round_trip_and_vec_env(tmp_path):
    torch.manual_seed(1)
    policy = make_policy(robot_observation_space(SimConfig(), 20.0, proprioception=True))
    save_policy(tmp_path / "p.pt", policy, {"command": "test"})
    loaded, _ = load_policy(tmp_path / "p.pt")
    assert "motion" in loaded.observation_space.spaces
    env = RobotSlotVecEnv(num_worlds=2, seed=0, proprioception=True)
    obs = env.reset()
    assert env.observation_space.contains({k: v[0] for k, v in obs.items()}) and np.all(obs["motion"] == 0)
    obs, _, _, infos = env.step(np.full((4, 2), 0.5, np.float32))
    moved = np.stack([info["positions"][info["robot"]] - info["previous_positions"][info["robot"]] for info in infos])
    np.testing.assert_allclose(obs["motion"][:, :2], moved / env.sim.config.step_length, atol=1e-6)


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
    with torch.no_grad():
        expected = net(torch.as_tensor(f[0, 1])).numpy()
    np.testing.assert_allclose(r[:2], expected, rtol=1e-5, atol=1e-6)
    assert "env_reward" in infos[0]
    # An episode's return (it ends when both robots have arrived) is the IRL return of the
    # trajectory padded to a longer horizon: the absorbing goal earns nothing.
    from narrowpass.irl.features import pad_absorbing
    from narrowpass.irl.loss import trajectory_reward

    fn = LearnedReward(net, model, cfg, 0.6)
    g = goals[0]
    path = np.stack([g + [[0.3, 0.0], [0.0, 0.25]], g + [[0.15, 0.0], [0.0, 0.12]], g + [[0.0, 0.0], [0.0, 0.05]]])
    episode_return = sum(fn(path[t][None], path[t + 1][None], goals).sum() for t in range(len(path) - 1))
    padded = robot_features(model, pad_absorbing(path, 7)[None], goals, cfg.step_length, cfg.goal_tolerance, 0.6)
    with torch.no_grad():
        irl_return = float(trajectory_reward(net, torch.as_tensor(padded))[0])
    assert episode_return == pytest.approx(irl_return, rel=1e-5, abs=1e-5)

    cost = ExpertCost()
    true = TrueCostReward(cost, model)
    prev, pos = infos[0]["previous_positions"], infos[0]["positions"]
    expected = -cost.per_robot_step_costs(model, np.stack([prev.reshape(4), pos.reshape(4)]))[0]
    np.testing.assert_allclose(true(prev[None], pos[None], infos[0]["goals"][None])[0], expected)


def test_the_goal_bonus_and_time_penalty_are_paid_per_robot_on_the_way():
    """One world, robot 0 two steps from its goal, robot 1 parked on its own: robot 0 pays the time
    penalty and earns the bonus on arriving, then (parked) neither; robot 1 never either."""
    cfg = SimConfig(max_steps=50)
    goals = np.array([[9.0, 6.0], [1.5, 5.0]])
    starts = goals + np.array([[-0.25, 0.0], [0.0, 0.0]])  # goal tolerance 0.1 m, steps of 0.1 m
    env = RobotSlotVecEnv(num_worlds=1, config=cfg, problems=[(starts, goals)])
    zero = lambda prev, pos, g: np.zeros(prev.shape[:2])  # noqa: E731
    wrapped = RewardSwapVecEnv(env, zero, goal_bonus=5.0, time_penalty=0.25)
    wrapped.reset()
    _, r, _, _ = wrapped.step(np.array([[1.0, 0.0], [0.0, 0.0]], np.float32))  # still 0.15 m out
    np.testing.assert_allclose(r, [-0.25, 0.0])
    _, r, done, _ = wrapped.step(np.array([[1.0, 0.0], [0.0, 0.0]], np.float32))  # arrives
    np.testing.assert_allclose(r, [5.0 - 0.25, 0.0])
    assert done.all()  # both at their goals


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


def test_demonstration_motion_is_the_previous_step_of_the_demonstration(tiny_demos):
    from narrowpass.rl.bc import demonstration_steps

    ds, _ = tiny_demos
    obs, _, index = demonstration_steps(ds)
    # independent: replay the demonstration's actions in the simulator and read its motion
    from narrowpass.sim import TwoRobotSim

    ep = ds.episodes[0]
    sim = TwoRobotSim(ds.grid, ds.sim_config)
    sim.reset(ep.starts[None], ep.goals[None])
    replayed = [sim.motion[0].copy()]
    for a in ep.actions:
        sim.step(a[None])
        replayed.append(sim.motion[0].copy())
    rows = index[:, 0] == 0
    for (_, t, i), m in zip(index[rows], obs["motion"][rows]):
        np.testing.assert_allclose(m, replayed[t][i], atol=1e-5)


def test_behaviour_cloning_raises_the_demonstrations_likelihood(tiny_demos):
    from narrowpass.rl.bc import BCConfig, batch_log_prob, behaviour_cloning, demonstration_pairs

    ds, _ = tiny_demos
    obs, act = demonstration_pairs(ds)
    ep = ds.episodes[0]
    assert len(act) <= 2 * len(ep.actions) * len(ds) and np.abs(act).max() <= 0.95 + 1e-9
    torch.manual_seed(0)
    policy = make_policy(robot_observation_space(ds.sim_config, 20.0))
    idx = np.arange(len(act))
    before = float(batch_log_prob(policy, obs, act, idx).mean().detach())
    behaviour_cloning(policy, ds, BCConfig(epochs=3, validation=0.0, batch_size=128), progress=False)
    after = float(batch_log_prob(policy, obs, act, idx).mean().detach())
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
    resumed = torch.load(tmp_path / "run" / "state.pt", weights_only=True)
    assert resumed["num_timesteps"] == 256
    with pytest.raises(ConfigError, match="other settings"):
        train_ppo(replace(cfg, lr=1e-3), tmp_path / "run", progress=False)
    # The resume is exact: the same parameters, optimizer moments and learning curve as 256 steps at
    # once (the interruption falls mid-episode, and the two minibatches per epoch are shuffled).
    train_ppo(replace(cfg, total_timesteps=256), tmp_path / "once", progress=False)
    once = torch.load(tmp_path / "once" / "state.pt", weights_only=True)
    assert once["policy"].keys() == resumed["policy"].keys()
    for name, value in once["policy"].items():
        assert torch.equal(value, resumed["policy"][name]), name
    for k, moments in once["optimizer"]["state"].items():
        for name, value in moments.items():
            assert torch.equal(value, resumed["optimizer"]["state"][k][name]), (k, name)
    assert once["curve"] == resumed["curve"]
    assert torch.equal(once["resume"]["torch_rng"], resumed["resume"]["torch_rng"])
    for name, value in once["resume"]["env"].items():
        assert (torch.equal(value, resumed["resume"]["env"][name]) if isinstance(value, torch.Tensor)
                else value == resumed["resume"]["env"][name]), name


def test_robot_slot_env_state_restores_the_worlds_mid_episode_and_across_resets():
    """A second environment given the first's :meth:`state` steps exactly like it, through the end
    of the episode (max_steps) and the next problem, drawn by the restored episode counters."""
    cfg = SimConfig(max_steps=30)
    a = RobotSlotVecEnv(config=cfg, num_worlds=2, seed=5, proprioception=True)
    a.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(60, a.num_envs, 2)).astype(np.float32)
    for act in actions[:20]:
        a.step(act)
    b = RobotSlotVecEnv(config=cfg, num_worlds=2, seed=0, proprioception=True)  # the state carries the seed
    b.reset()
    obs_b = b.set_state(a.state())
    obs_a = a._observe()
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    ends = 0
    for act in actions[20:]:
        oa, ra, da, ia = a.step(act)
        ob, rb, db, ib = b.step(act)
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        assert [i.get("episode") for i in ia] == [i.get("episode") for i in ib]
        ends += int(da.any())
    assert ends >= 1  # an episode ended and the next problems agree
    with pytest.raises(ValueError, match="shape"):
        RobotSlotVecEnv(config=cfg, num_worlds=1).set_state(a.state())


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
    # the randomized escape: a policy that pushes into the wall forever is replaced after each blocked
    # move by k steps of one random velocity; seeded, valid, and it gets the robots moving again
    from narrowpass.errors import ConfigError

    wall = tmp_path / "wall.pt"
    pusher = make_policy(robot_observation_space(SimConfig(), 20.0))
    with torch.no_grad():
        pusher.action_net.weight.zero_()
        pusher.action_net.bias.copy_(torch.tensor([-5.0, 0.0]))  # tanh(-5) ~ -1: full speed to -x
        pusher.log_std.fill_(-20.0)
    save_policy(wall, pusher, {"command": "pushes left"})
    box = PlanningProblem(grid, np.array([[0.3, 1.0], [1.0, 5.0]]), np.array([[1.5, 1.0], [1.5, 5.0]]))
    stuck = make_planner("policy", checkpoint=wall, max_steps=20).solve(box, 10.0, seed=0)
    assert stuck.stats["blocked_moves"] >= 19  # robot 0 at the map's edge: every move refused
    escaping = make_planner("policy", checkpoint=wall, max_steps=20, escape_steps=3)
    r_e = escaping.solve(box, 10.0, seed=0)
    assert 0 < r_e.stats["escape_steps"] and r_e.stats["blocked_moves"] < stuck.stats["blocked_moves"]
    assert ValidityChecker(model).path_valid(r_e.path)
    np.testing.assert_array_equal(r_e.path, escaping.solve(box, 10.0, seed=0).path)
    with pytest.raises(ConfigError, match="escape_steps"):
        make_planner("policy", checkpoint=wall, escape_steps=-1)

    # a policy that observes its motion gets it from the planner's simulator
    save_policy(tmp_path / "m.pt", make_policy(robot_observation_space(SimConfig(), 20.0, proprioception=True)), {})
    r_m = make_planner("policy", checkpoint=tmp_path / "m.pt", max_steps=30).solve(problem, 10.0, seed=0)
    assert r_m.stats["steps"] == 30 and ValidityChecker(model).path_valid(r_m.path)


@pytest.mark.parametrize("proprioception", [False, True])
def test_policy_controller_acts_exactly_as_sb3s_distribution(proprioception):
    from narrowpass.rl.policy import observation_tensors

    torch.manual_seed(2)
    policy = make_policy(robot_observation_space(SimConfig(), 20.0, proprioception=proprioception))
    rng = np.random.default_rng(1)
    images = (rng.random((3, 2, 4, 100, 100)) > 0.8).astype(np.uint8) * 255
    goal = rng.uniform(-1, 1, (3, 2, 3)).astype(np.float32)
    motion = rng.uniform(-1, 1, (3, 2, 3)).astype(np.float32)
    obs = observation_tensors(images.reshape(6, 4, 100, 100), goal.reshape(6, 3),
                              motion.reshape(6, 3) if proprioception else None)
    for deterministic in (True, False):
        torch.manual_seed(7)
        with torch.no_grad():
            ref = policy.get_distribution(obs).get_actions(deterministic=deterministic).numpy().reshape(3, 2, 2)
        torch.manual_seed(7)
        got = PolicyController(policy, deterministic=deterministic)(images, goal, 0.5, motion)
        np.testing.assert_array_equal(got, 0.5 * ref.astype(np.float64))  # the same numbers, bit for bit


def test_policy_candidates_carry_the_exact_squashed_density():
    torch.manual_seed(1)
    policy = make_policy(robot_observation_space(SimConfig(), 20.0))
    images = torch.randint(0, 2, (3, 2, 4, 100, 100)).numpy().astype(np.uint8) * 255
    goal = np.random.default_rng(0).uniform(-1, 1, (3, 2, 3)).astype(np.float32)
    velocity, log_density = PolicyController(policy, deterministic=False).candidates(images, goal, 0.5, None, 7)
    assert velocity.shape == (7, 3, 2, 2) and log_density.shape == (7, 3, 2) and np.abs(velocity).max() < 0.5
    obs = {"image": torch.as_tensor(images.reshape(6, 4, 100, 100)).float(), "goal": torch.as_tensor(goal.reshape(6, 3))}
    for k in range(7):  # the log density of the squashed action, as the policy itself computes it
        a = torch.as_tensor(velocity[k].reshape(6, 2) / 0.5, dtype=torch.float32)
        np.testing.assert_allclose(log_density[k].reshape(6), policy.log_prob(obs, a).detach().numpy(), atol=2e-3)
    # deterministic: candidate 0 is the controller's own tanh(mean) action
    ctrl = PolicyController(policy, deterministic=True)
    velocity, _ = ctrl.candidates(images, goal, 0.5, None, 4)
    np.testing.assert_allclose(velocity[0], ctrl(images, goal, 0.5), atol=1e-6)
    assert not np.allclose(velocity[1], velocity[0])
    with pytest.raises(ValueError, match="n must"):
        ctrl.candidates(images, goal, 0.5, None, 0)


def brute_force_shield(model, positions, running, escaping, escape_velocity, samples, log_density, dt):
    """Every pair of options checked on its own, the best by the documented priorities."""
    m = len(samples)
    options = [[], []]
    for i in range(2):
        if not running[i]:
            options[i] = [(m, np.zeros(2), 0.0)]
            continue
        if escaping[i]:
            options[i].append((-1, escape_velocity[i], 1e12))
        options[i].append((0, samples[0, i], 1e6 + log_density[0, i]))
        options[i] += [(k, samples[k, i], log_density[k, i]) for k in range(1, m)]
        options[i].append((m, np.zeros(2), -1e6))
    best, best_score = None, -np.inf
    q0 = positions.reshape(1, 4)
    for ka, va, sa in options[0]:
        for kb, vb, sb in options[1]:
            q1 = q0 + dt * np.concatenate([va, vb])[None]
            if model.joint_motion_valid(q0, q1)[0] and sa + sb > best_score:
                best, best_score = (ka, kb), sa + sb
    return best


def brute_force_prioritized(model, positions, running, escaping, escape_velocity, samples, log_density, dt):
    """Robot 0's best option valid with robot 1 standing, then robot 1's best given robot 0's, one by one."""
    m = len(samples)
    chosen, moves = [], []
    q0 = positions.reshape(1, 4)
    for i in range(2):
        if not running[i]:
            options = [(m, np.zeros(2), 0.0)]
        else:
            options = ([(-1, escape_velocity[i], 1e12)] if escaping[i] else []) + [(0, samples[0, i], 1e6 + log_density[0, i])]
            options += [(k, samples[k, i], log_density[k, i]) for k in range(1, m)] + [(m, np.zeros(2), -1e6)]
        best, best_score = None, -np.inf
        for k, v, score in options:
            step = np.zeros(4)
            if i == 1:
                step[:2] = moves[0]
            step[2 * i:2 * i + 2] = v
            if model.joint_motion_valid(q0, q0 + dt * step[None])[0] and score > best_score:
                best, best_score = (k, v), score
        chosen.append(best[0])
        moves.append(best[1])
    return tuple(chosen)


def brute_force_independent(model, positions, running, escaping, escape_velocity, samples, log_density, dt, vmax):
    """Each robot's best option free of the map and clear of the other on a fine grid of times,
    against the worst the other can do (each axis's gap closed by t * vmax * dt), else standing;
    ``None`` when an option lies within the grid's error of the contact distance (undecided)."""
    m = len(samples)
    reach = model.kernel_args[-1] + 1e-9
    t = np.linspace(0.0, 1.0, 4001)
    chosen = []
    for i in range(2):
        if not running[i]:
            chosen.append(m)
            continue
        options = ([(-1, escape_velocity[i], 1e12)] if escaping[i] else []) + [(0, samples[0, i], 1e6 + log_density[0, i])]
        options += [(k, samples[k, i], log_density[k, i]) for k in range(1, m)] + [(m, np.zeros(2), -1e6)]
        other_step = vmax * dt if running[1 - i] else 0.0
        best, best_score = m, -np.inf
        for k, v, score in options:
            a0 = positions[i]
            if model.sweep_collides(a0[None], (a0 + dt * v)[None])[0]:
                continue
            rel = (a0 - positions[1 - i])[None] + t[:, None] * (dt * v)[None]
            gap = (np.abs(rel).max(axis=1) - t * other_step).min()
            # a grid can only overestimate the minimum, by at most its Lipschitz constant times the spacing
            allowance = (np.abs(dt * v).max() + other_step) / 4000
            if gap >= reach and gap - allowance < reach:
                return None
            if gap >= reach and score > best_score:
                best, best_score = k, score
        chosen.append(best)
    return tuple(chosen)


@settings(max_examples=200, deadline=None)
@given(offset=st.tuples(*[st.floats(-1.0, 1.0)] * 2), move=st.tuples(*[st.floats(-0.2, 0.2)] * 2),
       other_step=st.floats(0.0, 0.2), seed=st.integers(0, 2**31 - 1))
def test_worst_case_separation_is_the_minimum_over_the_motion_and_no_move_beats_it(offset, move, other_step, seed):
    from narrowpass.geometry import worst_case_separation

    d, v = np.array([offset]), np.array([move])
    w = worst_case_separation(d, v, other_step)[0]
    t = np.linspace(0.0, 1.0, 20001)
    g = np.maximum(np.abs(d + t[:, None] * v).max(axis=1) - t * other_step, 0.0)
    assert w <= g.min() + 1e-12 and w >= g.min() - (np.abs(v).max() + other_step) / 20000 - 1e-12
    # no move of the other robot within the bound brings the centres closer than that (exact sweep)
    rng = np.random.default_rng(seed)
    others = np.concatenate([rng.uniform(-other_step, other_step, (64, 2)),
                             other_step * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])])
    model_reach = max(w - 1e-9, 0.0)
    if model_reach > 0:
        from narrowpass.geometry import _relative_sweep_collides_kernel

        a0 = np.broadcast_to(d, others.shape).copy()
        hits = _relative_sweep_collides_kernel(a0, a0 + v, np.zeros_like(others), others, model_reach)
        assert not hits.any()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), near=st.booleans(), parked=st.integers(0, 2), escape=st.integers(0, 3))
def test_shield_picks_the_best_jointly_valid_pair(seed, near, parked, escape):
    from narrowpass.maps import narrow_passage
    from narrowpass.planning import ValidityChecker
    from narrowpass.rl.policy_planner import shielded_choice

    grid = narrow_passage()
    model = CollisionModel(grid, 0.4)
    rng = np.random.default_rng(seed)
    while True:  # a valid joint state; near: the robots close together, by the corridor
        if near:
            p0 = rng.uniform([4.0, 3.0], [6.0, 4.0])
            q = np.concatenate([p0, p0 + rng.uniform(-0.6, 0.6, 2)])
        else:
            q = rng.uniform([0.2, 0.2, 0.2, 0.2], [9.8, 6.8, 9.8, 6.8])
        if model.state_valid(q[None])[0]:
            break
    running = np.array([parked != 1, parked != 2])
    escaping = np.array([bool(escape & 1), bool(escape & 2)])
    m = 6
    samples = rng.uniform(-1, 1, (m, 2, 2))
    log_density = rng.normal(size=(m, 2))
    escape_velocity = rng.uniform(-1, 1, (2, 2))
    choice, velocity = shielded_choice(ValidityChecker(model), q.reshape(2, 2), running, escaping & running,
                                       escape_velocity, samples, log_density, 0.1)
    assert tuple(choice) == brute_force_shield(model, q.reshape(2, 2), running, escaping & running, escape_velocity,
                                               samples, log_density, 0.1)
    assert model.joint_motion_valid(q[None], q[None] + 0.1 * velocity.reshape(1, 4))[0]
    assert np.all(velocity[~running] == 0)
    # the prioritized (decentralized) filter: robot 0 first, robot 1 given robot 0's move
    choice, velocity = shielded_choice(ValidityChecker(model), q.reshape(2, 2), running, escaping & running,
                                       escape_velocity, samples, log_density, 0.1, "prioritized")
    assert tuple(choice) == brute_force_prioritized(model, q.reshape(2, 2), running, escaping & running,
                                                    escape_velocity, samples, log_density, 0.1)
    assert model.joint_motion_valid(q[None], q[None] + 0.1 * velocity.reshape(1, 4))[0]
    assert np.all(velocity[~running] == 0)
    # the independent filter (no message): each robot's choice is safe against any move of the other
    choice, velocity = shielded_choice(ValidityChecker(model), q.reshape(2, 2), running, escaping & running,
                                       escape_velocity, samples, log_density, 0.1, "independent", 1.0)
    expected = brute_force_independent(model, q.reshape(2, 2), running, escaping & running,
                                       escape_velocity, samples, log_density, 0.1, 1.0)
    assert expected is None or tuple(choice) == expected
    assert model.joint_motion_valid(q[None], q[None] + 0.1 * velocity.reshape(1, 4))[0]
    assert np.all(velocity[~running] == 0)
    # each moving robot's choice is valid against the other's corner moves too (and standing)
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1], [0, 0]], dtype=float)
    for i in range(2):
        if running[i] and np.any(velocity[i]) and running[1 - i]:
            q1 = np.repeat(q[None], len(corners), axis=0)
            q1[:, 2 * i:2 * i + 2] += 0.1 * velocity[i]
            q1[:, 2 * (1 - i):2 * (1 - i) + 2] += 0.1 * corners
            free = ~model.sweep_collides(np.repeat(q[None, 2 * (1 - i):2 * (1 - i) + 2], len(corners), 0),
                                         q1[:, 2 * (1 - i):2 * (1 - i) + 2])
            # only the robot-robot part matters here: where the other's corner move is itself free of the map
            assert model.joint_motion_valid(q[None].repeat(len(corners), 0)[free], q1[free]).all()


def test_shielded_policy_planner_never_collides_and_escapes_stalls(tmp_path):
    from narrowpass.errors import ConfigError
    from narrowpass.maps import narrow_passage
    from narrowpass.planning import PlanningProblem, ValidityChecker, make_planner

    grid = narrow_passage()
    model = CollisionModel(grid, 0.4)
    wall = tmp_path / "wall.pt"
    pusher = make_policy(robot_observation_space(SimConfig(), 20.0))
    with torch.no_grad():
        pusher.action_net.weight.zero_()
        pusher.action_net.bias.copy_(torch.tensor([-5.0, 0.0]))  # full speed to -x, nearly no noise
        pusher.log_std.fill_(-6.0)
    save_policy(wall, pusher, {"command": "pushes left"})
    # robot 0 at the map's left edge, robot 1 right behind it: every unshielded move of both is refused
    box = PlanningProblem(grid, np.array([[0.3, 1.0], [0.75, 1.0]]), np.array([[1.5, 1.0], [1.5, 5.0]]))
    bare = make_planner("policy", checkpoint=wall, max_steps=40).solve(box, 10.0, seed=0)
    assert bare.stats["blocked_moves"] >= 70
    shielded = make_planner("policy", checkpoint=wall, max_steps=40, shield_samples=8)
    r = shielded.solve(box, 10.0, seed=0)
    assert r.stats["blocked_moves"] == 0 and r.stats["shield_interventions"] > 0
    assert ValidityChecker(model).path_valid(r.path)
    # pressed against the edge, the robots stall; the stall escape moves them on, still without collision
    hybrid = make_planner("policy", checkpoint=wall, max_steps=40, shield_samples=8, escape_steps=3, stall_steps=5)
    r_h = hybrid.solve(box, 10.0, seed=0)
    assert r_h.stats["blocked_moves"] == 0 and r_h.stats["stalls"] > 0 and r_h.stats["escape_steps"] > 0
    assert ValidityChecker(model).path_valid(r_h.path)
    moved = np.abs(np.diff(r_h.path, axis=0)).sum()
    assert moved > np.abs(np.diff(r.path, axis=0)).sum()
    np.testing.assert_array_equal(r_h.path, hybrid.solve(box, 10.0, seed=0).path)  # seeded
    # the prioritized filter: also no refused move, seeded; the planner's label names the hybrid
    prioritized = make_planner("policy", checkpoint=wall, max_steps=40, shield_samples=8, escape_steps=3,
                               stall_steps=5, shield="prioritized")
    r_p = prioritized.solve(box, 10.0, seed=0)
    assert r_p.stats["blocked_moves"] == 0 and ValidityChecker(model).path_valid(r_p.path)
    np.testing.assert_array_equal(r_p.path, prioritized.solve(box, 10.0, seed=0).path)
    assert prioritized.name == "policy + shield 8 prioritized + escape 3 on stall 5"
    assert hybrid.name == "policy + shield 8 + escape 3 on stall 5"
    independent = make_planner("policy", checkpoint=wall, max_steps=40, shield_samples=8, escape_steps=3,
                               stall_steps=5, shield="independent")
    r_i = independent.solve(box, 10.0, seed=0)
    assert r_i.stats["blocked_moves"] == 0 and ValidityChecker(model).path_valid(r_i.path)
    assert independent.name == "policy + shield 8 independent + escape 3 on stall 5"
    # a deterministic policy behind the filter still samples its other candidates: seeded too
    det = make_planner("policy", checkpoint=wall, max_steps=40, shield_samples=8, deterministic=True)
    np.testing.assert_array_equal(det.solve(box, 10.0, seed=3).path, det.solve(box, 10.0, seed=3).path)
    # without the shield, the stall trigger works on its own as well
    r_s = make_planner("policy", checkpoint=wall, max_steps=40, escape_steps=3, stall_steps=5).solve(box, 10.0, seed=0)
    assert r_s.stats["stalls"] > 0
    with pytest.raises(ConfigError, match="stall_steps"):
        make_planner("policy", checkpoint=wall, stall_steps=5)
    with pytest.raises(ConfigError, match="shield_samples"):
        make_planner("policy", checkpoint=wall, shield_samples=-1)
    with pytest.raises(ConfigError, match="stall_distance"):
        make_planner("policy", checkpoint=wall, escape_steps=3, stall_steps=5, stall_distance=float("nan"))
    with pytest.raises(ConfigError, match="stall_distance"):
        make_planner("policy", checkpoint=wall, escape_steps=3, stall_steps=5, stall_distance=True)
    with pytest.raises(ConfigError, match="only a stall"):  # under the filter nothing is refused
        make_planner("policy", checkpoint=wall, shield_samples=8, escape_steps=3)
    with pytest.raises(ConfigError, match="shield"):
        make_planner("policy", checkpoint=wall, shield_samples=8, shield="central")
    with pytest.raises(ConfigError, match="needs shield_samples"):
        make_planner("policy", checkpoint=wall, shield="prioritized")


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
    # a policy without proprioception warm starts one with it: the same weights, zero for the new inputs
    prop = replace(cfg, proprioception=True)
    widened, _ = load_policy(train_ppo(prop, tmp_path / "prop", progress=False))
    assert "motion" in widened.observation_space.spaces
    for name, a in start.state_dict().items():
        b = widened.state_dict()[name]
        np.testing.assert_allclose(a.numpy(), b.numpy()[..., :a.shape[-1]] if a.ndim == 2 else b.numpy(), atol=1e-6,
                                   err_msg=name)
        if a.shape != b.shape:
            np.testing.assert_allclose(b.numpy()[:, a.shape[-1]:], 0.0, atol=1e-6)
    with pytest.raises(ConfigError, match="proprioception"):  # and not the other way round
        train_ppo(replace(cfg, init_policy=str(tmp_path / "prop" / "policy.pt")), tmp_path / "back", progress=False)
    with pytest.raises(ConfigError, match="demo_resets"):
        PPOConfig(demo_resets=0.5)
    with pytest.raises(ConfigError, match="motion input"):
        PPOConfig(proprioception=True, demos="d.h5", bc_epochs=3)
    with pytest.raises(ConfigError, match="demo_resets"):
        PPOConfig(demo_resets=2.0, demos="d.h5")


def test_arrival_bonus_makes_every_demonstrated_robot_beat_standing_still(tiny_demos, tmp_path):
    from types import SimpleNamespace

    from narrowpass.errors import ConfigError
    from narrowpass.rl.ppo import PPOConfig, calibrated_goal_bonus
    from narrowpass.rl.reward import arrival_bonus

    def length_cost(prev, pos, goals):  # -(step length), the length part of c*
        return -np.linalg.norm(pos - prev, axis=-1)

    # robot 0 moves for 10 steps of 0.1 m, then parks at its goal; robot 1 moves for all 20
    pos = np.zeros((21, 2, 2))
    pos[:, 0, 0] = np.minimum(np.arange(21), 10) * 0.1
    pos[:, 1, 1] = np.arange(21) * 0.1
    ep = SimpleNamespace(positions=pos, goals=np.array([[1.0, 0.0], [0.0, 2.0]]))
    gamma = 0.9
    robot1 = sum(gamma**t * 0.1 for t in range(20)) / gamma**19  # enters its goal on the step with index 19
    assert arrival_bonus(length_cost, [ep], 0.05, gamma, margin=1.0) == pytest.approx(robot1)
    assert arrival_bonus(length_cost, [ep], 0.05, gamma, margin=2.0) == pytest.approx(2 * robot1)
    assert arrival_bonus(length_cost, [ep], 0.05, 1.0, margin=1.0, horizon=400) == pytest.approx(2.0)  # its length

    def with_step_cost(prev, pos, goals):  # standing still now costs 0.05 per step, moving 0.05 more
        return length_cost(prev, pos, goals) - 0.05

    # independent check: returns summed step by step (standing still over a long horizon)
    still = sum(gamma**t * -0.05 for t in range(2000))
    moving = sum(gamma**t * (-0.1 - 0.05) for t in range(20))
    expected = (still - moving) / gamma**19
    assert arrival_bonus(with_step_cost, [ep], 0.05, gamma, margin=1.0) == pytest.approx(expected)
    with pytest.raises(ValueError, match="robot 1 never reaches"):
        arrival_bonus(length_cost, [SimpleNamespace(positions=pos[:15], goals=ep.goals)], 0.05, gamma)
    with pytest.raises(ValueError, match="gamma"):
        arrival_bonus(length_cost, [ep], 0.05, 0.0)
    with pytest.raises(ValueError, match="horizon"):
        arrival_bonus(length_cost, [ep], 0.05, 1.0)

    # real demonstrations, the true cost: with the bonus (margin 1) the hardest robot's return,
    # summed step by step over its demonstration, just equals standing still's
    ds, path = tiny_demos
    config = PPOConfig(reward="true")
    bonus = calibrated_goal_bonus(config, path, margin=1.0)
    cost = TrueCostReward(ExpertCost(), CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin))
    worst = np.inf
    for e in ds.episodes:
        r = cost(e.positions[:-1], e.positions[1:], np.broadcast_to(e.goals, (len(e.positions) - 1, 2, 2)).copy())
        r_still = cost(e.positions[:1], e.positions[:1], e.goals[None])[0]
        for i in range(2):
            t = int(np.argmax(np.linalg.norm(e.positions[1:, i] - e.goals[i], axis=-1) <= ds.sim_config.goal_tolerance))
            moving = sum(config.gamma**k * r[k, i] for k in range(len(r))) + config.gamma**t * bonus
            worst = min(worst, moving - sum(config.gamma**k * r_still[i] for k in range(3000)))
    assert bonus > 0 and worst == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ConfigError, match="goal_bonus"):
        PPOConfig(goal_bonus=float("nan"))
    with pytest.raises(ConfigError, match="goal_bonus"):
        PPOConfig(reward="hand", goal_bonus=5.0)  # the hand reward has its own


def test_reward_normalization_keeps_its_statistics_across_a_resume_and_old_runs_resume(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    from narrowpass.errors import ConfigError
    from narrowpass.rl.ppo import PPOConfig, make_env, train_ppo

    cfg = PPOConfig(reward="true", goal_bonus=5.0, normalize_reward=True, total_timesteps=256, num_worlds=1,
                    n_steps=128, batch_size=64, n_epochs=1)
    env = make_env(cfg)
    assert isinstance(env, VecNormalize) and env.clip_reward == np.inf and not env.norm_obs
    env.close()
    train_ppo(cfg, tmp_path / "run", progress=False)
    state = torch.load(tmp_path / "run" / "state.pt", weights_only=True)
    first = json.loads(state["reward_rms"])["count"]
    assert first > 250  # one statistic per slot and step
    train_ppo(replace(cfg, total_timesteps=512), tmp_path / "run", progress=False)  # resume
    second = json.loads(torch.load(tmp_path / "run" / "state.pt", weights_only=True)["reward_rms"])["count"]
    assert second == pytest.approx(first + 256)  # continued from the saved statistics, not from scratch
    with pytest.raises(ConfigError, match="normalize_reward"):
        PPOConfig(reward="hand", normalize_reward=True)

    # a run saved before critic_warmup and normalize_reward existed resumes with their defaults
    old = replace(cfg, normalize_reward=False)
    train_ppo(old, tmp_path / "old", progress=False)
    st = torch.load(tmp_path / "old" / "state.pt", weights_only=True)
    saved = json.loads(st["config"])
    del saved["critic_warmup"], saved["normalize_reward"]
    st["config"] = json.dumps(saved)
    torch.save(st, tmp_path / "old" / "state.pt")
    train_ppo(replace(old, total_timesteps=512), tmp_path / "old", progress=False)


def test_critic_warmup_trains_only_the_value_function(tmp_path):
    from narrowpass.errors import ConfigError
    from narrowpass.rl.ppo import PPOConfig, train_ppo

    torch.manual_seed(4)
    start = make_policy(robot_observation_space(SimConfig(), 20.0))
    save_policy(tmp_path / "start.pt", start, {"command": "test"})
    cfg = PPOConfig(reward="true", goal_bonus=5.0, total_timesteps=256, num_worlds=1, n_steps=128, batch_size=64,
                    n_epochs=2, init_policy=str(tmp_path / "start.pt"), critic_warmup=10_000)
    out, _ = load_policy(train_ppo(cfg, tmp_path / "run", progress=False))
    before, after = start.state_dict(), out.state_dict()
    critic = [k for k in before if k.startswith(("value_net.", "mlp_extractor.value_net."))]
    assert critic and all(not torch.equal(before[k], after[k]) for k in critic)
    for k in before:
        if k not in critic:
            assert torch.equal(before[k], after[k]), k  # actor, log std and shared CNN untouched
    # frozen for the first rollout (2 slots x 128 steps), learning again on the second
    out, _ = load_policy(train_ppo(replace(cfg, critic_warmup=300, total_timesteps=512), tmp_path / "run2", progress=False))
    assert not torch.equal(before["action_net.weight"], out.state_dict()["action_net.weight"])
    with pytest.raises(ConfigError, match="critic_warmup"):
        PPOConfig(critic_warmup=-1)


def test_airl_relabels_the_rollout_with_its_discriminator(tiny_demos):
    """The rollout PPO trains on carries f(s, s') - log pi(a|o) - g(goal) per running robot (0 when
    parked) plus the geodesic shaping, recomputed here from positions recorded independently."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from narrowpass.rl.airl import state_features
    from narrowpass.rl.policy import SquashedGaussianPolicy
    from narrowpass.rl.ppo import PPOConfig, _airl_callback, make_env

    _, path = tiny_demos
    cfg = PPOConfig(reward="airl", demos=str(path), bc_epochs=0, num_worlds=2, n_steps=32, batch_size=64, n_epochs=1,
                    lr=1e-12, total_timesteps=32 * 4)
    env = make_env(cfg)
    airl = _airl_callback(cfg, env)
    seen = []

    class Record(BaseCallback):
        def _on_step(self):
            infos = self.locals["infos"]
            seen.append([(i["previous_positions"], i["positions"], i["goals"], i["robot"], i["shaping"]) for i in infos])
            return True

    model = PPO(SquashedGaussianPolicy, env, n_steps=cfg.n_steps, batch_size=cfg.batch_size, n_epochs=1,
                learning_rate=cfg.lr, seed=0, device="cpu")
    model.learn(cfg.n_steps * env.num_envs, callback=[Record(), airl])
    assert len(airl.history) == 1 and 0.0 <= airl.history[0]["disc_accuracy"] <= 1.0
    buf = model.rollout_buffer
    assert buf.generator_ready  # PPO's update flattened obs/actions env-major: row k * n_steps + t
    obs_at = {key: v.reshape(env.num_envs, cfg.n_steps, *v.shape[1:]) for key, v in buf.observations.items()}
    act_at = buf.actions.reshape(env.num_envs, cfg.n_steps, -1)
    sim = env.get_attr("sim")[0]
    ccm = airl.collision_model
    expected = np.zeros((cfg.n_steps, env.num_envs))
    for t, slots in enumerate(seen):
        for k, (prev, pos, goals, robot, shaping) in enumerate(slots):
            f = robot_features(ccm, np.stack([prev, pos])[None], goals[None], sim.config.step_length,
                               sim.config.goal_tolerance, airl.safety_radius)[0]
            fg = robot_features(ccm, np.stack([goals, goals])[None], goals[None], sim.config.step_length,
                                sim.config.goal_tolerance, airl.safety_radius)[0, 1, robot]
            s, st = torch.as_tensor(f[0, robot])[None], torch.as_tensor(f[1, robot])[None]
            obs = {key: torch.as_tensor(v[k, t][None]).float() for key, v in obs_at.items()}
            with torch.no_grad():
                disc = airl.disc
                fval = disc.g(st) + disc.gamma * disc.h(state_features(st)) - disc.h(s)
                logp = model.policy.log_prob(obs, torch.as_tensor(act_at[k, t][None]))
                r = float(fval - logp - disc.g(torch.as_tensor(fg)[None]))
            parked = np.linalg.norm(prev[robot] - goals[robot]) <= sim.config.goal_tolerance
            expected[t, k] = (0.0 if parked else r) + shaping
    np.testing.assert_allclose(buf.rewards, expected, rtol=1e-4, atol=1e-4)


def test_airl_training_checkpoints_resumes_and_writes_a_reward(tiny_demos, tmp_path):
    from narrowpass.errors import ConfigError
    from narrowpass.irl.checkpoint import load_checkpoint, load_reward
    from narrowpass.rl.ppo import PPOConfig, train_ppo

    _, path = tiny_demos
    cfg = PPOConfig(reward="airl", demos=str(path), bc_epochs=1, total_timesteps=128, num_worlds=1, n_steps=64,
                    batch_size=64, n_epochs=1, checkpoint_every=64)
    train_ppo(cfg, tmp_path / "run", progress=False, command="test")
    net, _ = load_reward(tmp_path / "run" / "reward.pt")
    ck = load_checkpoint(tmp_path / "run" / "reward.pt")
    assert ck["meta"]["algo"] == "airl" and len(ck["history"]) == 1  # one rollout of 2 slots x 64 steps
    train_ppo(replace(cfg, total_timesteps=256), tmp_path / "run", progress=False)
    st = torch.load(tmp_path / "run" / "state.pt", weights_only=True)
    assert st["num_timesteps"] == 256 and len(json.loads(st["airl"]["history"])) == 2
    with pytest.raises(ConfigError, match="needs demonstrations"):
        PPOConfig(reward="airl")


def test_policy_proposal_density_is_exact_and_seeded():
    """log q of a policy rollout equals the sum of SB3's squashed-Gaussian log densities of the
    recorded actions on re-rendered observations (per axis, in velocity units: - log vmax)."""
    from narrowpass.maps import narrow_passage
    from narrowpass.rl.policy_proposal import PolicyProposal
    from narrowpass.sim import TwoRobotSim

    torch.manual_seed(1)
    cfg = SimConfig()
    policy = make_policy(robot_observation_space(cfg, 20.0))
    grid = narrow_passage()
    starts = np.array([[[1.5, 3.5], [9.4, 3.5]], [[1.5, 6.0], [9.4, 1.0]]])
    goals = np.array([[[9.4, 3.5], [1.5, 3.5]], [[9.4, 6.0], [1.5, 3.6]]])
    goals[1, 0] = starts[1, 0] + [0.1, 0.0]  # robot 0 of problem 1 parks within a few steps
    prop = PolicyProposal(policy, cfg)
    s = prop.sample(grid, starts, goals, 3, 25, np.random.default_rng(5))
    assert s.positions.shape == (6, 26, 2, 2) and s.active.shape == (6, 25, 2)
    assert s.active[3:, -1, 0].sum() < 3  # some parked robots: no action, no density
    s2 = prop.sample(grid, starts, goals, 3, 25, np.random.default_rng(5))
    np.testing.assert_array_equal(s.positions, s2.positions)
    sim = TwoRobotSim(grid, cfg, num_envs=6)
    sim.reset(np.repeat(starts, 3, axis=0), np.repeat(goals, 3, axis=0))
    expected = np.zeros(6)
    for t in range(25):
        sim.positions[:] = s.positions[:, t]
        images, goal = sim.observe()
        for w in range(6):
            for i in range(2):
                if s.active[w, t, i]:
                    obs = {"image": torch.as_tensor(images[w, i][None]).float(), "goal": torch.as_tensor(goal[w, i][None])}
                    a = torch.as_tensor(np.tanh(s.u[w, t, i])[None], dtype=torch.float32)
                    with torch.no_grad():
                        expected[w] += float(policy.log_prob(obs, a)) - 2 * math.log(cfg.vmax)
    np.testing.assert_allclose(s.log_q, expected, rtol=1e-4, atol=2e-2)


@pytest.mark.slow
def test_irl_problem_sets_are_the_same_on_two_workers_and_planner_samples_are_expert_draws(tiny_demos):
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.samples import build_problems

    ds, _ = tiny_demos
    cfg = IRLConfig(samples_per_problem=3, paths_per_problem=1)
    one = build_problems(ds, cfg, [0, 2], progress=False)
    two = build_problems(ds, cfg, [0, 2], progress=False, workers=2)
    for name in ("sample_positions", "log_q", "demo_log_q", "sample_feats"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name), err_msg=name)
    planner = build_problems(ds, IRLConfig(samples_per_problem=3, proposal="planner"), [1], progress=False)
    assert planner.sample_positions.shape == (1, 3, 301, 2, 2) and (planner.log_q == 0).all()
    ep = ds.episodes[1]
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    for traj in planner.sample_positions[0]:
        np.testing.assert_allclose(traj[0], ep.starts)
        assert np.linalg.norm(traj[-1] - ep.goals, axis=-1).max() <= ds.sim_config.goal_tolerance
        assert model.path_valid(traj.reshape(-1, 4))
        # executed like the demonstrations: at most 0.95 vmax per axis and step
        assert np.abs(np.diff(traj, axis=0)).max() <= 0.95 * ds.sim_config.step_length + 1e-9
    # tilted: the same draws resampled (seeded), with log q = log(J p_j) relative to them
    tilt = IRLConfig(samples_per_problem=3, proposal="planner", proposal_tilt=0.8)
    tilted = build_problems(ds, tilt, [1], progress=False)
    assert (tilted.sample_positions == build_problems(ds, tilt, [1], progress=False).sample_positions).all()
    pool = planner.sample_positions[0]
    lengths = np.linalg.norm(np.diff(pool, axis=1), axis=-1).sum(axis=(1, 2))
    log_mean = np.log(np.mean(np.exp(-0.8 * lengths)))
    for traj, lq in zip(tilted.sample_positions[0], tilted.log_q[0]):
        k = next(k for k in range(3) if np.array_equal(traj, pool[k]))  # every sample is a draw of the pool
        assert lq == pytest.approx(-0.8 * lengths[k] - log_mean)
    demo_length = np.linalg.norm(np.diff(planner.demo_positions[0], axis=0), axis=-1).sum()
    assert tilted.demo_log_q[0] == pytest.approx(-0.8 * demo_length - log_mean)
    np.testing.assert_array_equal(tilted.demo_feats, planner.demo_feats)


def test_irl_sample_cache_reuses_problems_resumes_and_refuses_foreign_files(tiny_demos, tmp_path):
    from dataclasses import fields, replace

    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.samples import SampleCacheError, build_problems, sample_cache_folder

    ds, _ = tiny_demos
    cfg = IRLConfig(samples_per_problem=3, paths_per_problem=1)
    fresh = build_problems(ds, cfg, [0, 2], progress=False)
    first = build_problems(ds, cfg, [2], progress=False, cache=tmp_path)  # an interrupted build: one problem drawn
    folder = sample_cache_folder(tmp_path, ds, cfg)
    assert sorted(p.name for p in folder.iterdir()) == ["episode_000002.npz"]
    cached = build_problems(ds, cfg, [0, 2], progress=False, cache=tmp_path)  # draws only problem 0
    assert sorted(p.name for p in folder.iterdir()) == ["episode_000000.npz", "episode_000002.npz"]
    mtimes = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    again = build_problems(ds, cfg, [0, 2], progress=False, cache=tmp_path)
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == mtimes  # nothing drawn again
    for ps in (cached, again):
        for f in fields(ps):
            np.testing.assert_array_equal(getattr(ps, f.name), getattr(fresh, f.name), err_msg=f.name)
    np.testing.assert_array_equal(first.sample_positions[0], fresh.sample_positions[1])
    # other sampling settings use another folder; training-only settings share it
    assert sample_cache_folder(tmp_path, ds, replace(cfg, seed=1)) != folder
    assert sample_cache_folder(tmp_path, ds, replace(cfg, lr=1e-2, iterations=7)) == folder
    assert sample_cache_folder(tmp_path, replace(ds, seed=ds.seed + 1), cfg) != folder  # other problems
    # a file of another problem, or a truncated one, is refused with its name
    (folder / "episode_000002.npz").write_bytes((folder / "episode_000000.npz").read_bytes())
    with pytest.raises(SampleCacheError, match="episode_000002.npz.*another demonstration"):
        build_problems(ds, cfg, [2], progress=False, cache=tmp_path)
    (folder / "episode_000000.npz").write_bytes((folder / "episode_000000.npz").read_bytes()[:100])
    with pytest.raises(SampleCacheError, match="episode_000000.npz.*truncated"):
        build_problems(ds, cfg, [0], progress=False, cache=tmp_path)


@pytest.mark.slow
def test_the_features_represent_the_expert_cost_exactly(tiny_demos):
    """A network computing -beta c* from the per-robot features (length = speed x step, the clearance
    hinge, the proximity potential) scores exactly like the true reward in the validation table:
    the MaxEnt model with these features is well specified. With potential shaping added (the
    goal-progress feature) the likelihoods, per-problem rankings and EPIC distance stay the same."""
    from narrowpass.demos.expert import ExpertConfig
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.evaluate import true_reward_network, validation_rows
    from narrowpass.irl.loss import random_choice_sets
    from narrowpass.irl.samples import build_problems

    ds, _ = tiny_demos
    cfg = ds.sim_config
    cost = ExpertConfig.from_dict(ds.expert).cost
    beta = 2.0
    config = IRLConfig(samples_per_problem=4, proposal="planner", estimator="choice", choice_candidates=3)
    problems = build_problems(ds, config, [0, 1], progress=False)
    model = CollisionModel(ds.grid, cfg.robot_size, cfg.margin)
    for estimator, sets in (("importance", None), ("choice", random_choice_sets(config))):
        shaped = true_reward_network(cost, cfg, beta, shaping=beta * cfg.step_length).double()
        rows = validation_rows(problems, {"net": true_reward_network(cost, cfg, beta).double(), "true": None, "shaped": shaped},
                               model, cfg, cost, 0.6, beta=beta, estimator=estimator, choice_sets=sets)
        net, true, shaped = rows
        assert net["spearman_pooled"] == pytest.approx(1.0) and net["epic"] < 1e-3
        assert net["heldout_loglik"] == pytest.approx(true["heldout_loglik"], abs=1e-3)
        assert net["ess"] == pytest.approx(true["ess"], rel=1e-3)
        assert net["demo_margin"] == pytest.approx(beta * true["demo_margin"], rel=1e-4)
        # goal tolerance: the final distance to the goal differs a little between trajectories
        assert shaped["spearman_per_problem"] > 0.99 and shaped["epic"] < 0.02
        assert shaped["heldout_loglik"] == pytest.approx(true["heldout_loglik"], abs=0.1)
    with pytest.raises(ValueError, match="safety radius"):
        true_reward_network(cost, cfg, beta, safety_radius=0.5)


class _NotPlainData:
    pass


def test_load_torch_file_refuses_bad_files_in_one_line(tmp_path):
    """Every kind of bad file raises the caller's error naming the file, in one line, without torch's
    advice to load it with ``weights_only=False``; a good file loads."""
    from narrowpass.fileio import load_torch_file

    good = tmp_path / "good.pt"
    torch.save({"w": torch.arange(3.0), "meta": "{}"}, good)
    assert torch.equal(load_torch_file(good, "thing", PolicyCheckpointError)["w"], torch.arange(3.0))
    data = good.read_bytes()
    objects = tmp_path / "objects.pt"
    torch.save({"x": _NotPlainData()}, objects)
    damaged = bytearray(data)
    start = data.index(b"data.pkl") + 40  # inside the pickle member, the central directory intact
    damaged[start:start + 8] = b"\xff" * 8
    cases = {"text.pt": b"# a README, not a checkpoint\n", "empty.pt": b"", "cut.pt": data[: len(data) // 2],
             "damaged.pt": bytes(damaged)}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    for name, pattern in [("text.pt", "not a torch archive"), ("empty.pt", "not a torch archive"),
                          ("cut.pt", "not a torch archive"), ("objects.pt", "never unpickled"),
                          ("damaged.pt", "corrupted"), ("missing.pt", "does not exist")]:
        with pytest.raises(PolicyCheckpointError, match=pattern) as info:
            load_torch_file(tmp_path / name, "thing", PolicyCheckpointError)
        message = str(info.value)
        assert message.startswith(str(tmp_path / name)) and "\n" not in message and "weights_only" not in message
    with pytest.raises(PolicyCheckpointError, match="is a folder, not a thing file"):
        load_torch_file(tmp_path, "thing", PolicyCheckpointError)
    # every single-byte flip either still loads or raises the one-line error (a damaged end-of-archive
    # record makes zipfile raise, a damaged pickle opcode raises UnpicklingError without a class in it)
    flipped = tmp_path / "flipped.pt"
    reasons = set()
    for i in range(len(data)):
        one = bytearray(data)
        one[i] ^= 0xFF
        flipped.write_bytes(bytes(one))
        try:
            load_torch_file(flipped, "thing", PolicyCheckpointError)
        except PolicyCheckpointError as exc:
            assert "\n" not in str(exc) and "weights_only" not in str(exc), (i, str(exc))
            reasons.add(str(exc).split(": ")[1])
    assert reasons == {"not a readable thing (corrupted?)", "not a readable thing"}, reasons
