"""The validation table of docs/irl.md: learned rewards, a random network and the true reward,
evaluated on the same held-out problems (their demonstrations and proposal samples)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import combine_pvalues

from narrowpass.core.errors import ConfigError
from narrowpass.experts.cost import ExpertCost
from narrowpass.irl.features import FEATURE_NAMES
from narrowpass.irl.loss import irl_loss, loss_inputs, returns_loss, step_rewards, trajectory_reward
from narrowpass.irl.metrics import dard_distance, epic_distance, permutation_test, spearman, true_returns
from narrowpass.world.actions import ActionSet
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_families import map_group
from narrowpass.world.sim import SimConfig, arrival_and_time_terms

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

    import torch

    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.irl.samples import ProblemSet


def _pack(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Transition endpoints as ``(N, 4, 2)``: both positions, then both goals."""
    return np.concatenate([positions, np.broadcast_to(goals, positions.shape)], axis=1)


def net_transition_reward(net: torch.nn.Module, model: CollisionModel, config: SimConfig,
                          safety_radius: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``(s, s') -> sum_i g(f_i(s'))`` for packed states (features of the step ``s -> s'``)."""
    def reward(s: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        return step_rewards(net, model, config, safety_radius, s[:, :2], s_next[:, :2], s[:, 2:]).sum(axis=1)

    return reward


def true_reward_network(cost: ExpertCost, config: SimConfig, beta: float, shaping: float = 0.0,
                        safety_radius: float = 0.6) -> torch.nn.Module:
    """``-beta c*`` written as a reward network over the per-robot features (length = speed x
    step, the clearance hinge, half the proximity penalty), plus ``shaping`` times the
    ``goal_progress`` feature.

    ``goal_progress`` is ``(d(s) - d(s')) / step``: a potential-based shaping term (Ng et al.
    1999). With ``shaping != 0`` the return of a trajectory moves by ``shaping`` x (start-to-goal
    distance minus its final distance to the goal) / step: almost a constant per problem, as
    trajectories that arrive end within the goal tolerance. So every demonstration keeps almost
    the same likelihood, every problem almost the same ranking of its trajectories, and the EPIC
    distance stays 0 (EPIC is invariant to shaping), while returns of *different* problems move
    apart. No IRL estimator can tell the two apart, which is why Spearman correlations are
    reported per problem as well as pooled.

    The proximity feature is normalized by the features' ``safety_radius``; it carries the
    expert's proximity penalty only when that equals ``cost.proximity_radius``.
    """
    import torch

    if abs(safety_radius - cost.proximity_radius) > 1e-12:
        raise ValueError(f"the features' safety radius {safety_radius} differs from the expert's proximity radius "
                         f"{cost.proximity_radius}: the proximity feature cannot carry the expert's penalty")

    i_progress, i_clear, i_prox, i_speed = (FEATURE_NAMES.index(n) for n in
                                            ("goal_progress", "clearance", "proximity_potential", "speed"))

    class TrueReward(torch.nn.Module):
        def forward(self, f: torch.Tensor) -> torch.Tensor:
            length = f[..., i_speed] * config.step_length
            clear = cost.w_clearance * torch.clamp(cost.clearance_margin - f[..., i_clear], min=0.0) ** 2
            prox = 0.5 * cost.w_proximity * cost.proximity_radius**2 * f[..., i_prox]
            return -beta * (length + clear + prox) + shaping * f[..., i_progress]

    return TrueReward().eval()


def random_successors(model: CollisionModel, config: SimConfig,
                      levels: int = 5) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
    """DARD's transition model on packed states ``(M, 4, 2)`` (both positions, both goals), the
    simulator's rule (:mod:`narrowpass.world.sim`): each robot not yet at its goal takes a uniformly drawn
    velocity of the fast learner's action set (``levels`` speeds per axis, one step of ``vmax dt``);
    a robot whose straight move would hit an obstacle or the wall stays (the other still moves);
    then, if the two synchronized moves would bring the robots into contact, every robot that tried
    to move stays. A robot at its goal stays (the absorbing goal). Goals are kept."""
    velocities = ActionSet(levels).velocities * config.step_length

    def successors(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        pos, goals = x[:, :2], x[:, 2:]
        step = velocities[rng.integers(0, len(velocities), size=pos.shape[:2])]  # (M, 2, 2)
        parked = np.linalg.norm(pos - goals, axis=-1) <= config.goal_tolerance
        step = np.where(parked[..., None], 0.0, step)
        moved = pos + step
        blocked = model.sweep_collides(pos.reshape(-1, 2), moved.reshape(-1, 2)).reshape(-1, 2)
        moved = np.where(blocked[..., None], pos, moved)
        contact = model.h2h_sweep_collides(pos[:, 0], moved[:, 0], pos[:, 1], moved[:, 1])
        tried = np.any(step != 0.0, axis=-1) & ~blocked
        moved = np.where((contact[:, None] & tried)[..., None], pos, moved)
        return np.concatenate([moved, goals], axis=1)

    return successors


def true_transition_reward(model: CollisionModel, cost: ExpertCost) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``(s, s') -> -c*`` of the step (both robots' lengths and the penalties at ``s'``)."""

    def reward(s: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        traj = np.stack([s[:, :2].reshape(-1, 4), s_next[:, :2].reshape(-1, 4)], axis=1)
        d = np.diff(traj, axis=1)[:, 0]
        length = np.hypot(d[:, 0], d[:, 1]) + np.hypot(d[:, 2], d[:, 3])
        return -(length + cost.per_robot_state_costs(model, traj[:, 1]).sum(axis=1))

    return reward


class HandReward:
    """The simulator's hand-written reward (:class:`~narrowpass.world.sim.RewardConfig`) with the absorbing
    goal (``SimConfig.absorbing_goal``: the reward the hand-reward PPO policies are trained on), scored
    beside the learned ones: per robot and step, while the robot is not parked at its goal,
    ``progress (d(s) - d(s')) - time_penalty + goal_bonus [arrived at s']``, ``d`` the straight-line
    distance to its goal; the arrival and time terms are :func:`narrowpass.world.sim.arrival_and_time_terms`.
    The trajectories scored are collision-free, so no collision penalty. Ranking trajectories of one
    problem it prefers those that arrive sooner; the progress term is nearly a potential difference,
    which EPIC and DARD cancel."""

    def __init__(self, config: SimConfig) -> None:
        if not config.absorbing_goal:
            raise ConfigError("absorbing_goal", "the hand reward is scored as PPO is trained on it, with the robot "
                                                "parked at its goal: pass a SimConfig with absorbing_goal=True")
        self.config = config

    def transition(self, s: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        """The reward of transitions between packed states ``(N, 4, 2)`` (both positions, both goals)."""
        w, tol = self.config.reward, self.config.goal_tolerance
        before, after, goals = s[:, :2], s_next[:, :2], s[:, 2:]
        d = np.linalg.norm(before - goals, axis=-1)
        progress = np.where(d > tol, w.progress * (d - np.linalg.norm(after - goals, axis=-1)), 0.0)
        per_robot = arrival_and_time_terms(progress.reshape(-1), before, after, goals, tol, w.goal_bonus, w.time_penalty,
                                           dtype=np.float64)
        return per_robot.reshape(-1, 2).sum(axis=-1)

    def returns(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Returns of trajectories ``positions (P, ..., T + 1, 2, 2)`` of problems with ``goals (P, 2, 2)``."""
        positions = np.asarray(positions, dtype=np.float64)
        goals = np.broadcast_to(np.asarray(goals, dtype=np.float64).reshape(
            len(positions), *([1] * (positions.ndim - 3)), 2, 2), positions.shape)
        steps = positions.shape[-3] - 1
        s = np.concatenate([positions[..., :-1, :, :], goals[..., 1:, :, :]], axis=-2).reshape(-1, 4, 2)
        s_next = np.concatenate([positions[..., 1:, :, :], goals[..., 1:, :, :]], axis=-2).reshape(-1, 4, 2)
        return self.transition(s, s_next).reshape(*positions.shape[:-3], steps).sum(axis=-1)


def validation_rows(problems: ProblemSet, rewards: dict[str, object], model: CollisionModel, config: SimConfig,
                    cost: ExpertCost, safety_radius: float, seed: int = 0, estimator: str = "importance",
                    beta: float | None = None, choice_sets: np.ndarray | None = None) -> list[dict]:
    """One row per reward: Spearman with ``-c*``, EPIC and DARD distances to the true reward, held-out
    demonstration log-likelihood (``-loss`` of ``estimator``; ``choice_sets`` for the choice
    estimator), its ESS, and the permutation test. ``rewards`` maps a name to a reward network, or
    to ``None`` for the true reward, whose log-likelihood and ESS are those of ``R = -beta c*`` (the
    expert's inverse temperature; not reported without ``beta``), or to a :class:`HandReward` (no
    log-likelihood: its scale is not a temperature)."""
    import torch

    truth = true_returns(problems.sample_positions, problems.goals, model, cost, config.goal_tolerance)
    truth_demo = true_returns(problems.demo_positions, problems.goals, model, cost, config.goal_tolerance)
    # Coverage transitions for EPIC: every step of every held-out sample.
    p, j, t1 = problems.sample_positions.shape[:3]
    pos = problems.sample_positions.reshape(p * j, t1, 2, 2)
    goals = np.repeat(problems.goals, j, axis=0)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, t1 - 1, size=min(4000, p * j * (t1 - 1)))
    rows_idx = rng.integers(0, p * j, size=len(pick))
    s = _pack(pos[rows_idx, pick], goals[rows_idx])
    s_next = _pack(pos[rows_idx, pick + 1], goals[rows_idx])
    true_tr = true_transition_reward(model, cost)
    successors = random_successors(model, config)
    out = []
    inputs = None  # the loss's packed features, built once for all networks
    for name, net in rewards.items():
        if isinstance(net, HandReward):
            r_samp = net.returns(problems.sample_positions, problems.goals)
            r_demo = net.returns(problems.demo_positions, problems.goals)
            epic = epic_distance(net.transition, true_tr, s, s_next, np.random.default_rng(seed))
            dard = dard_distance(net.transition, true_tr, s, s_next, successors, np.random.default_rng(seed))
            ll, ess = float("nan"), float("nan")
        elif net is None:
            r_samp, r_demo = truth, truth_demo
            epic = epic_distance(true_tr, true_tr, s, s_next, np.random.default_rng(seed))
            dard = dard_distance(true_tr, true_tr, s, s_next, successors, np.random.default_rng(seed))
            ll, ess = float("nan"), float("nan")
            if beta is not None:  # R = -beta c* under the same likelihood as the networks
                loss, ess_t = returns_loss(torch.as_tensor(beta * truth_demo), torch.as_tensor(beta * truth),
                                           torch.as_tensor(problems.log_q), torch.as_tensor(problems.demo_log_q),
                                           estimator, choice_sets)
                ll, ess = -float(loss), float(ess_t.mean())
        else:
            with torch.no_grad():
                if inputs is None:
                    inputs = loss_inputs(problems)
                r_samp = trajectory_reward(net, inputs[1]).numpy().astype(np.float64)
                r_demo = trajectory_reward(net, torch.as_tensor(problems.demo_feats)).numpy().astype(np.float64)
                loss, ess_t = irl_loss(net, *inputs, estimator, choice_sets)
            ll, ess = -float(loss), float(ess_t.mean())
            learned = net_transition_reward(net, model, config, safety_radius)
            epic = epic_distance(learned, true_tr, s, s_next, np.random.default_rng(seed))
            dard = dard_distance(learned, true_tr, s, s_next, successors, np.random.default_rng(seed))
        sp = spearman(r_samp, truth)
        stat, pval = permutation_test(r_demo, r_samp, np.random.default_rng(seed))
        out.append({"reward": name, "spearman_pooled": sp["pooled"], "spearman_per_problem": sp["per_problem"],
                    "epic": epic, "dard": dard, "heldout_loglik": ll, "ess": ess, "demo_margin": stat, "permutation_p": pval})
    return out


def validation_rows_by_group(parts: Iterable[tuple[DemoDataset, ProblemSet]], rewards: dict[str, object],
                             cost: ExpertCost, safety_radius: float,
                             **kwargs: object) -> dict[str, list[tuple[int, list[dict]]]]:
    """:func:`validation_rows` of each dataset's problems ``(dataset, problems)`` on its own map (datasets without
    problems left out), grouped by map family (:func:`~narrowpass.world.map_families.map_group` of the map's
    name; any other map on its own) as ``(problems, rows)`` blocks for :func:`pooled_rows`; ``kwargs`` go to
    :func:`validation_rows` (``seed``, ``estimator``, ``beta``, ``choice_sets``)."""
    groups: dict[str, list[tuple[int, list[dict]]]] = {}
    for ds, problems in parts:
        if not len(problems):
            continue
        model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
        rows = validation_rows(problems, rewards, model, ds.sim_config, cost, safety_radius, **kwargs)
        groups.setdefault(map_group(ds.grid.name), []).append((len(problems), rows))
    return groups


ROW_METRICS = ("spearman_pooled", "spearman_per_problem", "epic", "dard", "heldout_loglik", "ess", "demo_margin",
               "permutation_p")


def pooled_rows(blocks: list[tuple[int, list[dict]]]) -> list[dict]:
    """The rows of several maps (``(problems, rows)`` per map, the same rewards in the same order) as one
    table: every metric the mean over the maps weighted by their problems (the pooled Spearman too: the
    mean of each map's own; a map whose figure is not finite is left out of that mean), but the
    permutation tests' p-values combined by Fisher's method (one test of all maps); ``maps`` and
    ``problems`` counted."""
    weights = np.array([n for n, _ in blocks], dtype=np.float64)
    out = []
    for k, first in enumerate(blocks[0][1]):
        if any(rows[k]["reward"] != first["reward"] for _, rows in blocks):
            raise ValueError(f"row {k}: the maps' tables score other rewards ({first['reward']!r} first)")
        row = {"reward": first["reward"], "maps": len(blocks), "problems": int(weights.sum())}
        for m in ROW_METRICS:
            values = np.array([rows[k][m] for _, rows in blocks], dtype=np.float64)
            ok = np.isfinite(values)
            if not ok.any():
                row[m] = float("nan")
            elif m == "permutation_p":
                row[m] = float(combine_pvalues(values[ok], method="fisher").pvalue) if ok.sum() > 1 else float(values[ok][0])
            else:
                row[m] = float(np.average(values[ok], weights=weights[ok]))
        out.append(row)
    return out


def format_rows(rows: list[dict]) -> str:
    lines = ["| reward | Spearman(R, -c*) pooled | per problem | EPIC to true | DARD to true | held-out demo log-lik. | "
             "ESS | R(demo) - mean R(samples) | permutation p |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['reward']} | {r['spearman_pooled']:.3f} | {r['spearman_per_problem']:.3f} | {r['epic']:.3f} | "
                     f"{r['dard']:.3f} | "
                     f"{r['heldout_loglik']:.1f} | {r['ess']:.2f} | {r['demo_margin']:.2f} | {r['permutation_p']:.4f} |")
    return "\n".join(lines)
