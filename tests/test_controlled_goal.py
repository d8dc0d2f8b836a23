"""A robot kept controlled at its goal (``MaskedPolicyConfig.parked_at_goal=False``): the learner's
worlds, the policy planner and the refusals. Parked (the default) is every earlier checkpoint's."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.maps.grid import OccupancyGrid  # noqa: E402
from narrowpass.pipelines.policy_planner import PolicyPlanner  # noqa: E402
from narrowpass.planning.space import PlanningProblem  # noqa: E402
from narrowpass.rl.config import FastPPOConfig, MapMix, MaskedPolicyConfig  # noqa: E402
from narrowpass.rl.fast_ppo import make_training_env  # noqa: E402
from narrowpass.rl.map_mix import MapMixVecEnv  # noqa: E402
from narrowpass.rl.masked_policy import MaskedPolicy, load_masked_policy, save_masked_policy  # noqa: E402
from narrowpass.world.sim import SimConfig  # noqa: E402


def test_the_option_is_checked_and_old_checkpoints_are_parked(tmp_path):
    with pytest.raises(ConfigError, match="parked_at_goal"):
        MaskedPolicyConfig(parked_at_goal=0)
    shipped, _ = load_masked_policy("src/narrowpass/data/policy.pt")
    assert shipped.config.parked_at_goal is True  # written before the option: the default
    path = tmp_path / "controlled.pt"
    save_masked_policy(path, MaskedPolicy(MaskedPolicyConfig(parked_at_goal=False)), {})
    assert load_masked_policy(path)[0].config.parked_at_goal is False


def test_only_the_hand_reward_trains_robots_controlled_at_their_goals(tmp_path):
    from narrowpass.rl.fast_ppo import make_training_env

    config = FastPPOConfig(reward="true", policy=MaskedPolicyConfig(parked_at_goal=False), num_worlds=2)
    with pytest.raises(ConfigError, match="parked_at_goal.*each arrival"):
        make_training_env(config, None)


def _arrive_and_leave(parked: bool) -> tuple[np.ndarray, np.ndarray, bool]:
    """One world whose robot 0 starts on its goal: it is told to move right for 3 steps. Returns
    robot 0's positions, the live flags of its slot and whether the world ended."""
    mix = MapMix(seeds=(3, 4), reference_fraction=0.0, episodes_per_map=1, families=("walls",))
    env = MapMixVecEnv(mix, SimConfig(view_pixels=25, max_steps=50, absorbing_goal=parked), num_worlds=1, seed=0)
    env.reset()
    env.sim.goals[0, 0] = env.sim.positions[0, 0]
    env.sim.active[0, 0] = not parked  # as a reset onto the goal leaves it
    xs, live, done = [env.sim.positions[0, 0].copy()], [], False
    for _ in range(3):
        live.append(env.live[0])
        _, _, dones, _ = env.step(np.array([[1.0, 0.0], [0.0, 0.0]], np.float32))
        xs.append(env.sim.positions[0, 0].copy())
        done = done or bool(dones[0])
    return np.array(xs), np.array(live), done


def test_a_robot_controlled_at_its_goal_can_leave_it_and_a_parked_one_cannot():
    xs, live, done = _arrive_and_leave(parked=True)
    assert np.allclose(xs, xs[0]) and not live.any()
    xs, live, done = _arrive_and_leave(parked=False)
    assert xs[-1, 0] > xs[0, 0] + 0.05 and live.all() and not done  # one robot at its goal ends nothing


class RightPolicy:
    """The controller with every decision replaced by the move straight right (where the mask allows it)."""

    def __init__(self, inner):
        self._inner = inner
        self._right = int(np.argmax(inner.velocities[:, 0] - np.abs(inner.velocities[:, 1])))

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __call__(self, images, goal, mask, rng):
        return np.where(mask[..., self._right], self._right, int(np.flatnonzero((self._inner.velocities == 0).all(1))[0]))


@pytest.mark.parametrize("parked", [True, False])
def test_the_policy_planner_runs_the_policy_as_it_was_trained(tmp_path, parked):
    path = tmp_path / "p.pt"
    save_masked_policy(path, MaskedPolicy(MaskedPolicyConfig(parked_at_goal=parked)), {})
    planner = PolicyPlanner(checkpoint=str(path), max_steps=5)
    planner.masked = RightPolicy(planner.masked)
    grid = OccupancyGrid(np.zeros((40, 80), bool), 0.1)
    problem = PlanningProblem(grid, np.array([[2.0, 2.0], [6.0, 2.0]]), np.array([[2.0, 2.0], [7.0, 2.0]]))
    result = planner.solve(problem, 10.0, seed=0)
    moved = np.abs(result.path[:, 0] - 2.0).max()
    assert (moved == 0.0) == parked  # robot 0 starts on its goal: parked it stays, controlled it drives off


def test_the_team_time_penalty_reaches_the_training_worlds_and_only_with_the_hand_reward():
    _, base, _ = make_training_env(FastPPOConfig(num_worlds=2, team_time_penalty=0.02), None)
    assert base.sim.config.reward.team_time_penalty == 0.02
    with pytest.raises(ConfigError, match="team_time_penalty"):
        make_training_env(FastPPOConfig(num_worlds=2, team_time_penalty=0.02, reward="true"), None)
    with pytest.raises(ConfigError, match="team_time_penalty"):
        FastPPOConfig(team_time_penalty=-1.0)
