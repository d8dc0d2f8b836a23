"""Tests of the RL stack: the robot-slot VecEnv, reward swapping and shaping, the arrival bonus,
the policy as a planner, the IRL sample sets, and the loading of torch files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from narrowpass.experts.cost import ExpertCost  # noqa: E402
from narrowpass.irl.features import NUM_FEATURES, robot_features  # noqa: E402
from narrowpass.irl.networks import reward_network  # noqa: E402
from narrowpass.rl.masked_policy import MaskedPolicy, MaskedPolicyConfig, PolicyCheckpointError, save_masked_policy  # noqa: E402
from narrowpass.rl.reward import LearnedReward, RewardSwapVecEnv, TrueCostReward  # noqa: E402
from narrowpass.rl.vec_env import RobotSlotVecEnv  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402
from narrowpass.world.sim import SimConfig  # noqa: E402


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
    from narrowpass.core.errors import ConfigError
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


def test_robot_slot_env_state_restores_the_worlds_mid_episode_and_across_resets():
    """A second environment given the first's :meth:`state` steps exactly like it, through the end
    of the episode (max_steps) and the next problem, drawn by the restored episode counters."""
    cfg = SimConfig(max_steps=30)
    a = RobotSlotVecEnv(config=cfg, num_worlds=2, seed=5)
    a.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(60, a.num_envs, 2)).astype(np.float32)
    for act in actions[:20]:
        a.step(act)
    b = RobotSlotVecEnv(config=cfg, num_worlds=2, seed=0)  # the state carries the seed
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
    save_masked_policy(path, MaskedPolicy(MaskedPolicyConfig()), {"command": "untrained"})
    planner = make_planner("policy", checkpoint=path, max_steps=30)
    grid = narrow_passage()
    from narrowpass.world.scenarios import narrow_passage_scenario, sample_problem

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
    np.testing.assert_array_equal(r.path, r2.path)  # the query's seed draws the same actions
    # a checkpoint of the removed Stable-Baselines3 learner is refused in one line naming the file
    old = tmp_path / "sb3.pt"
    torch.save({"format": "narrowpass-policy", "version": 1, "model": {}, "meta": "{}"}, old)
    with pytest.raises(PolicyCheckpointError, match=r"sb3\.pt: a squashed-Gaussian policy of the Stable-Baselines3 "
                                                    r"learner, which narrowpass no longer runs") as info:
        make_planner("policy", checkpoint=old)
    assert "\n" not in str(info.value)


@settings(max_examples=200, deadline=None)
@given(offset=st.tuples(*[st.floats(-1.0, 1.0)] * 2), move=st.tuples(*[st.floats(-0.2, 0.2)] * 2),
       other_step=st.floats(0.0, 0.2), seed=st.integers(0, 2**31 - 1))
def test_worst_case_separation_is_the_minimum_over_the_motion_and_no_move_beats_it(offset, move, other_step, seed):
    from narrowpass.world.geometry import worst_case_separation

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
        from narrowpass.world.geometry import _relative_sweep_collides_kernel

        a0 = np.broadcast_to(d, others.shape).copy()
        hits = _relative_sweep_collides_kernel(a0, a0 + v, np.zeros_like(others), others, model_reach)
        assert not hits.any()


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


def test_arrival_bonus_makes_every_demonstrated_robot_beat_standing_still(tiny_demos, tmp_path):
    from types import SimpleNamespace

    from narrowpass.core.errors import ConfigError
    from narrowpass.rl.fast_ppo import FastPPOConfig
    from narrowpass.rl.reward import arrival_bonus, calibrated_goal_bonus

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
    # gamma 0.7: robot 1 arrives on step index 19, where 0.7^19 = 1.1e-3 still calibrates; 0.6^19 = 6.1e-5 does not
    assert arrival_bonus(length_cost, [ep], 0.05, 0.7, margin=1.0) == pytest.approx(
        sum(0.7**t * 0.1 for t in range(20)) / 0.7**19)
    with pytest.raises(ValueError, match=r"robot 1 arrives after 20 steps, where the discount 0.6\^19 = 6.1e-05"):
        arrival_bonus(length_cost, [ep], 0.05, 0.6)

    # real demonstrations, the true cost: with the bonus (margin 1) the hardest robot's return,
    # summed step by step over its demonstration, just equals standing still's
    ds, path = tiny_demos
    gamma = FastPPOConfig().gamma
    bonus = calibrated_goal_bonus("true", "", path, gamma, margin=1.0)
    cost = TrueCostReward(ExpertCost(), CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin))
    worst = np.inf
    for e in ds.episodes:
        r = cost(e.positions[:-1], e.positions[1:], np.broadcast_to(e.goals, (len(e.positions) - 1, 2, 2)).copy())
        r_still = cost(e.positions[:1], e.positions[:1], e.goals[None])[0]
        for i in range(2):
            t = int(np.argmax(np.linalg.norm(e.positions[1:, i] - e.goals[i], axis=-1) <= ds.sim_config.goal_tolerance))
            moving = sum(gamma**k * r[k, i] for k in range(len(r))) + gamma**t * bonus
            worst = min(worst, moving - sum(gamma**k * r_still[i] for k in range(3000)))
    assert bonus > 0 and worst == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ConfigError, match="reward"):  # the hand reward is not swapped in
        calibrated_goal_bonus("hand", "", path, gamma)
    with pytest.raises(ConfigError, match="reward_checkpoint"):
        calibrated_goal_bonus("learned", "", path, gamma)
    with pytest.raises(ConfigError, match="goal_bonus"):
        FastPPOConfig(reward="true", goal_bonus=float("nan"))
    with pytest.raises(ConfigError, match="goal_bonus"):
        FastPPOConfig(reward="hand", goal_bonus=5.0)  # the hand reward has its own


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
    # a simulator setting added after the key was defined is out of it at its default (a cache drawn before it
    # existed is found: the hash of the settings without it), in it at any other value
    import hashlib
    import json

    from narrowpass.demos.dataset import sim_config_to_dict
    from narrowpass.irl.samples import _SAMPLE_SETTINGS

    sim = sim_config_to_dict(ds.sim_config)
    assert sim["reward"].pop("team_time_penalty") == 0.0
    key = {"map": ds.grid.fingerprint(), "sim": sim, "expert": ds.expert,
           "problems": {"scenario": ds.scenario, "seed": int(ds.seed)},
           "samples": {k: getattr(cfg, k) for k in _SAMPLE_SETTINGS}}
    before = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    assert folder.name == f"{cfg.proposal}-{before}"
    team = replace(ds.sim_config, reward=replace(ds.sim_config.reward, team_time_penalty=0.02))
    assert sample_cache_folder(tmp_path, replace(ds, sim_config=team), cfg) != folder
    # a cache drawn while the field was in the key at its default is found where no newer one is
    key["sim"] = sim_config_to_dict(ds.sim_config)
    with_field = tmp_path / f"{cfg.proposal}-{hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]}"
    elsewhere = tmp_path / "elsewhere"
    assert sample_cache_folder(elsewhere, ds, cfg) == elsewhere / folder.name
    (elsewhere / with_field.name).mkdir(parents=True)
    assert sample_cache_folder(elsewhere, ds, cfg) == elsewhere / with_field.name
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
    from narrowpass.experts.expert import ExpertConfig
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
    from narrowpass.core.fileio import load_torch_file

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
