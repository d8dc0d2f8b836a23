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

The seed's Alg. 1 is kept as ``estimator="unweighted"``: ``log sum exp R`` over the sample set
*with the demonstration added* and no ``1/q`` correction. It learns roughly ``r - log q`` of the
sampler, which is biased whenever the samples are not uniform.

Training is full-batch Adam over all problems; samples are drawn once (the proposals do not
depend on ``theta``); checkpoints are written atomically every ``checkpoint_every`` iterations
and ``train`` resumes from one (``torch.load(weights_only=True)``).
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
    seed: int = 0
    safety_radius: float = 0.6
    checkpoint_every: int = 50

    def __post_init__(self) -> None:
        for name in ("horizon", "samples_per_problem", "paths_per_problem", "hidden", "iterations", "checkpoint_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        for name in ("sigma", "lr", "safety_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ConfigError(name, f"must be a positive number, got {v!r}")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            raise ConfigError("weight_decay", f"must be a non-negative number, got {self.weight_decay!r}")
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

    from narrowpass.irl.features import robot_features

    f = robot_features(model, np.stack([previous, positions], axis=1), goals, config.step_length, config.goal_tolerance,
                       safety_radius)[:, 1]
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

    def __len__(self) -> int:
        return len(self.goals)

    def subset(self, index) -> ProblemSet:
        """The problems ``index`` (a sequence of problem positions), in that order."""
        index = np.asarray(index, dtype=np.int64)
        return ProblemSet(*(getattr(self, f.name)[index] for f in fields(self)))


def build_problems(dataset, config: IRLConfig, episodes: list[int] | None = None, progress: bool = True) -> ProblemSet:
    """Proposal paths, samples and features for the demonstrations ``episodes`` of ``dataset``."""
    from tqdm import tqdm

    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.features import pad_absorbing, robot_features
    from narrowpass.demos.expert import ExpertConfig, candidate_paths
    from narrowpass.irl.proposals import PathTrackerMixture
    from narrowpass.planning import PlanningProblem, time_parameterize

    cfg = dataset.sim_config
    model = CollisionModel(dataset.grid, cfg.robot_size, cfg.margin)
    expert = ExpertConfig.from_dict(dataset.expert)
    expert = replace(expert, candidates=config.paths_per_problem)
    step = 0.9 * cfg.step_length  # leave the tracker room to catch up
    episodes = list(range(len(dataset))) if episodes is None else episodes
    demo_pos, samp_pos, log_q, goals, demo_lq = [], [], [], [], []
    for e in tqdm(episodes, desc="IRL samples", unit="problem", disable=not progress):
        ep = dataset.episodes[e]
        rng = np.random.default_rng([config.seed, ep.problem_index])
        problem = PlanningProblem(dataset.grid, ep.starts, ep.goals, robot_size=cfg.robot_size, margin=cfg.margin)
        # Planner paths improved for the expert's cost keep clear of corners, which a noisy tracker
        # with blocked-move dynamics would otherwise get stuck on.
        found, _, _, _ = candidate_paths(problem, expert, step, rng)
        paths = [time_parameterize(p, step) for p in found if p is not None]
        if not paths:
            raise ConfigError("dataset", f"episode {e}: the planner found no proposal path for its problem")
        # The demonstration's own path is one more component (it "stands for the demos"), so that the
        # demonstration itself can join the sample set with an exact density.
        demo = pad_absorbing(ep.positions, config.horizon)
        mixture = PathTrackerMixture([*paths, demo.reshape(-1, 4)], cfg, sigma=config.sigma)
        s = mixture.sample(dataset.grid, ep.starts, ep.goals, config.samples_per_problem, config.horizon, rng)
        d_goal = np.linalg.norm(demo[:-1] - ep.goals, axis=-1)
        demo_active = np.cumsum(d_goal <= cfg.goal_tolerance, axis=0) == 0  # parked after the first arrival
        demo_u = np.zeros((config.horizon, 2, 2))
        demo_u[: len(ep.actions)] = np.arctanh(np.clip(ep.actions / cfg.vmax, -1 + 1e-12, 1 - 1e-12))
        demo_active[len(ep.actions):] = False
        demo_lq.append(float(mixture.log_density(demo[None], demo_u[None], demo_active[None])[0]))
        demo_pos.append(demo)
        samp_pos.append(s.positions)
        log_q.append(s.log_q)
        goals.append(ep.goals)
    demo_pos_a, samp_pos_a, goals_a = np.stack(demo_pos), np.stack(samp_pos), np.stack(goals)
    p, j = samp_pos_a.shape[:2]

    def feats(pos: np.ndarray, g: np.ndarray) -> np.ndarray:
        return robot_features(model, pos, g, cfg.step_length, cfg.goal_tolerance, config.safety_radius)

    demo_f = feats(demo_pos_a, goals_a)
    samp_f = feats(samp_pos_a.reshape(p * j, *samp_pos_a.shape[2:]), np.repeat(goals_a, j, axis=0))
    return ProblemSet(demo_f, samp_f.reshape(p, j, *samp_f.shape[1:]), np.stack(log_q), np.asarray(demo_lq),
                      samp_pos_a, demo_pos_a, goals_a)


def irl_loss(net, demo_feats, sample_feats, log_q, demo_log_q, estimator: str = "importance"):
    """``(loss, per-problem ESS)`` of the estimator (tensors; see the module docstring).

    The demonstration joins its problem's sample set (with its density under the proposal, which
    has a component around the demonstration), as in Guided Cost Learning; without it the
    estimate of ``log Z`` can fall below ``R(demo)`` and the loss is unbounded below.
    """
    import torch

    r_demo = trajectory_reward(net, demo_feats)  # (P,)
    r_samp = trajectory_reward(net, sample_feats)  # (P, J)
    if estimator == "importance":
        logw = torch.cat([r_samp - log_q, (r_demo - demo_log_q)[:, None]], dim=1)
        log_z = torch.logsumexp(logw, dim=1) - math.log(logw.shape[1])
    else:
        logw = torch.cat([r_samp, r_demo[:, None]], dim=1)
        log_z = torch.logsumexp(logw, dim=1)
    w = torch.softmax(logw.detach(), dim=1)
    ess = 1.0 / (w**2).sum(dim=1)
    return (log_z - r_demo).mean(), ess


@dataclass
class TrainResult:
    net: object
    history: list[dict] = field(default_factory=list)


def _save_checkpoint(path: Path, net, optimizer, iteration: int, config: IRLConfig, history: list[dict],
                     meta: dict) -> None:
    import torch

    buf = io.BytesIO()
    torch.save({"format": "narrowpass-reward", "version": 1, "model": net.state_dict(),
                "optimizer": optimizer.state_dict(), "iteration": iteration, "config": json.dumps(asdict(config)),
                "history": json.dumps(history), "meta": json.dumps(meta)}, buf)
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
    """The reward network ``g_theta`` of a checkpoint, in eval mode, and its config."""
    from narrowpass.irl.features import NUM_FEATURES

    ck = load_checkpoint(path)
    net = reward_network(NUM_FEATURES, ck["config"].hidden)
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit the network: {exc}") from exc
    return net.eval(), ck["config"]


def train(problems: ProblemSet, config: IRLConfig, out: str | Path | None = None, resume: bool = True,
          progress: bool = True, meta: dict | None = None) -> TrainResult:
    """Fit ``g_theta`` on ``problems`` by minimizing the estimator's loss; checkpoint to ``out``."""
    import torch
    from tqdm import tqdm

    from narrowpass.irl.features import NUM_FEATURES

    torch.manual_seed(config.seed)
    net = reward_network(NUM_FEATURES, config.hidden)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict] = []
    start = 0
    out = Path(out) if out is not None else None
    if out is not None and resume and out.exists():
        ck = load_checkpoint(out)
        if asdict(ck["config"]) != asdict(config):
            raise CheckpointError(f"{out}: it was trained with other settings; remove it or pass the same settings")
        net.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        start, history = int(ck["iteration"]), ck["history"]
    demo = torch.as_tensor(problems.demo_feats)
    samp = torch.as_tensor(problems.sample_feats)
    log_q = torch.as_tensor(problems.log_q, dtype=torch.float32)
    demo_log_q = torch.as_tensor(problems.demo_log_q, dtype=torch.float32)
    bar = tqdm(range(start, config.iterations), desc="IRL", unit="update", disable=not progress, initial=start,
               total=config.iterations)
    for it in bar:
        t0 = time.perf_counter()
        optimizer.zero_grad()
        loss, ess = irl_loss(net, demo, samp, log_q, demo_log_q, config.estimator)
        loss.backward()
        optimizer.step()
        rec = {"iteration": it + 1, "loss": float(loss.detach()), "ess_mean": float(ess.mean()), "ess_min": float(ess.min()),
               "seconds": time.perf_counter() - t0}
        history.append(rec)
        bar.set_postfix(loss=f"{rec['loss']:.3f}", ess=f"{rec['ess_mean']:.1f}")
        if out is not None and ((it + 1) % config.checkpoint_every == 0 or it + 1 == config.iterations):
            _save_checkpoint(out, net, optimizer, it + 1, config, history, meta or {})
    return TrainResult(net.eval(), history)
