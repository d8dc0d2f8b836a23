"""The fast learner: PPO with valid actions only, uint8 rollouts and a small encoder (docs/learning.md).

One module, top to bottom, in the manner of CleanRL's ``ppo.py``. One
:class:`~narrowpass.rl.masked_policy.MaskedPolicy` acts for every robot slot of a
:class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` (parameter sharing, decentralized execution),
each slot on its own view and its own valid-action mask.

Per update (``num_worlds`` worlds, ``2 num_worlds`` slots, ``n_steps`` steps):

1. Rollout. For each slot the mask ``M_t`` (:meth:`RobotSlotVecEnv.action_masks`) and the
   masked categorical ``pi_theta(. | o_t, M_t)``; an action ``a_t ~ pi`` is drawn from a seeded
   :class:`torch.Generator` and executed as its velocity. Images stay uint8 in the buffer
   (``4 P^2`` bytes a step: 2.5 kB at ``P = 25``), masks as bool.
2. Advantages by GAE (Schulman et al. 2016): ``delta_t = r_t + gamma V(o_{t+1}) (1 - d_t) - V(o_t)``,
   ``A_t = delta_t + gamma lambda (1 - d_t) A_{t+1}``; a time-limit truncation bootstraps:
   its reward gets ``gamma V(o_terminal)`` (the episode did not end, only its budget did).
3. ``n_epochs`` passes of minibatches over the rollout, minimizing
   ``L = -mean_live min(rho A, clip(rho, 1 - eps, 1 + eps) A) + c_v mean (V - R)^2 - c_e mean_live H``
   with ``rho = pi_theta(a | o, M) / pi_old(a | o, M)`` of the *masked* distribution, the one
   sampled, and ``H`` its entropy (:func:`~narrowpass.rl.masked_policy.masked_entropy`), both exact;
   advantages normalized per minibatch; gradients clipped to ``max_grad_norm``. "Live" samples are
   those of robots not yet parked at their goal: a parked robot's action has no effect, so it
   carries no policy gradient, but its value is still fitted (the arriving step bootstraps from it).

Rewards: the simulator's hand reward (``"hand"``), the expert's true cost (``"true"``) or the
learned IRL reward (``"learned"``) swapped in by :class:`~narrowpass.rl.reward.RewardSwapVecEnv`
(with ``goal_bonus``, :func:`narrowpass.rl.ppo.calibrated_goal_bonus` sizes it, and an optional
``time_penalty``), or a discriminator's learned from demonstrations, GAIL's (``"gail"``,
:mod:`narrowpass.rl.gail`: priced as the steps are taken, updated after the rollout) or AIRL's
(``"airl"``, :class:`narrowpass.rl.airl.FastAIRL`: priced after the rollout with its ``log pi``);
plus the potential-based geodesic progress term (:class:`~narrowpass.rl.reward.GeodesicShaping`).
Rewards are scaled (``normalize_reward``) and bootstrapped after each rollout, in step order.
``init_policy`` starts from a masked checkpoint (behaviour cloning's: the swapped-in rewards
charge every metre moved, and from a random start PPO collapses to standing still before any
robot has arrived, measured in docs/results-log.md); ``critic_warmup`` then fits the value head
alone, the shared trunk frozen, for the first agent steps.
``normalize_reward`` divides rewards by a running standard deviation of the discounted return.

Checkpoints: ``<out>/state.pt`` after the first update past every ``checkpoint_every`` agent
steps and at the end (tensors, numbers and strings; read with ``weights_only=True``): the
policy, Adam's state, the worlds mid-episode, the reward scale, the random generator and GAIL's or
AIRL's discriminator. Calling
:func:`train_fast_ppo` again with the same config resumes exactly (same parameters as one
uninterrupted run, tested); a larger ``total_timesteps`` trains further. ``<out>/policy.pt``
(also written with every checkpoint, so a run can be evaluated while it trains) is the policy
alone (:func:`~narrowpass.rl.masked_policy.load_masked_policy`), ``<out>/reward.pt`` AIRL's ``g``
(a reward checkpoint); ``<out>/curve.json`` has one row per finished episode (steps, success, scenario, refused moves, length, and
``demo_start`` for an episode started from a demonstration state, which the progress bar's
success leaves out) and one per update (losses, throughput).

``demo_resets`` (with ``demos``, reference map only) starts that fraction of the episodes from a
state along a demonstration (a reset curriculum, Salimans & Chen 2018), as the Stable-Baselines3
learner does.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from narrowpass.errors import ConfigError, check_choice, check_number
from narrowpass.fileio import atomic_write_bytes, load_torch_file
from narrowpass.rl import torch_threads

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv

    from narrowpass.rl.airl import FastAIRL
    from narrowpass.rl.gail import Discriminator
    from narrowpass.rl.map_mix import MapMix, MapMixVecEnv
    from narrowpass.rl.masked_policy import MaskedPolicy, MaskedPolicyConfig
    from narrowpass.rl.vec_env import RobotSlotVecEnv

SCENARIO_MIXES = {"swap": ("swap",), "follow": ("follow",), "both": ("swap", "follow"), "random": ("random",)}
"""``FastPPOConfig.scenario`` names and the scenarios each episode draws from."""


RENAMED_FIELDS = {"gail_reward": "disc_reward"}
"""Config fields under their old names (saved states and loop logs older than the rename)."""


def current_field_names(saved: dict) -> dict:
    """``saved`` (a config as a dict) with every field of :data:`RENAMED_FIELDS` under its current name."""
    out = dict(saved)
    for old, new in RENAMED_FIELDS.items():
        if old in out:
            out.setdefault(new, out.pop(old))
    return out


class TrainingStateError(ConfigError):
    """A saved training state does not belong to this config (or is unreadable)."""


@dataclass(frozen=True)
class FastPPOConfig:
    reward: str = "hand"  # "hand", "true", "learned", "gail" or "airl" (rl.gail, rl.airl: a discriminator on demos)
    reward_checkpoint: str = ""  # the IRL reward for reward="learned"
    goal_bonus: float = 0.0  # added to a swapped-in reward on arrival
    time_penalty: float = 0.0  # subtracted from a swapped-in reward per robot-step before arrival
    normalize_reward: bool = False
    scenario: str = "both"  # a key of SCENARIO_MIXES
    view_pixels: int = 25
    encoder: str = "small"  # "small" or "nature" (masked_policy.ENCODERS)
    action_levels: int = 5
    valid_actions_only: bool = True  # sample from the masked distribution (False: every action, moves refused)
    mask_rule: str = "any"  # what a robot's mask assumes of the other's move: "any" or "standing" (narrowpass.actions)
    total_timesteps: int = 1_000_000
    num_worlds: int = 32
    n_steps: int = 64
    n_epochs: int = 4
    minibatch_size: int = 512
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    geodesic_shaping: float = 1.0
    collision_penalty: float = 0.05  # per refused move, in the hand reward
    straight_progress: float = 1.0  # weight of the hand reward's straight-line progress (0: the geodesic shaping's only)
    init_policy: str = ""  # start from this masked-policy checkpoint (e.g. behaviour cloning's; "" = random init)
    critic_warmup: int = 0  # first agent steps in which only the value head learns (the shared trunk frozen)
    max_steps: int = 400
    maps: str = "reference"  # "reference" (the narrow-passage map) or "mix" (generated maps and the reference, map_mix)
    map_seed_first: int = 0  # generated maps drawn from seeds [map_seed_first, map_seed_end)
    map_seed_end: int = 400
    reference_fraction: float = 0.25
    episodes_per_map: int = 4
    guidance: bool = False  # each robot's own guidance direction as input (narrowpass.geodesic)
    # Probability that a world's episode starts from a state along one of the ``demos`` instead of a
    # fresh problem (a reset curriculum, Salimans & Chen 2018; reference map only; 0 = off)
    demo_resets: float = 0.0
    demos: str = ""
    # reward="gail" or "airl": the discriminator's hidden width, Adam step and passes over each rollout
    disc_hidden: int = 32
    disc_lr: float = 3e-4
    disc_epochs: int = 1
    disc_reward: str = "log_d"  # the policy's reward from the discriminator: "log_d" or "logit" (rl.gail, rl.airl)
    seed: int = 0
    checkpoint_every: int = 200_000

    def __post_init__(self) -> None:
        check_choice("reward", self.reward, ("hand", "true", "learned", "gail", "airl"))
        if self.reward in ("gail", "airl"):
            if not self.demos:
                raise ConfigError("demos", f"reward={self.reward!r} needs the demonstrations its discriminator learns from")
            if self.maps != "reference":
                raise ConfigError("maps", f"reward={self.reward!r} trains on the reference map (maps='reference')")
        if self.reward == "airl" and not self.valid_actions_only:
            raise ConfigError("valid_actions_only", "reward='airl' compares log pi of the masked categorical at the "
                                                    "demonstrations with the policy's: it samples valid actions only")
        check_number("disc_hidden", self.disc_hidden, positive=True, integer=True)
        check_number("disc_epochs", self.disc_epochs, positive=True, integer=True)
        check_number("disc_lr", self.disc_lr, positive=True)
        from narrowpass.rl.gail import DISCRIMINATOR_REWARDS

        check_choice("disc_reward", self.disc_reward, DISCRIMINATOR_REWARDS)
        check_choice("scenario", self.scenario, tuple(SCENARIO_MIXES))
        if self.reward == "learned" and not self.reward_checkpoint:
            raise ConfigError("reward_checkpoint", "reward='learned' needs the IRL reward checkpoint")
        for name in ("total_timesteps", "num_worlds", "n_steps", "n_epochs", "minibatch_size", "max_steps",
                     "checkpoint_every"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        check_number("critic_warmup", self.critic_warmup, nonnegative=True, integer=True)
        check_choice("maps", self.maps, ("reference", "mix"))
        if self.maps == "mix":
            _ = self.map_mix  # validates the mix's fields
        check_number("reference_fraction", self.reference_fraction, nonnegative=True, at_most=1.0)
        check_number("demo_resets", self.demo_resets, nonnegative=True, at_most=1.0)
        if self.demo_resets and not self.demos:
            raise ConfigError("demo_resets", "resets to demonstration states need demonstrations (demos)")
        if self.demo_resets and self.maps != "reference":
            raise ConfigError("demo_resets", "resets to demonstration states are on the reference map (maps='reference')")
        check_number("seed", self.seed, nonnegative=True, integer=True)
        for name in ("lr", "clip_range", "max_grad_norm"):
            check_number(name, getattr(self, name), positive=True)
        for name in ("ent_coef", "vf_coef", "geodesic_shaping", "collision_penalty", "goal_bonus", "time_penalty",
                     "straight_progress"):
            check_number(name, getattr(self, name), nonnegative=True)
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            check_number(name, v, positive=True)
            if v > 1:
                raise ConfigError(name, f"must be in (0, 1], got {v!r}")
        for name in ("normalize_reward", "valid_actions_only", "guidance"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"must be True or False, got {getattr(self, name)!r}")
        if (self.goal_bonus or self.normalize_reward or self.time_penalty) and self.reward == "hand":
            raise ConfigError("goal_bonus" if self.goal_bonus else "time_penalty" if self.time_penalty else "normalize_reward",
                              "applies to a swapped-in reward ('true' or 'learned'); the hand reward has its own goal bonus")
        _ = self.policy_config  # validates view_pixels, encoder and action_levels together

    @property
    def policy_config(self) -> MaskedPolicyConfig:
        from narrowpass.rl.masked_policy import MaskedPolicyConfig

        return MaskedPolicyConfig(view_pixels=self.view_pixels, encoder=self.encoder, action_levels=self.action_levels,
                                  mask_rule=self.mask_rule, guidance=self.guidance)

    @property
    def map_mix(self) -> MapMix:
        from narrowpass.rl.map_mix import MapMix

        return MapMix((self.map_seed_first, self.map_seed_end), self.reference_fraction, self.episodes_per_map)


def make_training_env(config: FastPPOConfig
                      ) -> tuple[VecEnv, RobotSlotVecEnv | MapMixVecEnv, Discriminator | FastAIRL | None]:
    """``(env with the reward wrappers, the RobotSlotVecEnv or MapMixVecEnv under them, the
    discriminator)``; across maps (``maps="mix"``) each world carries its own reward wrappers, so
    both envs are the same. ``reward="gail"`` prices the steps with a
    :class:`~narrowpass.rl.gail.Discriminator`, ``reward="airl"`` with a
    :class:`~narrowpass.rl.airl.FastAIRL`, on the training world's map and simulator (``None``
    for the other rewards)."""
    from narrowpass.rl.ppo import PPOConfig, swapped_reward
    from narrowpass.rl.reward import GeodesicShaping, RewardSwapVecEnv
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.sim import RewardConfig, SimConfig

    sim_config = SimConfig(reward=RewardConfig(collision_penalty=config.collision_penalty, progress=config.straight_progress),
                           view_pixels=config.view_pixels, max_steps=config.max_steps)
    if config.maps == "mix":
        from narrowpass.rl.map_mix import MapMixVecEnv, world_reward_wrapper

        wrap = world_reward_wrapper(config.reward, config.reward_checkpoint, config.goal_bonus, config.geodesic_shaping,
                                    config.time_penalty)
        mixed = MapMixVecEnv(config.map_mix, sim_config, config.num_worlds, config.seed, config.guidance, wrap)
        return mixed, mixed, None
    reset_states = None
    if config.demo_resets:
        from narrowpass.rl.vec_env import demonstration_reset_states

        reset_states = demonstration_reset_states(config.demos, sim_config)
    base = RobotSlotVecEnv(scenario=SCENARIO_MIXES[config.scenario], config=sim_config, num_worlds=config.num_worlds,
                           seed=config.seed, guidance=config.guidance, reset_states=reset_states,
                           reset_state_prob=config.demo_resets)
    env: VecEnv = base
    discriminator = None
    if config.reward == "gail":
        from narrowpass.rl.gail import Discriminator

        discriminator = Discriminator(config.demos, base.sim.collision_model, base.sim.config, hidden=config.disc_hidden,
                                      lr=config.disc_lr, epochs=config.disc_epochs, seed=config.seed,
                                      form=config.disc_reward)
    elif config.reward == "airl":
        from narrowpass.rl.airl import FastAIRL

        discriminator = FastAIRL(config.demos, base.sim.collision_model, base.sim.config, config.policy_config,
                                 gamma=config.gamma, hidden=config.disc_hidden, lr=config.disc_lr,
                                 epochs=config.disc_epochs, seed=config.seed, form=config.disc_reward)
    if config.reward != "hand":
        fn = discriminator.reward if discriminator is not None else swapped_reward(
            PPOConfig(reward=config.reward, reward_checkpoint=config.reward_checkpoint), base.sim.grid, base.sim.config)
        env = RewardSwapVecEnv(env, fn, goal_bonus=config.goal_bonus, time_penalty=config.time_penalty)
    if config.geodesic_shaping:
        env = GeodesicShaping(env, config.geodesic_shaping)
    return env, base, discriminator


class ReturnScale:
    """Running standard deviation of the discounted return per slot (as SB3's ``VecNormalize``
    scales rewards, without centring or clipping); its state is a dict of plain numbers."""

    def __init__(self, n: int, gamma: float) -> None:
        self.gamma, self.returns = gamma, np.zeros(n)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        self.returns = self.returns * self.gamma + rewards
        x = self.returns
        b_mean, b_var, b_n = float(x.mean()), float(x.var()), len(x)
        delta, total = b_mean - self.mean, self.count + b_n
        self.var = (self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / total) / total
        self.mean, self.count = self.mean + delta * b_n / total, total
        self.returns[dones] = 0.0
        return rewards / np.sqrt(self.var + 1e-8)

    def state(self) -> dict:
        return {"returns": self.returns.tolist(), "mean": self.mean, "var": self.var, "count": self.count}

    def set_state(self, st: dict) -> None:
        self.returns = np.asarray(st["returns"], dtype=np.float64)
        self.mean, self.var, self.count = float(st["mean"]), float(st["var"]), float(st["count"])


def _obs_tensors(obs: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(obs["image"]), torch.from_numpy(obs["goal"])


def train_fast_ppo(config: FastPPOConfig, out: str | Path, progress: bool = True, command: str = "",
                   threads: int | None = 1) -> Path:
    """Train (or resume) a masked policy with the fast learner; returns ``<out>/policy.pt``.

    ``threads``: torch intra-op threads during training (1: the one-core figure of
    ``benchmarks/ppo_throughput.py``; ``None`` leaves the setting alone). The caller's torch
    thread count and random state are given back.
    """
    from tqdm import tqdm

    from narrowpass.rl.masked_policy import MaskedPolicy, masked_entropy, masked_log_probs, save_masked_policy

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.pt"
    with torch_threads(threads):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            policy = MaskedPolicy(config.policy_config)
        if config.init_policy:
            from narrowpass.rl.masked_policy import load_masked_policy

            start, _ = load_masked_policy(config.init_policy)
            if config.guidance and not start.config.guidance:  # it follows its own shortest path from here (with_guidance)
                from narrowpass.rl.masked_policy import with_guidance

                start = with_guidance(start)
            if start.config != policy.config:
                raise ConfigError("init_policy", f"{config.init_policy} is a {start.config}, not the {policy.config} "
                                                 "this run trains")
            policy.load_state_dict(start.state_dict())
        env, base, discriminator = make_training_env(config)
        actions = config.policy_config.actions
        velocities = torch.tensor(actions.velocities, dtype=torch.float32)
        optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr, eps=1e-5)
        generator = torch.Generator().manual_seed(config.seed)
        scale = ReturnScale(base.num_envs, config.gamma) if config.normalize_reward else None
        curve: list[dict] = []
        steps = 0
        if state_path.exists():
            steps, obs = _restore(state_path, config, policy, optimizer, generator, base, scale, curve, discriminator)
        else:
            obs = env.reset()
        n, t_len = base.num_envs, config.n_steps
        p = config.view_pixels
        buf_img = torch.zeros((t_len, n, 4, p, p), dtype=torch.uint8)
        buf_goal = torch.zeros((t_len, n, config.policy_config.goal_size))
        buf_mask = torch.ones((t_len, n, actions.size), dtype=torch.bool)
        buf_act = torch.zeros((t_len, n), dtype=torch.long)
        buf_logp = torch.zeros((t_len, n))
        buf_val = torch.zeros((t_len, n))
        buf_rew = torch.zeros((t_len, n))
        raw_rew = np.zeros((t_len, n))  # the env's rewards; scaled and bootstrapped after the rollout
        bootstrap = np.zeros((t_len, n))
        buf_done = torch.zeros((t_len, n))
        buf_live = torch.zeros((t_len, n), dtype=torch.bool)
        batch = t_len * n
        bar = tqdm(total=config.total_timesteps, initial=min(steps, config.total_timesteps), unit="step",
                   desc="fast PPO", disable=not progress, smoothing=0.05)
        next_save = (steps // config.checkpoint_every + 1) * config.checkpoint_every

        def write_outputs() -> None:
            """curve.json, policy.pt and, with AIRL, its g as reward.pt (a reward checkpoint irl-eval reads)."""
            atomic_write_bytes(out / "curve.json", json.dumps(curve).encode())
            meta = {"command": command, "config": asdict(config), "num_timesteps": steps}
            save_masked_policy(out / "policy.pt", policy.eval(), {**meta, "algo": "fast-ppo"})
            if config.reward == "airl":
                discriminator.save_reward(out / "reward.pt", {**meta, "algo": "fast-airl"})

        while steps < config.total_timesteps:
            t0 = time.perf_counter()
            policy.eval()
            for t in range(t_len):
                img, goal = _obs_tensors(obs)
                mask = torch.from_numpy(base.action_masks(actions, config.mask_rule)) if config.valid_actions_only else None
                live = torch.from_numpy(base.live)
                with torch.no_grad():
                    logits, value = policy(img, goal)
                    logp_all = masked_log_probs(logits, mask)
                    a = torch.multinomial(logp_all.exp(), 1, generator=generator).squeeze(1)
                buf_img[t], buf_goal[t], buf_act[t], buf_val[t], buf_live[t] = img, goal, a, value, live
                buf_logp[t] = logp_all.gather(1, a[:, None]).squeeze(1)
                if mask is not None:
                    buf_mask[t] = mask
                obs, rewards, dones, infos = env.step(velocities[a].numpy())
                raw_rew[t] = rewards
                bootstrap[t] = 0.0
                truncated = [k for k, info in enumerate(infos) if info.get("TimeLimit.truncated")]
                if truncated:  # bootstrap the cut-off episodes from their last observation
                    last = {key: np.stack([infos[k]["terminal_observation"][key] for k in truncated]) for key in obs}
                    with torch.no_grad():
                        _, v_last = policy(*_obs_tensors(last))
                    bootstrap[t, truncated] = config.gamma * v_last.numpy()
                buf_done[t] = torch.from_numpy(dones.astype(np.float32))
                for k in range(0, n, 2):
                    ep = infos[k].get("episode")
                    if ep is not None:
                        curve.append({"steps": steps + (t + 1) * n, "success": ep["success"], "reached": ep["reached"],
                                      "scenario": ep["scenario"], "length": ep["l"],
                                      "refused": ep["refused"] + infos[k + 1]["episode"]["refused"],
                                      **({"map": ep["map"]} if "map" in ep else {}),
                                      **({"demo_start": True} if ep.get("demo_start") else {})})
            disc_stats = {}
            if config.reward == "airl":  # AIRL's reward needs this rollout's log pi and a discriminator update
                airl_rewards, disc_stats = discriminator.relabel(buf_logp.numpy(), buf_live.numpy(), policy)
                raw_rew += airl_rewards
            elif discriminator is not None:  # GAIL's is priced as the steps were taken; it learns from them now
                disc_stats = discriminator.update()
            for t in range(t_len):  # in step order, as the running return scale needs
                r = scale(raw_rew[t], buf_done[t].numpy().astype(bool)) if scale is not None else raw_rew[t]
                buf_rew[t] = torch.from_numpy((r + bootstrap[t]).astype(np.float32))
            with torch.no_grad():
                _, next_value = policy(*_obs_tensors(obs))
            advantages = torch.zeros((t_len, n))
            gae = torch.zeros(n)
            for t in reversed(range(t_len)):
                v_next = next_value if t == t_len - 1 else buf_val[t + 1]
                not_done = 1.0 - buf_done[t]
                delta = buf_rew[t] + config.gamma * v_next * not_done - buf_val[t]
                gae = delta + config.gamma * config.gae_lambda * not_done * gae
                advantages[t] = gae
            returns = advantages + buf_val
            t_rollout = time.perf_counter() - t0

            policy.train()
            flat = [x.reshape(batch, *x.shape[2:]) for x in (buf_img, buf_goal, buf_mask, buf_act, buf_logp, advantages,
                                                                returns, buf_live)]
            b_img, b_goal, b_mask, b_act, b_logp, b_adv, b_ret, b_live = flat
            stats = []
            for _ in range(config.n_epochs):
                perm = torch.randperm(batch, generator=generator)
                for start in range(0, batch, config.minibatch_size):
                    idx = perm[start:start + config.minibatch_size]
                    warmup = steps < config.critic_warmup
                    h = policy.trunk(b_img[idx], b_goal[idx])
                    logits = policy.actor(h)
                    value = policy.critic(h.detach() if warmup else h).squeeze(-1)
                    logp_all = masked_log_probs(logits, b_mask[idx] if config.valid_actions_only else None)
                    logp = logp_all.gather(1, b_act[idx, None]).squeeze(1)
                    live = b_live[idx]
                    adv = b_adv[idx]
                    if live.sum() > 1:
                        adv = (adv - adv[live].mean()) / (adv[live].std() + 1e-8)
                    ratio = (logp - b_logp[idx]).exp()
                    surrogate = torch.min(ratio * adv, ratio.clamp(1 - config.clip_range, 1 + config.clip_range) * adv)
                    weight = live.float() / live.float().sum().clamp(min=1.0)
                    policy_loss = -(surrogate * weight).sum()
                    entropy = (masked_entropy(logp_all) * weight).sum()
                    value_loss = 0.5 * ((value - b_ret[idx]) ** 2).mean()
                    loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
                    if warmup:  # a started policy meets an untrained critic: fit the value head alone first
                        loss = config.vf_coef * value_loss
                    optimizer.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(policy.parameters(), config.max_grad_norm)
                    optimizer.step()
                    with torch.no_grad():
                        kl = (((ratio - 1) - (logp - b_logp[idx])) * weight).sum()
                    stats.append((float(policy_loss.detach()), float(value_loss.detach()), float(entropy.detach()), float(kl)))
            steps += batch
            elapsed = time.perf_counter() - t0
            recent = [c for c in curve if "success" in c and not c.get("demo_start")][-100:]  # fresh problems
            s = np.mean(stats, axis=0)
            curve.append({"update_steps": steps, "policy_loss": float(s[0]), "value_loss": float(s[1]),
                          "entropy": float(s[2]), "approx_kl": float(s[3]), "steps_per_s": batch / elapsed,
                          "rollout_fraction": t_rollout / elapsed, **disc_stats})
            bar.update(min(batch, config.total_timesteps - bar.n))
            if recent:
                bar.set_postfix(success=f"{np.mean([c['success'] for c in recent]):.2f}",
                                refused=f"{np.mean([c['refused'] for c in recent]):.1f}", sps=f"{batch / elapsed:.0f}")
            if steps >= next_save or steps >= config.total_timesteps:
                _save(state_path, config, policy, optimizer, generator, base, scale, curve, steps, discriminator)
                write_outputs()  # the policy so far, to evaluate while training goes on
                next_save = (steps // config.checkpoint_every + 1) * config.checkpoint_every
        bar.close()
        write_outputs()
        return out / "policy.pt"


def _tensor_state(d: dict) -> dict:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v for k, v in d.items()}


def _save(path: Path, config: FastPPOConfig, policy: MaskedPolicy, optimizer: torch.optim.Optimizer,
          generator: torch.Generator, base: RobotSlotVecEnv, scale: ReturnScale | None, curve: list, steps: int,
          discriminator: Discriminator | FastAIRL | None = None) -> None:
    state = {"format": "narrowpass-fast-ppo-state", "version": 1, "config": json.dumps(asdict(config)),
             "policy": policy.state_dict(), "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
             "env": _tensor_state(base.state()), "scale": json.dumps(scale.state() if scale else None),
             "curve": json.dumps(curve), "steps": int(steps)}
    if discriminator is not None:
        state["discriminator"] = discriminator.state()
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _restore(path: Path, config: FastPPOConfig, policy: MaskedPolicy, optimizer: torch.optim.Optimizer,
             generator: torch.Generator, base: RobotSlotVecEnv, scale: ReturnScale | None,
             curve: list, discriminator: Discriminator | FastAIRL | None = None) -> tuple[int, dict]:
    st = load_torch_file(path, "fast-PPO training state", TrainingStateError)
    if not isinstance(st, dict) or st.get("format") != "narrowpass-fast-ppo-state" or st.get("version") != 1:
        raise TrainingStateError("state", f"{path}: not a fast-PPO training state")
    saved = current_field_names(json.loads(st["config"]))
    # only the length of the run may change between a run and its resume
    # (a field newer than the saved state counts as its default)
    default = {f.name: f.default for f in fields(config)}
    differ = [name for name in default
              if name != "total_timesteps" and saved.get(name, default[name]) != getattr(config, name)]
    if differ:
        name = differ[0]
        raise TrainingStateError(name, f"{path} was trained with {name}={saved.get(name, default[name])!r}, not "
                                       f"{getattr(config, name)!r}: use another --out, or the same settings")
    policy.load_state_dict(st["policy"])
    optimizer.load_state_dict(st["optimizer"])
    generator.set_state(st["generator"])
    if scale is not None:
        scale.set_state(json.loads(st["scale"]))
    if discriminator is not None:
        if "discriminator" not in st:
            raise TrainingStateError("state", f"{path}: holds no {config.reward.upper()} discriminator")
        discriminator.set_state(st["discriminator"])
    curve.extend(json.loads(st["curve"]))
    obs = base.set_state({k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in st["env"].items()})
    return int(st["steps"]), obs

