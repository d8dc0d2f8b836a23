"""AIRL (Fu, Luo & Levine 2018), the adversarial IRL baseline of docs/irl.md: a state-only reward
plus a shaping potential, learned jointly with the PPO policy (the Stable-Baselines3 learner's
:class:`AIRLCallback`, and the fast learner's :class:`FastAIRL`).

Per robot step ``(s, a, s')`` (``f_i`` the per-robot features of :mod:`narrowpass.irl.features`,
so ``g`` is the same network and input as the MaxEnt reward):

``f(s, s') = g_theta(f_i(s, s')) + gamma h_phi(f_i(s')) - h_phi(f_i(s))``   (AIRL eq. 4)

``D(s, a, s') = exp(f) / (exp(f) + pi(a | o))``, i.e. ``logit D = f - log pi(a | o)``

``h_phi`` sees only state features (the step's progress and speed set to 0). After every PPO
rollout the discriminator takes ``updates`` Adam steps of logistic regression,
``L_D = -E_demo log D - E_pi log(1 - D)`` on equal minibatches of demonstration steps (each
robot's steps before it first arrives) and of the rollout's running robots' steps, with
``log pi`` of the *current* policy for both. Then the rollout's rewards are relabelled with

``r = log D - log(1 - D) - g_theta(f_i(goal, goal)) = f - log pi(a | o) - g_theta(f_i(goal, goal))``

for running robots and 0 for parked ones (the offset has the role it has in
:class:`~narrowpass.rl.reward.LearnedReward`: an episode ends when both robots are in, so a
positive per-step reward must not make arriving a loss), keeping the potential-based geodesic
shaping and SB3's time-limit bootstrap already in the buffer, and the returns and advantages
are recomputed before PPO trains on them. ``log pi`` is in units of the normalized action
``a / vmax`` for demonstrations and rollouts alike.

**On the fast learner** (:class:`FastAIRL`, ``narrowpass train --reward airl``, the default
learner): the same ``f`` and logistic regression, with the masked policy's exact ``log pi(a | o, M)``
of the masked categorical. A demonstration step's observation (view and goal input, with the
guidance direction when the policy has it) is rendered from its positions, and its action is the
valid action nearest to the demonstrated velocity, as behaviour cloning labels it
(:func:`~narrowpass.rl.bc.masked_demonstration_samples`); its ``log pi`` is the current policy's.
:meth:`FastAIRL.reward` keeps each world step's features and prices it 0; after the rollout and
before the advantages, :meth:`FastAIRL.relabel` takes ``epochs`` passes of minibatches over the
rollout's live robot steps (their ``log pi`` as sampled, exact: PPO has not updated since) with as
many random demonstration steps, and prices every live step by ``form``:

* ``"log_d"`` (default): ``log D = -softplus(-(f - log pi))``, at most 0 and at least ``-clip``, a
  cost as :mod:`narrowpass.rl.gail`'s default (the reason is the same: the demonstrations hold
  robots waiting for the other, and a positive reward per step makes lasting pay);
* ``"logit"``: ``f - log pi``, Fu et al.'s policy reward, clipped to ``[-clip, clip]``.

A demonstration step's features are those of its recorded, continuous transition, while the
policy moves by one of its 25 velocities (its speeds 0, 0.5, 0.71, 1, 1.12 or 1.41 x vmax dt),
so the discriminator could tell the two by speed alone; GAIL's has the same inputs. Measured, it
does not get far (55-60 % on expert steps at the end, results log 2026-12-18).

Parked robots get 0. The fast learner's return scale and time-limit bootstrap are applied after
the relabelling, so they see the AIRL reward. The discriminator (networks, Adam, generator) is part
of the fast learner's checkpoint: a run resumes exactly.

Both learners write ``g_theta`` as a reward checkpoint (``<out>/reward.pt``, :func:`save_airl_reward`),
so ``narrowpass irl-eval``, the validation table and ``narrowpass train --reward learned`` read it
like a MaxEnt reward.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from stable_baselines3.common.callbacks import BaseCallback

from narrowpass.geometry import CollisionModel
from narrowpass.irl.features import FEATURE_NAMES, NUM_FEATURES, step_features
from narrowpass.irl.networks import reward_network
from narrowpass.rl.bc import batch_log_prob, demonstration_steps
from narrowpass.rl.gail import DISCRIMINATOR_REWARDS, discriminator_reward
from narrowpass.rl.reward import world_steps

if TYPE_CHECKING:
    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.rl.masked_policy import MaskedPolicyConfig
    from narrowpass.sim import SimConfig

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


@dataclass
class RobotSteps:
    """Per-robot steps for the discriminator: features and the policy's inputs."""

    prev_state: np.ndarray  # (N, F) state features of s
    step: np.ndarray  # (N, F) step features of s -> s'
    obs: dict[str, np.ndarray]  # the robot's observation at s
    actions: np.ndarray  # (N, 2) in units of vmax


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


def demonstration_robot_steps(dataset: DemoDataset, safety_radius: float) -> RobotSteps:
    """Every robot step of ``dataset`` before that robot's first arrival (as behaviour cloning uses)."""
    cfg = dataset.sim_config
    obs, actions, index = demonstration_steps(dataset)
    model = CollisionModel(dataset.grid, cfg.robot_size, cfg.margin)
    return RobotSteps(*indexed_step_features(dataset, index, model, safety_radius), obs, actions)


class AIRLCallback(BaseCallback):
    """Records each rollout's robot steps, trains the discriminator and relabels the rollout (module docstring)."""

    def __init__(self, discriminator: AIRLDiscriminator, optimizer: torch.optim.Optimizer, demos: RobotSteps,
                 model: CollisionModel, step_length: float, goal_tolerance: float, safety_radius: float,
                 updates: int = 16, batch_size: int = 256, seed: int = 0) -> None:
        super().__init__()
        self.disc, self.opt, self.demos = discriminator, optimizer, demos
        self.collision_model, self.step_length, self.goal_tolerance = model, step_length, goal_tolerance
        self.safety_radius = safety_radius
        self.updates, self.batch_size = updates, batch_size
        self.rng = np.random.default_rng(seed)
        self.history: list[dict] = []
        self._steps: list[tuple[np.ndarray, ...]] = []

    def _on_rollout_start(self) -> None:
        self._steps = []

    def _on_step(self) -> bool:
        prev, pos, goals = world_steps(self.locals["infos"])
        s, st = step_features(self.collision_model, prev, pos, goals, self.step_length, self.goal_tolerance,
                              self.safety_radius)
        parked = np.linalg.norm(prev - goals, axis=-1) <= self.goal_tolerance  # (W, 2)
        _, at_goal = step_features(self.collision_model, goals, goals, goals, self.step_length, self.goal_tolerance,
                                   self.safety_radius)
        shaping = np.array([info.get("shaping", 0.0) for info in self.locals["infos"]])
        # rewards before SB3 adds its time-limit bootstrap: the hand reward plus the shaping
        self._steps.append((s.reshape(-1, NUM_FEATURES), st.reshape(-1, NUM_FEATURES), parked.reshape(-1),
                            np.array(self.locals["rewards"], dtype=np.float64) - shaping,
                            at_goal.reshape(-1, NUM_FEATURES)))
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        s = np.stack([x[0] for x in self._steps])  # (n_steps, n_envs, F)
        st = np.stack([x[1] for x in self._steps])
        parked = np.stack([x[2] for x in self._steps])
        base = np.stack([x[3] for x in self._steps])  # the reward part AIRL replaces
        n_steps, n_envs = parked.shape
        # log pi of the rollout's actions under the current policy: PPO has not updated it since it
        # sampled them, so SB3's recorded log-probabilities are exact.
        flat_logp = torch.as_tensor(buf.log_probs.reshape(-1))
        running = np.flatnonzero(~parked.reshape(-1))
        policy = self.model.policy
        s_t = torch.as_tensor(s.reshape(-1, NUM_FEATURES))
        st_t = torch.as_tensor(st.reshape(-1, NUM_FEATURES))

        # Discriminator: logistic regression, demonstrations = 1, policy steps = 0.
        losses, acc = [], []
        for _ in range(self.updates if len(running) else 0):
            pi_idx = self.rng.choice(running, size=min(self.batch_size, len(running)), replace=False)
            de_idx = self.rng.integers(0, len(self.demos.actions), size=len(pi_idx))
            with torch.no_grad():
                logp_de = batch_log_prob(policy, self.demos.obs, self.demos.actions, de_idx)
            logit_de = self.disc.f(torch.as_tensor(self.demos.prev_state[de_idx]),
                                   torch.as_tensor(self.demos.step[de_idx])) - logp_de
            logit_pi = self.disc.f(s_t[pi_idx], st_t[pi_idx]) - flat_logp[pi_idx]
            loss = F.softplus(-logit_de).mean() + F.softplus(logit_pi).mean()
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            losses.append(float(loss.detach()))
            acc.append(0.5 * float((logit_de > 0).float().mean() + (logit_pi < 0).float().mean()))

        # Relabel the rollout with the updated discriminator and recompute returns and advantages.
        at_goal = torch.as_tensor(np.stack([x[4] for x in self._steps]).reshape(-1, NUM_FEATURES))
        with torch.no_grad():
            r = (self.disc.f(s_t, st_t) - flat_logp - self.disc.g(at_goal)).numpy()
        r = np.where(parked.reshape(-1), 0.0, r).reshape(n_steps, n_envs)
        buf.rewards[:] = (buf.rewards - base + r).astype(buf.rewards.dtype)
        buf.compute_returns_and_advantage(last_values=self.locals["values"], dones=self.locals["dones"])
        rec = {"steps": int(self.num_timesteps), "disc_loss": float(np.mean(losses)) if losses else float("nan"),
               "disc_accuracy": float(np.mean(acc)) if acc else float("nan"),
               "airl_reward": float(r[~parked].mean()) if (~parked).any() else 0.0}
        self.history.append(rec)
        for k, v in rec.items():
            if k != "steps":
                self.logger.record(f"airl/{k}", v)


def save_airl_reward(path: Path, g: nn.Module, optimizer: torch.optim.Optimizer, updates: int, hidden: int,
                     history: list[dict], meta: dict) -> None:
    """Write AIRL's ``g_theta`` as a reward checkpoint (:func:`narrowpass.irl.checkpoint.load_reward`
    reads it, so ``irl-eval`` and ``--reward learned`` do)."""
    from narrowpass.irl.checkpoint import save_checkpoint
    from narrowpass.irl.config import IRLConfig

    save_checkpoint(path, g, optimizer, updates, IRLConfig(hidden=hidden), history, meta)


class FastAIRL:
    """AIRL for the fast learner's masked policy (module docstring, "On the fast learner").

    The ``reward_fn`` of :class:`~narrowpass.rl.reward.RewardSwapVecEnv`: :meth:`reward` keeps each
    world step's features and prices it 0; after the rollout, :meth:`relabel` trains the
    discriminator on those steps and the demonstrations' and returns each slot's AIRL reward.
    """

    def __init__(self, demos: str | Path, model: CollisionModel, config: SimConfig, policy_config: MaskedPolicyConfig,
                 gamma: float = 0.99, hidden: int = 32, lr: float = 3e-4, epochs: int = 1, minibatch_size: int = 512,
                 clip: float = 10.0, seed: int = 0, safety_radius: float = 0.6, form: str = "log_d") -> None:
        from narrowpass.demos import load_dataset
        from narrowpass.errors import ConfigError, check_choice
        from narrowpass.rl.bc import masked_demonstration_samples
        from narrowpass.rl.vec_env import check_reference_demonstrations

        check_choice("disc_reward", form, DISCRIMINATOR_REWARDS)
        ds = load_dataset(demos, load_observations=False)
        # the views, velocities and masks of the demonstrations must be those the policy meets
        check_reference_demonstrations(ds, demos, config, "demos",
                                       ("robot_size", "margin", "goal_tolerance", "vmax", "dt", "view_size"))
        pc = policy_config
        if not len(ds):
            raise ConfigError("demos", f"{demos} holds no demonstrations")
        images, goal, mask, target, index = masked_demonstration_samples(ds, list(range(len(ds))), pc.actions,
                                                                         pc.view_pixels, pc.mask_rule, pc.guidance)
        if not len(index):
            raise ConfigError("demos", f"{demos} holds no robot step before an arrival")
        s, st = indexed_step_features(ds, index, model, safety_radius)  # the dataset's step and tolerance are checked
        self.expert = {"state": torch.as_tensor(s, dtype=torch.float32), "step": torch.as_tensor(st, dtype=torch.float32),
                       "image": torch.from_numpy(np.ascontiguousarray(images)), "goal": torch.from_numpy(goal),
                       "mask": torch.from_numpy(mask), "action": torch.from_numpy(target)}
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.disc = AIRLDiscriminator(hidden, gamma)
        self.optimizer = torch.optim.Adam(self.disc.parameters(), lr=lr)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.model, self.config, self.safety_radius = model, config, safety_radius
        self.epochs, self.minibatch_size, self.clip, self.form = int(epochs), int(minibatch_size), float(clip), form
        self.pending: list[tuple[np.ndarray, np.ndarray]] = []
        self.hidden, self.updates = int(hidden), 0  # discriminator updates (rollouts) so far

    def reward(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(N, 2)`` zeros for the steps ``previous -> positions`` of ``N`` worlds, whose features it keeps."""
        s, st = step_features(self.model, previous, positions, goals, self.config.step_length,
                              self.config.goal_tolerance, self.safety_radius)
        self.pending.append((s.reshape(-1, NUM_FEATURES), st.reshape(-1, NUM_FEATURES)))
        return np.zeros(previous.shape[:2])

    def expert_log_probs(self, policy: torch.nn.Module, idx: torch.Tensor) -> torch.Tensor:
        """``log pi(a_E | o_E)`` of the demonstration steps ``idx`` under ``policy``'s masked categorical."""
        from narrowpass.rl.masked_policy import masked_log_probs

        e = self.expert
        with torch.no_grad():
            logits, _ = policy(e["image"][idx], e["goal"][idx])
            return masked_log_probs(logits, e["mask"][idx]).gather(1, e["action"][idx, None]).squeeze(1)

    def logits(self, state: torch.Tensor, step: torch.Tensor, log_pi: torch.Tensor) -> torch.Tensor:
        """``logit D = f(s, s') - log pi(a | o)``."""
        return self.disc.f(state, step) - log_pi

    def relabel(self, log_pi: np.ndarray, live: np.ndarray, policy: torch.nn.Module) -> tuple[np.ndarray, dict]:
        """Train the discriminator on the rollout's live robot steps (``log_pi``, ``live``: ``(T, n)``
        per slot, as sampled) and as many random demonstration steps (``epochs`` passes of minibatches),
        then return the ``(T, n)`` rewards of the rollout's steps under it (0 for parked robots) and
        the discriminator's loss and accuracies (before the update)."""
        t_len, n = live.shape
        if len(self.pending) != t_len or self.pending[0][0].shape[0] != n:
            raise RuntimeError(f"AIRL kept {len(self.pending)} steps for a rollout of {t_len}")
        state = torch.as_tensor(np.concatenate([p[0] for p in self.pending]), dtype=torch.float32)
        step = torch.as_tensor(np.concatenate([p[1] for p in self.pending]), dtype=torch.float32)
        self.pending = []
        logp = torch.as_tensor(log_pi.reshape(-1), dtype=torch.float32)
        running = torch.from_numpy(np.flatnonzero(live.reshape(-1)))
        stats: dict = {}
        self.updates += 1
        if len(running):
            ex = torch.randint(len(self.expert["action"]), (min(len(running), 4096),), generator=self.generator)
            with torch.no_grad():
                e_logit = self.logits(self.expert["state"][ex], self.expert["step"][ex], self.expert_log_probs(policy, ex))
                p_logit = self.logits(state[running], step[running], logp[running])
            stats = {"disc_expert_acc": float((e_logit > 0).float().mean()),
                     "disc_policy_acc": float((p_logit < 0).float().mean())}
            losses = []
            for _ in range(self.epochs):
                perm = running[torch.randperm(len(running), generator=self.generator)]
                for start in range(0, len(perm), self.minibatch_size):
                    p = perm[start:start + self.minibatch_size]
                    ex = torch.randint(len(self.expert["action"]), (len(p),), generator=self.generator)
                    e_logit = self.logits(self.expert["state"][ex], self.expert["step"][ex],
                                          self.expert_log_probs(policy, ex))
                    loss = F.softplus(-e_logit).mean() + F.softplus(self.logits(state[p], step[p], logp[p])).mean()
                    self.optimizer.zero_grad()
                    loss.backward()
                    self.optimizer.step()
                    losses.append(float(loss.detach()))
            if losses:
                stats["disc_loss"] = float(np.mean(losses))
        with torch.no_grad():
            logit = self.logits(state, step, logp).numpy().astype(np.float64)
        r = np.where(live.reshape(-1), discriminator_reward(logit, self.form, self.clip), 0.0).reshape(t_len, n)
        if live.any():
            stats["airl_reward"] = float(r[live].mean())
        return r, stats

    def save_reward(self, path: Path, meta: dict) -> None:
        """``g_theta`` as a reward checkpoint (:func:`save_airl_reward`)."""
        save_airl_reward(path, self.disc.g, self.optimizer, self.updates, self.hidden, [], meta)

    def state(self) -> dict:
        return {"net": self.disc.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(), "updates": self.updates}

    def set_state(self, st: dict) -> None:
        self.disc.load_state_dict(st["net"])
        self.optimizer.load_state_dict(st["optimizer"])
        self.generator.set_state(st["generator"])
        self.updates = int(st.get("updates", 0))
        self.pending = []
