"""Maximum-Entropy deep IRL in continuous state and action spaces (DESIGN §7; seed eq. 1-5).

Model. For one problem (starts, goals) the demonstrations' action sequences have density
``P(a) = exp(R_theta(zeta(a))) / Z(theta)`` with the reward summed over robots and steps

``R_theta(zeta) = sum_{t=1..T} sum_i g_theta(f_i(s_t))``

(``g_theta`` a small MLP over the per-robot features of :mod:`narrowpass.irl.features`; a fixed
horizon ``T`` with the absorbing goal: trajectories are padded with their last state, and a
robot at its goal has no more actions).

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

The seed's Alg. 1 is kept as ``estimator="unweighted"``: ``log sum exp R`` over the sample set
*with the demonstration added* and no ``1/q`` correction. It learns roughly ``r - log q`` of the
sampler, which is biased whenever the samples are not uniform.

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
from narrowpass.fileio import atomic_write_bytes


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
    lr: float = 3e-3
    weight_decay: float = 1e-4
    iterations: int = 300
    estimator: Literal["importance", "unweighted"] = "importance"
    # Where the samples come from: noisy path trackers with an exact density ("trackers"), or fresh
    # draws of the expert's own candidate planner paths ("planner"; log q = 0 relative to that base
    # measure, see the module docstring).
    proposal: Literal["trackers", "planner"] = "trackers"
    seed: int = 0
    safety_radius: float = 0.6
    checkpoint_every: int = 50
    # Noisy executions of each demonstrated path (the proposal's tracker noise) that stand in for
    # the recorded, noise-free demonstration in the loss; 0 = use the recorded demonstration.
    demo_rollouts: int = 0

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
        if self.proposal not in ("trackers", "planner"):
            raise ConfigError("proposal", f"must be 'trackers' or 'planner', got {self.proposal!r}")
        if self.proposal == "planner" and self.demo_rollouts:
            raise ConfigError("demo_rollouts", "noisy demonstration rollouts need proposal='trackers'")
        if self.estimator not in ("importance", "unweighted"):
            raise ConfigError("estimator", f"must be 'importance' or 'unweighted', got {self.estimator!r}")


def reward_network(num_features: int, hidden: int):
    """``g_theta``: features ``(..., F)`` -> per-robot step reward ``(...,)``."""
    import torch.nn as nn

    return nn.Sequential(nn.Linear(num_features, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                         nn.Linear(hidden, 1), nn.Flatten(-2))


def trajectory_reward(net, feats):
    """``R_theta`` of trajectories with features ``(..., T + 1, 2, F)``: sum over robots and ``t >= 1``."""
    return net(feats[..., 1:, :, :]).sum(dim=(-1, -2))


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


def build_problems(dataset, config: IRLConfig, episodes: list[int] | None = None, progress: bool = True,
                   backend: str = "local", workers: int = 1) -> ProblemSet:
    """Proposal paths, samples and features for the demonstrations ``episodes`` of ``dataset``.

    Problems are independent jobs on the parallel backend of :mod:`narrowpass.parallel` (local
    processes or Ray); each is seeded by ``[config.seed, problem_index]``, so the result does not
    depend on the backend or the number of workers.
    """
    from tqdm import tqdm

    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.features import robot_features
    from narrowpass.parallel import make_backend

    cfg = dataset.sim_config
    model = CollisionModel(dataset.grid, cfg.robot_size, cfg.margin)
    episodes = list(range(len(dataset))) if episodes is None else list(episodes)
    jobs = [(dataset.grid, cfg, dataset.expert, dataset.episodes[e], config, e) for e in episodes]
    pool = make_backend(backend, workers)
    done: dict[int, tuple] = {}
    try:
        for e, res in tqdm(pool.imap_unordered(_problem_samples, jobs), total=len(jobs), desc="IRL samples",
                           unit="problem", disable=not progress):
            done[e] = res
    finally:
        pool.close()
    demo_pos_a, samp_pos_a, log_q, demo_lq, roll_pos, roll_lq = (np.stack([np.asarray(done[e][k]) for e in episodes])
                                                                 for k in range(6))
    goals_a = np.stack([dataset.episodes[e].goals for e in episodes])
    demo_f = robot_features(model, demo_pos_a, goals_a, cfg.step_length, cfg.goal_tolerance, config.safety_radius)

    def batch(pos: np.ndarray) -> np.ndarray:
        return problem_features(model, cfg, pos, goals_a, config.safety_radius)

    return ProblemSet(demo_f, batch(samp_pos_a), log_q, demo_lq, samp_pos_a, demo_pos_a, goals_a, batch(roll_pos), roll_lq)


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


def irl_loss(net, demo_feats, sample_feats, log_q, demo_log_q, estimator: str = "importance"):
    """``(loss, per-problem ESS)`` of the estimator (tensors; see the module docstring).

    ``demo_feats`` is ``(P, T + 1, 2, F)`` (one demonstration per problem) or ``(P, M, T + 1, 2, F)``
    (``M`` per problem, e.g. noisy executions of the demonstrated path), ``demo_log_q`` ``(P,)`` or
    ``(P, M)``. The demonstrations join their problem's sample set (with their density under the
    proposal, which has a component around the demonstration), as in Guided Cost Learning; without
    them the estimate of ``log Z`` can fall below ``R(demo)`` and the loss is unbounded below.
    """
    import torch

    if demo_feats.dim() == sample_feats.dim() - 1:
        demo_feats, demo_log_q = demo_feats[:, None], demo_log_q[:, None]
    r_demo = trajectory_reward(net, demo_feats)  # (P, M)
    r_samp = trajectory_reward(net, sample_feats)  # (P, J)
    if estimator == "importance":
        logw = torch.cat([r_samp - log_q, r_demo - demo_log_q], dim=1)
        log_z = torch.logsumexp(logw, dim=1) - math.log(logw.shape[1])
    else:
        logw = torch.cat([r_samp, r_demo], dim=1)
        log_z = torch.logsumexp(logw, dim=1)
    w = torch.softmax(logw.detach(), dim=1)
    ess = 1.0 / (w**2).sum(dim=1)
    return (log_z - r_demo.mean(dim=1)).mean(), ess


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
    import torch

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: file does not exist")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, wrong format, unsafe content
        raise CheckpointError(f"{path}: not a readable reward checkpoint (truncated or corrupted?): {exc}") from exc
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
    net = reward_network(NUM_FEATURES, ck["config"].hidden)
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
    net = reward_network(NUM_FEATURES, config.hidden)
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

    def tensors(ps: ProblemSet):
        pos_feats, pos_log_q = ps.positives()
        return (torch.as_tensor(pos_feats), torch.as_tensor(ps.sample_feats), torch.as_tensor(ps.log_q, dtype=torch.float32),
                torch.as_tensor(pos_log_q, dtype=torch.float32))

    demo, samp, log_q, demo_log_q = tensors(problems)
    val = tensors(validation) if validation is not None else None
    bar = tqdm(range(start, config.iterations), desc="IRL", unit="update", disable=not progress, initial=start,
               total=config.iterations)
    for it in bar:
        t0 = time.perf_counter()
        optimizer.zero_grad()
        loss, ess = irl_loss(net, demo, samp, log_q, demo_log_q, config.estimator)
        rec = {"iteration": it + 1, "loss": float(loss.detach()), "ess_mean": float(ess.mean()), "ess_min": float(ess.min())}
        if val is not None:  # the same parameters as "loss": before this update's step
            with torch.no_grad():
                rec["val_loss"] = float(irl_loss(net, *val, config.estimator)[0])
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
                final = float(irl_loss(net, *val, config.estimator)[0])
            if final < best["val_loss"]:
                best = {"model": {k: v.detach().clone() for k, v in net.state_dict().items()}, "iteration": it + 1,
                        "val_loss": final}
        if out is not None and ((it + 1) % config.checkpoint_every == 0 or it + 1 == config.iterations):
            save_checkpoint(out, net, optimizer, it + 1, config, history, meta or {}, best)
    if best is not None:
        net.load_state_dict(best["model"])
    return TrainResult(net.eval(), history)
