"""One base for the adversarial rewards, GAIL's (:mod:`narrowpass.rl.gail`) and AIRL's
(:mod:`narrowpass.rl.airl`), as the ``imitation`` library structures its ``AdversarialTrainer``:
the base holds the discriminator's training loop and the policy's reward, a subclass gives the
discriminator's logit.

A discriminator ``D = sigmoid(logit)`` sees one robot's step at a time, through the per-robot
features of :mod:`narrowpass.irl.features` (the learned IRL reward's input), and is trained to
tell the demonstrations' robot steps (label 1) from the policy's (label 0):

``L = -mean_expert log D - mean_policy log(1 - D)``

After each rollout (:meth:`AdversarialReward.relabel`, the :class:`~narrowpass.rl.reward.RewardHook`
call of the fast learner) the base first records both accuracies (on the rollout's policy steps
and on as many random demonstration steps, at most 4,096), then takes ``epochs`` passes of Adam
over the rollout's policy steps in minibatches of ``minibatch_size``, each with as many
demonstration steps drawn at random. The policy's reward for a robot step is, by ``reward_form``
(:func:`discriminator_reward`):

* ``"log_d"`` (default): ``log D = -softplus(-logit)``, at most 0 and at least ``-clip``: a cost,
  like the expert's ``c*``, so that an episode pays for every step it lasts and arriving (which
  ends it) is worth reaching;
* ``"logit"``: ``logit = log D - log(1 - D)`` (Fu et al. 2018's form), clipped to ``[-clip, clip]``.
  Measured here, it fails (results log, 2026-12-18): the demonstrations hold robots waiting for
  the other to pass, so standing still is expert-like, earns a positive reward, and within
  300,000 steps all three seeds learned to stand until the 400-step limit (0 % of fresh problems
  at 600,000 steps). ``-log(1 - D)``, GAIL's original form, is positive everywhere and has the
  same bias towards lasting (Kostrikov et al. 2019).

The discriminator's state (network, Adam, random generator, updates so far) is part of the fast
learner's checkpoint, so a run resumes exactly. Subclasses set :attr:`AdversarialReward.name` (the
``FastPPOConfig.reward`` they serve), build the network, keep each world step's features in
:meth:`~AdversarialReward.reward`, and give :meth:`~AdversarialReward.expert_logits` and
:meth:`~AdversarialReward.policy_logits`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from narrowpass.core.errors import ConfigError
from narrowpass.rl.config import DiscriminatorConfig
from narrowpass.rl.reward import Rollout

if TYPE_CHECKING:
    from narrowpass.world.geometry import CollisionModel
    from narrowpass.world.sim import SimConfig

EVALUATION_SAMPLES = 4096
"""Demonstration steps (at most) on which the accuracies are recorded before each update."""


def discriminator_reward(logit: np.ndarray, form: str, clip: float) -> np.ndarray:
    """The policy's reward from the discriminator's ``logit D``: ``log D = log sigmoid(logit)`` in
    ``[-clip, 0]`` (``"log_d"``) or the logit itself in ``[-clip, clip]`` (``"logit"``)."""
    if form == "log_d":
        return np.maximum(-np.logaddexp(0.0, -logit), -clip)
    return np.clip(logit, -clip, clip)


def seeded_network(seed: int, build: Callable[[], torch.nn.Module]) -> torch.nn.Module:
    """``build()`` with torch's generator seeded by ``seed``, the caller's random state given back."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


class AdversarialReward:
    """The discriminator's training loop and the policy's reward (module docstring); a
    :class:`~narrowpass.rl.reward.RewardHook`."""

    name = ""
    """The ``FastPPOConfig.reward`` this discriminator serves ("gail" or "airl")."""

    def __init__(self, net: torch.nn.Module, config: DiscriminatorConfig, seed: int, model: CollisionModel,
                 sim_config: SimConfig, safety_radius: float) -> None:
        self.net, self.config = net, config
        self.optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.model, self.sim_config, self.safety_radius = model, sim_config, safety_radius
        self.updates = 0  # discriminator updates (rollouts) so far

    # --- what a subclass gives ------------------------------------------------------------------
    @property
    def expert_size(self) -> int:
        """Demonstration steps the discriminator learns from."""
        raise NotImplementedError

    def expert_logits(self, idx: torch.Tensor, policy: torch.nn.Module | None) -> torch.Tensor:
        """``logit D`` of the demonstration steps ``idx`` (``policy``: the one that sampled the rollout)."""
        raise NotImplementedError

    def policy_logits(self, rows: torch.Tensor) -> torch.Tensor:
        """``logit D`` of the rollout's robot steps ``rows``, kept for :meth:`train_on`."""
        raise NotImplementedError

    def loss(self, expert_logits: torch.Tensor, policy_logits: torch.Tensor) -> torch.Tensor:
        """``-mean log D(expert) - mean log(1 - D(policy))``."""
        return F.softplus(-expert_logits).mean() + F.softplus(policy_logits).mean()

    # --- the shared loop ------------------------------------------------------------------------
    def train_on(self, rows: torch.Tensor, policy: torch.nn.Module | None) -> dict:
        """Record the accuracies, then train on the policy's steps ``rows`` and as many random
        demonstration steps (module docstring); returns the accuracies (before) and the mean loss."""
        self.updates += 1
        if not len(rows):
            return {}
        cfg, gen = self.config, self.generator
        with torch.no_grad():
            e_logit = self.expert_logits(torch.randint(self.expert_size, (min(len(rows), EVALUATION_SAMPLES),),
                                                       generator=gen), policy)
            stats = {"disc_expert_acc": float((e_logit > 0).float().mean()),
                     "disc_policy_acc": float((self.policy_logits(rows) < 0).float().mean())}
        losses = []
        for _ in range(cfg.epochs):
            perm = rows[torch.randperm(len(rows), generator=gen)]
            for start in range(0, len(perm), cfg.minibatch_size):
                p = perm[start:start + cfg.minibatch_size]
                ex = torch.randint(self.expert_size, (len(p),), generator=gen)
                loss = self.loss(self.expert_logits(ex, policy), self.policy_logits(p))
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                losses.append(float(loss.detach()))
        stats["disc_loss"] = float(np.mean(losses))
        return stats

    def policy_reward(self, logit: np.ndarray) -> np.ndarray:
        """The policy's reward for steps of discriminator logit ``logit`` (:func:`discriminator_reward`)."""
        return discriminator_reward(logit, self.config.reward_form, self.config.clip)

    # --- the reward hook ------------------------------------------------------------------------
    def reward(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def relabel(self, rollout: Rollout) -> tuple[np.ndarray | None, dict]:
        raise NotImplementedError

    def write_outputs(self, out: Path, meta: dict) -> None:
        """Nothing besides the policy by default."""

    def state(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(), "updates": self.updates}

    def set_state(self, st: dict) -> None:
        self.net.load_state_dict(st["net"])
        self.optimizer.load_state_dict(st["optimizer"])
        self.generator.set_state(st["generator"])
        self.updates = int(st.get("updates", 0))  # GAIL's states before issue 29 did not count them
        self.clear()

    def clear(self) -> None:
        """Forget the steps kept since the last :meth:`relabel`."""
        raise NotImplementedError

    @classmethod
    def check_serves(cls, reward: str) -> None:
        """A :class:`~narrowpass.core.errors.ConfigError` unless this discriminator is the one ``reward`` names."""
        if reward != cls.name:
            raise ConfigError("reward", f"the {cls.name.upper()} discriminator serves reward={cls.name!r}, not {reward!r}")
