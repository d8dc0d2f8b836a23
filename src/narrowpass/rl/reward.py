"""The learner's rewards: wrappers for :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` that swap in
a learned reward (the IRL reward network) or the expert's true cost, keeping the simulator's own
reward in ``info["env_reward"]`` for logging, the potential-based geodesic shaping, the arrival
bonus's calibration, and the hook through which a reward learned alongside the policy (GAIL's or
AIRL's discriminator, :mod:`narrowpass.rl.adversarial`) plugs into PPO (:class:`RewardHook`).

A reward function maps the worlds' step ``(previous_positions, positions, goals)``, each
``(W, 2, 2)``, to per-robot rewards ``(W, 2)``:

- :class:`LearnedReward`: ``r_i = g_theta(f_i(s_t, s_{t+1}))`` of the IRL reward network, the same
  per-robot term that :func:`narrowpass.irl.loss.trajectory_reward` sums (a robot parked while
  the other still moves keeps receiving its parked-state term; the episode ends when both have
  arrived, where the IRL model's absorbing goal earns nothing);
- :class:`TrueCostReward`: ``r_i = -(step length + state penalties)`` of :class:`ExpertCost`.

Optional ``time_penalty`` subtracts a constant on every step of a robot that has not yet arrived
(off by default; unlike the geodesic shaping it is not policy-invariant: it trades ``c*`` for
time, like the hand reward's own time penalty). Optional ``goal_bonus`` adds a reward on the
step a robot arrives (off by default);
:func:`arrival_bonus` calibrates it on the demonstrations (:func:`calibrated_goal_bonus`). Neither the expert's cost ``c*`` nor
a reward learned from goal-reaching samples has an arrival term: the expert arrives because its
planner only proposes arriving paths, a constraint, not a preference. Under such a reward a
robot that stands still (cost 0) beats one that moves (cost = its length), so PPO needs the
constraint back as a reward: a bonus on arrival, large enough that the demonstrations beat
standing still (a Lagrange multiplier of the arrival constraint).

A :class:`RewardHook` prices each world step as it is taken (:meth:`RewardHook.reward`, the
``reward_fn`` of :class:`RewardSwapVecEnv`) and, once the rollout is complete and before PPO
computes its advantages, may add rewards to the whole rollout (:meth:`RewardHook.relabel`), e.g.
after training a discriminator on it. Its state is part of the learner's checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.demos import load_collection
from narrowpass.experts.cost import ExpertCost
from narrowpass.irl.checkpoint import load_reward
from narrowpass.irl.loss import step_rewards
from narrowpass.rl.config import SWAPPED_REWARDS
from narrowpass.rl.vec_env import StepReturn, VecEnv, VecEnvWrapper
from narrowpass.world.atlas import MapAtlas
from narrowpass.world.geodesic import GeodesicDistance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig, arrival_and_time_terms

if TYPE_CHECKING:
    import torch

    from narrowpass.demos.dataset import Episode

RewardFn = Callable[..., np.ndarray]
"""``reward_fn(previous_positions, positions, goals) -> (W, 2)`` per-robot rewards of ``W`` world steps; a
function made on a :class:`~narrowpass.world.atlas.MapAtlas` also takes ``map_of``, each world's slot ``(W,)``."""


class LearnedReward:
    """Per-robot rewards of an IRL reward network ``g_theta`` (see :func:`narrowpass.irl.checkpoint.load_reward`).

    The IRL model sums ``g`` over the steps before both robots have arrived (the absorbing goal
    earns nothing, :func:`narrowpass.irl.loss.live_steps`), and an RL episode ends when both
    have arrived, so an episode's return is exactly the IRL return ``R_theta`` of its trajectory.
    """

    def __init__(self, net: torch.nn.Module, model: CollisionModel | MapAtlas, config: SimConfig,
                 safety_radius: float) -> None:
        self.net, self.model, self.config, self.safety_radius = net, model, config, safety_radius

    def __call__(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray,
                 map_of: np.ndarray | None = None) -> np.ndarray:
        return step_rewards(self.net, self.model, self.config, self.safety_radius, previous, positions, goals, map_of)


class TrueCostReward:
    """``-c*`` per robot and step (the expert's known cost), for the 'PPO on the true cost' baseline."""

    def __init__(self, cost: ExpertCost, model: CollisionModel | MapAtlas) -> None:
        self.cost, self.model = cost, model

    def __call__(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray,
                 map_of: np.ndarray | None = None) -> np.ndarray:
        w = len(positions)
        length = np.linalg.norm(positions - previous, axis=-1)
        return -(length + self.cost.per_robot_state_costs(self.model, positions.reshape(w, 4), map_of))


def swapped_reward_factory(reward: str,
                           reward_checkpoint: str | Path = "") -> Callable[[CollisionModel | MapAtlas, SimConfig], RewardFn]:
    """``make(model, sim_config)``: the per-robot reward function that replaces the simulator's in a
    world with collision model ``model`` (or in worlds on the slots of a :class:`~narrowpass.world.atlas.MapAtlas`,
    the function then taking each world's ``map_of``), for ``reward="true"`` (:class:`TrueCostReward`) or
    ``"learned"`` (:class:`LearnedReward` of the IRL network at ``reward_checkpoint``, loaded once
    here, so that every world of a mix of maps shares it)."""
    if reward == "true":
        cost = ExpertCost()
        return lambda model, sim_config: TrueCostReward(cost, model)
    if reward != "learned":
        raise ConfigError("reward", f"only {' and '.join(map(repr, SWAPPED_REWARDS))} swap in a reward, got {reward!r}")
    if not reward_checkpoint:
        raise ConfigError("reward_checkpoint", "reward='learned' needs the IRL reward checkpoint")
    net, irl_config = load_reward(reward_checkpoint)
    return lambda model, sim_config: LearnedReward(net, model, sim_config, irl_config.safety_radius)


def swapped_reward(reward: str, reward_checkpoint: str | Path, model: CollisionModel, sim_config: SimConfig) -> RewardFn:
    """The per-robot reward function that replaces the simulator's (:func:`swapped_reward_factory`)."""
    return swapped_reward_factory(reward, reward_checkpoint)(model, sim_config)


def calibrated_goal_bonus(reward: str, reward_checkpoint: str | Path, demos: str | Path | Sequence[str | Path],
                          gamma: float, margin: float = 1.5) -> float:
    """:func:`arrival_bonus` of the swapped-in reward (:func:`swapped_reward`) on the demonstrations
    ``demos`` (a dataset, or several and folders of them, e.g. the collections a reward was fitted on
    across maps: each priced on its own map, the largest bonus kept; of several, those with no
    demonstration, all its problems skipped, are passed over) at the discount ``gamma``: the
    goal bonus under which every demonstrated robot's return beats standing still, times ``margin``;
    a :class:`~narrowpass.core.errors.ConfigError` on ``goal_bonus`` names the file when it cannot be
    calibrated."""
    collection = load_collection([demos] if isinstance(demos, str | Path) else list(demos))
    bonus = 0.0  # a dataset whose problems were all skipped has nothing to say; if every one is, the first refuses
    for path, ds in [(p, ds) for p, ds in collection if ds.episodes] or collection[:1]:
        cfg = ds.sim_config
        fn = swapped_reward(reward, reward_checkpoint, CollisionModel(ds.grid, cfg.robot_size, cfg.margin), cfg)
        try:
            bonus = max(bonus, arrival_bonus(fn, ds.episodes, cfg.goal_tolerance, gamma, margin, horizon=cfg.max_steps))
        except ValueError as exc:
            raise ConfigError("goal_bonus", f"cannot calibrate on {path}: {exc}") from exc
    return bonus


def world_steps(infos: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(previous_positions, positions, goals)``, each ``(W, 2, 2)``, of the worlds behind the slot ``infos``."""
    worlds = range(len(infos) // 2)
    return tuple(np.stack([infos[2 * w][key] for w in worlds]) for key in ("previous_positions", "positions", "goals"))


MIN_ARRIVAL_DISCOUNT = 1e-3
"""The smallest ``gamma^T`` at which :func:`arrival_bonus` still calibrates a bonus (T the step of a
robot's arrival; 687 steps at gamma 0.99): beyond it the bonus it needs grows as ``gamma^-T``, and a
run with it would be all bonus (e.g. 7e8 on the longest crossings of large generated maps)."""


def arrival_bonus(reward_fn: RewardFn, episodes: Iterable[Episode],
                  goal_tolerance: float, gamma: float, margin: float = 1.5, horizon: int | None = None) -> float:
    """The goal bonus under which every demonstrated robot's discounted return beats standing still.

    For robot ``i`` of a demonstration (``episodes``: objects with ``positions (T + 1, 2, 2)``, the
    executed trajectory up to both robots' arrival, and ``goals (2, 2)``) that enters its goal
    tolerance on the step with 0-based index ``T_i``, the return with bonus ``B`` is
    ``G_i + gamma^T_i B``, ``G_i = sum_{t < T} gamma^t r_t`` under ``reward_fn`` (including the
    steps it spends parked while the other robot still moves, as :class:`RewardSwapVecEnv` pays
    them). Standing still, both robots at their starts, earns ``r_still`` every step; the learner
    bootstraps the time limit, so its return is ``r_still / (1 - gamma)`` (``r_still * horizon``
    for ``gamma = 1``, which needs ``horizon``). Returns
    ``margin * max_i max(0, G_still_i - G_i) / gamma^T_i``. The potential-based geodesic shaping
    that PPO adds is left out: it pays a robot that moves to its goal and nothing one that stands,
    so the bonus errs on the large side. Raises ``ValueError`` for a demonstration whose robot
    never arrives, or arrives so late (:data:`MIN_ARRIVAL_DISCOUNT`) that no sensible bonus would do, or
    bad settings.
    """
    if not (0 < gamma <= 1) or not margin >= 1:
        raise ValueError(f"arrival_bonus needs 0 < gamma <= 1 and margin >= 1, got gamma={gamma!r}, margin={margin!r}")
    if gamma == 1 and not (horizon and horizon >= 1):
        raise ValueError("arrival_bonus with gamma = 1 needs the episode horizon")
    still_steps = horizon if gamma == 1 else 1.0 / (1.0 - gamma)
    needed = []
    for n, ep in enumerate(episodes):
        pos = np.asarray(ep.positions, dtype=np.float64)
        goals = np.asarray(ep.goals, dtype=np.float64)
        steps = len(pos) - 1
        if steps < 1:
            raise ValueError(f"demonstration {n} has no step")
        r = np.asarray(reward_fn(pos[:-1], pos[1:], np.broadcast_to(goals, (steps, 2, 2)).copy()), dtype=np.float64)
        r_still = np.asarray(reward_fn(pos[:1], pos[:1], goals[None]), dtype=np.float64)[0]  # (2,)
        inside = np.linalg.norm(pos[1:] - goals, axis=-1) <= goal_tolerance  # (T, 2)
        discount = gamma ** np.arange(steps)
        for i in range(2):
            if not inside[:, i].any():
                raise ValueError(f"demonstration {n}: robot {i} never reaches its goal")
            t = int(np.argmax(inside[:, i]))
            g = float((discount * r[:, i]).sum())
            shortfall = max(0.0, still_steps * float(r_still[i]) - g)
            if shortfall and discount[t] < MIN_ARRIVAL_DISCOUNT:
                raise ValueError(f"demonstration {n}: robot {i} arrives after {t + 1} steps, where the discount "
                                 f"{gamma:g}^{t} = {discount[t]:.1e} leaves almost nothing of a bonus, so the bonus "
                                 f"it needs is {shortfall / discount[t]:.3g}; give --goal-bonus as a number (or "
                                 "--shaping large enough that moving pays)")
            needed.append(shortfall / discount[t])
    if not needed:
        raise ValueError("arrival_bonus needs at least one demonstration")
    return float(margin * max(needed))


def geodesic_shaping(weight: float, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """``weight * (D(s) - D(s'))`` of geodesic distances ``before`` and ``after`` a step, 0 where either is
    not finite (a goal unreachable on the lattice): :class:`GeodesicShaping`'s term."""
    shaping = weight * (before - after)
    return np.where(np.isfinite(shaping), shaping, 0.0)


class RewardSwapVecEnv(VecEnvWrapper):
    """Replace the slots' rewards by ``reward_fn`` of their world's step (module docstring)."""

    def __init__(self, venv: VecEnv, reward_fn: RewardFn, goal_bonus: float = 0.0, time_penalty: float = 0.0) -> None:
        super().__init__(venv)
        self.reward_fn = reward_fn
        self.goal_bonus = float(goal_bonus)
        self.time_penalty = float(time_penalty)
        self.goal_tolerance = venv.sim.config.goal_tolerance

    def step_wait(self) -> StepReturn:
        obs, env_rewards, dones, infos = self.venv.step_wait()
        prev, pos, goals = world_steps(infos)
        r = arrival_and_time_terms(self.reward_fn(prev, pos, goals).reshape(-1), prev, pos, goals, self.goal_tolerance,
                                   self.goal_bonus, self.time_penalty)
        for k, info in enumerate(infos):
            info["env_reward"] = float(env_rewards[k])
        return obs, r, dones, infos


class GeodesicShaping(VecEnvWrapper):
    """Add ``weight * (D(s) - D(s'))`` per robot, ``D`` its geodesic distance to its goal: a
    potential-based shaping term (Ng et al. 1999, with potential ``-D``), which leaves the optimal
    policies of the wrapped reward unchanged while telling a robot in a room that the way to a goal
    behind a wall goes through the corridor. Reported as ``info["shaping"]``. ``geodesic``: a field to
    share (e.g. :func:`narrowpass.world.geodesic.guidance_distance`); by default the real robot's at ``step``."""

    def __init__(self, venv: VecEnv, weight: float = 1.0, step: float = 0.1,
                 geodesic: GeodesicDistance | None = None) -> None:
        super().__init__(venv)
        if geodesic is None:  # the real robot's exact lattice
            sim = venv.sim
            geodesic = GeodesicDistance(CollisionModel(sim.grid, sim.config.robot_size, sim.config.margin), step)
        self.distance = geodesic
        self.weight = float(weight)

    def step_wait(self) -> StepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        prev, pos, goals = (a.reshape(-1, 2) for a in world_steps(infos))
        shaping = geodesic_shaping(self.weight, self.distance(prev, goals), self.distance(pos, goals))
        for k, info in enumerate(infos):
            info["shaping"] = float(shaping[k])
        return obs, (rewards + shaping).astype(np.float32), dones, infos


@dataclass(frozen=True)
class Rollout:
    """What a :class:`RewardHook` sees of a finished rollout of ``T`` steps of ``n`` slots."""

    log_pi: np.ndarray  # (T, n) log pi of each slot's action, as sampled
    live: np.ndarray  # (T, n) bool: the slot's robot was still on its way (not parked)
    policy: torch.nn.Module  # the policy that sampled it, not updated since


class RewardHook(Protocol):
    """A reward learned alongside the policy (module docstring): GAIL's and AIRL's discriminators."""

    def reward(self, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """``(W, 2)`` rewards of the world steps ``previous -> positions`` as they are taken (a :data:`RewardFn`)."""

    def relabel(self, rollout: Rollout) -> tuple[np.ndarray | None, dict]:
        """After the rollout, before its advantages: ``(T, n)`` rewards to add to it (``None``: none)
        and statistics for the learning curve."""

    def state(self) -> dict:
        """Everything an exact resume needs (tensors, numbers and strings)."""

    def set_state(self, state: dict) -> None:
        """Restore a :meth:`state`."""

    def write_outputs(self, out: Path, meta: dict) -> None:
        """Write what the run leaves besides the policy into the folder ``out`` (e.g. a reward checkpoint)."""
