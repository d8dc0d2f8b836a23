"""AIRL (Fu, Luo & Levine 2018), the adversarial IRL baseline of docs/irl.md: a state-only reward
plus a shaping potential, learned jointly with the fast learner's policy (:class:`AIRLReward`,
``narrowpass train --reward airl``; the training loop is :mod:`narrowpass.rl.adversarial`'s).

Per robot step ``(s, a, s')`` (``f_i`` the per-robot features of :mod:`narrowpass.irl.features`,
so ``g`` is the same network and input as the MaxEnt reward):

``f(s, s') = g_theta(f_i(s, s')) + gamma h_phi(f_i(s')) - h_phi(f_i(s))``   (AIRL eq. 4)

``D(s, a, s') = exp(f) / (exp(f) + pi(a | o))``, i.e. ``logit D = f - log pi(a | o)``

``h_phi`` sees only state features (the step's progress and speed set to 0). ``log pi(a | o, M)``
is the masked policy's exact log-probability of the masked categorical. A demonstration step's
observation (view and goal input, with the guidance direction when the policy has it) is rendered
from its positions, and its action is the valid action nearest to the demonstrated velocity, as
behaviour cloning labels it (:func:`~narrowpass.rl.bc.masked_demonstration_samples`); its
``log pi`` is the current policy's. :meth:`AIRLReward.reward` keeps each world step's features and
prices it 0; after the rollout and before the advantages, :meth:`AIRLReward.relabel` trains the
discriminator on the rollout's live robot steps (their ``log pi`` as sampled, exact: PPO has not
updated since) and the demonstrations' (:meth:`~narrowpass.rl.adversarial.AdversarialReward.train_on`),
and prices every live step by ``reward_form`` (:func:`~narrowpass.rl.adversarial.discriminator_reward`):
``log D = -softplus(-(f - log pi))`` by default, a cost (the reason is GAIL's: the demonstrations
hold robots waiting for the other, and a positive reward per step makes lasting pay), or
``f - log pi``, Fu et al.'s policy reward, clipped.

A demonstration step's features are those of its recorded, continuous transition, while the
policy moves by one of its 25 velocities (its speeds 0, 0.5, 0.71, 1, 1.12 or 1.41 x vmax dt),
so the discriminator could tell the two by speed alone; GAIL's has the same inputs. Measured, it
does not get far (55-60 % on expert steps at the end, results log 2026-12-18).

Parked robots get 0. The fast learner's return scale and time-limit bootstrap are applied after
the relabelling, so they see the AIRL reward. The discriminator (networks, Adam, generator) is part
of the fast learner's checkpoint: a run resumes exactly.

The run writes ``g_theta`` as a reward checkpoint (``<out>/reward.pt``, :func:`save_airl_reward`),
so ``narrowpass irl-eval``, the validation table and ``narrowpass train --reward learned`` read it
like a MaxEnt reward.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn as nn

from narrowpass.core.errors import ConfigError
from narrowpass.demos import load_dataset
from narrowpass.irl.checkpoint import save_checkpoint
from narrowpass.irl.config import IRLConfig
from narrowpass.irl.features import FEATURE_NAMES, NUM_FEATURES, step_features
from narrowpass.irl.networks import reward_network
from narrowpass.rl.adversarial import AdversarialReward, seeded_network
from narrowpass.rl.bc import masked_demonstration_samples
from narrowpass.rl.config import DiscriminatorConfig, MaskedPolicyConfig
from narrowpass.rl.masked_policy import masked_log_probs
from narrowpass.rl.reward import Rollout
from narrowpass.rl.vec_env import RobotSlotVecEnv, check_reference_demonstrations
from narrowpass.world.geometry import CollisionModel

if TYPE_CHECKING:
    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.rl.config import FastPPOConfig
    from narrowpass.world.sim import SimConfig

_STEP_FEATURES = [FEATURE_NAMES.index("goal_progress"), FEATURE_NAMES.index("speed")]  # the step's, not the state's


def state_features(step_features: torch.Tensor) -> torch.Tensor:
    """Features of the step's end state alone (progress and speed zeroed), the input of ``h_phi``."""
    out = step_features.clone()
    out[..., _STEP_FEATURES] = 0.0
    return out


class AIRLDiscriminator(nn.Module):
    """``g_theta`` (reward) and ``h_phi`` (shaping potential) over per-robot features."""

    def __init__(self, hidden: int = 32, gamma: float = 0.99) -> None:
        super().__init__()
        self.g = reward_network(NUM_FEATURES, hidden)
        self.h = reward_network(NUM_FEATURES, hidden)
        self.gamma = float(gamma)

    def f(self, prev_state: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """``f(s, s')`` from the state features of ``s`` and the step features of ``s -> s'``, ``(N, F)`` each."""
        return self.g(step) + self.gamma * self.h(state_features(step)) - self.h(prev_state)


def indexed_step_features(dataset: DemoDataset, index: np.ndarray, model: CollisionModel,
                          safety_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """``(features of s, features of s -> s')``, ``(N, F)`` each, of the robot steps ``index``
    ``(N, 3) = (episode, step, robot)`` of ``dataset``."""
    cfg = dataset.sim_config
    prev = np.stack([dataset.episodes[e].positions[t] for e, t, _ in index])
    pos = np.stack([dataset.episodes[e].positions[t + 1] for e, t, _ in index])
    goals = np.stack([dataset.episodes[e].goals for e, _, _ in index])
    s, st = step_features(model, prev, pos, goals, cfg.step_length, cfg.goal_tolerance, safety_radius)
    rows = np.arange(len(index))
    return s[rows, index[:, 2]], st[rows, index[:, 2]]


def save_airl_reward(path: Path, g: nn.Module, optimizer: torch.optim.Optimizer, updates: int, hidden: int,
                     history: list[dict], meta: dict) -> None:
    """Write AIRL's ``g_theta`` as a reward checkpoint (:func:`narrowpass.irl.checkpoint.load_reward`
    reads it, so ``irl-eval`` and ``--reward learned`` do)."""
    save_checkpoint(path, g, optimizer, updates, IRLConfig(hidden=hidden), history, meta)


class AIRLReward(AdversarialReward):
    """AIRL's discriminator and reward for the masked policy (module docstring).

    :meth:`reward` keeps each world step's features and prices it 0; after the rollout,
    :meth:`relabel` trains the discriminator on those steps and the demonstrations' and returns each
    slot's AIRL reward.
    """

    name = "airl"

    def __init__(self, demos: str | Path, model: CollisionModel, sim_config: SimConfig, policy_config: MaskedPolicyConfig,
                 gamma: float = 0.99, config: DiscriminatorConfig | None = None, seed: int = 0,
                 safety_radius: float = IRLConfig().safety_radius) -> None:
        config = config or DiscriminatorConfig()
        ds = load_dataset(demos, load_observations=False)
        # the views, velocities and masks of the demonstrations must be those the policy meets
        check_reference_demonstrations(ds, demos, sim_config, "demos",
                                       ("robot_size", "margin", "goal_tolerance", "vmax", "dt", "view_size"))
        pc = policy_config
        if not len(ds):
            raise ConfigError("demos", f"{demos} holds no demonstrations")
        images, goal, mask, target, index = masked_demonstration_samples(ds, list(range(len(ds))), pc.actions,
                                                                         pc.view_pixels, pc.mask_rule, pc.guidance,
                                                                         pc.guidance_field)
        if not len(index):
            raise ConfigError("demos", f"{demos} holds no robot step before an arrival")
        s, st = indexed_step_features(ds, index, model, safety_radius)  # the dataset's step and tolerance are checked
        self.expert = {"state": torch.as_tensor(s, dtype=torch.float32), "step": torch.as_tensor(st, dtype=torch.float32),
                       "image": torch.from_numpy(np.ascontiguousarray(images)), "goal": torch.from_numpy(goal),
                       "mask": torch.from_numpy(mask), "action": torch.from_numpy(target)}
        super().__init__(seeded_network(seed, lambda: AIRLDiscriminator(config.hidden, gamma)), config, seed, model,
                         sim_config, safety_radius)
        self.pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._state = self._step = self._log_pi = torch.zeros(0)  # the rollout being learned from

    @classmethod
    def for_training(cls, config: FastPPOConfig, env: RobotSlotVecEnv) -> AIRLReward:
        """The discriminator of a fast-learner run (``config.reward="airl"``) in the world of ``env``."""
        cls.check_serves(config.reward)
        return cls(config.demos, env.sim.collision_model, env.sim.config, config.policy, gamma=config.gamma,
                   config=config.discriminator, seed=config.seed)

    @property
    def expert_size(self) -> int:
        return len(self.expert["action"])

    def expert_log_probs(self, policy: torch.nn.Module, idx: torch.Tensor) -> torch.Tensor:
        """``log pi(a_E | o_E)`` of the demonstration steps ``idx`` under ``policy``'s masked categorical."""
        e = self.expert
        with torch.no_grad():
            logits, _ = policy(e["image"][idx], e["goal"][idx])
            return masked_log_probs(logits, e["mask"][idx]).gather(1, e["action"][idx, None]).squeeze(1)

    def logits(self, state: torch.Tensor, step: torch.Tensor, log_pi: torch.Tensor) -> torch.Tensor:
        """``logit D = f(s, s') - log pi(a | o)``."""
        return self.net.f(state, step) - log_pi

    def expert_logits(self, idx: torch.Tensor, policy: torch.nn.Module | None) -> torch.Tensor:
        e = self.expert
        return self.logits(e["state"][idx], e["step"][idx], self.expert_log_probs(policy, idx))

    def policy_logits(self, rows: torch.Tensor) -> torch.Tensor:
        return self.logits(self._state[rows], self._step[rows], self._log_pi[rows])

    def reward(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N, 2)`` zeros for the steps ``previous -> positions`` of ``N`` worlds, whose features it keeps."""
        cfg = self.sim_config
        s, st = step_features(self.model, previous, positions, goals, cfg.step_length, cfg.goal_tolerance,
                              self.safety_radius)
        self.pending.append((s.reshape(-1, NUM_FEATURES), st.reshape(-1, NUM_FEATURES)))
        return np.zeros(previous.shape[:2])

    def relabel(self, rollout: Rollout) -> tuple[np.ndarray, dict]:
        """Train the discriminator on the rollout's live robot steps (``rollout.log_pi``,
        ``rollout.live``: ``(T, n)`` per slot, as sampled) and as many random demonstration steps,
        then return the ``(T, n)`` rewards of the rollout's steps under it (0 for parked robots) and
        the discriminator's loss and accuracies (before the update)."""
        live = rollout.live
        t_len, n = live.shape
        if len(self.pending) != t_len or self.pending[0][0].shape[0] != n:
            raise RuntimeError(f"AIRL kept {len(self.pending)} steps for a rollout of {t_len}")
        self._state = torch.as_tensor(np.concatenate([p[0] for p in self.pending]), dtype=torch.float32)
        self._step = torch.as_tensor(np.concatenate([p[1] for p in self.pending]), dtype=torch.float32)
        self._log_pi = torch.as_tensor(rollout.log_pi.reshape(-1), dtype=torch.float32)
        self.pending = []
        stats = self.train_on(torch.from_numpy(np.flatnonzero(live.reshape(-1))), rollout.policy)
        with torch.no_grad():
            logit = self.logits(self._state, self._step, self._log_pi).numpy().astype(np.float64)
        r = np.where(live.reshape(-1), self.policy_reward(logit), 0.0).reshape(t_len, n)
        if live.any():
            stats["airl_reward"] = float(r[live].mean())
        return r, stats

    def write_outputs(self, out: Path, meta: dict) -> None:
        """``g_theta`` as a reward checkpoint, ``<out>/reward.pt`` (:func:`save_airl_reward`)."""
        save_airl_reward(out / "reward.pt", self.net.g, self.optimizer, self.updates, self.config.hidden, [],
                         {**meta, "algo": "fast-airl"})

    def clear(self) -> None:
        self.pending = []
