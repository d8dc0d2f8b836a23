"""GAIL for the fast learner (Ho & Ermon 2016), with a state-only discriminator on the IRL features.

The discriminator ``D_phi(f) = sigmoid(d_phi(f))`` sees one robot's step at a time, through the
same per-robot features ``f_i(s_t)`` of the step ``s_{t-1} -> s_t`` as the learned IRL reward
(:mod:`narrowpass.irl.features`: distance to its goal and its change, clearance, the other
robot's distance, speed, at-goal), and is an MLP of the same kind (:func:`narrowpass.irl.networks.reward_network`).
It is trained to tell the demonstrations' robot steps (label 1) from the policy's (label 0):

``L(phi) = -mean_expert log D(f) - mean_policy log(1 - D(f))``

with Adam, ``epochs`` passes of minibatches over each rollout's robot steps and as many expert
steps drawn at random. The policy's reward for a robot step is, by ``form``:

* ``"log_d"`` (default): ``log D(f) = -softplus(-d_phi(f))``, at most 0 and at least ``-clip``:
  a cost, like the expert's ``c*``, so that an episode pays for every step it lasts and arriving
  (which ends it) is worth reaching;
* ``"logit"``: ``d_phi(f) = log D - log(1 - D)`` (Fu et al. 2018's form), clipped to ``[-clip, clip]``.
  Measured here, it fails (results log, 2026-12-18): the demonstrations hold robots waiting for
  the other to pass, so standing still is expert-like, earns a positive reward, and within
  300,000 steps all three seeds learned to stand until the 400-step limit (0 % of fresh problems
  at 600,000 steps). ``-log(1 - D)``, GAIL's original form, is positive everywhere and has the
  same bias towards lasting (Kostrikov et al. 2019).

Every robot step before both robots have
arrived counts, a parked robot's included, as in the demonstrations' features and in the
learned reward (:class:`~narrowpass.rl.reward.LearnedReward`).

The discriminator is the ``reward_fn`` of :class:`~narrowpass.rl.reward.RewardSwapVecEnv`:
:meth:`Discriminator.reward` prices a step with the current ``phi`` and keeps its features;
:meth:`Discriminator.update` runs after each rollout, on that rollout's features, before the
PPO update. Its state (network, Adam, random generator) is part of the fast learner's
checkpoint, so a run resumes exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from narrowpass.errors import ConfigError

if TYPE_CHECKING:
    from narrowpass.geometry import CollisionModel
    from narrowpass.sim import SimConfig


DISCRIMINATOR_REWARDS = ("log_d", "logit")
"""The forms of the policy's reward from a discriminator, GAIL's or AIRL's (module docstring)."""


def discriminator_reward(logit: np.ndarray, form: str, clip: float) -> np.ndarray:
    """The policy's reward from the discriminator's ``logit D``: ``log D = log sigmoid(logit)`` in
    ``[-clip, 0]`` (``"log_d"``) or the logit itself in ``[-clip, clip]`` (``"logit"``)."""
    if form == "log_d":
        return np.maximum(-np.logaddexp(0.0, -logit), -clip)
    return np.clip(logit, -clip, clip)


def expert_step_features(demos: str | Path, safety_radius: float = 0.6, sim_config: SimConfig | None = None) -> np.ndarray:
    """``float32 (M, F)``: the features of every robot step of the demonstrations ``demos`` (both
    robots, steps ``1 .. T_e``, until both have arrived). With ``sim_config``, a dataset of another
    map, robot or goal tolerance than the fast learner's world is refused (a ``ConfigError`` on ``demos``)."""
    from narrowpass.demos import load_dataset
    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.features import robot_features
    from narrowpass.irl.loss import live_steps

    ds = load_dataset(demos, load_observations=False)
    if sim_config is not None:
        from narrowpass.rl.vec_env import check_reference_demonstrations

        check_reference_demonstrations(ds, demos, sim_config, "demos")
    cfg = ds.sim_config
    model = CollisionModel(ds.grid, cfg.robot_size, cfg.margin)
    rows = []
    for ep in ds.episodes:
        f = robot_features(model, ep.positions[None], ep.goals[None], cfg.step_length, cfg.goal_tolerance, safety_radius)
        live = live_steps(f)[0]  # (T,): steps before both were at their goals
        rows.append(f[0, 1:][live].reshape(-1, f.shape[-1]))
    if not rows:
        raise ConfigError("demos", f"{demos} holds no demonstrations")
    return np.concatenate(rows).astype(np.float32)


class Discriminator:
    """The GAIL discriminator and reward (module docstring)."""

    def __init__(self, demos: str | Path, model: CollisionModel, config: SimConfig, hidden: int = 32, lr: float = 3e-4,
                 epochs: int = 1, minibatch_size: int = 512, clip: float = 10.0, seed: int = 0,
                 safety_radius: float = 0.6, form: str = "log_d") -> None:
        from narrowpass.errors import check_choice
        from narrowpass.irl.features import NUM_FEATURES
        from narrowpass.irl.networks import reward_network

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = reward_network(NUM_FEATURES, hidden, "mlp")
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.expert = torch.as_tensor(expert_step_features(demos, safety_radius, config))
        self.model, self.config, self.safety_radius = model, config, safety_radius
        self.epochs, self.minibatch_size, self.clip = int(epochs), int(minibatch_size), float(clip)
        check_choice("disc_reward", form, DISCRIMINATOR_REWARDS)
        self.form = form
        self.pending: list[np.ndarray] = []

    def reward(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N, 2)`` rewards of the steps ``previous -> positions`` of ``N`` worlds (by ``form``); keeps ``f``."""
        from narrowpass.irl.features import step_features

        _, f = step_features(self.model, previous, positions, goals, self.config.step_length, self.config.goal_tolerance,
                             self.safety_radius)
        self.pending.append(f.reshape(-1, f.shape[-1]))
        with torch.no_grad():
            d = self.net(torch.as_tensor(f)).numpy().astype(np.float64)
        return discriminator_reward(d, self.form, self.clip)

    def update(self) -> dict:
        """``epochs`` passes of the discriminator's loss over the policy's steps since the last update
        and as many random expert steps; returns the loss and both accuracies (before the update)."""
        if not self.pending:
            return {}
        policy = torch.as_tensor(np.concatenate(self.pending))
        self.pending = []
        n = len(policy)
        bce = torch.nn.functional.binary_cross_entropy_with_logits
        with torch.no_grad():
            expert_eval = self.expert[torch.randint(len(self.expert), (min(n, 4096),), generator=self.generator)]
            stats = {"disc_expert_acc": float((self.net(expert_eval) > 0).float().mean()),
                     "disc_policy_acc": float((self.net(policy) < 0).float().mean())}
        losses = []
        for _ in range(self.epochs):
            perm = torch.randperm(n, generator=self.generator)
            for start in range(0, n, self.minibatch_size):
                p = policy[perm[start:start + self.minibatch_size]]
                e = self.expert[torch.randint(len(self.expert), (len(p),), generator=self.generator)]
                loss = bce(self.net(e), torch.ones(len(e))) + bce(self.net(p), torch.zeros(len(p)))
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                losses.append(float(loss.detach()))
        stats["disc_loss"] = float(np.mean(losses))
        return stats

    def state(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state()}

    def set_state(self, st: dict) -> None:
        self.net.load_state_dict(st["net"])
        self.optimizer.load_state_dict(st["optimizer"])
        self.generator.set_state(st["generator"])
        self.pending = []
