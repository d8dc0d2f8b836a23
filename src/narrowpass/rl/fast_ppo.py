"""The fast learner, the library's PPO: valid actions only, uint8 rollouts and a small encoder (docs/learning.md).

One module, top to bottom, in the manner of CleanRL's ``ppo.py``. One
:class:`~narrowpass.rl.masked_policy.MaskedPolicy` acts for every robot slot of a
:class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` (parameter sharing, decentralized execution),
each slot on its own view and its own valid-action mask.

Per update (``num_worlds`` worlds, ``2 num_worlds`` slots, ``n_steps`` steps):

1. Rollout. For each slot the mask ``M_t`` (:meth:`RobotSlotVecEnv.action_masks`) and the
   masked categorical ``pi_theta(. | o_t, M_t)``; an action ``a_t ~ pi`` is drawn from a seeded
   :class:`torch.Generator` and executed as its velocity. Images stay uint8 in the buffer
   (``4 P^2`` bytes a step: 2.5 kB at ``P = 25``; ``4 k P^2`` for a policy of ``frames = k``,
   each slot's own last ``k`` views, :mod:`narrowpass.rl.frame_stack`), masks as bool.
2. Advantages by GAE (Schulman et al. 2016, :func:`gae`): ``delta_t = r_t + gamma V(o_{t+1}) (1 - d_t) - V(o_t)``,
   ``A_t = delta_t + gamma lambda (1 - d_t) A_{t+1}``; a time-limit truncation bootstraps:
   its reward gets ``gamma V(o_terminal)`` (the episode did not end, only its budget did).
3. ``n_epochs`` passes of minibatches over the rollout, minimizing (:func:`ppo_loss`)
   ``L = -mean_live min(rho A, clip(rho, 1 - eps, 1 + eps) A) + c_v mean (V - R)^2 / 2 - c_e mean_live H``
   with ``rho = pi_theta(a | o, M) / pi_old(a | o, M)`` of the *masked* distribution, the one
   sampled, and ``H`` its entropy (:func:`~narrowpass.rl.masked_policy.masked_entropy`), both exact;
   advantages normalized per minibatch (:func:`normalized_advantages`); gradients clipped to
   ``max_grad_norm``. "Live" samples are those of robots not yet parked at their goal: a parked
   robot's action has no effect, so it carries no policy gradient, but its value is still fitted
   (the arriving step bootstraps from it).

Rewards: the simulator's hand reward (``"hand"``), the expert's true cost (``"true"``) or the
learned IRL reward (``"learned"``) swapped in by :class:`~narrowpass.rl.reward.RewardSwapVecEnv`
(with ``goal_bonus``, :func:`narrowpass.rl.reward.calibrated_goal_bonus` sizes it, and an optional
``time_penalty``), or a reward learned alongside the policy from the demonstrations, which plugs in
as a :class:`~narrowpass.rl.reward.RewardHook` (``reward_hook``: GAIL's discriminator for
``"gail"``, :meth:`narrowpass.rl.gail.GAILReward.for_training`, priced as the steps are taken and
updated after the rollout, or AIRL's for ``"airl"``, :meth:`narrowpass.rl.airl.AIRLReward.for_training`,
priced after the rollout with its ``log pi``); plus the potential-based geodesic progress term
(:class:`~narrowpass.rl.reward.GeodesicShaping`). Rewards are scaled (``normalize_reward``) and
bootstrapped after each rollout, in step order. ``init_policy`` starts from a masked checkpoint
(behaviour cloning's: the swapped-in rewards charge every metre moved, and from a random start PPO
collapses to standing still before any robot has arrived, measured in docs/results/learning-vs-planning.md);
``critic_warmup`` then fits the value head alone, the shared trunk frozen, for the first agent steps.
``normalize_reward`` divides rewards by a running standard deviation of the discounted return.

Checkpoints: ``<out>/state.pt`` after the first update past every ``checkpoint_every`` agent
steps, at the end, and when Ctrl-C (SIGINT) stops a run: the run finishes the update under way,
writes the checkpoint and raises :class:`~narrowpass.core.errors.Interrupted` (a second Ctrl-C stops it
at once). The state holds tensors, numbers and strings (read with ``weights_only=True``): the
policy, Adam's state, the worlds mid-episode, the reward scale, the random generator and the
reward hook's state (with several workers each one's worlds, scale and generator, in ``shares``),
and the worker count. Calling :func:`train_fast_ppo` again with the same config and worker count
resumes exactly (same parameters as one uninterrupted run, tested); a larger ``total_timesteps``
trains further.
``<out>/policy.pt`` (also written with every checkpoint, so a run can be evaluated while it
trains) is the policy alone (:func:`~narrowpass.rl.masked_policy.load_masked_policy`); the hook
may leave files of its own (AIRL: ``<out>/reward.pt``, its ``g`` as a reward checkpoint);
``<out>/curve.json`` has one row per finished episode (steps, success, scenario, refused moves,
length, with ``blocking_arrival_penalty`` the arrivals that cut the other's way, ``blocking_arrivals``,
and ``demo_start`` for an episode started from a demonstration state, which the progress
bar's success leaves out) and one per update (losses, throughput); ``<out>/tensorboard/`` holds
them live, per update (:class:`~narrowpass.core.scalars.ScalarLog`: ``loss/*``, ``train/*`` over the
last 100 fresh episodes, ``train/robot_return`` (each robot's episode return under the training
reward, discriminator's included, before the return scale; episodes that ended in the update's
rollout; ``robot_return`` of the update row), ``time/*``, ``reward/*`` of a reward hook;
``tensorboard --logdir <out>``).

``imitation`` (labelled robot steps, :func:`~narrowpass.rl.bc.load_labelled_steps`: the local fallback's way out
of the policy's own stalls, :mod:`narrowpass.pipelines.fallback_labels`) adds to every minibatch's loss after the
critic warm-up ``imitation_coef L_im``, ``L_im = -mean_j log pi_theta(a_j | o_j, M_j)`` over ``imitation_batch``
(split among the workers) of them drawn uniformly from the run's generator (:class:`ImitationSteps`; DAPG's
behaviour-cloning term, Rajeswaran et al. 2018, with a constant weight): PPO keeps its own objective while it
learns the moves its reward rarely shows it.

``demo_resets`` (with ``demos``, reference map only) starts that fraction of the episodes from a
state along a demonstration (a reset curriculum, Salimans & Chen 2018).

Workers (``parallel=ParallelConfig(workers=N)``; docs/scale.md): synchronous data-parallel PPO
(DD-PPO, Wijmans et al. 2020), since the update, not the env, is most of the time. Each
:class:`PPOWorker` ``r`` of ``N`` holds worlds ``[r W / N, (r + 1) W / N)`` of the run's ``W`` (they
draw what those worlds draw in one process), a replica of the policy and of Adam, its own
:class:`torch.Generator` (seeded from ``(seed, r)``, :func:`worker_seed`) and its own
:class:`ReturnScale`. It collects its rollout (``n_steps x 2 W / N`` slots) and its advantages; in
the update every minibatch is ``minibatch_size / N`` samples of each worker (its own permutation),
the gradients are averaged across the workers (:class:`~narrowpass.rl.data_parallel.GradientAverage`,
one all-reduce per minibatch), then clipped and applied by Adam identically on every replica, so the
replicas stay equal. ``N = 1`` is the one learner in this process, as before workers existed. A
changed ``N`` changes the result (the minibatches' advantage normalization, the return scales and
the random streams are per worker), so a run resumes only with its own ``N``; the backend (local
processes or Ray actors, :mod:`narrowpass.core.parallel`) and the cluster's address do not. The
driver (this process) makes one call per update per worker and writes the curve, TensorBoard,
the progress bar and the checkpoints. It keeps the state after each update in memory (the policy,
Adam and every worker's own state); a worker that dies (killed, out of memory, its node lost)
costs the update under way: the driver stops the others, starts fresh workers from that state and
re-runs the update, which gives the parameters of an uninterrupted run (tested); after
:data:`MAX_RESTARTS` restarts for one update it writes the checkpoint and raises
:class:`~narrowpass.core.errors.WorkerError`. Discriminator rewards (GAIL, AIRL) train with one worker.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from types import FrameType, TracebackType
from typing import NamedTuple, TypeVar

import numpy as np
import torch
from tqdm import tqdm

from narrowpass.core.errors import ConfigError, Interrupted, WorkerError, check_number
from narrowpass.core.fileio import atomic_write_bytes, load_torch_file
from narrowpass.core.parallel import ActorGroup, LocalBackend, ParallelConfig, free_port, make_backend, node_address
from narrowpass.core.scalars import ScalarLog, tensorboard_folder
from narrowpass.irl.checkpoint import load_checkpoint
from narrowpass.rl import torch_threads
from narrowpass.rl.bc import LabelFileError, load_labelled_steps
from narrowpass.rl.config import (
    ADVERSARIAL_REWARDS,
    SCENARIO_MIXES,
    DiscriminatorConfig,
    FastPPOConfig,
    MapMix,
    MaskedPolicyConfig,
)
from narrowpass.rl.data_parallel import GradientAverage
from narrowpass.rl.frame_stack import FrameStackVecEnv, stack_frames
from narrowpass.rl.map_mix import MapMixVecEnv, WorldRewards
from narrowpass.rl.masked_policy import (
    ChannelsLastImages,
    MaskedPolicy,
    expand_frames,
    load_masked_policy,
    masked_entropy,
    masked_log_probs,
    nested_policy_fields,
    save_masked_policy,
    with_guidance,
)
from narrowpass.rl.reward import GeodesicShaping, RewardHook, RewardSwapVecEnv, Rollout, calibrated_goal_bonus, swapped_reward
from narrowpass.rl.vec_env import RobotSlotVecEnv, VecEnv, demonstration_reset_states
from narrowpass.world.sim import RewardConfig, SimConfig

NESTED_FIELDS = {"policy": MaskedPolicyConfig, "map_mix": MapMix, "discriminator": DiscriminatorConfig}
"""The configs inside :class:`FastPPOConfig`, by field."""

OLD_FIELDS = {"reference_fraction": "map_mix.reference_fraction", "episodes_per_map": "map_mix.episodes_per_map",
              "disc_hidden": "discriminator.hidden", "disc_lr": "discriminator.lr", "disc_epochs": "discriminator.epochs",
              "disc_reward": "discriminator.reward_form", "gail_reward": "discriminator.reward_form"}
"""Fields of :class:`FastPPOConfig` before its configs nested (issue 29; ``gail_reward`` before
``disc_reward``), as saved in older training states and loop logs, and where each is now
(``map_seed_first`` and ``map_seed_end`` are ``map_mix.seeds``; the policy's fields:
:func:`~narrowpass.rl.masked_policy.nested_policy_fields`)."""


class TrainingStateError(ConfigError):
    """A saved training state is unreadable or does not belong to this config; the message names the file."""

    def __init__(self, message: str, field: str = "out") -> None:
        super().__init__(field, message)


def saved_config(saved: dict) -> dict:
    """``saved`` (a :class:`FastPPOConfig` as JSON, written by this or an older version) as this
    version writes it: old fields (:data:`OLD_FIELDS`) in their nested configs, and a field newer
    than it at its default (older runs meant the default)."""
    out = json.loads(json.dumps(asdict(FastPPOConfig())))
    saved = nested_policy_fields(json.loads(json.dumps(saved)))
    for name, value in saved.items():
        if name in NESTED_FIELDS and isinstance(value, dict):
            out[name].update(value)
        elif name in ("map_seed_first", "map_seed_end"):
            out["map_mix"]["seeds"][name == "map_seed_end"] = value
        elif name in OLD_FIELDS:
            outer, inner = OLD_FIELDS[name].split(".")
            if not (name == "gail_reward" and "disc_reward" in saved):
                out[outer][inner] = value
        else:
            out[name] = value
    return out


def prepared_config(config: FastPPOConfig) -> tuple[FastPPOConfig, str]:
    """``(config, demos)``: ``config`` as a run records it, with ``goal_bonus="auto"`` calibrated
    (:func:`~narrowpass.rl.reward.calibrated_goal_bonus`, rounded to 3 decimals) on ``demos``, or
    with ``reward="learned"`` on the demonstrations its reward checkpoint was trained on, and
    ``demos`` kept only where the run reads them (``demo_resets``, a discriminator): demonstrations
    that served the calibration alone, or nothing, are not part of the run. ``demos`` is what the
    bonus was calibrated on ("" when it was given as a number). :func:`train_fast_ppo` calls it on a
    config with ``goal_bonus="auto"``."""
    if config.goal_bonus != "auto":
        return (config if config.reads_demos else replace(config, demos="")), ""
    demos: str | list[str] = config.demos
    if not demos and config.reward == "learned":  # one dataset's path, or since issue 32 a list (across maps)
        demos = load_checkpoint(config.reward_checkpoint)["meta"].get("demos", "")
    if not demos:
        raise ConfigError("goal_bonus", "'auto' calibrates on demonstrations: give demos (with reward='learned', "
                                        "a reward checkpoint that records its own)")
    bonus = round(calibrated_goal_bonus(config.reward, config.reward_checkpoint, demos, config.gamma), 3)
    calibrated = replace(config, goal_bonus=bonus)
    shown = demos if isinstance(demos, str) or len(demos) != 1 else demos[0]
    if not isinstance(shown, str):
        shown = f"{len(demos)} datasets: {demos[0]}, ..."
    return replace(calibrated, demos=config.demos if calibrated.reads_demos else ""), shown


def _flat(d: dict, prefix: str = "") -> dict:
    """``{"policy": {"guidance": x}}`` as ``{"policy.guidance": x}``."""
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


RewardHookFactory = Callable[[FastPPOConfig, RobotSlotVecEnv], RewardHook]
"""``make(config, env)``: the reward hook of a run in the world of ``env`` (e.g.
:meth:`narrowpass.rl.gail.GAILReward.for_training`)."""


def training_sim_config(config: FastPPOConfig) -> SimConfig:
    """The simulator's config of a run: its hand reward's terms, the policy's view and the goal rule."""
    return SimConfig(reward=RewardConfig(collision_penalty=config.collision_penalty, progress=config.straight_progress,
                                         team_time_penalty=config.team_time_penalty),
                     view_pixels=config.policy.view_pixels, max_steps=config.max_steps,
                     absorbing_goal=config.policy.parked_at_goal)


def make_training_env(config: FastPPOConfig, reward_hook: RewardHookFactory | None = None, first_world: int = 0,
                      num_worlds: int | None = None
                      ) -> tuple[VecEnv, RobotSlotVecEnv | MapMixVecEnv | FrameStackVecEnv, RewardHook | None]:
    """``(env with the reward wrappers, the RobotSlotVecEnv or MapMixVecEnv under them (in a
    FrameStackVecEnv for a policy with ``frames > 1``), the reward hook)``; across maps
    (``maps="mix"``) the env prices the run's reward itself (``WorldRewards``), so both envs are the same.
    ``reward_hook`` makes the hook that prices the steps of ``reward="gail"`` or ``"airl"`` on the
    training world's map and simulator (``None`` for the other rewards).
    ``first_world``, ``num_worlds``: a worker's share of the run's worlds, ``num_worlds`` of them from
    ``first_world`` on (default: all ``config.num_worlds``), which draw what those worlds of the whole
    run's env draw."""
    if config.goal_bonus == "auto":
        raise ConfigError("goal_bonus", "'auto' is calibrated before training: pass prepared_config(config)[0]")
    if (config.reward in ADVERSARIAL_REWARDS) != (reward_hook is not None):
        raise ConfigError("reward", f"reward={config.reward!r} " + (
            "is learned by a discriminator alongside the policy: pass its reward_hook (narrowpass.rl.gail.GAILReward"
            ".for_training or narrowpass.rl.airl.AIRLReward.for_training)" if reward_hook is None else
            f"takes no reward_hook (only {' and '.join(map(repr, ADVERSARIAL_REWARDS))} do)"))
    if not config.policy.parked_at_goal and config.reward != "hand":
        raise ConfigError("parked_at_goal", f"a robot kept controlled at its goal is for the hand reward, whose goal bonus "
                                            f"is paid once, when both robots are at their goals; reward={config.reward!r} "
                                            "pays a robot on each arrival (narrowpass.world.sim.arrival_and_time_terms)")
    sim_config = training_sim_config(config)
    num_worlds = config.num_worlds if num_worlds is None else num_worlds
    if config.maps == "mix":
        rewards = WorldRewards(config.reward, config.reward_checkpoint, config.goal_bonus, config.geodesic_shaping,
                               config.time_penalty, config.blocking_arrival_penalty)
        mixed = stack_frames(MapMixVecEnv(config.map_mix, sim_config, num_worlds, config.seed, config.policy.guidance,
                                          rewards, first_world=first_world,
                                          guidance_field=config.policy.guidance_field), config.policy.frames)
        return mixed, mixed, None
    reset_states = demonstration_reset_states(config.demos, sim_config) if config.demo_resets else None
    base = RobotSlotVecEnv(scenario=SCENARIO_MIXES[config.scenario], config=sim_config, num_worlds=num_worlds,
                           seed=config.seed, guidance=config.policy.guidance,
                           guidance_field=config.policy.guidance_field, reset_states=reset_states,
                           reset_state_prob=config.demo_resets, first_world=first_world)
    base = stack_frames(base, config.policy.frames)  # each slot's own last views (rl/frame_stack.py)
    env: VecEnv = base
    hook = reward_hook(config, base) if reward_hook is not None else None
    if config.reward != "hand":
        fn = hook.reward if hook is not None else swapped_reward(config.reward, config.reward_checkpoint,
                                                                 base.sim.collision_model, base.sim.config)
        env = RewardSwapVecEnv(env, fn, goal_bonus=config.goal_bonus, time_penalty=config.time_penalty)
    if config.geodesic_shaping:
        env = GeodesicShaping(env, config.geodesic_shaping)
    return env, base, hook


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


Array = TypeVar("Array", np.ndarray, torch.Tensor)


def gae(rewards: Array, values: Array, dones: Array, last_values: Array, gamma: float, lam: float) -> Array:
    """Generalized advantage estimates (Schulman et al. 2016) of ``N`` rollouts of ``T`` steps,
    batch-first: ``rewards``, ``values`` ``V(o_t)`` and ``dones`` ``(N, T)``, ``last_values (N,)``
    ``V(o_T)`` of the observation after the last step. ``d_t = 1`` where the episode ended at step
    ``t`` (the next value, a new episode's, is cut):

    ``delta_t = r_t + gamma V(o_{t+1}) (1 - d_t) - V(o_t)``,  ``A_t = delta_t + gamma lam (1 - d_t) A_{t+1}``.

    An episode cut by its time limit did not end: the learner adds ``gamma V(o_terminal)`` to that
    step's reward before (its ``d_t = 1`` cuts only the next episode's value). Arrays or tensors;
    returns ``A``, ``(N, T)``; the returns are ``A + values``."""
    zeros = torch.zeros_like if isinstance(rewards, torch.Tensor) else np.zeros_like
    advantages = zeros(rewards)
    running = zeros(last_values)
    t_len = rewards.shape[1]
    for t in reversed(range(t_len)):
        v_next = last_values if t == t_len - 1 else values[:, t + 1]
        not_done = 1.0 - dones[:, t]
        delta = rewards[:, t] + gamma * v_next * not_done - values[:, t]
        running = delta + gamma * lam * not_done * running
        advantages[:, t] = running
    return advantages


def normalized_advantages(advantages: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """``(A - mean) / (std + 1e-8)`` with the mean and standard deviation of the live samples' ``A``
    (a minibatch's), or ``A`` itself when at most one sample is live."""
    if live.sum() > 1:
        return (advantages - advantages[live].mean()) / (advantages[live].std() + 1e-8)
    return advantages


class PPOLoss(NamedTuple):
    """:func:`ppo_loss`'s terms (scalar tensors; ``total`` carries the gradient)."""

    total: torch.Tensor
    policy: torch.Tensor  # -mean_live min(rho A, clip(rho) A)
    value: torch.Tensor  # mean (V - R)^2 / 2
    entropy: torch.Tensor  # mean_live H
    approx_kl: torch.Tensor  # mean_live (rho - 1) - log rho, no gradient


def ppo_loss(log_probs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
             live: torch.Tensor, values: torch.Tensor, returns: torch.Tensor, clip_range: float, vf_coef: float,
             ent_coef: float) -> PPOLoss:
    """PPO's clipped loss on a minibatch of ``B`` samples (batch-first): ``log_probs (B, K)`` the current
    policy's ``log pi`` over the actions (``-inf`` outside a mask), ``actions (B,)`` the sampled ones,
    ``old_log_prob (B,)`` their ``log pi`` when sampled, ``advantages (B,)`` (normalized), ``live (B,)``
    bool (the policy and entropy terms average over the live samples), ``values``, ``returns (B,)``.

    ``total = policy + vf_coef value - ent_coef entropy`` (module docstring, step 3), with
    ``rho = exp(log pi(a) - log pi_old(a))`` clipped to ``[1 - clip_range, 1 + clip_range]``."""
    logp = log_probs.gather(1, actions[:, None]).squeeze(1)
    ratio = (logp - old_log_prob).exp()
    surrogate = torch.min(ratio * advantages, ratio.clamp(1 - clip_range, 1 + clip_range) * advantages)
    weight = live.float() / live.float().sum().clamp(min=1.0)
    policy_loss = -(surrogate * weight).sum()
    entropy = (masked_entropy(log_probs) * weight).sum()
    value_loss = 0.5 * ((values - returns) ** 2).mean()
    with torch.no_grad():
        approx_kl = (((ratio - 1) - (logp - old_log_prob)) * weight).sum()
    return PPOLoss(policy_loss + vf_coef * value_loss - ent_coef * entropy, policy_loss, value_loss, entropy, approx_kl)


class DeferredInterrupt:
    """Within the block, Ctrl-C (SIGINT) only sets :attr:`requested`, for the training loop to stop
    where a checkpoint can be written; a second Ctrl-C interrupts at once. Off the main thread,
    where Python cannot take signals, the block runs unchanged."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Callable | int | None = None

    def __enter__(self) -> DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True
        self._restore()  # a second Ctrl-C is the previous handler's (KeyboardInterrupt)

    def _restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self._restore()


def _obs_tensors(obs: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(obs["image"]), torch.from_numpy(obs["goal"])


MAX_RESTARTS = 3
"""How many times the workers are started afresh for one update before the run gives up (WorkerError)."""
KILL_WORKER_ONCE = "NARROWPASS_TEST_KILL_WORKER"
"""Fault injection, for the tests of fault tolerance only: ``RANK:STEPS:MARKER`` makes worker ``RANK``
of a run with ``workers > 1`` kill its own process with SIGKILL in the update that starts at ``STEPS``
agent steps, after its rollout, if it can create the file ``MARKER`` (so once: its replacement finds it)."""
SHARE_KEYS = ("generator", "env", "scale", "robot_return", "discriminator", "imitation")
"""A worker's own part of a training state (the policy and Adam are every worker's; ``imitation``: the digest
of the labelled steps it trains on)."""


def check_workers(config: FastPPOConfig, workers: int, reward_hook: RewardHookFactory | None = None) -> None:
    """Raise :class:`ConfigError` on ``workers`` unless ``workers`` workers can share the run of ``config``:
    they divide its worlds and its minibatch evenly, and no discriminator learns alongside (its update sees
    the whole rollout, in the learner's process)."""
    check_number("workers", workers, positive=True, integer=True)
    if workers == 1:
        return
    if config.reward in ADVERSARIAL_REWARDS or reward_hook is not None:
        raise ConfigError("workers", f"reward={config.reward!r} learns its discriminator on the whole rollout in one "
                                     "process: train it with one worker")
    for name, value in (("num_worlds", config.num_worlds), ("minibatch_size", config.minibatch_size)):
        if value % workers:
            raise ConfigError("workers", f"{workers} workers share {name}={value} evenly only if they divide it")


def worker_seed(seed: int, rank: int) -> int:
    """The seed of worker ``rank``'s random stream (actions, minibatch order) in a run of several workers."""
    return int(np.random.SeedSequence([seed, rank]).generate_state(1)[0])


class ImitationSteps:
    """The labelled robot steps of ``FastPPOConfig.imitation`` (:func:`~narrowpass.rl.bc.load_labelled_steps`)
    and their term in the PPO loss: ``L_im = -mean_j log pi_theta(a_j | o_j, M_j)`` over a minibatch of them drawn
    uniformly, added as ``imitation_coef L_im`` to every minibatch's loss after the critic warm-up (the
    behaviour-cloning term of DAPG, Rajeswaran et al. 2018, there with a weight that decays; here a constant)."""

    def __init__(self, steps: dict[str, np.ndarray]) -> None:
        digest = hashlib.sha256()
        for key in ("image", "goal", "mask", "target"):
            digest.update(np.ascontiguousarray(steps[key]).tobytes())
        self.digest = f"{len(steps['target'])} steps, sha256 {digest.hexdigest()[:16]}"
        """Which steps these are: a resumed run refuses other ones under the same path."""
        self.image = ChannelsLastImages(torch.from_numpy(np.ascontiguousarray(steps["image"])))
        self.goal = torch.from_numpy(np.ascontiguousarray(steps["goal"], dtype=np.float32))
        self.mask = torch.from_numpy(np.ascontiguousarray(steps["mask"]))
        self.target = torch.from_numpy(np.ascontiguousarray(steps["target"], dtype=np.int64))

    def __len__(self) -> int:
        return len(self.target)

    def loss(self, policy: MaskedPolicy, n: int, generator: torch.Generator) -> torch.Tensor:
        """``L_im`` on ``n`` steps drawn with replacement from ``generator``."""
        idx = torch.randint(len(self), (max(1, n),), generator=generator)
        logits, _ = policy.update_forward(self.image.take(idx), self.goal.index_select(0, idx))
        return -masked_log_probs(logits, self.mask.index_select(0, idx)).gather(
            1, self.target.index_select(0, idx)[:, None]).mean()


def imitation_steps(config: FastPPOConfig) -> ImitationSteps:
    """The run's :class:`ImitationSteps`; unreadable files, and steps of other inputs than the policy's (views,
    goal input, action set), are a :class:`~narrowpass.core.errors.ConfigError` on ``imitation`` naming the path."""
    try:
        steps = load_labelled_steps(config.imitation)
    except LabelFileError as exc:
        raise ConfigError("imitation", str(exc)) from exc
    pc = config.policy
    want = {"image": (pc.channels, pc.view_pixels, pc.view_pixels), "goal": (pc.goal_size,), "mask": (pc.actions.size,)}
    for key, shape in want.items():
        if steps[key].shape[1:] != shape:
            raise ConfigError("imitation", f"{config.imitation}: its {key} rows are {steps[key].shape[1:]}, this "
                                           f"run's policy reads {shape}")
    if not len(steps["target"]):
        raise ConfigError("imitation", f"{config.imitation} holds no labelled step")
    return ImitationSteps(steps)


class PPOWorker:
    """One worker of a run: worlds ``[rank W / N, (rank + 1) W / N)`` of its ``W`` worlds, a replica of
    the policy and of Adam, its own random stream, return scale and reward hook (module docstring,
    "Workers"). With ``workers=1`` it is the whole run, in the learner's process, seeded as always.

    ``threads``: torch intra-op threads of this worker's process (``None``: leave them). ``state``: a
    :meth:`state` to go on from (read from ``state_file``, named in errors). :meth:`update` collects a
    rollout and makes one PPO update on it; with ``workers > 1`` the gradients are averaged across the
    workers (:meth:`connect` first)."""

    def __init__(self, config: FastPPOConfig, rank: int = 0, workers: int = 1,
                 reward_hook: RewardHookFactory | None = None, threads: int | None = None, state: dict | None = None,
                 state_file: str = "") -> None:
        if threads is not None:
            torch.set_num_threads(threads)
        check_workers(config, workers, reward_hook)
        self.config, self.rank, self.workers = config, rank, workers
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            policy = MaskedPolicy(config.policy)
        if config.init_policy:
            start, _ = load_masked_policy(config.init_policy)
            if config.policy.guidance and not start.config.guidance:  # it follows its own shortest path from here
                start = with_guidance(start)
            if config.policy.frames > 1 and start.config.frames == 1:  # older views with zero weights: acts as it did
                start = expand_frames(start, config.policy.frames)
            # parking, the mask rule and the guidance's field are what the episode gives, not the network: a policy
            # trained parked, under one mask rule or on one field, may go on unparked, under another or on another
            if replace(start.config, parked_at_goal=policy.config.parked_at_goal, mask_rule=policy.config.mask_rule,
                       guidance_field=policy.config.guidance_field) != policy.config:
                raise ConfigError("init_policy", f"{config.init_policy} is a {start.config}, not the {policy.config} "
                                                 "this run trains")
            policy.load_state_dict(start.state_dict())
        self.policy = policy
        self.imitation = imitation_steps(config) if config.imitation else None
        share = config.num_worlds // workers
        self.env, self.base, self.hook = make_training_env(config, reward_hook, first_world=rank * share, num_worlds=share)
        self.velocities = torch.tensor(config.policy.actions.velocities, dtype=torch.float32)
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr, eps=1e-5, fused=True)  # one kernel per step
        self.generator = torch.Generator().manual_seed(config.seed if workers == 1 else worker_seed(config.seed, rank))
        self.scale = ReturnScale(self.base.num_envs, config.gamma) if config.normalize_reward else None
        self.robot_return = np.zeros(self.base.num_envs)  # each slot's return so far under the training reward (logged)
        self.gradients: GradientAverage | None = None
        self.obs = self.env.reset() if state is None else self.set_state(state, state_file)

    def rendezvous(self) -> tuple[str, int]:
        """``(host, port)`` where rank 0 waits for the others: its node's address and a free port there."""
        host = node_address()
        return host, free_port(host)

    def connect(self, host: str, port: int) -> None:
        """Join the gradient averaging of the run's workers at rank 0's ``host:port``."""
        self.gradients = GradientAverage(host, port, self.rank, self.workers, node_address())

    def update(self, steps: int, keep_state: bool = False) -> dict:
        """A rollout of ``n_steps`` steps of this worker's slots and one PPO update on it; ``steps``: the
        run's agent steps before it. Returns ``episodes`` (``(step, slot, curve row)`` of the episodes that
        ended, the slot in the run's numbering), ``returns_done`` (their robots' returns), ``stats`` (per
        minibatch: policy and value loss, entropy, approximate KL), ``hook_stats``, ``rollout_s`` and, with
        ``keep_state``, ``state`` (:meth:`state`; the policy and Adam from rank 0 only: the replicas are equal)."""
        config, policy, generator, base, env = self.config, self.policy, self.generator, self.base, self.env
        actions = config.policy.actions
        n, t_len = base.num_envs, config.n_steps
        n_run, first_slot = 2 * config.num_worlds, 2 * base.first_world
        p = config.policy.view_pixels
        t0 = time.perf_counter()
        c = config.policy.channels  # 4 per stacked view
        buf_img = torch.zeros((t_len, n, c, p, p), dtype=torch.uint8)
        buf_goal = torch.zeros((t_len, n, config.policy.goal_size))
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
        episodes: list[tuple[int, int, dict]] = []
        obs = self.obs
        policy.eval()
        for t in range(t_len):
            img, goal = _obs_tensors(obs)
            mask = (torch.from_numpy(base.action_masks(actions, config.policy.mask_rule))
                    if config.valid_actions_only else None)
            live = torch.from_numpy(base.live)
            with torch.no_grad():
                logits, value = policy(img, goal)
                logp_all = masked_log_probs(logits, mask)
                a = torch.multinomial(logp_all.exp(), 1, generator=generator).squeeze(1)
            buf_img[t], buf_goal[t], buf_act[t], buf_val[t], buf_live[t] = img, goal, a, value, live
            buf_logp[t] = logp_all.gather(1, a[:, None]).squeeze(1)
            if mask is not None:
                buf_mask[t] = mask
            obs, rewards, dones, infos = env.step(self.velocities[a].numpy())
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
                    episodes.append((t, first_slot + k, {
                        "steps": steps + (t + 1) * n_run, "success": ep["success"], "reached": ep["reached"],
                        "scenario": ep["scenario"], "length": ep["l"],
                        "refused": ep["refused"] + infos[k + 1]["episode"]["refused"],
                        **({"map": ep["map"]} if "map" in ep else {}),
                        **({"blocking_arrivals": int(ep["blocking_arrival"]) + int(infos[k + 1]["episode"]["blocking_arrival"])}
                           if config.blocking_arrival_penalty else {}),
                        **({"demo_start": True} if ep.get("demo_start") else {})}))
        self.obs = obs
        hook_stats: dict = {}
        if self.hook is not None:  # e.g. a discriminator's update on this rollout, and its rewards
            extra, hook_stats = self.hook.relabel(Rollout(buf_logp.numpy(), buf_live.numpy(), policy))
            if extra is not None:
                raw_rew += extra
        returns_done: list[float] = []
        for t in range(t_len):  # in step order, as the running return scale needs
            ended = buf_done[t].numpy().astype(bool)
            r = self.scale(raw_rew[t], ended) if self.scale is not None else raw_rew[t]
            buf_rew[t] = torch.from_numpy((r + bootstrap[t]).astype(np.float32))
            self.robot_return += raw_rew[t]
            returns_done += self.robot_return[ended].tolist()
            self.robot_return[ended] = 0.0
        with torch.no_grad():
            _, next_value = policy(*_obs_tensors(obs))
        advantages = gae(buf_rew.T, buf_val.T, buf_done.T, next_value, config.gamma, config.gae_lambda).T
        returns = advantages + buf_val
        t_rollout = time.perf_counter() - t0
        self._die_if_told(steps)
        waited = self.gradients.waited if self.gradients is not None else 0.0

        policy.train()
        b_img = ChannelsLastImages(buf_img.reshape(batch, c, p, p))  # the layout update_forward reads fastest
        flat = [x.reshape(batch, *x.shape[2:]) for x in (buf_goal, buf_mask, buf_act, buf_logp, advantages, returns,
                                                            buf_live)]
        minibatch = config.minibatch_size // self.workers  # this worker's share of each minibatch
        warmup = steps < config.critic_warmup
        stats = []
        for _ in range(config.n_epochs):
            perm = torch.randperm(batch, generator=generator)
            for start in range(0, batch, minibatch):
                idx = perm[start:start + minibatch]
                goal, mask, act, logp, adv, ret, live = (x.index_select(0, idx) for x in flat)  # whole rows at once
                # a started policy meets an untrained critic: during warm-up the value head learns alone
                logits, value = policy.update_forward(b_img.take(idx), goal, detach_critic=warmup)
                logp_all = masked_log_probs(logits, mask if config.valid_actions_only else None)
                terms = ppo_loss(logp_all, act, logp, normalized_advantages(adv, live), live, value, ret,
                                 config.clip_range, config.vf_coef, config.ent_coef)
                loss = config.vf_coef * terms.value if warmup else terms.total
                imitation = torch.full((), float("nan"))  # none during the warm-up (logged only once it runs)
                if self.imitation is not None and not warmup:
                    imitation = self.imitation.loss(policy, config.imitation_batch // self.workers, generator)
                    loss = loss + config.imitation_coef * imitation
                self.optimizer.zero_grad()
                loss.backward()
                if self.gradients is not None:
                    self.gradients.average(policy.parameters())
                torch.nn.utils.clip_grad_norm_(policy.parameters(), config.max_grad_norm)
                self.optimizer.step()
                stats.append((float(terms.policy.detach()), float(terms.value.detach()),
                              float(terms.entropy.detach()), float(terms.approx_kl), float(imitation.detach())))
        return {"episodes": episodes, "returns_done": returns_done, "stats": stats, "hook_stats": hook_stats,
                "rollout_s": t_rollout, "update_s": time.perf_counter() - t0 - t_rollout,
                "allreduce_s": (self.gradients.waited - waited) if self.gradients is not None else 0.0,
                "state": self.state(model=self.rank == 0) if keep_state else None}

    def _die_if_told(self, steps: int) -> None:
        """:data:`KILL_WORKER_ONCE` (tests of fault tolerance; never the learner's own process)."""
        told = os.environ.get(KILL_WORKER_ONCE, "")
        if self.workers == 1 or not told:
            return
        rank, at, marker = told.split(":", 2)
        if int(rank) == self.rank and int(at) == steps:
            try:
                os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                return
            os.kill(os.getpid(), signal.SIGKILL)

    def state(self, model: bool = True) -> dict:
        """Everything this worker's next update depends on (tensors, numbers and strings): its random
        generator, worlds, return scale, robots' running returns and reward hook; with ``model`` the
        policy and Adam too. The tensors are this worker's own: copy them to keep them past its next update."""
        st: dict = {"generator": self.generator.get_state(), "env": _tensor_state(self.base.state()),
                    "scale": json.dumps(self.scale.state() if self.scale else None),
                    "robot_return": json.dumps(self.robot_return.tolist())}
        if self.hook is not None:
            st["discriminator"] = self.hook.state()
        if self.imitation is not None:
            st["imitation"] = self.imitation.digest
        if model:
            st.update(policy=self.policy.state_dict(), optimizer=self.optimizer.state_dict())
        return st

    def set_state(self, st: dict, state_file: str = "") -> dict[str, np.ndarray]:
        """Restore a :meth:`state` (with the policy and Adam); returns the observation it was taken at.
        A state that does not fit raises :class:`TrainingStateError` naming ``state_file``."""
        if self.imitation is not None and st.get("imitation", self.imitation.digest) != self.imitation.digest:
            raise TrainingStateError(f"{state_file}: trained on the imitation steps {st['imitation']} of "
                                     f"{self.config.imitation}, which now holds {self.imitation.digest}", field="imitation")
        try:
            self.policy.load_state_dict(st["policy"])
            self.optimizer.load_state_dict(st["optimizer"])
            self.generator.set_state(st["generator"])
            if self.scale is not None:
                self.scale.set_state(json.loads(st["scale"]))
            if self.hook is not None:
                self.hook.set_state(st["discriminator"])
            running = json.loads(st.get("robot_return", "null"))  # a state written before it was kept: from 0
            if running is not None:
                self.robot_return[:] = running
            self.obs = self.base.set_state({k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in st["env"].items()})
            return self.obs
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise TrainingStateError(f"{state_file}: a damaged fast-PPO training state ({type(exc).__name__}: "
                                     f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc

    def write_outputs(self, out: str, meta: dict) -> None:
        """What the reward hook leaves in ``out`` besides the policy (e.g. AIRL's reward.pt)."""
        if self.hook is not None:
            self.hook.write_outputs(Path(out), meta)

    def close(self) -> None:
        if self.gradients is not None:
            self.gradients.close()
            self.gradients = None


def train_fast_ppo(config: FastPPOConfig, out: str | Path, progress: bool = True, command: str = "",
                   threads: int | None = 1, reward_hook: RewardHookFactory | None = None,
                   parallel: ParallelConfig | None = None) -> Path:
    """Train (or resume) a masked policy with the fast learner; returns ``<out>/policy.pt``.

    ``threads``: torch intra-op threads during training, per worker (1: the one-core figure of
    ``benchmarks/ppo_throughput.py``; ``None`` leaves the setting alone). The caller's torch
    thread count and random state are given back. ``reward_hook``: for ``reward="gail"`` or
    ``"airl"``, the factory of its discriminator (:data:`RewardHookFactory`). ``parallel``: the
    workers (module docstring, "Workers": ``workers=1``, the default, trains in this process; more
    run as local processes or Ray actors, ``backend`` and ``address`` do not change the result).
    Ctrl-C writes a checkpoint at the end of the update under way and raises
    :class:`~narrowpass.core.errors.Interrupted` (module docstring).
    """
    parallel = parallel or ParallelConfig()
    workers = parallel.workers
    if config.goal_bonus == "auto":
        config = prepared_config(config)[0]
    check_workers(config, workers, reward_hook)
    if config.imitation:  # a bad label file is refused here, before any worker starts
        imitation_steps(config)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.pt"
    with torch_threads(threads), DeferredInterrupt() as interrupt:
        restored = _read_state(state_path, config, workers, reward_hook is not None) if state_path.exists() else None
        steps, curve, kept = restored if restored is not None else (0, [], None)
        backend = LocalBackend(1) if workers == 1 else make_backend(parallel.backend, workers, parallel.address)

        def start(states: list[dict] | None) -> ActorGroup:
            """The workers, from ``states`` (one per worker) or afresh, their gradient averaging joined."""
            group = backend.actors(PPOWorker, [(config, r, workers, reward_hook, None if workers == 1 else threads,
                                                None if states is None else states[r], str(state_path))
                                               for r in range(workers)])
            if workers > 1:
                host, port = group.call_all("rendezvous")[0]  # rank 0's
                group.call_all("connect", [(host, port)] * workers)
            return group

        group: ActorGroup | None = None
        batch = config.n_steps * 2 * config.num_worlds
        next_save = (steps // config.checkpoint_every + 1) * config.checkpoint_every
        saved_at = steps if state_path.exists() else -1

        def states() -> list[dict]:
            """Every worker's state now (with one worker, asked; with more, the one kept after the last update)."""
            return group.call_all("state") if workers == 1 else kept

        def checkpoint() -> None:
            """state.pt, then curve.json, policy.pt and what the reward hook leaves (e.g. AIRL's reward.pt)."""
            nonlocal saved_at
            if saved_at != steps:
                _save(state_path, config, states(), curve, steps)
                saved_at = steps
            write_outputs()

        def write_outputs() -> None:
            atomic_write_bytes(out / "curve.json", json.dumps(curve).encode())
            meta = {"command": command, "config": asdict(config), "num_timesteps": steps, "workers": workers}
            with torch.random.fork_rng(devices=[]):
                policy = MaskedPolicy(config.policy)
            policy.load_state_dict(states()[0]["policy"])
            save_masked_policy(out / "policy.pt", policy.eval(), {**meta, "algo": "fast-ppo"})
            if reward_hook is not None:
                group.call_all("write_outputs", [(str(out), meta)] * workers)

        def update() -> tuple[list[dict], int]:
            """Every worker's :meth:`PPOWorker.update`, and how many times the workers were restarted for it:
            a lost worker costs the update under way, re-run from the state before it."""
            nonlocal group
            for restarts in range(MAX_RESTARTS + 1):
                try:
                    if group is None:
                        group = start(_with_model(kept))
                    return group.call_all("update", [(steps, workers > 1)] * workers), restarts
                except WorkerError as exc:
                    if workers == 1:
                        raise
                    group = None  # stopped by the error
                    if restarts == MAX_RESTARTS:
                        checkpoint()
                        raise WorkerError(f"{exc}; the workers were restarted {MAX_RESTARTS} times for the update from "
                                          f"{steps:,} agent steps, each time in vain: checkpoint {state_path}") from exc
                    tqdm.write(f"fast PPO: {exc}; restarting the {workers} workers from the state at {steps:,} agent "
                               "steps", file=sys.stderr)
            raise AssertionError("unreachable")

        try:
            group = start(kept)
            if workers > 1 and kept is None:  # the state a restart after a lost worker goes on from
                kept = group.call_all("state")
            bar = tqdm(total=config.total_timesteps, initial=min(steps, config.total_timesteps), unit="step",
                       desc="fast PPO", disable=not progress, smoothing=0.05)
            scalars = ScalarLog(tensorboard_folder(out))  # the curve's numbers, live: tensorboard --logdir <out>
            try:
                while steps < config.total_timesteps:
                    if interrupt.requested:  # at the start or between two updates: a state that resumes exactly
                        checkpoint()
                        raise Interrupted(f"stopped at {steps:,} of {config.total_timesteps:,} agent steps, "
                                          f"checkpoint {state_path}")
                    t0 = time.perf_counter()
                    results, restarts = update()
                    if workers > 1:
                        kept = [r["state"] for r in results]
                    curve.extend(row for _, _, row in sorted((e for r in results for e in r["episodes"]),
                                                             key=lambda e: e[:2]))  # in step order, then slot order
                    returns_done = [x for r in results for x in r["returns_done"]]
                    t_rollout = float(np.mean([r["rollout_s"] for r in results]))
                    steps += batch
                    elapsed = time.perf_counter() - t0
                    recent = [c for c in curve if "success" in c and not c.get("demo_start")][-100:]  # fresh problems
                    s = np.array([x for r in results for x in r["stats"]])
                    s = np.concatenate([s[:, :4].mean(axis=0), [np.nanmean(s[:, 4]) if np.isfinite(s[:, 4]).any()
                                                                else np.nan]])
                    hook_stats = results[0]["hook_stats"]
                    curve.append({"update_steps": steps, "policy_loss": float(s[0]), "value_loss": float(s[1]),
                                  "entropy": float(s[2]), "approx_kl": float(s[3]),
                                  **({"imitation_loss": float(s[4])} if np.isfinite(s[4]) else {}),
                                  "steps_per_s": batch / elapsed,
                                  "rollout_fraction": t_rollout / elapsed,
                                  "update_fraction": float(np.mean([r["update_s"] for r in results])) / elapsed,
                                  "allreduce_fraction": float(np.mean([r["allreduce_s"] for r in results])) / elapsed,
                                  "rollout_spread_s": float(np.ptp([r["rollout_s"] for r in results])),
                                  "robot_return": float(np.mean(returns_done)) if returns_done else None, "workers": workers,
                                  **({"worker_restarts": restarts} if restarts else {}), **hook_stats})
                    scalars.add("loss", {k: curve[-1][f"{k}_loss"] for k in ("policy", "value", "imitation")
                                     if f"{k}_loss" in curve[-1]} |
                                {k: curve[-1][k] for k in ("entropy", "approx_kl")}, steps)
                    scalars.add("time", {k: curve[-1][k] for k in ("steps_per_s", "rollout_fraction", "update_fraction",
                                                                   "allreduce_fraction")}, steps)
                    scalars.add("train", {"robot_return": curve[-1]["robot_return"]}, steps)
                    scalars.add("reward", hook_stats, steps)
                    if recent:  # the last 100 episodes from fresh problems
                        scalars.add("train", {k: float(np.mean([c[k] for c in recent]))
                                              for k in ("success", "reached", "refused", "length")}, steps)
                    bar.update(min(batch, config.total_timesteps - bar.n))
                    if recent:
                        bar.set_postfix(success=f"{np.mean([c['success'] for c in recent]):.2f}",
                                        refused=f"{np.mean([c['refused'] for c in recent]):.1f}", sps=f"{batch / elapsed:.0f}")
                    if steps >= next_save or steps >= config.total_timesteps:
                        checkpoint()  # the policy so far, to evaluate while training goes on
                        next_save = (steps // config.checkpoint_every + 1) * config.checkpoint_every
                write_outputs()
            finally:
                bar.close()
                scalars.close()
        finally:
            if group is not None:
                group.close()
            backend.close()
        return out / "policy.pt"


def _tensor_state(d: dict) -> dict:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v for k, v in d.items()}


def _with_model(states: list[dict]) -> list[dict]:
    """Every worker's state with the policy and Adam of rank 0's (kept after an update: the replicas are equal)."""
    model = {k: states[0][k] for k in ("policy", "optimizer")}
    return [{**st, **model} for st in states]


def _save(path: Path, config: FastPPOConfig, states: list[dict], curve: list, steps: int) -> None:
    """The training state: the settings, the policy and Adam, the curve so far, and every worker's own part
    (:data:`SHARE_KEYS`): at the top level for one worker (the format before workers), in ``shares`` for more."""
    state = {"format": "narrowpass-fast-ppo-state", "version": 1, "config": json.dumps(asdict(config)),
             "policy": states[0]["policy"], "optimizer": states[0]["optimizer"], "curve": json.dumps(curve),
             "steps": int(steps), "workers": len(states)}
    shares = [{k: st[k] for k in SHARE_KEYS if k in st} for st in states]
    if len(shares) == 1:
        state.update(shares[0])
    else:
        state["shares"] = shares
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _read_state(path: Path, config: FastPPOConfig, workers: int, with_hook: bool) -> tuple[int, list, list[dict]]:
    """``(steps, curve, one state per worker)`` of the training state at ``path``, refused with a
    :class:`TrainingStateError` naming the file if it is unreadable or not this run's (another config
    but for ``total_timesteps``, another worker count, no discriminator where the run has one)."""
    st = load_torch_file(path, "fast-PPO training state", TrainingStateError)
    if not isinstance(st, dict) or st.get("format") != "narrowpass-fast-ppo-state" or st.get("version") != 1:
        raise TrainingStateError(f"{path}: not a fast-PPO training state")
    try:
        saved = _flat(saved_config(json.loads(st["config"])))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise TrainingStateError(f"{path}: unreadable settings ({exc!r})") from exc
    # only the length of the run may change between a run and its resume
    wanted = _flat(json.loads(json.dumps(asdict(config))))
    differ = [name for name in wanted if name != "total_timesteps" and saved.get(name) != wanted[name]]
    if differ:
        name = differ[0]
        raise TrainingStateError(f"{path} was trained with {name}={saved.get(name)!r}, not {wanted[name]!r}: use "
                                 f"another --out, or the same settings", field=name)
    trained_with = st.get("workers", 1)  # a state written before workers: one
    if trained_with != workers:
        raise TrainingStateError(f"{path} was trained with {trained_with} worker(s), not {workers}: the worker count "
                                 f"changes the result; use --workers {trained_with}, or another --out", field="workers")
    shares = st.get("shares", [st])
    if with_hook and not all("discriminator" in share for share in shares):
        raise TrainingStateError(f"{path}: holds no {config.reward.upper()} discriminator")
    try:
        states = [{"policy": st["policy"], "optimizer": st["optimizer"], **{k: s[k] for k in SHARE_KEYS if k in s}}
                  for s in shares]
        if len(states) != workers:
            raise ValueError(f"{len(states)} workers' states for {workers} workers")
        return int(st["steps"]), json.loads(st["curve"]), states
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise TrainingStateError(f"{path}: a damaged fast-PPO training state ({type(exc).__name__}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
