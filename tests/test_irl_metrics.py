"""Reward-validation metrics: EPIC invariances, Spearman, the permutation test, and irl-eval."""

from __future__ import annotations

import numpy as np
import pytest

from narrowpass.irl.metrics import epic_distance, permutation_test, spearman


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
    assert "| true reward -c* | 1.000 | " in text and "random network" in text and "r.pt (importance)" in text
