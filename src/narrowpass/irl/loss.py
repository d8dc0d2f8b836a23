"""Returns under a reward network ``g_theta`` and the loss of each MaxEnt estimator.

The model, the estimators and their equations are in :mod:`narrowpass.irl.maxent`'s docstring:
here ``R_theta`` of trajectories (dense, :func:`trajectory_reward`, or packed,
:class:`PackedTrajectories`) and of single steps (:func:`step_rewards`, the reward that RL
optimizes), the loss ``L(theta)`` with each problem's effective sample size (:func:`irl_loss`,
:func:`returns_loss`), and the loss's inputs (:func:`loss_inputs`, :func:`random_choice_sets`).
Torch is imported on first use, so that the settings and the samples work without it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from narrowpass.irl.config import IRLConfig
from narrowpass.irl.features import FEATURE_NAMES, NUM_FEATURES, step_features
from narrowpass.irl.networks import AdditiveReward

if TYPE_CHECKING:
    import torch

    from narrowpass.irl.samples import ProblemSet
    from narrowpass.world.atlas import MapAtlas
    from narrowpass.world.geometry import CollisionModel
    from narrowpass.world.sim import SimConfig


def live_steps(feats: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """``(..., T)``: whether step ``t = 1..T`` of trajectories with features ``(..., T + 1, 2, F)``
    counts, i.e. the robots were not both at their goals before it. Once both are, the episode
    is over: the absorbing goal state earns nothing for the rest of the horizon, so that ``R``
    sums the steps the expert's cost ``c*`` sums (a robot parked while the other still moves
    keeps its state term, as in ``c*``). Works on arrays and tensors. Features other than those
    of :mod:`narrowpass.irl.features` (the tabular tests' ones) have no at-goal flag, and every
    step counts."""
    if feats.shape[-1] != NUM_FEATURES:
        shape = (*feats.shape[:-3], feats.shape[-3] - 1)
        if isinstance(feats, np.ndarray):
            return np.ones(shape, dtype=bool)
        import torch

        return torch.ones(shape, dtype=torch.bool)
    both_at_goal = (feats[..., :-1, :, FEATURE_NAMES.index("at_goal")] > 0.5).all(-1)
    return ~both_at_goal


def trajectory_reward(net: torch.nn.Module, feats: torch.Tensor | PackedTrajectories) -> torch.Tensor:
    """``R_theta`` of trajectories with features ``(..., T + 1, 2, F)`` (a tensor, or the same
    trajectories as :class:`PackedTrajectories`): the sum over robots and the live steps ``t >= 1``
    (:func:`live_steps`)."""
    if isinstance(feats, PackedTrajectories):
        return feats.reward(net)
    return (net(feats[..., 1:, :, :]).sum(dim=-1) * live_steps(feats)).sum(dim=-1)


class PackedTrajectories:
    """Trajectory features without their absorbed steps and with constant tails collapsed, for a
    faster exact ``R_theta``.

    Steps after both robots have arrived earn nothing (:func:`live_steps`) and are dropped; a
    robot that stopped short of its goal repeats the same features, so ``sum_t g(f_t)`` over such
    a tail is ``g(f_T)`` times its length. On the reference map half the horizon is absorbed,
    so a reward update is about twice as fast; :func:`trajectory_reward` gives the dense sum up
    to float rounding.
    """

    def __init__(self, feats: np.ndarray) -> None:
        import torch

        f = np.asarray(feats, dtype=np.float32)
        self.shape = f.shape[:-3]
        f = f.reshape(-1, *f.shape[-3:])
        live = live_steps(f)  # (N, T)
        f = f[:, 1:]  # (N, T, 2, F): the summed steps
        n, t = f.shape[:2]
        differs = (f != f[:, -1:]).any(axis=(2, 3))  # (N, T): step differs from the final one
        # steps 0 .. last_differing, then the final step for the whole constant tail
        keep_len = np.minimum(np.where(differs.any(axis=1), t - np.argmax(differs[:, ::-1], axis=1), 0), t - 1)
        steps = np.arange(t)
        weight = live.astype(np.float32)
        weight[:, -1] = (live & (steps[None, :] >= keep_len[:, None])).sum(axis=1)  # the tail's live steps
        kept = ((steps[None, :] < keep_len[:, None]) | (steps[None, :] == t - 1)) & (weight > 0)
        self.rows = torch.as_tensor(f[kept])  # (rows, 2, F)
        self.weight = torch.as_tensor(weight[kept])
        self.segment = torch.as_tensor(np.nonzero(kept)[0])
        self.num_trajectories = n
        self._hat_sums: dict = {}

    def reward(self, net: torch.nn.Module) -> torch.Tensor:
        import torch

        if isinstance(net, AdditiveReward):  # linear in its knot values: precompute the weights once
            key = (net.knots, tuple(net.lo.tolist()), tuple(net.hi.tolist()))
            if key not in self._hat_sums:
                steps = torch.zeros(self.num_trajectories).index_add_(0, self.segment, self.weight) * self.rows.shape[1]
                self._hat_sums[key] = (net.hat_sums(self.rows, self.weight, self.segment, self.num_trajectories), steps)
            return net.return_from_hat_sums(*self._hat_sums[key]).reshape(self.shape)
        per_row = net(self.rows).sum(dim=-1) * self.weight
        out = torch.zeros(self.num_trajectories, dtype=per_row.dtype).index_add_(0, self.segment, per_row)
        return out.reshape(self.shape)


def step_rewards(net: torch.nn.Module, model: CollisionModel | MapAtlas, config: SimConfig, safety_radius: float,
                 previous: np.ndarray, positions: np.ndarray, goals: np.ndarray,
                 map_of: np.ndarray | None = None) -> np.ndarray:
    """``g_theta(f_i)`` of each robot for the steps ``previous -> positions`` (each ``(N, 2, 2)``, goals too): ``(N, 2)``
    (worlds on ``model``'s map, or each on its slot ``map_of[n]`` of an atlas)."""
    import torch

    _, f = step_features(model, previous, positions, goals, config.step_length, config.goal_tolerance, safety_radius,
                         map_of)
    with torch.no_grad():
        return net(torch.as_tensor(f)).numpy().astype(np.float64)


def irl_loss(net: torch.nn.Module, demo_feats: torch.Tensor | PackedTrajectories,
             sample_feats: torch.Tensor | PackedTrajectories, log_q: torch.Tensor, demo_log_q: torch.Tensor,
             estimator: str = "importance", choice_sets: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loss, per-problem ESS)`` of the estimator (tensors; see :mod:`narrowpass.irl.maxent`).

    ``demo_feats`` is ``(P, T + 1, 2, F)`` (one demonstration per problem) or ``(P, M, T + 1, 2, F)``
    (``M`` per problem, e.g. noisy executions of the demonstrated path), ``demo_log_q`` ``(P,)`` or
    ``(P, M)``. The demonstrations join their problem's sample set (with their density under the
    proposal, which has a component around the demonstration), as in Guided Cost Learning; without
    them the estimate of ``log Z`` can fall below ``R(demo)`` and the loss is unbounded below.
    ``choice_sets`` (:func:`random_choice_sets`) is needed by ``estimator="choice"``.
    """
    return returns_loss(trajectory_reward(net, demo_feats), trajectory_reward(net, sample_feats), log_q, demo_log_q,
                        estimator, choice_sets)


def returns_loss(r_demo: torch.Tensor, r_samp: torch.Tensor, log_q: torch.Tensor, demo_log_q: torch.Tensor,
                 estimator: str = "importance", choice_sets: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`irl_loss` from the returns ``R(demo) (P,) or (P, M)`` and ``R(samples) (P, J)``."""
    import torch

    if r_demo.dim() == 1:
        r_demo, demo_log_q = r_demo[:, None], demo_log_q[:, None]
    if estimator == "choice":
        if choice_sets is None or r_demo.shape[1] != 1:
            raise ValueError("the choice estimator needs choice_sets and one demonstration per problem")
        sets = torch.as_tensor(choice_sets)
        others = r_samp[:, sets]  # (P, B, K - 1): the other candidates of B random choice sets
        demo = r_demo[:, :1, None].expand(-1, sets.shape[0], 1)
        log_choice = r_demo - torch.logsumexp(torch.cat([others, demo], dim=2), dim=2)  # (P, B)
        # log P(demo) relative to the base measure: log K + log E_S[softmax of the demo in S + demo]
        log_lik = math.log(sets.shape[1] + 1) + torch.logsumexp(log_choice, dim=1) - math.log(sets.shape[0])
        w = torch.softmax(torch.cat([r_samp, r_demo], dim=1).detach(), dim=1)
        return -log_lik.mean(), 1.0 / (w**2).sum(dim=1)
    if estimator == "importance":
        logw = torch.cat([r_samp - log_q, r_demo - demo_log_q], dim=1)
        log_z = torch.logsumexp(logw, dim=1) - math.log(logw.shape[1])
    else:
        logw = torch.cat([r_samp, r_demo], dim=1)
        log_z = torch.logsumexp(logw, dim=1)
    w = torch.softmax(logw.detach(), dim=1)
    ess = 1.0 / (w**2).sum(dim=1)
    return (log_z - r_demo.mean(dim=1)).mean(), ess


class ChoiceRecords:
    """Choices among fully observed sets: record ``n`` offered the trajectories with features
    ``feats[n]`` ``(K, T + 1, 2, F)`` and the expert took ``chosen[n]``. Their loss
    (:meth:`loss`) is the conditional logit's exact negative log-likelihood
    ``-mean_n [R(tau_{n, chosen}) - log sum_k exp R(tau_{n, k})]``: the set is observed, so no
    density of how its members were drawn is needed (McFadden 1974), whatever drew them."""

    def __init__(self, feats: np.ndarray, chosen: np.ndarray) -> None:
        import torch

        feats = np.asarray(feats, dtype=np.float32)
        chosen = np.asarray(chosen, dtype=np.int64)
        if feats.ndim != 5 or chosen.shape != feats.shape[:1]:
            raise ValueError(f"choice records need features (N, K, T + 1, 2, F) and one choice per record, got "
                             f"{feats.shape} and {chosen.shape}")
        if len(chosen) and not ((chosen >= 0) & (chosen < feats.shape[1])).all():
            raise ValueError(f"a chosen index is outside its set of {feats.shape[1]}")
        self.trajectories = PackedTrajectories(feats)
        self.chosen = torch.as_tensor(chosen)

    def __len__(self) -> int:
        return len(self.chosen)

    def loss(self, net: torch.nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        """``(negative mean log-likelihood, per-record ESS of the set's softmax weights)``."""
        import torch

        r = trajectory_reward(net, self.trajectories)  # (N, K)
        log_p = r.gather(1, self.chosen[:, None])[:, 0] - torch.logsumexp(r, dim=1)
        w = torch.softmax(r.detach(), dim=1)
        return -log_p.mean(), 1.0 / (w**2).sum(dim=1)


def random_choice_sets(config: IRLConfig) -> np.ndarray | None:
    """``(choice_sets, K - 1)`` sample indices: the other candidates of the random choice sets of
    ``estimator="choice"`` (each row distinct samples; the same rows for every problem, seeded);
    ``None`` for the other estimators."""
    if config.estimator != "choice":
        return None
    rng = np.random.default_rng([config.seed, 7])
    k, j = config.choice_candidates, config.samples_per_problem
    return np.stack([rng.choice(j, size=k - 1, replace=False) for _ in range(config.choice_sets)]).astype(np.int64)


def loss_inputs(problems: ProblemSet) -> tuple:
    """The arguments of :func:`irl_loss` after the network: ``(demonstrations, samples, log q,
    demonstrations' log q)``, the features packed (:class:`PackedTrajectories`)."""
    import torch

    pos_feats, pos_log_q = problems.positives()
    return (PackedTrajectories(pos_feats), PackedTrajectories(problems.sample_feats),
            torch.as_tensor(problems.log_q, dtype=torch.float32), torch.as_tensor(pos_log_q, dtype=torch.float32))
