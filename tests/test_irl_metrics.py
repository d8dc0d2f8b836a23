"""Reward-validation metrics: EPIC invariances, Spearman, the permutation test, and irl-eval."""

from __future__ import annotations

import numpy as np
import pytest

from narrowpass.irl.metrics import dard_distance, epic_distance, permutation_test, spearman


def _transitions(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 3))
    return s, s + 0.1 * rng.normal(size=(n, 3))


def base_reward(s, t):
    return np.sin(t[:, 0]) - t[:, 1] ** 2 + 0.5 * (t - s)[:, 2]


def test_epic_is_zero_for_scaled_and_shaped_rewards_and_large_otherwise():
    s, t = _transitions()

    def phi(x):
        return 3.0 * x[:, 0] - x[:, 2] ** 3

    def shaped(a, b):  # positive scaling plus potential shaping (undiscounted): the same preferences
        return 2.5 * base_reward(a, b) + phi(b) - phi(a) + 7.0

    rng = np.random.default_rng(1)
    assert epic_distance(base_reward, base_reward, s, t, rng) == pytest.approx(0.0, abs=1e-6)
    assert epic_distance(base_reward, shaped, s, t, np.random.default_rng(1)) == pytest.approx(0.0, abs=1e-6)
    negated = epic_distance(base_reward, lambda a, b: -base_reward(a, b), s, t, np.random.default_rng(1))
    assert negated == pytest.approx(1.0, abs=1e-6)
    unrelated = epic_distance(base_reward, lambda a, b: np.cos(3 * b[:, 1]), s, t, np.random.default_rng(1))
    assert 0.5 < unrelated < 0.9


def test_dard_equals_the_exact_canonicalization_on_an_enumerated_chain():
    """A 12-state chain with moves {-1, 0, +1} (clipped at the ends) and a random reward table:
    with successors that enumerate the three moves in turn, DARD's expectations are exact, so it
    equals the Pearson distance of the canonicalization computed by brute force."""
    rng = np.random.default_rng(3)
    n_states, moves = 12, np.array([-1, 0, 1])
    table_a, table_b = rng.normal(size=(n_states, n_states)), rng.normal(size=(n_states, n_states))
    ra = lambda s, t: table_a[s[:, 0], t[:, 0]]  # noqa: E731
    rb = lambda s, t: table_b[s[:, 0], t[:, 0]]  # noqa: E731

    def enumerate_moves(x, _rng):  # row r of the repeated block takes move r mod 3
        return np.clip(x + moves[np.arange(len(x)) % 3][:, None], 0, n_states - 1)

    s = rng.integers(0, n_states, size=(40, 1))
    t = np.clip(s + rng.choice(moves, size=(40, 1)), 0, n_states - 1)

    def exact(table):
        succ = lambda x: np.clip(x + moves, 0, n_states - 1)  # noqa: E731
        out = []
        for a, b in zip(s[:, 0], t[:, 0]):
            ahead = table[b, succ(b)].mean()
            here = table[a, succ(a)].mean()
            between = table[np.repeat(succ(a), 3), np.tile(succ(b), 3)].mean()
            out.append(table[a, b] + ahead - here - between)
        return np.array(out)

    rho = np.corrcoef(exact(table_a), exact(table_b))[0, 1]
    assert dard_distance(ra, rb, s, t, enumerate_moves, rng, n_successors=3) == pytest.approx(np.sqrt((1 - rho) / 2))


def test_dard_is_zero_for_scaled_and_shaped_rewards_and_large_otherwise():
    s, t = _transitions()

    def phi(x):
        return 3.0 * x[:, 0] - x[:, 2] ** 3

    def successors(x, rng):  # a random small step, like a robot's move
        return x + rng.uniform(-0.1, 0.1, size=x.shape)

    def shaped(a, b):
        return 2.5 * base_reward(a, b) + phi(b) - phi(a) + 7.0

    d = lambda other, seed=1: dard_distance(base_reward, other, s, t, successors, np.random.default_rng(seed))  # noqa: E731
    assert d(base_reward) == pytest.approx(0.0, abs=1e-6)
    assert d(shaped) == pytest.approx(0.0, abs=1e-6)
    assert d(lambda a, b: -base_reward(a, b)) == pytest.approx(1.0, abs=1e-6)
    assert 0.3 < d(lambda a, b: np.cos(3 * b[:, 1])) < 0.9
    with pytest.raises(ValueError, match="at least 2 transitions"):
        dard_distance(base_reward, base_reward, s[:1], t[:1], successors, np.random.default_rng(0))


def test_spearman_pooled_and_per_problem():
    truth = np.array([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])
    out = spearman(np.array([[3.0, 2.0, 1.0], [4.0, 5.0, 6.0]]), truth)
    assert out["per_problem"] == pytest.approx(0.0)  # rho = -1 on the first problem, +1 on the second
    # Pooled: ranks (3, 2, 1, 4, 5, 6) against (1, 2, 3, 4, 5, 6), d = (2, 0, -2, 0, 0, 0), sum d^2 = 8,
    # n = 6: rho = 1 - 6 * 8 / (6 * (36 - 1)) = 27/35.
    assert out["pooled"] == pytest.approx(1 - 6 * 8 / (6 * 35)) and out["pooled"] == pytest.approx(27 / 35)


@pytest.mark.filterwarnings("ignore:An input array is constant")
def test_spearman_with_ties_uses_average_ranks():
    # Ties take the mean of their ranks and rho is Pearson's r of the ranks (scipy's definition; the
    # 1 - 6 sum d^2 / (n (n^2 - 1)) shortcut would give 0.95 here): ranks (1, 2.5, 2.5, 4) against
    # (1, 2, 3, 4), centred (-1.5, 0, 0, 1.5) and (-1.5, -0.5, 0.5, 1.5): r = 4.5 / sqrt(4.5 * 5) = 3 / sqrt(10).
    out = spearman(np.array([[1.0, 2.0, 2.0, 3.0]]), np.array([[10.0, 20.0, 30.0, 40.0]]))
    assert out["pooled"] == pytest.approx(3 / np.sqrt(10)) and out["per_problem"] == pytest.approx(3 / np.sqrt(10))
    # a problem whose returns are all equal has no rank correlation: left out of the per-problem mean
    out = spearman(np.array([[1.0, 1.0, 1.0], [1.0, 2.0, 3.0]]), np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]))
    assert out["per_problem"] == pytest.approx(-1.0)


def test_permutation_test():
    rng = np.random.default_rng(0)
    samples = rng.normal(size=(20, 16))
    stat, p = permutation_test(samples.mean(axis=1) + 3.0, samples, np.random.default_rng(1))
    assert stat > 2.5 and p < 0.001
    ps = [permutation_test(rng.normal(size=20), rng.normal(size=(20, 16)), np.random.default_rng(k), 500)[1]
          for k in range(30)]
    assert 0.2 < np.mean(ps) < 0.8  # p-values of exchangeable data are spread out


@pytest.mark.slow
def test_cli_irl_eval(tmp_path, capsys):
    pytest.importorskip("torch")
    from narrowpass.cli import main

    demos = tmp_path / "d.h5"
    assert main(["demos", "--n", "3", "--chunk", "3", "--candidates", "2", "--time", "1", "--out", str(demos)]) == 0
    r = tmp_path / "r.pt"
    assert main(["irl", "--demos", str(demos), "--out", str(r), "--samples", "4", "--paths", "1", "--iterations", "2",
                 "--holdout", "0.34"]) == 0
    capsys.readouterr()
    assert main(["irl-eval", "--demos", str(demos), "--rewards", str(r)]) == 0
    text = capsys.readouterr().out
    assert "| true reward -c* | 1.000 | 1.000 | 0.000 | 0.000 |" in text and "random network" in text
    assert "r.pt (importance)" in text and "DARD to true" in text and "1 held-out problems x" in text
    fresh = tmp_path / "fresh.h5"
    assert main(["demos", "--n", "2", "--chunk", "2", "--candidates", "2", "--time", "1", "--seed", "7",
                 "--out", str(fresh)]) == 0
    capsys.readouterr()
    assert main(["irl-eval", "--demos", str(fresh), "--all-problems", "--rewards", str(r)]) == 0
    assert "2 held-out problems (all) x" in capsys.readouterr().out
    # a map whose crossings outlast the reward's horizon: a readable refusal, and --horizon to fit them
    assert main(["irl-eval", "--demos", str(fresh), "--all-problems", "--rewards", str(r), "--horizon", "50"]) == 1
    assert "--horizon: episode 0: its demonstration has" in capsys.readouterr().err
    assert main(["irl-eval", "--demos", str(fresh), "--all-problems", "--rewards", str(r), "--horizon", "400"]) == 0
    assert "2 held-out problems (all) x" in capsys.readouterr().out
    assert main(["irl-eval", "--demos", str(demos), "--all-problems", "--rewards", str(r)]) == 1
    assert "a dataset the rewards were trained on" in capsys.readouterr().err


def test_dards_transition_model_is_the_simulators_step():
    """On states reached by random play (robots near walls, each other, parked), the successors
    are where the simulator puts the robots for the same velocities."""
    from narrowpass.irl.evaluate import random_successors
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.world.actions import ActionSet
    from narrowpass.world.sim import SimConfig, TwoRobotSim

    n = 200
    env = RobotSlotVecEnv(scenario=("swap", "follow"), config=SimConfig(), num_worlds=n, seed=3)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(60):
        env.step(rng.uniform(-1, 1, size=(2 * n, 2)).astype(np.float32))
    sim = env.sim
    pos, goals = sim.positions.copy(), sim.goals.copy()
    y = random_successors(sim.collision_model, sim.config)(np.concatenate([pos, goals], axis=1), np.random.default_rng(5))
    draws = np.random.default_rng(5).integers(0, 25, size=(n, 2))  # the same stream: one draw per robot
    reference = TwoRobotSim(sim.grid, SimConfig(), num_envs=n)
    for w in range(n):
        reference.reset(pos[w], goals[w], env_index=w)
    reference.step(ActionSet(5).velocities[draws] * sim.config.vmax)
    np.testing.assert_allclose(y[:, :2], reference.positions, atol=1e-12)
    assert np.array_equal(y[:, 2:], goals)
    moved = np.linalg.norm(y[:, :2] - pos, axis=-1) > 0
    blocked_one = (moved.sum(axis=1) == 1) & (np.linalg.norm(pos - goals, axis=-1) > sim.config.goal_tolerance).all(axis=1)
    assert blocked_one.any()  # a robot blocked alone while the other moves: the simulator's rule, not "both stay"
