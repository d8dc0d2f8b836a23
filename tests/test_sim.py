"""The pure simulator: dynamics, blocking, goals, rewards, errors, observations, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from narrowpass.core.errors import ConfigError, InvalidActionError, InvalidStateError
from narrowpass.maps import OccupancyGrid, narrow_passage
from narrowpass.world.scenarios import narrow_passage_scenario, sample_problem
from narrowpass.world.sim import (
    COLLISION_NONE,
    COLLISION_OBSTACLE,
    COLLISION_ROBOT,
    COLLISION_WALL,
    VIEW_PIXELS,
    RewardConfig,
    SimConfig,
    TwoRobotSim,
    area_average_view,
)

GRID = narrow_passage()


def make_sim(starts, goals, **cfg) -> TwoRobotSim:
    sim = TwoRobotSim(GRID, SimConfig(**cfg))
    sim.reset(np.asarray(starts, float), np.asarray(goals, float))
    return sim


FAR_GOALS = [[9.0, 6.0], [9.0, 1.0]]


def test_free_move_is_exact_displacement():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS)
    out = sim.step(np.array([[0.5, -0.3], [-1.0, 1.0]]))
    np.testing.assert_allclose(sim.positions[0], [[1.05, 0.97], [0.9, 5.1]])
    assert out.collisions.tolist() == [[COLLISION_NONE, COLLISION_NONE]]


def test_move_into_obstacle_is_blocked_and_reported():
    # Robot 0's right edge at 2.49 m; the wall's first column starts at 2.52 m.
    sim = make_sim([[2.29, 1.0], [1.0, 5.0]], FAR_GOALS)
    out = sim.step(np.array([[1.0, 0.0], [0.0, 1.0]]))
    np.testing.assert_allclose(sim.positions[0, 0], [2.29, 1.0])
    np.testing.assert_allclose(sim.positions[0, 1], [1.0, 5.1])
    assert out.collisions[0].tolist() == [COLLISION_OBSTACLE, COLLISION_NONE]
    # A move that stops short of the wall (edge at 2.52 touches it) is allowed.
    out = sim.step(np.array([[0.3, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(sim.positions[0, 0], [2.32, 1.0])
    assert out.collisions[0, 0] == COLLISION_NONE


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)), min_size=1, max_size=12))
def test_a_move_not_refused_is_the_commanded_velocity_for_one_step(moves):
    sim = make_sim([[2.0, 3.5], [4.4, 3.5]], FAR_GOALS)  # robot 1 in the chamber's mouth: blocks are common
    for m in moves:
        before = sim.positions.copy()
        out = sim.step(np.array(m).reshape(1, 2, 2))
        moved = (sim.positions - before) / sim.config.step_length  # in units of vmax dt
        free = out.collisions[0] == COLLISION_NONE  # vmax = 1: the command clipped to [-1, 1]
        np.testing.assert_allclose(moved[0, free], np.clip(np.array(m).reshape(2, 2), -1, 1)[free], atol=1e-6)


def test_move_off_the_map_is_a_wall_collision():
    sim = make_sim([[0.25, 1.0], [1.0, 5.0]], FAR_GOALS)
    out = sim.step(np.array([[-1.0, 0.0], [0.0, 0.0]]))
    assert out.collisions[0, 0] == COLLISION_WALL
    np.testing.assert_allclose(sim.positions[0, 0], [0.25, 1.0])


def test_head_on_robots_are_both_blocked():
    sim = make_sim([[1.0, 1.0], [1.5, 1.0]], FAR_GOALS)
    out = sim.step(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert out.collisions[0].tolist() == [COLLISION_ROBOT, COLLISION_ROBOT]
    np.testing.assert_allclose(sim.positions[0], [[1.0, 1.0], [1.5, 1.0]])


def test_moving_into_a_standing_robot_blocks_only_the_mover():
    sim = make_sim([[1.0, 1.0], [1.45, 1.0]], FAR_GOALS)
    sim.step(np.array([[1.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(sim.positions[0, 0], [1.0, 1.0])
    # The standing robot can still move away.
    out = sim.step(np.array([[0.0, 0.0], [1.0, 0.0]]))
    assert out.collisions[0].tolist() == [COLLISION_NONE, COLLISION_NONE]


def test_crossing_paths_detected_between_steps():
    # At both step ends the robots are apart, but they pass through each other mid-step.
    sim = make_sim([[1.0, 1.0], [1.41, 1.0]], FAR_GOALS, vmax=5.0)
    out = sim.step(np.array([[4.1, 0.0], [-4.1, 0.0]]))  # would swap places in one step
    assert out.collisions[0].tolist() == [COLLISION_ROBOT, COLLISION_ROBOT]


def test_following_at_equal_speed_is_not_a_collision():
    sim = make_sim([[1.0, 1.0], [1.4, 1.0]], FAR_GOALS)  # touching
    out = sim.step(np.array([[1.0, 0.0], [1.0, 0.0]]))
    assert out.collisions[0].tolist() == [COLLISION_NONE, COLLISION_NONE]


def test_terminate_mode_ends_episode_with_penalty():
    sim = make_sim([[1.0, 1.0], [1.5, 1.0]], FAR_GOALS, collision="terminate")
    out = sim.step(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert out.terminated[0].all()
    assert sim.done[0]
    assert (out.rewards[0] < -0.4).all()


def test_absorbing_goal_parks_robot_and_rewards_once():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], [[1.15, 1.0], [9.0, 1.0]])
    out = sim.step(np.array([[1.0, 0.0], [0.0, 0.0]]))  # now 0.05 from the goal
    assert out.reached[0, 0] and out.terminated[0, 0] and not out.terminated[0, 1]
    r = RewardConfig()
    assert out.rewards[0, 0] == pytest.approx(r.progress * 0.1 - r.time_penalty + r.goal_bonus)
    out = sim.step(np.array([[1.0, 1.0], [0.0, 0.0]]))  # a parked robot ignores its action
    np.testing.assert_allclose(sim.positions[0, 0], [1.1, 1.0])
    assert out.rewards[0, 0] == 0.0 and not out.terminated[0, 0]
    assert not sim.done[0]


def test_non_absorbing_goal_needs_both_robots():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], [[1.1, 1.0], [1.0, 5.45]], absorbing_goal=False)
    out = sim.step(np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert out.reached[0].tolist() == [True, False]
    assert not out.terminated.any()
    for _ in range(3):
        out = sim.step(np.array([[0.0, 0.0], [0.0, 1.0]]))
    assert out.terminated[0].all()
    assert sim.done[0]


def test_progress_reward_and_time_penalty():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS, reward=RewardConfig(progress=2.0, time_penalty=0.05))
    d0 = np.linalg.norm(sim.goals[0] - sim.positions[0], axis=1)
    out = sim.step(np.array([[1.0, 1.0], [0.0, 0.0]]))
    d1 = np.linalg.norm(sim.goals[0] - sim.positions[0], axis=1)
    np.testing.assert_allclose(out.rewards[0], 2.0 * (d0 - d1) - 0.05)


def test_truncation_after_max_steps():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS, max_steps=3)
    for _ in range(2):
        assert not sim.step(np.zeros((2, 2))).truncated.any()
    out = sim.step(np.zeros((2, 2)))
    assert out.truncated[0].all() and not out.terminated.any()
    assert sim.done[0]


def test_nan_and_bad_shape_actions_raise():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS)
    with pytest.raises(InvalidActionError, match="robot 1"):
        sim.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(InvalidActionError, match="shape"):
        sim.step(np.zeros(3))
    np.testing.assert_allclose(sim.positions[0], [[1.0, 1.0], [1.0, 5.0]])  # nothing moved


@pytest.mark.parametrize("bounds", ["clip", "error"])
def test_a_non_finite_action_in_any_world_is_named_and_moves_no_world(bounds: str) -> None:
    sim = TwoRobotSim(GRID, SimConfig(action_bounds=bounds), num_envs=3)
    sim.reset(np.array([[1.0, 1.0], [1.0, 5.0]]), np.asarray(FAR_GOALS, float))
    before = sim.state()
    actions = np.full((3, 2, 2), 0.5)
    actions[1, 0, 1] = np.inf
    actions[2, 1, 0] = np.nan
    actions[0, 0, 0] = 2.0  # out of range, in a world before them: the non-finite action is still the error
    with pytest.raises(InvalidActionError, match=r"robot 0 in env 1 is not finite: \[0.5, inf\]"):
        sim.step(actions)
    for key, value in sim.state().items():
        np.testing.assert_array_equal(value, before[key], err_msg=key)


def test_a_non_finite_action_is_the_error_before_a_world_waiting_for_its_reset() -> None:
    sim = TwoRobotSim(GRID, SimConfig(), num_envs=2)
    sim.reset(np.array([[1.0, 1.0], [1.0, 5.0]]), np.asarray(FAR_GOALS, float))
    sim.set_map(1, GRID)
    actions = np.zeros((2, 2, 2))
    actions[0, 1, 0] = np.nan
    with pytest.raises(InvalidActionError, match="robot 1 in env 0 is not finite"):
        sim.step(actions)
    with pytest.raises(InvalidStateError, match="not reset"):
        sim.step(np.zeros((2, 2, 2)))


def test_out_of_range_actions_clip_or_raise():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS)
    sim.step(np.array([[5.0, -7.0], [0.0, 0.0]]))
    np.testing.assert_allclose(sim.positions[0, 0], [1.1, 0.9])
    strict = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS, action_bounds="error")
    with pytest.raises(InvalidActionError, match="vmax"):
        strict.step(np.array([[1.5, 0.0], [0.0, 0.0]]))


@pytest.mark.parametrize(
    ("starts", "goals", "match"),
    [
        ([[3.0, 1.0], [1.0, 5.0]], FAR_GOALS, "robot 0's start .* obstacle"),
        ([[1.0, 1.0], [0.1, 5.0]], FAR_GOALS, "robot 1's start .* outside the map"),
        ([[1.0, 1.0], [1.2, 1.2]], FAR_GOALS, "starts .* overlap"),
        ([[1.0, 1.0], [1.0, 5.0]], [[5.0, 1.0], [9.0, 1.0]], "robot 0's goal .* obstacle"),
        ([[1.0, 1.0], [1.0, 5.0]], [[9.0, 1.0], [9.1, 1.1]], "goals .* overlap"),
        ([[1.0, np.nan], [1.0, 5.0]], FAR_GOALS, "finite"),
    ],
)
def test_invalid_problems_raise(starts, goals, match):
    sim = TwoRobotSim(GRID)
    with pytest.raises(InvalidStateError, match=match):
        sim.reset(np.asarray(starts), np.asarray(goals))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(dt=0.0), "dt"), (dict(robot_size=-1.0), "robot_size"), (dict(vmax=float("nan")), "vmax"),
        (dict(max_steps=0), "max_steps"), (dict(max_steps=2.5), "max_steps"), (dict(collision="bounce"), "collision"),
        (dict(action_bounds="wrap"), "action_bounds"), (dict(margin=-0.1), "margin"), (dict(view_pixels=0), "view_pixels"),
        (dict(absorbing_goal="yes"), "absorbing_goal"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=f"^{field}:"):
        SimConfig(**kwargs)


def test_reward_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="reward.goal_bonus"):
        RewardConfig(goal_bonus=float("inf"))


# --- observations against a per-pixel brute-force renderer ----------------------------------
def brute_force_observation(grid: OccupancyGrid, cfg: SimConfig, pos: np.ndarray, goals: np.ndarray, i: int):
    p = cfg.view_pixels
    pix = cfg.view_size / p
    h = cfg.robot_size / 2
    o = 1 - i
    img = np.zeros((4, p, p), dtype=np.uint8)
    for r in range(p):
        for c in range(p):
            wx = pos[i, 0] - cfg.view_size / 2 + (c + 0.5) * pix
            wy = pos[i, 1] - cfg.view_size / 2 + (r + 0.5) * pix
            img[0, r, c] = 255 * bool(grid.occupied_at(np.array([wx, wy])))
            img[1, r, c] = 255 * (abs(wx - pos[o, 0]) <= h and abs(wy - pos[o, 1]) <= h)
            img[2, r, c] = 255 * (abs(wx - goals[i, 0]) <= h and abs(wy - goals[i, 1]) <= h)
            img[3, r, c] = 255 * (abs(wx - goals[o, 0]) <= h and abs(wy - goals[o, 1]) <= h)
    d = goals[i] - pos[i]
    n = math.hypot(*d)
    return img, np.array([d[0] / n, d[1] / n, n])


@pytest.mark.parametrize("view", [(6.0, 100), (3.0, 100)])
def test_observations_match_brute_force_renderer(view):
    cfg = SimConfig(view_size=view[0], view_pixels=view[1])
    sim = TwoRobotSim(GRID, cfg)
    model = sim.collision_model
    rng = np.random.default_rng(7)
    for scenario in ("swap", "follow"):
        for _ in range(3):
            starts, goals = sample_problem(model, narrow_passage_scenario(scenario), rng)
            # Put robots near each other sometimes so the robot channel is exercised.
            if rng.random() < 0.5:
                starts[1] = starts[0] + rng.uniform(0.45, 1.5, 2) * rng.choice([-1, 1], 2)
                if not model.state_valid(starts.reshape(1, 4))[0]:
                    continue
            sim.reset(starts, goals)
            images, goal_vec = sim.observe()
            for i in range(2):
                img, gv = brute_force_observation(GRID, cfg, starts, goals, i)
                np.testing.assert_array_equal(images[0, i], img, err_msg=f"robot {i}, starts {starts}, goals {goals}")
                np.testing.assert_allclose(goal_vec[0, i], gv, rtol=1e-6)


def test_observation_values_and_outside_map_is_obstacle():
    sim = make_sim([[0.3, 0.3], [1.0, 5.0]], FAR_GOALS)
    images, goal_vec = sim.observe()
    assert images.dtype == np.uint8 and set(np.unique(images)) <= {0, 255}
    assert (images[0, 0, 0, :40, :40] == 255).all()  # lower-left of the view is off the map
    assert goal_vec.dtype == np.float32


def test_goal_vector_is_zero_at_the_goal():
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], [[1.0, 1.0], [9.0, 1.0]])
    _, goal_vec = sim.observe()
    assert goal_vec[0, 0].tolist() == [0.0, 0.0, 0.0]
    assert not sim.active[0, 0]  # starts parked at its goal


# --- invariants over random episodes ---------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scenario=st.sampled_from(["swap", "follow"]), margin=st.sampled_from([0.0, 0.1]))
def test_random_episodes_never_enter_collision(seed, scenario, margin):
    rng = np.random.default_rng(seed)
    sim = TwoRobotSim(GRID, SimConfig(max_steps=150, margin=margin))
    model = sim.collision_model
    sim.reset(*sample_problem(model, narrow_passage_scenario(scenario), rng))
    prev = sim.positions[0].copy()
    while not sim.done[0]:
        # Biased towards the other robot so that robot-robot blocking happens often.
        toward = sim.positions[0, ::-1] - sim.positions[0]
        a = np.clip(rng.normal(0, 0.7, (2, 2)) + 0.5 * toward, -1, 1)
        out = sim.step(a)
        q = sim.positions[0]
        assert model.state_valid(q.reshape(1, 4))[0], q
        assert model.joint_motion_valid(prev.reshape(1, 4), q.reshape(1, 4))[0], (prev, q)
        moved = np.abs(q - prev).max(axis=1) > 0
        assert not (moved & (out.collisions[0] != 0)).any()
        assert np.abs(q - prev).max() <= sim.config.step_length + 1e-12
        prev = q.copy()


def test_batch_equals_independent_worlds():
    rng = np.random.default_rng(3)
    n = 5
    model = TwoRobotSim(GRID).collision_model
    problems = [sample_problem(model, narrow_passage_scenario("swap"), rng) for _ in range(n)]
    batch = TwoRobotSim(GRID, SimConfig(max_steps=60), num_envs=n)
    batch.reset(np.stack([p[0] for p in problems]), np.stack([p[1] for p in problems]))
    singles = []
    for s, g in problems:
        sim = TwoRobotSim(GRID, SimConfig(max_steps=60))
        sim.reset(s, g)
        singles.append(sim)
    for _ in range(60):
        a = rng.uniform(-1, 1, (n, 2, 2))
        out = batch.step(a)
        imgs, gv = batch.observe()
        for k, sim in enumerate(singles):
            o = sim.step(a[k])
            np.testing.assert_array_equal(batch.positions[k], sim.positions[0])
            np.testing.assert_array_equal(out.rewards[k], o.rewards[0])
            np.testing.assert_array_equal(out.collisions[k], o.collisions[0])
            np.testing.assert_array_equal(imgs[k], sim.observe()[0][0])


def test_partial_reset_touches_only_selected_world():
    model = TwoRobotSim(GRID).collision_model
    rng = np.random.default_rng(0)
    (s0, g0), (s1, g1) = (sample_problem(model, narrow_passage_scenario("swap"), rng) for _ in range(2))
    sim = TwoRobotSim(GRID, num_envs=2)
    sim.reset(np.stack([s0, s0]), np.stack([g0, g0]))
    sim.step(np.full((2, 2, 2), 0.5))
    before = sim.positions[0].copy()
    sim.reset(s1, g1, env_index=1)
    np.testing.assert_array_equal(sim.positions[0], before)
    np.testing.assert_array_equal(sim.positions[1], s1)
    assert sim.steps.tolist() == [1, 0]


# --- view resolution (issue 17, item 1) -------------------------------------------------------
def random_view_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` joint states and goals anywhere around the map (validity is irrelevant to rendering):
    the other robot and the goals often close to the robot, a third on the 3 cm lattice where
    footprint edges fall exactly on pixel centres."""
    pos = rng.uniform([-1.0, -1.0], [11.0, 8.0], size=(n, 2, 2))
    goals = rng.uniform([-1.0, -1.0], [11.0, 8.0], size=(n, 2, 2))
    pos[::2, 1] = pos[::2, 0] + rng.uniform(-1.0, 1.0, (len(pos[::2]), 2))
    goals[1::3, 0] = pos[1::3, 0] + rng.uniform(-0.6, 0.6, (len(pos[1::3]), 2))
    goals[2::3, 1] = pos[2::3, 0] + rng.uniform(-0.6, 0.6, (len(pos[2::3]), 2))
    lattice = rng.random(n) < 1 / 3
    pos[lattice] = np.round(pos[lattice] / 0.03) * 0.03
    goals[lattice] = np.round(goals[lattice] / 0.03) * 0.03
    return pos, goals


def render(pos: np.ndarray, goals: np.ndarray, view_pixels: int, view_size: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    sim = TwoRobotSim(GRID, SimConfig(view_pixels=view_pixels, view_size=view_size), num_envs=len(pos))
    sim.positions[:] = pos
    sim.goals[:] = goals
    return sim.observe()


def test_area_average_view_definition():
    fine = np.zeros((4, 100, 100), np.uint8)
    fine[0, :2, :1] = 255  # 2 of the 4 fine pixels of coarse (0, 0) at 50, 2 of 16 at 25
    fine[1, :4, :2] = 255  # 8 of 16
    fine[2, :4, :4] = 255  # all 16
    fine[3, 4, 4] = 255  # 1 of 16, in coarse (1, 1)
    half, quarter = area_average_view(fine, 50), area_average_view(fine, 25)
    assert half.shape == (4, 50, 50) and quarter.shape == (4, 25, 25) and quarter.dtype == np.uint8
    assert half[0, 0, 0] == 128 and half[1, 0, 0] == 255 and half[1, 1, 0] == 255  # (255 * 2 + 2) // 4
    assert quarter[0, 0, 0] == (255 * 2 + 8) // 16 == 32 and quarter[1, 0, 0] == 128
    assert quarter[2, 0, 0] == 255 and quarter[3, 1, 1] == 16 and quarter[3, 0, 0] == 0
    assert np.array_equal(area_average_view(fine, 100), fine)
    k = np.arange(17)  # the count is recovered from the value
    assert np.array_equal(np.round(((255 * k + 8) // 16) * 16 / 255), k)


@pytest.mark.parametrize("view_pixels", [50, 25])
def test_direct_coarse_view_equals_the_area_average_of_the_fine_one(view_pixels):
    rng = np.random.default_rng(17)
    for view_size in (6.0, 4.2):
        pos, goals = random_view_states(rng, 1500)
        fine, fine_goal = render(pos, goals, 100, view_size)
        coarse, coarse_goal = render(pos, goals, view_pixels, view_size)
        assert coarse.shape == (1500, 2, 4, view_pixels, view_pixels) and coarse.dtype == np.uint8
        np.testing.assert_array_equal(coarse, area_average_view(fine, view_pixels))
        np.testing.assert_array_equal(coarse_goal, fine_goal)
    # the states exercise partial pixels in every channel
    for ch in range(4):
        part = coarse[:, :, ch]
        assert ((part > 0) & (part < 255)).any(), ch


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.5, 11.5), min_size=8, max_size=8), st.sampled_from([50, 25]))
def test_direct_coarse_view_equals_the_area_average_anywhere(xs, view_pixels):
    q = np.array(xs).reshape(1, 4, 2)
    pos, goals = q[:, :2], q[:, 2:]
    np.testing.assert_array_equal(render(pos, goals, view_pixels)[0], area_average_view(render(pos, goals, 100)[0], view_pixels))


# sha256 of observe()'s images for these states, computed with the renderer of before issue 17 (binary 100 x 100 only)
PINNED_POSITIONS = [[[4.3, 3.45], [5.1, 3.62]], [[0.25, 0.3], [1.0, 5.0]], [[7.77, 2.01], [6.9, 2.6]]]
PINNED_GOALS = [[[8.5, 3.5], [4.6, 3.1]], [[9.0, 6.0], [0.6, 0.9]], [[1.5, 3.4], [8.1, 2.2]]]
PINNED_SHA256 = "62ac08f1f9a29837fed8b3e759d704a26b531a359098fec952b89d9c54369116"


def test_default_view_is_unchanged_against_a_pinned_checksum():
    import hashlib

    assert SimConfig().view_pixels == 100
    images, _ = render(np.array(PINNED_POSITIONS), np.array(PINNED_GOALS), 100)
    assert hashlib.sha256(images.tobytes()).hexdigest() == PINNED_SHA256
    assert set(np.unique(images)) == {0, 255}


@pytest.mark.parametrize("bad", [0, 1, 10, 20, 37, 64, 75, 200, 100.0, 25.0, True, "25", None])
def test_view_pixels_other_than_100_50_25_are_refused(bad):
    with pytest.raises(ConfigError, match="^view_pixels:"):
        SimConfig(view_pixels=bad)
    with pytest.raises(ConfigError, match="^view_pixels:"):
        area_average_view(np.zeros((100, 100), np.uint8), bad)


def test_view_pixels_choices_and_buffer_shape():
    assert VIEW_PIXELS == (100, 50, 25)
    for p in VIEW_PIXELS:
        assert SimConfig(view_pixels=p).view_pixels == p
        assert SimConfig(view_pixels=np.int64(p)).view_pixels == p
    sim = make_sim([[1.0, 1.0], [1.0, 5.0]], FAR_GOALS, view_pixels=25)
    with pytest.raises(ValueError, match="view_pixels=25"):
        sim.observe(np.empty((1, 2, 4, 100, 100), np.uint8))
    images, _ = sim.observe(np.empty((1, 2, 4, 25, 25), np.uint8))
    assert images.shape == (1, 2, 4, 25, 25)


def test_the_team_time_penalty_charges_each_robot_parked_or_not_for_the_other_still_on_its_way() -> None:
    starts = np.array([[1.0, 1.0], [1.0, 5.0]])
    goals = np.array([[1.14, 1.0], [9.0, 1.0]])  # robot 0 arrives on the first step, robot 1 is far from its goal
    plain, team = (TwoRobotSim(GRID, SimConfig(reward=RewardConfig(team_time_penalty=w))) for w in (0.0, 0.25))
    for sim in (plain, team):
        sim.reset(starts, goals)
    move = np.array([[0.5, 0.0], [0.5, 0.0]])
    first = [sim.step(move).rewards[0] for sim in (plain, team)]
    np.testing.assert_allclose(first[1], first[0] - 0.25)  # both on their way before this step: both pay
    assert not plain.active[0, 0] and plain.active[0, 1]
    second = [sim.step(move).rewards[0] for sim in (plain, team)]
    assert second[0][0] == 0.0 and second[1][0] == -0.25  # parked: only the team term, for robot 1 on its way
    np.testing.assert_allclose(second[1][1], second[0][1])  # robot 0 no longer on its way: robot 1 pays nothing more
