"""GAIL for the fast learner (Ho & Ermon 2016), with a state-only discriminator on the IRL features.

The discriminator ``D_phi(f) = sigmoid(d_phi(f))`` sees one robot's step at a time, through the
same per-robot features ``f_i(s_t)`` of the step ``s_{t-1} -> s_t`` as the learned IRL reward
(:mod:`narrowpass.irl.features`: distance to its goal and its change, clearance, the other
robot's distance, speed, at-goal), and is an MLP of the same kind
(:func:`narrowpass.irl.networks.reward_network`): its logit is ``d_phi(f)``. Its training and the
policy's reward from it (``log D`` by default) are :mod:`narrowpass.rl.adversarial`'s.

Every robot step before both robots have arrived counts, a parked robot's included, as in the
demonstrations' features and in the learned reward (:class:`~narrowpass.rl.reward.LearnedReward`).
:meth:`GAILReward.reward` prices a step with the current ``phi`` as it is taken and keeps its
features; :meth:`GAILReward.relabel` trains the discriminator on the rollout's steps after it,
before the PPO update, and leaves the rollout's rewards as they were priced.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from narrowpass.core.errors import ConfigError
from narrowpass.demos import load_dataset
from narrowpass.irl.config import IRLConfig
from narrowpass.irl.features import NUM_FEATURES, robot_features, step_features
from narrowpass.irl.loss import live_steps
from narrowpass.irl.networks import reward_network
from narrowpass.rl.adversarial import AdversarialReward, seeded_network
from narrowpass.rl.config import DiscriminatorConfig
from narrowpass.rl.reward import Rollout
from narrowpass.rl.vec_env import RobotSlotVecEnv, check_reference_demonstrations
from narrowpass.world.geometry import CollisionModel

if TYPE_CHECKING:
    from narrowpass.rl.config import FastPPOConfig
    from narrowpass.world.sim import SimConfig


def expert_step_features(demos: str | Path, safety_radius: float = 0.6, sim_config: SimConfig | None = None) -> np.ndarray:
    """``float32 (M, F)``: the features of every robot step of the demonstrations ``demos`` (both
    robots, steps ``1 .. T_e``, until both have arrived). With ``sim_config``, a dataset of another
    map, robot or goal tolerance than the fast learner's world is refused (a ``ConfigError`` on ``demos``)."""
    ds = load_dataset(demos, load_observations=False)
    if sim_config is not None:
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


class GAILReward(AdversarialReward):
    """GAIL's discriminator and reward (module docstring)."""

    name = "gail"

    def __init__(self, demos: str | Path, model: CollisionModel, sim_config: SimConfig,
                 config: DiscriminatorConfig | None = None, seed: int = 0,
                 safety_radius: float = IRLConfig().safety_radius) -> None:
        config = config or DiscriminatorConfig()
        net = seeded_network(seed, lambda: reward_network(NUM_FEATURES, config.hidden, "mlp"))
        super().__init__(net, config, seed, model, sim_config, safety_radius)
        self.expert = torch.as_tensor(expert_step_features(demos, safety_radius, sim_config))
        self.pending: list[np.ndarray] = []
        self._batch = torch.zeros((0, NUM_FEATURES))

    @classmethod
    def for_training(cls, config: FastPPOConfig, env: RobotSlotVecEnv) -> GAILReward:
        """The discriminator of a fast-learner run (``config.reward="gail"``) in the world of ``env``."""
        cls.check_serves(config.reward)
        return cls(config.demos, env.sim.collision_model, env.sim.config, config.discriminator, seed=config.seed)

    @property
    def expert_size(self) -> int:
        return len(self.expert)

    def expert_logits(self, idx: torch.Tensor, policy: torch.nn.Module | None) -> torch.Tensor:
        return self.net(self.expert[idx])

    def policy_logits(self, rows: torch.Tensor) -> torch.Tensor:
        return self.net(self._batch[rows])

    def loss(self, expert_logits: torch.Tensor, policy_logits: torch.Tensor) -> torch.Tensor:
        # the base's logistic loss, in the form GAIL's recorded runs used (its rounding differs in the last bits)
        bce = torch.nn.functional.binary_cross_entropy_with_logits
        return bce(expert_logits, torch.ones(len(expert_logits))) + bce(policy_logits, torch.zeros(len(policy_logits)))

    def reward(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N, 2)`` rewards of the steps ``previous -> positions`` of ``N`` worlds (by ``reward_form``); keeps ``f``."""
        cfg = self.sim_config
        _, f = step_features(self.model, previous, positions, goals, cfg.step_length, cfg.goal_tolerance,
                             self.safety_radius)
        self.pending.append(f.reshape(-1, f.shape[-1]))
        with torch.no_grad():
            d = self.net(torch.as_tensor(f)).numpy().astype(np.float64)
        return self.policy_reward(d)

    def update(self) -> dict:
        """Train on the policy's steps since the last update (:meth:`AdversarialReward.train_on`)."""
        if not self.pending:
            return {}
        self._batch = torch.as_tensor(np.concatenate(self.pending))
        self.pending = []
        return self.train_on(torch.arange(len(self._batch)), None)

    def relabel(self, rollout: Rollout) -> tuple[None, dict]:
        """The rollout's steps were priced as they were taken: train on them (:meth:`update`)."""
        return None, self.update()

    def clear(self) -> None:
        self.pending = []
