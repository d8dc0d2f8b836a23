"""Maximum-Entropy deep IRL in continuous state and action spaces (DESIGN §7; seed eq. 1-5).

Model. For one problem (starts, goals) the demonstrations' action sequences have density
``P(a) = exp(R_theta(zeta(a))) / Z(theta)`` with the reward summed over robots and steps

``R_theta(zeta) = sum_{t=1..T} sum_i g_theta(f_i(s_t))``

(``g_theta`` a small MLP, or an additive model, over the per-robot features of
:mod:`narrowpass.irl.features`; a fixed horizon ``T`` with the absorbing goal: trajectories are
padded with their last state, a robot at its goal has no more actions, and once both robots are
at their goals the episode is over and the remaining steps earn nothing, :func:`live_steps`; so
``R = -beta c*`` is the true reward, ``c*`` summed over the executed steps as the expert does).

Estimator (Guided Cost Learning form). ``Z`` is estimated per problem by self-normalized
importance sampling from a proposal ``q`` with an exact density
(:class:`~narrowpass.irl.proposals.PathTrackerMixture`):

``L(theta) = mean_problems [ -R_theta(zeta_demo) + log mean_j exp(R_theta(tau_j) - log q(tau_j)) ]``

plus weight decay. ``-L`` estimates the demonstrations' mean log-likelihood (up to the estimate
of ``log Z``). The weights ``w_j ∝ exp(R(tau_j) - log q(tau_j))`` are reported through their
effective sample size ``ESS = 1 / sum_j w_j^2`` (1 = one sample carries everything, J = uniform).

Base measure (``proposal="planner"``). The density above is relative to Lebesgue measure on
action sequences, under which the noise-free demonstrations are extreme points: the fit can
raise their likelihood without bound by rewarding whatever tells smooth from noisy motion, and
the importance weights of tracker samples are degenerate (the benchmark measures both). The
Boltzmann expert of :mod:`narrowpass.demos.expert` instead chooses among draws of its planner,
``P(demo = tau) ∝ p_plan(tau) exp(-beta c*(tau))``, which is MaxEnt *relative to the planner's
distribution* ``p_plan``. With samples that are fresh draws of the same planner (same cost-aware
smoothing, speed and execution, :func:`planner_samples`) the density relative to that base
measure is ``q = 1`` (``log q = 0``), and the same loss is relative-entropy IRL's estimator
(Boularias, Kober & Peters 2011), with ``R = -beta c*`` the truth.

Finite choice sets (``estimator="choice"``, with ``proposal="planner"``). The expert does not
tilt ``p_plan`` over an unlimited pool: it draws ``K`` candidates (``ExpertConfig.candidates``)
and picks one with probability ``exp(R) / sum_{k<=K} exp(R_k)``, ``R = -beta c*``. Marginally
over the ``K - 1`` candidates it did not pick (i.i.d. draws of ``p_plan``, unseen), the density of
the demonstration relative to ``p_plan`` is exactly

``P(demo) / p_plan(demo) = K E_{S ~ p_plan^(K-1)} [ exp(R(demo)) / (exp(R(demo)) + sum_{tau in S} exp(R(tau))) ]``

(the conditional-logit / McFadden choice model with sampled alternatives). The expectation is
estimated with ``choice_sets`` random subsets ``S`` of the problem's fresh planner samples
(:func:`random_choice_sets`), and the loss is the negative mean log of the estimate. It is the
tilt model above as ``K -> infinity``; for the expert's ``K = 8`` the tilt model is misspecified
(the true reward's held-out tilt log-likelihood is *below* a flat reward's, see the README),
while this one is the expert's own model. A flat reward scores 0 under every estimator.

The seed's Alg. 1 is kept as ``estimator="unweighted"``: ``log sum exp R`` over the sample set
*with the demonstration added* and no ``1/q`` correction. It learns roughly ``r - log q`` of the
sampler, which is biased whenever the samples are not uniform.

Biased planner samples (``proposal_tilt = alpha > 0``, with ``proposal="planner"``). Fresh planner
draws are uniform relative to the base measure, so there the two estimators coincide. An
adaptive sampler concentrates on promising paths instead; :func:`tilt_planner_samples` stands for
one: it resamples each problem's ``J`` draws with replacement with probabilities
``p_j ∝ exp(-alpha L_j)`` (``L`` the executed path length of both robots, m), whose density
relative to the drawn pool is exactly ``q_j = J p_j``. The importance-weighted estimator then
still estimates the pool's ``Z``; the unweighted one learns about ``R + alpha L``.

Samples may come from several proposals, each with its own exact density (the trackers here, the
policy of :class:`~narrowpass.irl.proposals.PolicyProposal` through :func:`with_samples`); the
estimate is then stratified (see :func:`with_samples`).

Training is full-batch Adam over all problems; samples are drawn once per call (the proposals do
not depend on ``theta``); checkpoints are written atomically every ``checkpoint_every`` iterations
and ``train`` resumes from one (``torch.load(weights_only=True)``), also to train further with a
larger ``iterations`` (the RL-IRL loop of :mod:`narrowpass.rl.loop` does so with new samples).
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np

from narrowpass.errors import ConfigError, NarrowpassError
from narrowpass.fileio import atomic_write_bytes, load_torch_file


class CheckpointError(NarrowpassError, ValueError):
    """A reward checkpoint is missing, truncated or does not fit; the message names the file."""


@dataclass(frozen=True)
class IRLConfig:
    """Settings of MaxEnt deep IRL (recorded in every checkpoint)."""

    horizon: int = 300  # steps of dt; demonstrations longer than this are rejected
    samples_per_problem: int = 64
    paths_per_problem: int = 8  # planner paths the proposal tracks
    sigma: float = 0.3  # proposal noise (pre-squash)
    hidden: int = 32
    architecture: Literal["mlp", "additive"] = "mlp"  # of g_theta, see reward_network
    # Additive reward only: remove the linear trend of its goal_progress term, the shaping direction
    # that goal-reaching samples cannot identify (see networks.AdditiveReward).
    pin_shaping: bool = False
    lr: float = 3e-3
    weight_decay: float = 1e-4
    iterations: int = 300
    estimator: Literal["importance", "unweighted", "choice"] = "importance"
    # Where the samples come from: noisy path trackers with an exact density ("trackers"), or fresh
    # draws of the expert's own candidate planner paths ("planner"; log q = 0 relative to that base
    # measure, see the module docstring).
    proposal: Literal["trackers", "planner"] = "trackers"
    seed: int = 0
    safety_radius: float = 0.6
    checkpoint_every: int = 50
    # estimator="choice": the expert's number of candidates K, and how many random choice sets of
    # K - 1 planner samples estimate the expectation over the unseen other candidates.
    choice_candidates: int = 8
    choice_sets: int = 64
    # Noisy executions of each demonstrated path (the proposal's tracker noise) that stand in for
    # the recorded, noise-free demonstration in the loss; 0 = use the recorded demonstration.
    demo_rollouts: int = 0
    # proposal="planner": resample the planner draws towards short paths, p ∝ exp(-tilt * length in m)
    # (a biased proposal with an exact density; see the module docstring). 0 = the draws as they are.
    proposal_tilt: float = 0.0

    def __post_init__(self) -> None:
        for name in ("horizon", "samples_per_problem", "paths_per_problem", "hidden", "iterations", "checkpoint_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        if not (isinstance(self.demo_rollouts, int) and not isinstance(self.demo_rollouts, bool) and self.demo_rollouts >= 0):
            raise ConfigError("demo_rollouts", f"must be a non-negative integer, got {self.demo_rollouts!r}")
        for name in ("sigma", "lr", "safety_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ConfigError(name, f"must be a positive number, got {v!r}")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            raise ConfigError("weight_decay", f"must be a non-negative number, got {self.weight_decay!r}")
        if self.architecture not in ("mlp", "additive"):
            raise ConfigError("architecture", f"must be 'mlp' or 'additive', got {self.architecture!r}")
        if not isinstance(self.pin_shaping, bool):
            raise ConfigError("pin_shaping", f"must be True or False, got {self.pin_shaping!r}")
        if self.pin_shaping and self.architecture != "additive":
            raise ConfigError("pin_shaping", "pinning the shaping direction needs architecture='additive'")
        if self.proposal not in ("trackers", "planner"):
            raise ConfigError("proposal", f"must be 'trackers' or 'planner', got {self.proposal!r}")
        if not (isinstance(self.proposal_tilt, (int, float)) and not isinstance(self.proposal_tilt, bool)
                and math.isfinite(self.proposal_tilt)
                and self.proposal_tilt >= 0):
            raise ConfigError("proposal_tilt", f"must be a non-negative number, got {self.proposal_tilt!r}")
        if self.proposal_tilt and self.proposal != "planner":
            raise ConfigError("proposal_tilt", "tilting resamples planner draws: it needs proposal='planner'")
        if self.proposal_tilt and self.estimator == "choice":
            raise ConfigError("proposal_tilt", "the choice estimator needs untilted planner draws (its choice sets "
                                               "stand for the expert's other candidates)")
        if self.proposal == "planner" and self.demo_rollouts:
            raise ConfigError("demo_rollouts", "noisy demonstration rollouts need proposal='trackers'")
        if self.estimator not in ("importance", "unweighted", "choice"):
            raise ConfigError("estimator", f"must be 'importance', 'unweighted' or 'choice', got {self.estimator!r}")
        for name in ("choice_candidates", "choice_sets"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        if self.estimator == "choice":
            if self.proposal != "planner":
                raise ConfigError("estimator", "the choice estimator needs proposal='planner' (its samples stand for "
                                               "the expert's other candidates)")
            if not 2 <= self.choice_candidates <= self.samples_per_problem + 1:
                raise ConfigError("choice_candidates", f"must be in [2, samples_per_problem + 1 = "
                                                       f"{self.samples_per_problem + 1}], got {self.choice_candidates}")


def reward_network(num_features: int, hidden: int, architecture: str = "mlp", pin_shaping: bool = False):
    """``g_theta``: features ``(..., F)`` -> per-robot step reward ``(...,)``.

    ``"mlp"``: one MLP over all features. ``"additive"``: a neural additive model (Agarwal et al.
    2021), ``g(f) = sum_k h_k(f_k)`` with one small MLP per feature. The expert costs of DESIGN §7
    are sums of per-feature terms, so the additive model keeps their form while it cannot explain
    choices by interactions of features that merely correlate with them; each ``h_k`` can be
    plotted against the true term. ``pin_shaping`` (additive only) removes the linear trend of its
    ``goal_progress`` term.
    """
    import torch.nn as nn

    if architecture == "additive":
        from narrowpass.irl.features import FEATURE_NAMES
        from narrowpass.irl.networks import AdditiveReward

        return AdditiveReward(num_features, hidden,
                              detrended=(FEATURE_NAMES.index("goal_progress"),) if pin_shaping else ())
    if pin_shaping:
        raise ConfigError("pin_shaping", "pinning the shaping direction needs architecture='additive'")
    if architecture != "mlp":
        raise ConfigError("architecture", f"must be 'mlp' or 'additive', got {architecture!r}")
    return nn.Sequential(nn.Linear(num_features, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                         nn.Linear(hidden, 1), nn.Flatten(-2))


def live_steps(feats):
    """``(..., T)``: whether step ``t = 1..T`` of trajectories with features ``(..., T + 1, 2, F)``
    counts, i.e. the robots were not both at their goals before it. Once both are, the episode
    is over: the absorbing goal state earns nothing for the rest of the horizon, so that ``R``
    sums the steps the expert's cost ``c*`` sums (a robot parked while the other still moves
    keeps its state term, as in ``c*``). Works on arrays and tensors. Features other than those
    of :mod:`narrowpass.irl.features` (the tabular tests' ones) have no at-goal flag, and every
    step counts."""
    from narrowpass.irl.features import FEATURE_NAMES, NUM_FEATURES

    if feats.shape[-1] != NUM_FEATURES:
        shape = (*feats.shape[:-3], feats.shape[-3] - 1)
        if isinstance(feats, np.ndarray):
            return np.ones(shape, dtype=bool)
        import torch

        return torch.ones(shape, dtype=torch.bool)
    both_at_goal = (feats[..., :-1, :, FEATURE_NAMES.index("at_goal")] > 0.5).all(-1)
    return ~both_at_goal


def trajectory_reward(net, feats):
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

    def __init__(self, feats):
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

    def reward(self, net):
        import torch

        from narrowpass.irl.networks import AdditiveReward

        if isinstance(net, AdditiveReward):  # linear in its knot values: precompute the weights once
            key = (net.knots, tuple(net.lo.tolist()), tuple(net.hi.tolist()))
            if key not in self._hat_sums:
                steps = torch.zeros(self.num_trajectories).index_add_(0, self.segment, self.weight) * self.rows.shape[1]
                self._hat_sums[key] = (net.hat_sums(self.rows, self.weight, self.segment, self.num_trajectories), steps)
            return net.return_from_hat_sums(*self._hat_sums[key]).reshape(self.shape)
        per_row = net(self.rows).sum(dim=-1) * self.weight
        out = torch.zeros(self.num_trajectories, dtype=per_row.dtype).index_add_(0, self.segment, per_row)
        return out.reshape(self.shape)


def step_rewards(net, model, config, safety_radius: float, previous: np.ndarray, positions: np.ndarray,
                 goals: np.ndarray) -> np.ndarray:
    """``g_theta(f_i)`` of each robot for the steps ``previous -> positions`` (each ``(N, 2, 2)``, goals too): ``(N, 2)``."""
    import torch

    from narrowpass.irl.features import step_features

    _, f = step_features(model, previous, positions, goals, config.step_length, config.goal_tolerance, safety_radius)
    with torch.no_grad():
        return net(torch.as_tensor(f)).numpy().astype(np.float64)


@dataclass
class ProblemSet:
    """Features of the demonstrations and of the proposal samples, problem by problem."""

    demo_feats: np.ndarray  # (P, T + 1, 2, F) float32
    sample_feats: np.ndarray  # (P, J, T + 1, 2, F) float32
    log_q: np.ndarray  # (P, J) float64
    demo_log_q: np.ndarray  # (P,) log density of each demonstration's actions under its problem's proposal
    sample_positions: np.ndarray  # (P, J, T + 1, 2, 2)
    demo_positions: np.ndarray  # (P, T + 1, 2, 2)
    goals: np.ndarray  # (P, 2, 2)
    # Noisy executions of the demonstrated paths (``IRLConfig.demo_rollouts``; M = 0 when off).
    rollout_feats: np.ndarray  # (P, M, T + 1, 2, F) float32
    rollout_log_q: np.ndarray  # (P, M)

    def positives(self) -> tuple[np.ndarray, np.ndarray]:
        """The loss's demonstrations and their log densities under the proposal: the noisy
        executions when there are any, ``(P, M, T + 1, 2, F), (P, M)``, else the recorded ones."""
        if self.rollout_feats.shape[1]:
            return self.rollout_feats, self.rollout_log_q
        return self.demo_feats, self.demo_log_q

    def __len__(self) -> int:
        return len(self.goals)

    def subset(self, index) -> ProblemSet:
        """The problems ``index`` (a sequence of problem positions), in that order."""
        index = np.asarray(index, dtype=np.int64)
        return ProblemSet(*(getattr(self, f.name)[index] for f in fields(self)))


class SampleCacheError(NarrowpassError, ValueError):
    """A cached problem's samples are unreadable or do not belong to the dataset; the message names the file."""


# The settings that determine a problem's sample positions (the features are recomputed on load).
_SAMPLE_SETTINGS = ("horizon", "samples_per_problem", "paths_per_problem", "sigma", "proposal", "seed", "demo_rollouts")
_SAMPLE_ARRAYS = ("demo", "samples", "log_q", "demo_log_q", "rollouts", "rollout_log_q")


def sample_cache_folder(cache: str | Path, dataset, config: IRLConfig) -> Path:
    """The folder of ``cache`` that holds the samples of ``dataset``'s problems under ``config``:
    named by a hash of the map, the simulator, the expert, how the problems were drawn (scenario
    and seed: datasets that share them share their problems, e.g. 100 and 400 demonstrations of
    the same seed) and the sampling settings, so that other settings never read these samples."""
    import hashlib

    from narrowpass.demos.dataset import sim_config_to_dict

    key = {"map": dataset.grid.fingerprint(), "sim": sim_config_to_dict(dataset.sim_config), "expert": dataset.expert,
           "problems": {"scenario": dataset.scenario, "seed": int(dataset.seed)},
           "samples": {k: getattr(config, k) for k in _SAMPLE_SETTINGS}}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return Path(cache) / f"{config.proposal}-{digest}"


def _save_problem_samples(path: Path, result: tuple) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in zip(_SAMPLE_ARRAYS, result)})
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def _load_problem_samples(path: Path, demo: np.ndarray) -> tuple:
    """One cached problem's samples; refuses a file whose demonstration is not ``demo``."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as f:
            result = tuple(f[k] for k in _SAMPLE_ARRAYS)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise SampleCacheError(f"{path}: not a readable sample cache file (truncated?): {exc}; remove it") from exc
    if result[0].shape != demo.shape or not np.array_equal(result[0], demo):
        raise SampleCacheError(f"{path}: these samples belong to another demonstration; remove the file")
    return result


def build_problems(dataset, config: IRLConfig, episodes: list[int] | None = None, progress: bool = True,
                   backend: str = "local", workers: int = 1, cache: str | Path | None = None) -> ProblemSet:
    """Proposal paths, samples and features for the demonstrations ``episodes`` of ``dataset``.

    Problems are independent jobs on the parallel backend of :mod:`narrowpass.parallel` (local
    processes or Ray); each is seeded by ``[config.seed, problem_index]``, so the result does not
    depend on the backend or the number of workers.

    With ``cache`` (a folder), each problem's samples are written there (atomically) as soon as
    they are drawn and read back instead of drawn again, so an interrupted build resumes and
    later runs with the same sampling settings (any subset of the problems) start at once; see
    :func:`sample_cache_folder`.
    """
    from tqdm import tqdm

    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.features import pad_absorbing, robot_features
    from narrowpass.parallel import make_backend

    cfg = dataset.sim_config
    model = CollisionModel(dataset.grid, cfg.robot_size, cfg.margin)
    episodes = list(range(len(dataset))) if episodes is None else list(episodes)
    folder = sample_cache_folder(cache, dataset, config) if cache is not None else None
    done: dict[int, tuple] = {}
    if folder is not None:
        for e in episodes:
            path = folder / f"episode_{e:06d}.npz"
            if path.exists():
                done[e] = _load_problem_samples(path, pad_absorbing(dataset.episodes[e].positions, config.horizon))
    jobs = [(dataset.grid, cfg, dataset.expert, dataset.episodes[e], config, e) for e in episodes if e not in done]
    if jobs:
        pool = make_backend(backend, workers)
        try:
            for e, res in tqdm(pool.imap_unordered(_problem_samples, jobs), total=len(episodes), initial=len(done),
                               desc="IRL samples", unit="problem", disable=not progress):
                done[e] = res
                if folder is not None:
                    _save_problem_samples(folder / f"episode_{e:06d}.npz", res)
        finally:
            pool.close()
    if config.proposal_tilt:  # after the cache: the pool of draws does not depend on the tilt
        for e in episodes:
            rng = np.random.default_rng([config.seed, dataset.episodes[e].problem_index, 11])
            positions, lq, demo_lq = tilt_planner_samples(done[e][1], done[e][0], config.proposal_tilt, rng)
            done[e] = (done[e][0], positions, lq, demo_lq, *done[e][4:])
    demo_pos_a, samp_pos_a, log_q, demo_lq, roll_pos, roll_lq = (np.stack([np.asarray(done[e][k]) for e in episodes])
                                                                 for k in range(6))
    goals_a = np.stack([dataset.episodes[e].goals for e in episodes])
    demo_f = robot_features(model, demo_pos_a, goals_a, cfg.step_length, cfg.goal_tolerance, config.safety_radius)

    def batch(pos: np.ndarray) -> np.ndarray:
        return problem_features(model, cfg, pos, goals_a, config.safety_radius)

    return ProblemSet(demo_f, batch(samp_pos_a), log_q, demo_lq, samp_pos_a, demo_pos_a, goals_a, batch(roll_pos), roll_lq)


def tilt_planner_samples(positions: np.ndarray, demo: np.ndarray, tilt: float,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Resample one problem's planner draws ``positions (J, T + 1, 2, 2)`` with replacement, with
    probabilities ``p_j ∝ exp(-tilt L_j)`` (``L_j`` the path length of both robots, m). Returns
    the resampled positions, their ``log q`` with ``q = exp(-tilt L) / mean_pool exp(-tilt L)`` the
    density relative to the drawn pool (``= J p_j``), and the same ``log q`` of the demonstration
    ``demo (T + 1, 2, 2)``, which joins the sample set of the importance estimator."""
    def length(pos: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.diff(pos, axis=-3), axis=-1).sum(axis=(-1, -2))

    positions = np.asarray(positions, dtype=np.float64)
    logits = -tilt * length(positions)
    log_mean = logits.max() + np.log(np.mean(np.exp(logits - logits.max())))
    log_q = logits - log_mean
    idx = rng.choice(len(positions), size=len(positions), replace=True, p=np.exp(log_q) / len(positions))
    return positions[idx], log_q[idx], float(-tilt * length(np.asarray(demo, dtype=np.float64)) - log_mean)


def _problem_samples(job) -> tuple[int, tuple]:
    """One problem's ``(demo positions, sample positions, log q, demo log q, rollout positions, rollout log q)``."""
    from narrowpass.demos.expert import ExpertConfig, candidate_paths
    from narrowpass.irl.features import pad_absorbing
    from narrowpass.irl.proposals import PathTrackerMixture
    from narrowpass.planning import PlanningProblem, time_parameterize

    grid, cfg, expert_dict, ep, config, e = job
    rng = np.random.default_rng([config.seed, ep.problem_index])
    problem = PlanningProblem(grid, ep.starts, ep.goals, robot_size=cfg.robot_size, margin=cfg.margin)
    demo = pad_absorbing(ep.positions, config.horizon)
    no_rollouts = (np.zeros((0, config.horizon + 1, 2, 2)), np.zeros(0))
    if config.proposal == "planner":
        samples = planner_samples(problem, grid, cfg, expert_dict, config, rng, e)
        return e, (demo, samples, np.zeros(config.samples_per_problem), 0.0, *no_rollouts)
    # Planner paths improved for the expert's cost keep clear of corners, which a noisy tracker
    # with blocked-move dynamics would otherwise get stuck on.
    expert = replace(ExpertConfig.from_dict(expert_dict), candidates=config.paths_per_problem)
    step = 0.9 * cfg.step_length  # leave the tracker room to catch up
    found, _, _, _ = candidate_paths(problem, expert, step, rng)
    paths = [time_parameterize(p, step) for p in found if p is not None]
    if not paths:
        raise ConfigError("dataset", f"episode {e}: the planner found no proposal path for its problem")
    # The demonstration's own path is one more component (it "stands for the demos"), so that the
    # demonstration itself can join the sample set with an exact density.
    mixture = PathTrackerMixture([*paths, demo.reshape(-1, 4)], cfg, sigma=config.sigma)
    s = mixture.sample(grid, ep.starts, ep.goals, config.samples_per_problem, config.horizon, rng)
    d_goal = np.linalg.norm(demo[:-1] - ep.goals, axis=-1)
    demo_active = np.cumsum(d_goal <= cfg.goal_tolerance, axis=0) == 0  # parked after the first arrival
    demo_u = np.zeros((config.horizon, 2, 2))
    demo_u[: len(ep.actions)] = np.arctanh(np.clip(ep.actions / cfg.vmax, -1 + 1e-12, 1 - 1e-12))
    demo_active[len(ep.actions):] = False
    demo_lq = float(mixture.log_density(demo[None], demo_u[None], demo_active[None])[0])
    rollouts = no_rollouts
    log_q = s.log_q
    if config.demo_rollouts:
        r = mixture.sample(grid, ep.starts, ep.goals, config.demo_rollouts, config.horizon, rng,
                           component=mixture.num_components - 1)
        # J mixture draws and M draws of the demonstration's component form one sample of the
        # mixture q = (J q_mix + M q_demo) / (J + M); every sample gets that density.
        j, m = config.samples_per_problem, config.demo_rollouts

        def pooled(x) -> np.ndarray:
            comp = mixture.component_log_density(x.positions, x.u, x.active)
            return np.logaddexp(np.log(j / (j + m)) + x.log_q, np.log(m / (j + m)) + comp[:, -1])

        log_q = pooled(s)
        rollouts = (r.positions, pooled(r))
    return e, (demo, s.positions, log_q, demo_lq, *rollouts)


def planner_samples(problem, grid, cfg, expert_dict: dict, config: IRLConfig, rng: np.random.Generator,
                    episode: int) -> np.ndarray:
    """``(J, T + 1, 2, 2)``: fresh draws of the expert's candidate paths for ``problem`` (the same
    planner, cost-aware smoothing, speed and execution as the demonstrations), padded to the horizon.
    Draws that do not fit the horizon or that the simulator rejects are replaced by new ones."""
    from narrowpass.demos.convert import DemonstrationError, path_to_steps
    from narrowpass.demos.expert import ExpertConfig, candidate_paths
    from narrowpass.irl.features import pad_absorbing
    from narrowpass.planning import time_parameterize

    expert = ExpertConfig.from_dict(expert_dict)
    step = expert.speed_fraction * cfg.step_length
    out: list[np.ndarray] = []
    for _ in range(3):
        need = config.samples_per_problem - len(out)
        found, _, _, _ = candidate_paths(problem, replace(expert, candidates=need), step, rng)
        for path in found:
            if path is None:
                continue
            try:
                positions, _ = path_to_steps(time_parameterize(path, step), problem.goals, grid, cfg)
            except DemonstrationError:
                continue
            if len(positions) <= config.horizon + 1:
                out.append(pad_absorbing(positions, config.horizon))
        if len(out) == config.samples_per_problem:
            return np.stack(out)
    raise ConfigError("dataset", f"episode {episode}: {len(out)} of {config.samples_per_problem} planner samples fit "
                                 f"the horizon of {config.horizon} steps")


def problem_features(model, sim_config, positions: np.ndarray, goals: np.ndarray, safety_radius: float) -> np.ndarray:
    """Features ``(P, J, T + 1, 2, F)`` of ``J`` trajectories per problem, ``positions (P, J, T + 1, 2, 2)``, goals ``(P, 2, 2)``."""
    from narrowpass.irl.features import NUM_FEATURES, robot_features

    p, m = positions.shape[:2]
    if m == 0:
        return np.zeros((p, 0, positions.shape[2], 2, NUM_FEATURES), dtype=np.float32)
    f = robot_features(model, positions.reshape(p * m, *positions.shape[2:]), np.repeat(goals, m, axis=0),
                       sim_config.step_length, sim_config.goal_tolerance, safety_radius)
    return f.reshape(p, m, *f.shape[1:])


def with_samples(problems: ProblemSet, features: np.ndarray, log_q: np.ndarray, positions: np.ndarray) -> ProblemSet:
    """``problems`` with ``J'`` more samples per problem from another proposal (features ``(P, J', T + 1, 2, F)``,
    ``log_q (P, J')`` under *that* proposal, positions ``(P, J', T + 1, 2, 2)``).

    Each sample keeps the density of the proposal it came from: the loss's
    ``log mean_j exp(R(tau_j) - log q_{k(j)}(tau_j))`` is then the stratified importance-sampling
    estimate ``sum_k (J_k / J) Z_k`` of ``Z``, unbiased because each stratum's estimate is, so no
    proposal's density is needed at another proposal's samples.
    """
    return replace(problems, sample_feats=np.concatenate([problems.sample_feats, features], axis=1),
                   log_q=np.concatenate([problems.log_q, log_q], axis=1),
                   sample_positions=np.concatenate([problems.sample_positions, positions], axis=1))


def irl_loss(net, demo_feats, sample_feats, log_q, demo_log_q, estimator: str = "importance", choice_sets=None):
    """``(loss, per-problem ESS)`` of the estimator (tensors; see the module docstring).

    ``demo_feats`` is ``(P, T + 1, 2, F)`` (one demonstration per problem) or ``(P, M, T + 1, 2, F)``
    (``M`` per problem, e.g. noisy executions of the demonstrated path), ``demo_log_q`` ``(P,)`` or
    ``(P, M)``. The demonstrations join their problem's sample set (with their density under the
    proposal, which has a component around the demonstration), as in Guided Cost Learning; without
    them the estimate of ``log Z`` can fall below ``R(demo)`` and the loss is unbounded below.
    ``choice_sets`` (:func:`random_choice_sets`) is needed by ``estimator="choice"``.
    """
    return returns_loss(trajectory_reward(net, demo_feats), trajectory_reward(net, sample_feats), log_q, demo_log_q,
                        estimator, choice_sets)


def returns_loss(r_demo, r_samp, log_q, demo_log_q, estimator: str = "importance", choice_sets=None):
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


def estimator_label(config: IRLConfig) -> str:
    """A short name of the estimator and its samples, for tables: ``importance``, ``unweighted``,
    ``planner base measure`` or ``choice among K``; ``, additive`` for the additive network and
    ``, pinned`` when its shaping direction is pinned."""
    if config.proposal == "trackers":
        label = config.estimator
    else:
        label = {"choice": f"choice among {config.choice_candidates}", "importance": "planner base measure",
                 "unweighted": "unweighted, planner samples"}[config.estimator]
        if config.proposal_tilt:
            label += f", tilted {config.proposal_tilt:g}/m"
    return label + (", additive" if config.architecture == "additive" else "") + (", pinned" if config.pin_shaping else "")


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


@dataclass
class TrainResult:
    net: object
    history: list[dict] = field(default_factory=list)


def save_checkpoint(path: Path, net, optimizer, iteration: int, config: IRLConfig, history: list[dict],
                    meta: dict, best: dict | None = None) -> None:
    """Write a reward checkpoint (``g_theta`` and its optimizer) atomically; :func:`load_reward` reads it.

    ``best`` (``{"model": state_dict, "iteration": int, "val_loss": float}``) is the state with the
    lowest validation loss so far, when training watches validation problems.
    """
    import torch

    buf = io.BytesIO()
    state = {"format": "narrowpass-reward", "version": 1, "model": net.state_dict(),
             "optimizer": optimizer.state_dict(), "iteration": iteration, "config": json.dumps(asdict(config)),
             "history": json.dumps(history), "meta": json.dumps(meta)}
    if best is not None:
        state["best"] = best
    torch.save(state, buf)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict:
    """Read a reward checkpoint (never unpickles arbitrary objects: ``weights_only=True``)."""
    path = Path(path)
    ck = load_torch_file(path, "reward checkpoint", CheckpointError)
    if not isinstance(ck, dict) or ck.get("format") != "narrowpass-reward" or ck.get("version") != 1:
        raise CheckpointError(f"{path}: not a narrowpass reward checkpoint (format/version)")
    ck["config"] = IRLConfig(**json.loads(ck["config"]))
    ck["history"] = json.loads(ck["history"])
    ck["meta"] = json.loads(ck["meta"])
    return ck


def load_reward(path: str | Path):
    """The reward network ``g_theta`` of a checkpoint, in eval mode, and its config: the state with
    the best validation loss when it was trained with validation problems, else the last one."""
    from narrowpass.irl.features import NUM_FEATURES

    ck = load_checkpoint(path)
    net = reward_network(NUM_FEATURES, ck["config"].hidden, ck["config"].architecture, ck["config"].pin_shaping)
    try:
        net.load_state_dict(ck["best"]["model"] if "best" in ck else ck["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit the network: {exc}") from exc
    return net.eval(), ck["config"]


def train(problems: ProblemSet, config: IRLConfig, out: str | Path | None = None, resume: bool = True,
          progress: bool = True, meta: dict | None = None, validation: ProblemSet | None = None) -> TrainResult:
    """Fit ``g_theta`` on ``problems`` by minimizing the estimator's loss; checkpoint to ``out``.

    With ``validation`` problems, their loss is recorded at every update (``val_loss``) and the
    returned network is the one with the lowest validation loss (early stopping; it is kept in
    the checkpoint as ``best``, which :func:`load_reward` reads).
    """
    import torch
    from tqdm import tqdm

    from narrowpass.irl.features import NUM_FEATURES

    torch.manual_seed(config.seed)
    net = reward_network(NUM_FEATURES, config.hidden, config.architecture, config.pin_shaping)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict] = []
    start = 0
    best: dict | None = None
    out = Path(out) if out is not None else None
    if out is not None and resume and out.exists():
        ck = load_checkpoint(out)
        if {**asdict(ck["config"]), "iterations": 0} != {**asdict(config), "iterations": 0}:
            raise CheckpointError(f"{out}: it was trained with other settings; remove it or pass the same settings "
                                  f"(only iterations may change, to train further)")
        for key in ("train", "validation"):
            if meta and key in meta and key in ck["meta"] and list(meta[key]) != list(ck["meta"][key]):
                raise CheckpointError(f"{out}: it was trained on other {key} problems; remove it or use the same split")
        net.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        start, history = int(ck["iteration"]), ck["history"]
        best = ck.get("best") if validation is not None else None  # a best state means something only with validation

    demo, samp, log_q, demo_log_q = loss_inputs(problems)
    val = loss_inputs(validation) if validation is not None else None
    sets = random_choice_sets(config)
    bar = tqdm(range(start, config.iterations), desc="IRL", unit="update", disable=not progress, initial=start,
               total=config.iterations)
    for it in bar:
        t0 = time.perf_counter()
        optimizer.zero_grad()
        loss, ess = irl_loss(net, demo, samp, log_q, demo_log_q, config.estimator, sets)
        rec = {"iteration": it + 1, "loss": float(loss.detach()), "ess_mean": float(ess.mean()), "ess_min": float(ess.min())}
        if val is not None:  # the same parameters as "loss": before this update's step
            with torch.no_grad():
                rec["val_loss"] = float(irl_loss(net, *val, config.estimator, sets)[0])
            if best is None or rec["val_loss"] < best["val_loss"]:
                best = {"model": {k: v.detach().clone() for k, v in net.state_dict().items()}, "iteration": it,
                        "val_loss": rec["val_loss"]}
        loss.backward()
        optimizer.step()
        rec["seconds"] = time.perf_counter() - t0
        history.append(rec)
        bar.set_postfix(loss=f"{rec['loss']:.3f}", ess=f"{rec['ess_mean']:.1f}")
        if val is not None and it + 1 == config.iterations:  # the final state too
            with torch.no_grad():
                final = float(irl_loss(net, *val, config.estimator, sets)[0])
            if final < best["val_loss"]:
                best = {"model": {k: v.detach().clone() for k, v in net.state_dict().items()}, "iteration": it + 1,
                        "val_loss": final}
        if out is not None and ((it + 1) % config.checkpoint_every == 0 or it + 1 == config.iterations):
            save_checkpoint(out, net, optimizer, it + 1, config, history, meta or {}, best)
    if best is not None:
        net.load_state_dict(best["model"])
    return TrainResult(net.eval(), history)
