"""Validation of a learned reward against the expert's known cost (docs/irl.md).

Every metric takes per-trajectory or per-transition rewards, so the learned reward, a random
network and the true reward ``-c*`` are compared on exactly the same data:

* :func:`spearman` - rank correlation of returns with ``-c*`` (pooled, and mean per problem);
* :func:`epic_distance` - EPIC pseudometric (Gleave et al. 2021) between two transition rewards:
  both are canonicalized, ``C(R)(s, s') = R(s, s') + E[R(s', S')] - E[R(s, S')] - E[R(S, S')]``
  (undiscounted, ``S, S'`` independent draws from the coverage distribution), then
  ``D = sqrt((1 - rho) / 2)`` with ``rho`` the Pearson correlation over coverage transitions.
  Coverage: the transitions of the held-out proposal samples (all feasible); the expectations
  use next states drawn from those transitions' successors, so canonicalization evaluates
  rewards on pairs ``(s, S')`` that need not be feasible, as in EPIC's definition;
* :func:`dard_distance` - DARD (Wulfe et al. 2022), EPIC's dynamics-aware variant: the
  expectations of the canonicalization run over *feasible* transitions only,
  ``C(R)(s, s') = R(s, s') + E[R(s', S'')] - E[R(s, S')] - E[R(S', S'')]`` with ``S' ~ T(s, A)``
  and ``S'' ~ T(s', A)`` independent, ``A`` a random action (undiscounted, as the IRL model's
  returns), then the same Pearson distance. A reward is then asked only about transitions the
  robots can make or nearly (``S' -> S''`` spans two steps), never about a jump across the map
  or into a wall, where a learned network and ``-c*`` may differ arbitrarily without it
  mattering to any policy. Potential-based shaping cancels exactly, as in EPIC;
* :func:`permutation_test` - one-sided p-value that held-out demonstrations score higher than the
  samples of their own problems (labels permuted within each problem).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import spearmanr

from narrowpass.experts.cost import ExpertCost
from narrowpass.world.geometry import CollisionModel

if TYPE_CHECKING:
    from collections.abc import Callable


def true_returns(positions: np.ndarray, goals: np.ndarray, model: CollisionModel, cost: ExpertCost,
                 goal_tolerance: float) -> np.ndarray:
    """``-c*`` of trajectories ``positions (P, ..., T + 1, 2, 2)`` of problems with ``goals (P, 2, 2)``,
    each up to the step where both robots are at their goals (the absorbing goal, where the fixed
    horizon's padding costs nothing): the expert's own cost of its executed trajectory."""
    goals = np.asarray(goals, dtype=np.float64).reshape(len(positions), *([1] * (positions.ndim - 4)), 1, 2, 2)
    both = (np.linalg.norm(positions - goals, axis=-1) <= goal_tolerance).all(axis=-1)  # (P, ..., T + 1)
    end = np.where(both.any(axis=-1), both.argmax(axis=-1), positions.shape[-3] - 1)
    flat, flat_end = positions.reshape(-1, *positions.shape[-3:]), end.reshape(-1)
    out = np.array([-cost.trajectory_cost(model, p[: e + 1].reshape(-1, 4)) for p, e in zip(flat, flat_end)])
    return out.reshape(positions.shape[:-3])


def spearman(returns: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Rank correlation of ``returns (P, J)`` with ``truth (P, J)``: pooled and mean per problem."""
    per = [spearmanr(returns[p], truth[p]).statistic for p in range(len(returns))]
    return {"pooled": float(spearmanr(returns.ravel(), truth.ravel()).statistic), "per_problem": float(np.nanmean(per))}


def epic_distance(reward_a: Callable[[np.ndarray, np.ndarray], np.ndarray],
                  reward_b: Callable[[np.ndarray, np.ndarray], np.ndarray], states: np.ndarray, next_states: np.ndarray,
                  rng: np.random.Generator, n_canonical: int = 64) -> float:
    """EPIC distance between transition rewards ``reward_x(s (N, ...), s' (N, ...)) -> (N,)``.

    ``states``/``next_states`` (N, ...) are the coverage transitions; the expectations of the
    canonicalization use ``n_canonical`` next states drawn from ``next_states``.
    """
    n = len(states)
    idx = rng.integers(0, n, size=n_canonical)
    s_prime = next_states[idx]
    s_any = states[rng.integers(0, n, size=n_canonical)]

    def canonical(reward: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        def mean_over(src: np.ndarray) -> np.ndarray:
            # E_{S'}[R(src, S')] for every src
            rep_s = np.repeat(src, n_canonical, axis=0)
            rep_t = np.tile(s_prime, (len(src),) + (1,) * (s_prime.ndim - 1))
            return reward(rep_s, rep_t).reshape(len(src), n_canonical).mean(axis=1)

        r = reward(states, next_states)
        rep_s = np.repeat(s_any, n_canonical, axis=0)
        rep_t = np.tile(s_prime, (n_canonical,) + (1,) * (s_prime.ndim - 1))
        const = reward(rep_s, rep_t).mean()
        return r + mean_over(next_states) - mean_over(states) - const

    ca, cb = canonical(reward_a), canonical(reward_b)
    rho = float(np.corrcoef(ca, cb)[0, 1])
    return float(np.sqrt(max(0.0, (1.0 - rho) / 2.0)))


def dard_distance(reward_a: Callable[[np.ndarray, np.ndarray], np.ndarray],
                  reward_b: Callable[[np.ndarray, np.ndarray], np.ndarray], states: np.ndarray, next_states: np.ndarray,
                  successors: Callable[[np.ndarray, np.random.Generator], np.ndarray], rng: np.random.Generator,
                  n_successors: int = 8) -> float:
    """DARD distance between transition rewards ``reward_x(s (N, ...), s' (N, ...)) -> (N,)``.

    ``states``/``next_states`` (N, ...) are the coverage transitions; ``successors(x (M, ...), rng)``
    draws one feasible next state of each ``x`` under a random action (the transition model ``T``).
    Each expectation uses ``n_successors`` draws of ``S'`` and of ``S''`` per transition (all
    ``n_successors**2`` pairs for the last term). The successors are drawn once and shared by both
    rewards, so both are canonicalized on the same transitions.
    """
    n, k = len(states), int(n_successors)
    if n < 2 or k < 1:
        raise ValueError(f"dard_distance needs at least 2 transitions and 1 successor, got {n} and {k}")
    s1 = successors(np.repeat(states, k, axis=0), rng).reshape(n, k, *states.shape[1:])  # S' ~ T(s, .)
    s2 = successors(np.repeat(next_states, k, axis=0), rng).reshape(n, k, *states.shape[1:])  # S'' ~ T(s', .)
    flat = lambda x: x.reshape(-1, *states.shape[1:])  # noqa: E731
    pair_a = flat(np.repeat(s1, k, axis=1))  # S'_i paired with every S''_j: (n k k, ...)
    pair_b = flat(np.tile(s2, (1, k) + (1,) * (s2.ndim - 2)))

    def canonical(reward: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        r = reward(states, next_states)
        ahead = reward(np.repeat(next_states, k, axis=0), flat(s2)).reshape(n, k).mean(axis=1)
        here = reward(np.repeat(states, k, axis=0), flat(s1)).reshape(n, k).mean(axis=1)
        between = reward(pair_a, pair_b).reshape(n, k * k).mean(axis=1)
        return r + ahead - here - between

    ca, cb = canonical(reward_a), canonical(reward_b)
    rho = float(np.corrcoef(ca, cb)[0, 1])
    return float(np.sqrt(max(0.0, (1.0 - rho) / 2.0)))


def permutation_test(demo_returns: np.ndarray, sample_returns: np.ndarray, rng: np.random.Generator,
                     n_permutations: int = 2000) -> tuple[float, float]:
    """``(statistic, p-value)``: mean over problems of ``R(demo) - mean_j R(sample_j)``, and the
    one-sided p-value of a statistic at least as large when the demo's label is given to a random
    trajectory of its own problem."""
    all_r = np.concatenate([demo_returns[:, None], sample_returns], axis=1)  # (P, J + 1), demo first
    stat = float(np.mean(all_r[:, 0] - all_r[:, 1:].mean(axis=1)))
    j1 = all_r.shape[1]
    count = 0
    for _ in range(n_permutations):
        pick = rng.integers(0, j1, size=len(all_r))
        chosen = all_r[np.arange(len(all_r)), pick]
        rest = (all_r.sum(axis=1) - chosen) / (j1 - 1)
        count += np.mean(chosen - rest) >= stat - 1e-12
    return stat, (count + 1) / (n_permutations + 1)
