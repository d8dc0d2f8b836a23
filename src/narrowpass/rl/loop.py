"""The RL-IRL loop (seed Fig. 2; docs/irl.md, docs/learning.md): alternate reward updates and policy updates,
feeding the policy's rollouts back into the IRL sample sets.

Start: a MaxEnt reward checkpoint (``narrowpass irl``; its settings and its training/held-out
split are reused) and a policy checkpoint. Round ``r = 1 .. rounds``:

1. **Samples.** Roll the current policy out ``policy_samples`` times on every training problem
   (:class:`~narrowpass.rl.policy_proposal.PolicyProposal`, seeded by ``[seed, r]``), each rollout
   with its exact density under that policy, and add them to the problems' sample sets. Samples
   of earlier rounds stay: every stratum keeps its own proposal's density, which keeps the
   estimate of ``Z`` unbiased (:func:`narrowpass.irl.samples.with_samples`), and is the
   "sample buffer" of Guided Cost Learning.
2. **Reward.** ``irl_updates`` more updates of the MaxEnt loss from the previous round's reward
   (:func:`narrowpass.irl.maxent.train` resumed with a larger ``iterations``; round 1 starts from
   the initial checkpoint's best validation state when it has one). The initial reward must use
   the tracker proposals (``proposal="trackers"``): policy rollouts carry densities over actions.
3. **Policy.** ``ppo_timesteps`` PPO steps on the new reward (``reward="learned"``), starting
   from the previous round's policy.

Every round writes ``<out>/round_<r>/`` (``samples.npz``, ``reward.pt``, ``ppo/``) and appends to
``<out>/loop.json``: the effective sample size and loss of the reward updates, the Spearman
correlation of the reward with ``-c*`` on the held-out problems' tracker samples, and the policy's
training success rate. A finished round is never redone, so rerunning the same command resumes
after the last finished one (and PPO and IRL resume inside an unfinished round); a larger
``rounds`` runs more.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.fileio import atomic_write_bytes, load_npz_arrays, load_torch_file, save_npz_arrays

if TYPE_CHECKING:
    from narrowpass.rl.ppo import PPOConfig


@dataclass(frozen=True)
class LoopConfig:
    demos: str
    init_reward: str  # MaxEnt reward checkpoint (narrowpass irl) with a held-out split
    init_policy: str  # policy checkpoint the first round's PPO starts from
    rounds: int = 3
    policy_samples: int = 16  # rollouts per training problem and round
    irl_updates: int = 30
    ppo_timesteps: int = 50_000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("rounds", "policy_samples", "irl_updates", "ppo_timesteps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        for name in ("demos", "init_reward", "init_policy"):
            if not getattr(self, name):
                raise ConfigError(name, "is required")


def _save_samples(path: Path, positions: np.ndarray, log_q: np.ndarray) -> None:
    save_npz_arrays(path, positions=positions, log_q=log_q)


def _load_samples(path: Path) -> tuple[np.ndarray, np.ndarray]:
    f = load_npz_arrays(path, ("positions", "log_q"), "policy sample file; delete the round folder", _SamplesError)
    return f["positions"], f["log_q"]


class _SamplesError(ConfigError):
    def __init__(self, message: str) -> None:
        super().__init__("out", message)


def _start_from(src: Path, dst: Path) -> None:
    """Copy reward checkpoint ``src`` to ``dst`` to train further, from its best validation state when it
    has one (the reward ``load_reward`` and ``irl-eval`` report), else from its last state."""
    import torch

    from narrowpass.irl.checkpoint import CheckpointError

    ck = load_torch_file(src, "reward checkpoint", CheckpointError)
    if "best" in ck:
        ck["model"] = ck.pop("best")["model"]
    buf = io.BytesIO()
    torch.save(ck, buf)
    atomic_write_bytes(dst, buf.getvalue())


def rl_irl_loop(config: LoopConfig, out: str | Path, ppo_config: PPOConfig | None = None, progress: bool = True,
                command: str = "", workers: int = 1) -> Path:
    """Run (or resume) the loop; returns the last round's policy checkpoint."""
    import torch

    from narrowpass.demos import load_dataset
    from narrowpass.demos.expert import ExpertConfig
    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.checkpoint import load_checkpoint
    from narrowpass.irl.loss import trajectory_reward
    from narrowpass.irl.maxent import train
    from narrowpass.irl.metrics import spearman, true_returns
    from narrowpass.irl.samples import build_problems, problem_features, with_samples
    from narrowpass.rl.policy import load_policy, uses_proprioception
    from narrowpass.rl.policy_proposal import PolicyProposal
    from narrowpass.rl.ppo import PPOConfig, train_ppo

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "loop.json"
    log = json.loads(log_path.read_text()) if log_path.exists() else {"config": asdict(config), "rounds": []}
    if {**log["config"], "rounds": 0} != {**asdict(config), "rounds": 0}:
        raise ConfigError("out", f"{log_path} was written with other settings; use another --out or the same settings "
                                 f"(only rounds may change, to run more)")
    log["config"] = asdict(config)
    if len(log["rounds"]) >= config.rounds:
        return out / f"round_{config.rounds}" / "ppo" / "policy.pt"
    ds = load_dataset(config.demos, load_observations=False)
    init = load_checkpoint(config.init_reward)
    irl_cfg = init["config"]
    if irl_cfg.proposal != "trackers":
        # Policy rollouts carry a density over actions; planner samples one relative to the planner.
        raise ConfigError("init_reward", f"{config.init_reward} was trained with proposal={irl_cfg.proposal!r}; the loop "
                                         f"adds policy rollouts, whose densities need proposal='trackers'")
    train_ids, test_ids = init["meta"].get("train"), init["meta"].get("test")
    if not train_ids or not test_ids:
        raise ConfigError("init_reward", f"{config.init_reward} records no training/held-out split (train it with "
                                         f"narrowpass irl --holdout > 0)")
    problems = build_problems(ds, irl_cfg, train_ids, progress=progress, workers=workers)
    held_out = build_problems(ds, irl_cfg, test_ids, progress=progress, workers=workers)
    model = CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin)
    cost = ExpertConfig.from_dict(ds.expert).cost
    truth = true_returns(held_out.sample_positions, held_out.goals, model, cost, ds.sim_config.goal_tolerance)
    starts = problems.demo_positions[:, 0]
    ppo_base = ppo_config or PPOConfig()
    # the policy keeps the observation it started with (a proprioceptive one keeps its motion input)
    start_policy, _ = load_policy(config.init_policy)
    ppo_base = replace(ppo_base, proprioception=ppo_base.proprioception or uses_proprioception(start_policy))
    reward_path, policy_path = Path(config.init_reward), Path(config.init_policy)
    iterations = int(init["iteration"])
    for r in range(1, config.rounds + 1):
        rdir = out / f"round_{r}"
        rdir.mkdir(exist_ok=True)
        # 1. samples of the current policy, with their exact densities
        samples_path = rdir / "samples.npz"
        if not samples_path.exists():
            policy, _ = load_policy(policy_path)
            s = PolicyProposal(policy, ds.sim_config).sample(ds.grid, starts, problems.goals, config.policy_samples,
                                                             irl_cfg.horizon, np.random.default_rng([config.seed, r]))
            p = len(problems)
            _save_samples(samples_path, s.positions.reshape(p, config.policy_samples, *s.positions.shape[1:]),
                          s.log_q.reshape(p, config.policy_samples))
        pos, log_q = _load_samples(samples_path)
        problems = with_samples(problems, problem_features(model, ds.sim_config, pos, problems.goals,
                                                           irl_cfg.safety_radius), log_q, pos)
        iterations += config.irl_updates
        if r <= len(log["rounds"]):  # finished earlier
            reward_path, policy_path = rdir / "reward.pt", rdir / "ppo" / "policy.pt"
            continue
        # 2. reward updates from the previous round's reward, on the grown sample sets
        new_reward = rdir / "reward.pt"
        if not new_reward.exists():
            _start_from(reward_path, new_reward)
        result = train(problems, replace(irl_cfg, iterations=iterations), new_reward, progress=progress,
                       meta={**init["meta"], "loop_round": r, "command": command})
        hist = [h for h in result.history if h["iteration"] > iterations - config.irl_updates]
        # 3. PPO on the new reward from the previous round's policy
        ppo_cfg = replace(ppo_base, reward="learned", reward_checkpoint=str(new_reward), init_policy=str(policy_path),
                          demos="", demo_resets=0.0, total_timesteps=config.ppo_timesteps, seed=config.seed + r)
        policy_path = train_ppo(ppo_cfg, rdir / "ppo", progress=progress, command=command)
        reward_path = new_reward
        with torch.no_grad():
            ret = trajectory_reward(result.net, torch.as_tensor(held_out.sample_feats)).numpy()
        curve = json.loads((rdir / "ppo" / "curve.json").read_text())
        reached = np.linalg.norm(pos[:, :, -1] - problems.goals[:, None], axis=-1) <= ds.sim_config.goal_tolerance
        rec = {"round": r, "policy_samples_per_problem": int(problems.sample_feats.shape[1] - irl_cfg.samples_per_problem),
               "policy_samples_reached": float(reached.all(axis=-1).mean()),
               "ess_mean": float(np.mean([h["ess_mean"] for h in hist])), "loss": hist[-1]["loss"],
               "heldout_spearman": spearman(ret, truth), "ppo_episodes": len(curve),
               "ppo_success": float(np.mean([c["success"] for c in curve])) if curve else 0.0}
        log["rounds"].append(rec)
        atomic_write_bytes(log_path, json.dumps(log, indent=2).encode())
    return policy_path
