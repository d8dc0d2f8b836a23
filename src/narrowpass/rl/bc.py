"""Behaviour cloning of the shared per-robot policy on demonstrations (a baseline, and the warm
start of PPO).

Every (observation, action) pair of every robot while it is still on its way (steps before it
first reaches its goal; waiting steps included, they are how the expert lets the other robot
pass) is a sample. The policy maximizes the exact log density of the demonstrated action under
its tanh-squashed Gaussian, ``log pi(a / vmax | o)`` (demonstrations are recorded at 0.95 vmax,
strictly inside the squashing range), with minibatch Adam; the best epoch on a held-out split
of whole demonstrations is kept.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from narrowpass.errors import ConfigError

if TYPE_CHECKING:
    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.rl.policy import SquashedGaussianPolicy


@dataclass(frozen=True)
class BCConfig:
    epochs: int = 15
    batch_size: int = 256
    lr: float = 1e-3
    validation: float = 0.1  # fraction of demonstrations held out
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"bc.{name}", f"must be a positive integer, got {v!r}")
        if not (self.lr > 0):
            raise ConfigError("bc.lr", f"must be positive, got {self.lr!r}")
        if not (0 <= self.validation < 1):
            raise ConfigError("bc.validation", f"must be in [0, 1), got {self.validation!r}")


def demonstration_steps(dataset: DemoDataset, episodes: list[int] | None = None,
                        view_pixels: int | None = None) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """``(observations {"image": (N, 4, P, P) uint8, "goal": (N, 3), "motion": (N, 3)}, actions (N, 2)
    in units of vmax, index (N, 3) = (episode, step, robot))`` of every robot step before its first
    arrival (``motion``: the previous step's displacement in units of ``vmax dt``, never blocked -
    demonstrations are collision-free - as :attr:`~narrowpass.sim.TwoRobotSim.motion` has it).
    Images are re-rendered at ``view_pixels`` (100, 50 or 25; default the dataset's own)."""
    cfg = dataset.sim_config
    images, goals, motions, actions, index = [], [], [], [], []
    for e in episodes if episodes is not None else range(len(dataset)):
        ep = dataset.episodes[e]
        img, g = dataset.robot_observations(e, view_pixels)
        d = np.linalg.norm(ep.positions - ep.goals, axis=-1)  # (T + 1, 2)
        motion = np.zeros((len(ep.positions), 2, 3))
        motion[1:, :, :2] = np.diff(ep.positions, axis=0) / cfg.step_length
        for i in range(2):
            arrived = np.flatnonzero(d[:, i] <= cfg.goal_tolerance)
            n = min(len(ep.actions), int(arrived[0]) if arrived.size else len(ep.actions))
            images.append(img[:n, i])
            goals.append(g[:n, i])
            motions.append(motion[:n, i])
            actions.append(ep.actions[:n, i] / cfg.vmax)
            index.append(np.stack([np.full(n, e), np.arange(n), np.full(n, i)], axis=1))
    return ({"image": np.concatenate(images), "goal": np.concatenate(goals).astype(np.float32),
             "motion": np.concatenate(motions).astype(np.float32)},
            np.concatenate(actions).astype(np.float32), np.concatenate(index).astype(np.int64))


def demonstration_pairs(dataset: DemoDataset, episodes: list[int] | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``(observations, actions)`` of :func:`demonstration_steps`."""
    obs, actions, _ = demonstration_steps(dataset, episodes)
    return obs, actions


def batch_log_prob(policy: SquashedGaussianPolicy, obs: dict[str, np.ndarray], actions: np.ndarray,
                   idx: np.ndarray) -> torch.Tensor:
    """``log pi(actions[idx] | obs[idx])`` of the squashed policy for rows ``idx`` of numpy observations."""
    from narrowpass.rl.policy import observation_tensors, uses_proprioception

    o = observation_tensors(obs["image"][idx], obs["goal"][idx], obs["motion"][idx] if uses_proprioception(policy) else None)
    return policy.log_prob(o, torch.as_tensor(actions[idx]))


def behaviour_cloning(policy: SquashedGaussianPolicy, dataset: DemoDataset, config: BCConfig = BCConfig(),
                      progress: bool = True) -> list[dict]:
    """Fit ``policy`` (a :class:`~narrowpass.rl.policy.SquashedGaussianPolicy`) in place; returns per-epoch logs.

    The validation split and the minibatches come from ``np.random.default_rng(config.seed)``; the
    fit draws no torch random numbers, so the caller's random state is left as it was."""
    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(dataset))
    n_val = int(round(config.validation * len(dataset)))
    val_obs, val_act = demonstration_pairs(dataset, sorted(order[:n_val].tolist())) if n_val else (None, None)
    obs, act = demonstration_pairs(dataset, sorted(order[n_val:].tolist()))
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr)
    best, best_state, history = -np.inf, None, []
    bar = tqdm(range(config.epochs), desc="behaviour cloning", unit="epoch", disable=not progress)
    for epoch in bar:
        policy.train()
        perm = rng.permutation(len(act))
        losses = []
        for start in range(0, len(perm), config.batch_size):
            idx = perm[start:start + config.batch_size]
            loss = -batch_log_prob(policy, obs, act, idx).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        rec = {"epoch": epoch + 1, "train_nll": float(np.mean(losses))}
        if val_act is not None:
            policy.eval()
            with torch.no_grad():
                total = sum(float(batch_log_prob(policy, val_obs, val_act, np.arange(s, min(s + 1024, len(val_act)))).sum())
                            for s in range(0, len(val_act), 1024))
            rec["val_log_lik"] = total / len(val_act)
            if rec["val_log_lik"] > best:
                best = rec["val_log_lik"]
                best_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        history.append(rec)
        bar.set_postfix({k: f"{v:.3f}" for k, v in rec.items() if k != "epoch"})
    if best_state is not None:
        policy.load_state_dict(best_state)
    return history


def train_bc(demos: str | Path, config: BCConfig, out: str | Path, progress: bool = True, command: str = "") -> Path:
    """Behaviour cloning of a fresh policy on the dataset ``demos``; writes and returns ``<out>/policy.pt``."""
    from narrowpass.demos import load_dataset
    from narrowpass.envs.pettingzoo import robot_observation_space
    from narrowpass.rl.policy import make_policy, save_policy

    ds = load_dataset(demos, load_observations=False)
    with torch.random.fork_rng(devices=[]):  # seeded initial weights; the caller's random state stays
        torch.manual_seed(config.seed)
        policy = make_policy(robot_observation_space(ds.sim_config, 20.0))
    history = behaviour_cloning(policy, ds, config, progress=progress)
    path = Path(out) / "policy.pt"
    save_policy(path, policy, {"command": command, "algo": "bc", "config": {**asdict(config), "demos": str(demos)},
                               "history": history})
    return path
