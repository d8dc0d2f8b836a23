"""The shared per-robot policy: a small CNN over the four image channels plus the goal vector
(seed Figs. 5-6), separate policy and value heads, and tanh-squashed Gaussian actions so every
recorded action keeps an exact density (``log N(u) - sum log(1 - tanh(u)^2)``).

Built on Stable-Baselines3's ``MultiInputActorCriticPolicy`` with SB3's
``SquashedDiagGaussianDistribution`` in place of the clipped Gaussian (PPO would otherwise clip
actions before the step, and the recorded action's density would not be the policy's).

:func:`save_policy` / :func:`load_policy` store only tensors and a JSON header
(``torch.load(weights_only=True)``), never a pickle; :class:`PolicyController` runs one policy
for both robots of a :class:`~narrowpass.sim.TwoRobotSim`.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn as nn
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from narrowpass.errors import ConfigError, NarrowpassError
from narrowpass.fileio import atomic_write_bytes, load_torch_file
from narrowpass.sim import SimConfig

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import Schedule


class PolicyCheckpointError(NarrowpassError, ValueError):
    """A policy checkpoint is missing, truncated or does not fit; the message names the file."""


class RobotCNN(BaseFeaturesExtractor):
    """Image ``(4, P, P)`` uint8 -> 3 strided convolutions -> ``cnn_dim``; goal vector appended, then
    the proprioceptive ``motion`` (3,) when the observation space has it.

    The goal distance is squashed with ``tanh(d / 5 m)`` so all inputs are O(1); images arrive
    scaled to [0, 1] by SB3's preprocessing.
    """

    MIN_VIEW_PIXELS = 36
    """Smallest view its convolutions fit (``36 -> 8 -> 3 -> 1``): 100 and 50 work, 25 does not."""

    def __init__(self, observation_space: spaces.Dict, cnn_dim: int = 128) -> None:
        self.proprioception = "motion" in observation_space.spaces
        super().__init__(observation_space, cnn_dim + 3 + (3 if self.proprioception else 0))
        c, p = observation_space["image"].shape[0], observation_space["image"].shape[-1]
        if p < self.MIN_VIEW_PIXELS:
            raise ConfigError("view_pixels", f"RobotCNN (8x8/4, 4x4/2, 3x3/2 convolutions) needs views of at least "
                                             f"{self.MIN_VIEW_PIXELS} x {self.MIN_VIEW_PIXELS} pixels, got {p} x {p}; "
                                             "use view_pixels=100 or 50 with this network")
        self.cnn = nn.Sequential(
            nn.Conv2d(c, 16, 8, stride=4), nn.ReLU(),
            nn.Conv2d(16, 32, 4, stride=2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n = self.cnn(torch.zeros(1, *observation_space["image"].shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n, cnn_dim), nn.ReLU())

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        g = obs["goal"]
        parts = [self.linear(self.cnn(obs["image"])), g[:, :2], torch.tanh(g[:, 2:3] / 5.0)]
        if self.proprioception:
            parts.append(obs["motion"])
        return torch.cat(parts, dim=1)


class SquashedGaussianPolicy(MultiInputActorCriticPolicy):
    """SB3 actor-critic with :class:`RobotCNN` features and a tanh-squashed Gaussian (module docstring)."""

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Space, lr_schedule: Schedule,
                 **kwargs: Any) -> None:
        kwargs.setdefault("features_extractor_class", RobotCNN)
        kwargs.setdefault("net_arch", dict(pi=[64], vf=[64]))
        kwargs.setdefault("log_std_init", -0.5)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        self.action_dist = SquashedDiagGaussianDistribution(get_action_dim(self.action_space))
        super()._build(lr_schedule)

    def log_prob(self, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> torch.Tensor:
        """Exact log density of squashed ``actions`` in ``(-1, 1)^2`` (batch-first)."""
        dist = self.get_distribution(obs)
        return dist.log_prob(actions)


def make_policy(observation_space: spaces.Dict, lr: float = 3e-4) -> SquashedGaussianPolicy:
    return SquashedGaussianPolicy(observation_space, spaces.Box(-1.0, 1.0, (2,), dtype=np.float32), lambda _: lr)


def uses_proprioception(policy: SquashedGaussianPolicy) -> bool:
    """Whether the policy observes ``motion`` as well as the image and the goal vector."""
    return "motion" in policy.observation_space.spaces


def observation_tensors(images: np.ndarray, goal: np.ndarray, motion: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """Batch-first robot observations as the policy's input (``motion`` only if given)."""
    obs = {"image": torch.as_tensor(images).float(), "goal": torch.as_tensor(goal)}  # SB3 scales images by 1/255
    if motion is not None:
        obs["motion"] = torch.as_tensor(motion)
    return obs


def load_widened(policy: SquashedGaussianPolicy, state: dict[str, torch.Tensor]) -> None:
    """Load ``state`` into ``policy``, where the policy's features may be wider than the state's
    (a policy without proprioception warm starting one with it): the layers reading the features
    keep their weights for the old inputs, and the new inputs start with weight 0, so the widened
    policy computes exactly the same actions and values until it learns to use them."""
    own = policy.state_dict()
    if set(own) != set(state):
        raise PolicyCheckpointError(f"the checkpoint's layers {sorted(set(state) ^ set(own))} do not fit the policy")
    # only the first layers of the policy and value heads read the features, and only by the 3 motion inputs
    readers = ("mlp_extractor.policy_net.0.weight", "mlp_extractor.value_net.0.weight")
    merged = {}
    for key, target in own.items():
        src = state[key]
        if src.shape == target.shape:
            merged[key] = src
        elif (key in readers and uses_proprioception(policy) and src.ndim == 2 and src.shape[0] == target.shape[0]
              and src.shape[1] + 3 == target.shape[1]):
            w = torch.zeros_like(target)
            w[:, :src.shape[1]] = src
            merged[key] = w
        else:
            raise PolicyCheckpointError(f"layer {key}: shape {tuple(src.shape)} does not fit {tuple(target.shape)}")
    policy.load_state_dict(merged)


def save_policy(path: str | Path, policy: SquashedGaussianPolicy, meta: dict) -> None:
    """Write the policy's weights and ``meta`` (a JSON-able dict: command, seed, steps...) atomically."""
    buf = io.BytesIO()
    torch.save({"format": "narrowpass-policy", "version": 1, "model": policy.state_dict(),
                "view_pixels": int(policy.observation_space["image"].shape[-1]),
                "proprioception": uses_proprioception(policy), "meta": json.dumps(meta)}, buf)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_policy(path: str | Path, observation_space: spaces.Dict | None = None) -> tuple[SquashedGaussianPolicy, dict]:
    """``(policy in eval mode, meta)``; ``weights_only=True``, and every failure names the file."""
    path = Path(path)
    ck = load_torch_file(path, "policy checkpoint", PolicyCheckpointError)
    if not isinstance(ck, dict) or ck.get("format") != "narrowpass-policy" or ck.get("version") != 1:
        raise PolicyCheckpointError(f"{path}: not a narrowpass policy checkpoint (format/version)")
    if observation_space is None:
        from narrowpass.envs.pettingzoo import robot_observation_space

        observation_space = robot_observation_space(SimConfig(view_pixels=int(ck["view_pixels"])), 20.0,
                                                    bool(ck.get("proprioception", False)))
    policy = make_policy(observation_space)
    try:
        policy.load_state_dict(ck["model"])
    except RuntimeError as exc:
        raise PolicyCheckpointError(f"{path}: the weights do not fit the policy network: {exc}") from exc
    return policy.eval(), json.loads(ck["meta"])


class PolicyController:
    """One shared policy driving both robots of every world of a simulator, each on its own view.

    ``deterministic=True`` acts with ``tanh(mean)``; actions are returned as velocities ``(W, 2, 2)``.
    A policy with proprioception needs ``motion`` (``(W, 2, 3)``, :attr:`~narrowpass.sim.TwoRobotSim.motion`).
    Sampled actions draw their noise from ``generator`` (a :class:`torch.Generator`, so that a seeded
    rollout leaves torch's global random state alone), or from the global generator when it is ``None``.
    """

    def __init__(self, policy: SquashedGaussianPolicy, deterministic: bool = True) -> None:
        self.policy = policy
        self.deterministic = deterministic
        self.proprioception = uses_proprioception(policy)

    def _gaussian(self, images: np.ndarray, goal: np.ndarray, motion: np.ndarray | None) -> torch.distributions.Normal:
        """The pre-squash Gaussian of both robots of every world, as a batch of ``2 W``.

        The operations of SB3's ``get_distribution`` (images scaled by 1/255, features, actor
        head, ``std = exp(log_std)``) without its per-call preprocessing and argument checks, which
        add about 12 % to a call on a batch of two (docs/benchmarks.md, "Policy queries"); the numbers are the
        same, bit for bit (tested).
        """
        w = images.shape[0]
        if self.proprioception and motion is None:
            raise ValueError("this policy observes its motion (proprioception): pass motion=sim.motion")
        obs = observation_tensors(images.reshape(2 * w, *images.shape[2:]), goal.reshape(2 * w, 3),
                                  motion.reshape(2 * w, 3) if self.proprioception else None)
        obs["image"] = obs["image"] / 255.0
        p = self.policy
        mean = p.action_net(p.mlp_extractor.forward_actor(p.pi_features_extractor(obs)))
        return torch.distributions.Normal(mean, torch.ones_like(mean) * p.log_std.exp(), validate_args=False)

    def __call__(self, images: np.ndarray, goal: np.ndarray, vmax: float, motion: np.ndarray | None = None,
                 generator: torch.Generator | None = None) -> np.ndarray:
        w = images.shape[0]
        with torch.no_grad():
            gaussian = self._gaussian(images, goal, motion)
            if self.deterministic:
                u = gaussian.mean
            else:  # Normal.rsample's arithmetic, with the noise from ``generator``
                u = gaussian.loc + torch.empty_like(gaussian.loc).normal_(generator=generator) * gaussian.scale
            a = torch.tanh(u)
        return vmax * a.numpy().astype(np.float64).reshape(w, 2, 2)

    def candidates(self, images: np.ndarray, goal: np.ndarray, vmax: float, motion: np.ndarray | None = None,
                   n: int = 1, generator: torch.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``n`` actions per robot from one forward pass: velocities ``(n, W, 2, 2)`` and the exact log
        density of each squashed action ``(n, W, 2)`` (``log N(u) - sum log(1 - tanh(u)^2)``).

        Candidate 0 stands for the action :meth:`__call__` would take: ``tanh(mean)`` when
        deterministic, else a sample like the others.
        """
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n must be a positive number of candidates, got {n!r}")
        w = images.shape[0]
        with torch.no_grad():
            gaussian = self._gaussian(images, goal, motion)
            shape = (n, *gaussian.loc.shape)  # Normal.sample((n,)), with the noise from ``generator``
            u = torch.normal(gaussian.loc.expand(shape), gaussian.scale.expand(shape), generator=generator)
            if self.deterministic:
                u[0] = gaussian.mean
            # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
            log_density = (gaussian.log_prob(u) - 2.0 * (np.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u))).sum(-1)
        velocity = vmax * torch.tanh(u).numpy().astype(np.float64).reshape(n, w, 2, 2)
        return velocity, log_density.numpy().astype(np.float64).reshape(n, w, 2)
