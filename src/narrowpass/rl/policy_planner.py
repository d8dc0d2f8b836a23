"""The learned policy as a planner: each robot runs the shared policy on its own observation in
the simulator (decentralized execution), and the executed joint trajectory is the plan.

Two kinds of checkpoint. A *masked* policy (:mod:`narrowpass.rl.masked_policy`, the fast
learner's, shipped as :data:`DEFAULT_POLICY`) acts on its own 25 x 25 view with its own
valid-action mask (:func:`narrowpass.actions.valid_action_mask`, the rule it was trained with),
its actions drawn from the query's generator; ``mask=False`` runs it without the mask, to show
what the mask does. The escape and the safety filter below are for *squashed-Gaussian* policies
(:mod:`narrowpass.rl.policy`, :data:`SB3_POLICY`), which can propose invalid moves.
``result.stats["seconds_per_step"]`` is one decision of both robots, the simulator's step included.
A policy trained with guidance (``MaskedPolicyConfig.guidance``) gets each robot's own guidance
direction every step (:meth:`narrowpass.geodesic.GeodesicDistance.guide`); the map's guidance
lattice is built in :meth:`PolicyPlanner.prepare` (per map, cached), the two goal fields in the query.

Planning time is the whole rollout's inference and simulation. The trajectory is valid by
construction (the simulator blocks colliding moves) and is re-validated like every other
planner's path; when both robots end within the goal tolerance, the last tiny move onto the
exact goals is appended if it is a valid motion, so a solved query has status ``exact``.

``escape_steps = k > 0`` adds a randomized escape from the states where the policy gets stuck,
as the randomized path planner of Barraquand & Latombe (1991) escapes the local minima of its
potential field: when a robot's move is blocked (``TwoRobotSim.motion``'s flag), it moves for the next ``k`` steps with one
random velocity (uniform in ``[-vmax, vmax]^2``, drawn from the query's generator), then the
policy acts again. A memoryless policy pressed against a wall sees the same observation step
after step and repeats the refused move; this is where most held-out queries fail (docs/learning.md).
``stall_steps = w > 0`` also starts an escape when a running robot's net displacement over the
last ``w`` steps is below ``stall_distance`` (a policy that dithers in free space, in a local
minimum of what it learned, is never blocked; this is the random-walk trigger of Barraquand &
Latombe's planner). The window still spans the stall when an escape ends, so escapes follow one
another, a random walk, until the robot has moved ``stall_distance`` in ``w`` steps; the
``stalls`` statistic counts the escapes a stall started.

``shield_samples = m > 0`` puts a safety filter (a *shield*, Alshiekh et al. 2018) between the
policy and the simulator: each step draws ``m`` actions per robot from the policy (candidate 0
plays the part of the policy's own action: ``tanh(mean)`` when deterministic, else a sample like
the others), and the robots execute valid moves, checked with
:meth:`~narrowpass.planning.space.ValidityChecker.motion_valid` (the simulator's own collision
model), in this order of priority: an escape velocity while escaping, then the policy's own
action, then the other samples by their log density, then standing still. No move is ever
refused, so a shielded rollout has no collision by construction. ``shield`` says who checks:

* ``"joint"``: the jointly valid pair of highest summed priority (centralized: the check sees
  both robots' candidates; one check, and when that pair is invalid one batched check of up to
  ``(m + 2)^2`` pairs);
* ``"prioritized"``: robot 0 takes its best move that is valid with robot 1 standing, then
  robot 1 its best move that is valid with robot 0's chosen one (decentralized with one message
  per step, robot 0's move, as in prioritized planning; robot 1 standing still is always valid
  then, so the pair is);
* ``"independent"``: each robot alone takes its best move that is free of the map and keeps clear
  of the other robot *whatever* the other does in the same step (any move within ``vmax * dt`` per
  axis, or none if it is parked; :func:`~narrowpass.geometry.worst_case_separation`), and stands
  still when it has none. No message is needed, and the pair is valid: a moving robot's move is
  safe against any move of the other, and two standing robots do not collide.

Under the filter no move is refused, so its escape needs the stall trigger. A shielded planner
is a hybrid: its :attr:`~PolicyPlanner.name` names the filter and the escape.

The planner lives with the policy (the planning layer imports nothing from RL) and is made by
:func:`narrowpass.planning.make_planner` under ``"policy"`` once :func:`narrowpass.rl.register_planners`
has run (the command line and :mod:`narrowpass.evaluate` do). A rollout changes no global state:
its action noise comes from its own :class:`torch.Generator`, seeded by the query's seed, and it
leaves torch's thread count to the caller (one intra-op thread suits a batch of two observations
best; the benchmarks and the command line set it).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from narrowpass.actions import valid_action_mask
from narrowpass.errors import ConfigError, check_choice, check_number
from narrowpass.geodesic import guidance_distance
from narrowpass.geometry import worst_case_separation
from narrowpass.planning.planner import Planner
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.rl.masked_policy import MaskedPolicyController, is_masked_policy_checkpoint, load_masked_policy
from narrowpass.rl.policy import PolicyController, load_policy
from narrowpass.scenarios import scaled_step_limit
from narrowpass.sim import COLLISION_NAMES, SimConfig, TwoRobotSim

DEFAULT_POLICY = Path(__file__).resolve().parent.parent / "data" / "policy.pt"
"""The shipped policy: the fast learner's masked policy (``data/policy.json`` says how it was made)."""
SB3_POLICY = Path(__file__).resolve().parent.parent / "data" / "policy_sb3.pt"
"""The squashed-Gaussian policy shipped until 2026-12-17 (Stable-Baselines3 learner; the hybrids' base)."""
SHIELDS = ("joint", "prioritized", "independent")


class PolicyPlanner(Planner):
    """Roll out a policy checkpoint (default: the one shipped with the package) for ``max_steps``
    (``scaled_limit=True``: for the problem's own limit, :func:`~narrowpass.scenarios.scaled_step_limit`
    of the robots' geodesic distances, as in training across maps).

    By default actions are sampled from the policy (seeded by the query's seed): the sampled
    policy is the one PPO trained, and its noise breaks the symmetric stand-offs in which the
    deterministic ``tanh(mean)`` policy can leave two robots pushing against each other.
    """

    def __init__(self, checkpoint: str | Path | None = None, max_steps: int = 400, deterministic: bool = False,
                 config: SimConfig | None = None, simplify: bool = False, escape_steps: int = 0,
                 shield_samples: int = 0, stall_steps: int = 0, stall_distance: float = 0.3,
                 shield: str = "joint", mask: bool = True, scaled_limit: bool = False) -> None:
        super().__init__(simplify=simplify)
        for field_name, value in (("escape_steps", escape_steps), ("shield_samples", shield_samples),
                                  ("stall_steps", stall_steps)):
            check_number(field_name, value, nonnegative=True, integer=True)
        if stall_steps and not escape_steps:
            raise ConfigError("stall_steps", "a stall starts an escape: set escape_steps > 0 as well")
        if shield_samples and escape_steps and not stall_steps:
            raise ConfigError("escape_steps", "under the safety filter no move is refused, so only a stall can start "
                                              "an escape: set stall_steps > 0 as well")
        check_number("stall_distance", stall_distance, positive=True, unit="metres")
        check_choice("shield", shield, SHIELDS)
        if shield != "joint" and not shield_samples:
            raise ConfigError("shield", f"the {shield!r} filter needs shield_samples > 0")
        self.escape_steps = escape_steps
        self.shield_samples = shield_samples
        self.stall_steps = stall_steps
        self.stall_distance = float(stall_distance)
        self.shield = shield
        if not isinstance(mask, bool):
            raise ConfigError("mask", f"must be True or False, got {mask!r}")
        self.checkpoint = Path(checkpoint) if checkpoint is not None else DEFAULT_POLICY
        self.max_steps = int(max_steps)
        self.scaled_limit = bool(scaled_limit)
        self.config = config or SimConfig()
        self.masked: MaskedPolicyController | None = None
        if is_masked_policy_checkpoint(self.checkpoint):
            if shield_samples or escape_steps:
                raise ConfigError("shield_samples" if shield_samples else "escape_steps",
                                  f"{self.checkpoint} is a masked policy: it never proposes a move its own view rules "
                                  "out, so the safety filter and the escape are for squashed-Gaussian policies")
            policy, self.meta = load_masked_policy(self.checkpoint)
            self.masked = MaskedPolicyController(policy, deterministic=deterministic, use_mask=mask)
            self.config = replace(self.config, view_pixels=policy.config.view_pixels)
            self.controller = None
            return
        if not mask:
            raise ConfigError("mask", f"{self.checkpoint} is a squashed-Gaussian policy, which has no valid-action mask")
        policy, self.meta = load_policy(self.checkpoint)
        self.controller = PolicyController(policy, deterministic=deterministic)

    @property
    def name(self) -> str:
        """``policy``, or the hybrid it is (results, evaluation tables and pictures show it)."""
        parts = ["policy"]
        if self.masked is not None and not self.masked.use_mask:
            parts.append("no mask")
        if self.shield_samples:
            parts.append(f"shield {self.shield_samples}" + (f" {self.shield}" if self.shield != "joint" else ""))
        if self.escape_steps:
            trigger = "" if not self.stall_steps else (f" on stall {self.stall_steps}" if self.shield_samples
                                                        else f" on refusal or stall {self.stall_steps}")
            parts.append(f"escape {self.escape_steps}{trigger}")
        return " + ".join(parts)

    @property
    def guided(self) -> bool:
        """Whether the policy takes each robot's guidance direction (:mod:`narrowpass.geodesic`)."""
        return self.masked is not None and self.masked.policy.config.guidance

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        p = self.config.view_pixels
        images, vectors = np.zeros((1, 2, 4, p, p), np.uint8), np.zeros((1, 2, 3), np.float32)
        if self.guided or self.scaled_limit:  # the map's guidance lattice: per-map preparation, like a roadmap
            guidance_distance(checker.model)
        if self.masked is not None:  # compile (or load) the mask kernel and warm the forward pass, outside the query
            valid_action_mask(checker.model, np.zeros((1, 2, 2)), np.ones((1, 2), bool), self.masked.actions, 0.1)
            goal = np.zeros((1, 2, self.masked.policy.config.goal_size), np.float32)
            self.masked(images, goal, np.ones((1, 2, self.masked.actions.size), bool), np.random.default_rng(0))
            return
        warm_up = torch.Generator()  # throwaway noise: the warm-up leaves the global random state alone
        self.controller(images, vectors, 1.0, vectors, generator=warm_up)
        if self.shield_samples:
            self.controller.candidates(images, vectors, 1.0, vectors, self.shield_samples, generator=warm_up)

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        geodesic = guidance_distance(checker.model) if self.guided or self.scaled_limit else None
        max_steps = self.max_steps
        if self.scaled_limit:  # the goal fields are part of the query's time
            max_steps = scaled_step_limit(geodesic(problem.starts, problem.goals), self.config.step_length)
        result.stats["step_limit"] = float(max_steps)
        cfg = replace(self.config, robot_size=problem.robot_size, margin=problem.margin, absorbing_goal=True,
                      max_steps=max_steps)
        generator = None  # a deterministic, unshielded policy draws no noise
        if self.masked is None and (not self.controller.deterministic or self.shield_samples):
            # the same seed, the same sampled actions
            generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
        escape_left = np.zeros(2, dtype=np.int64)  # steps of the current escape left, per robot
        escape_velocity = np.zeros((2, 2))
        if self.escape_steps:
            result.stats["escape_steps"] = 0.0
        if self.stall_steps:
            result.stats["stalls"] = 0.0
        if self.shield_samples:
            result.stats["shield_interventions"] = 0.0
        sim = TwoRobotSim(problem.grid, cfg, num_envs=1)
        sim.reset(problem.starts[None], problem.goals[None])
        images = np.empty((1, 2, 4, cfg.view_pixels, cfg.view_pixels), np.uint8)
        goal = np.empty((1, 2, 3), np.float32)
        guided_goal = np.empty((1, 2, 5), np.float32)
        trail = [sim.positions[0].reshape(4).copy()]
        collisions = 0
        by_kind = np.zeros((2, len(COLLISION_NAMES)), dtype=np.int64)  # refused moves per robot and kind
        loop_start = time.perf_counter()
        while not sim.done[0] and time.perf_counter() < deadline:
            sim.observe(images, goal)
            if self.masked is not None:  # each robot on its own view and its own mask; samples from the query's rng
                own = valid_action_mask(sim.collision_model, sim.positions, sim.active, self.masked.actions, cfg.step_length,
                                        self.masked.policy.config.mask_rule)
                inputs = goal
                if self.guided:  # each robot's own way to its own goal, nothing of the other's plan
                    guided_goal[..., :3] = goal
                    guided_goal[0, :, 3:] = geodesic.guide(sim.positions[0], sim.goals[0])
                    inputs = guided_goal
                action = self.masked.velocities[self.masked(images, inputs, own, rng)] * cfg.vmax
                out = sim.step(action)
                collisions += int((out.collisions[0] != 0).sum())
                by_kind[[0, 1], out.collisions[0]] += 1
                trail.append(sim.positions[0].reshape(4).copy())
                result.iterations += 1
                continue
            motion = sim.motion
            running = sim.active[0]
            if self.shield_samples:
                samples, log_density = self.controller.candidates(images, goal, cfg.vmax, motion, self.shield_samples,
                                                                  generator=generator)
                action = samples[0].copy()
            else:
                action = self.controller(images, goal, cfg.vmax, motion, generator=generator)
            escaping = np.zeros(2, dtype=bool)
            if self.escape_steps:
                start = (motion[0, :, 2] > 0) & (escape_left == 0)  # blocked last step, not escaping yet
                if self.stall_steps and len(trail) > self.stall_steps:
                    moved = np.linalg.norm(sim.positions[0] - trail[-1 - self.stall_steps].reshape(2, 2), axis=-1)
                    stalled = running & (moved < self.stall_distance) & (escape_left == 0) & ~start
                    result.stats["stalls"] += float(stalled.sum())
                    start |= stalled
                escape_left[start] = self.escape_steps
                escape_velocity[start] = rng.uniform(-cfg.vmax, cfg.vmax, size=(int(start.sum()), 2))
                escaping = escape_left > 0
                action[0, escaping] = escape_velocity[escaping]
            if self.shield_samples:
                choice, action[0] = shielded_choice(checker, sim.positions[0], running, escaping, escape_velocity,
                                                    samples[:, 0], log_density[:, 0], cfg.dt, self.shield, cfg.vmax)
                result.stats["shield_interventions"] += float((running & (choice != 0) & ~escaping).sum())
                escaping &= choice == -1  # an escape velocity that is not valid ends the escape
                escape_left[~escaping] = 0
            if self.escape_steps:
                escape_left[escaping] -= 1
                result.stats["escape_steps"] += float((escaping & running).sum())  # parked: no effect
            out = sim.step(action)
            collisions += int((out.collisions[0] != 0).sum())
            by_kind[[0, 1], out.collisions[0]] += 1
            trail.append(sim.positions[0].reshape(4).copy())
            result.iterations += 1
        # one decision: both robots observe, mask (or filter) and act, and the world steps
        result.stats["seconds_per_step"] = (time.perf_counter() - loop_start) / max(result.iterations, 1)
        path = np.asarray(trail)
        at_goal = np.linalg.norm(sim.positions[0] - problem.goals, axis=-1) <= cfg.goal_tolerance
        result.stats["blocked_moves"] = float(collisions)
        for i in range(2):
            for code, kind in enumerate(COLLISION_NAMES[1:], start=1):
                result.stats[f"robot{i}_blocked_{kind}"] = float(by_kind[i, code])
        result.stats["steps"] = float(len(path) - 1)
        if at_goal.all() and checker.motion_valid(path[-1:], problem.q_goal[None])[0]:
            path = np.concatenate([path, problem.q_goal[None]])
            result.time_to_first_solution = time.perf_counter() - t0
        else:
            result.message = (f"robots {np.flatnonzero(~at_goal).tolist()} did not reach their goals in "
                              f"{len(path) - 1} steps")
        keep = np.concatenate([[True], np.abs(np.diff(path, axis=0)).max(axis=1) > 0])
        result.path = path[keep]


def shielded_choice(checker: ValidityChecker, positions: np.ndarray, running: np.ndarray, escaping: np.ndarray,
                    escape_velocity: np.ndarray, samples: np.ndarray, log_density: np.ndarray,
                    dt: float, shield: str = "joint", vmax: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The shield's choice for both robots (module docstring): ``(choice (2,) int, velocity (2, 2))``,
    with per robot ``choice`` ``-1`` for its escape velocity, ``k`` in ``[0, m)`` for the policy's
    sample ``k`` (0: the policy's own action), ``m`` for standing still.

    ``positions (2, 2)``; ``running (2,)`` and ``escaping (2,)`` bool; ``escape_velocity (2, 2)``;
    ``samples (m, 2, 2)`` velocities with ``log_density (m, 2)``. A parked robot stands still. The
    per-robot priorities are: escape 1e12, the policy's action 1e6 plus its log density, a sample
    its log density, standing still -1e6, so a robot's rank dominates its log densities. With
    ``shield="joint"`` the jointly valid pair with the highest sum wins (standing still together
    is always valid from a valid state); with ``"prioritized"`` robot 0's best move valid with
    robot 1 standing, then robot 1's best move valid with robot 0's; with ``"independent"`` each
    robot's best move that is free of the map and safe against any move of the other (up to
    ``vmax * dt`` per axis), else standing still.
    """
    if shield not in SHIELDS:
        raise ValueError(f"shield must be one of {SHIELDS}, got {shield!r}")
    if shield == "independent" and vmax is None:
        raise ValueError("the independent filter needs vmax, the bound on the other robot's speed per axis")
    m = samples.shape[0]
    options = np.concatenate([escape_velocity[None], samples, np.zeros((1, 2, 2))])  # option k + 1 is choice k
    priority = np.concatenate([np.full((1, 2), -np.inf), log_density.astype(np.float64), np.full((1, 2), -1e6)])
    priority[1] += 1e6
    priority[0, escaping] = 1e12
    priority[:, ~running] = -np.inf
    priority[m + 1, ~running] = 0.0  # a parked robot's only option
    q0 = positions.reshape(1, 4)
    if shield == "independent":
        model = checker.model
        contact = model.kernel_args[-1] + 1e-9  # the simulator's contact distance, and a hair
        top = np.full(2, m + 1, dtype=np.int64)  # standing still when nothing is safe
        for i in range(2):
            if not running[i]:
                continue
            start = np.repeat(positions[i][None], m + 2, axis=0)
            move = dt * options[:, i]
            other_step = vmax * dt if running[1 - i] else 0.0
            safe = ~model.sweep_collides(start, start + move)
            safe &= worst_case_separation(start - positions[1 - i], move, other_step) >= contact
            score = np.where(safe & np.isfinite(priority[:, i]), priority[:, i], -np.inf)
            if np.isfinite(score.max()):
                top[i] = int(np.argmax(score))
        return top - 1, options[top, [0, 1]]
    if shield == "prioritized":
        top = np.zeros(2, dtype=np.int64)
        for i in range(2):
            q1 = np.repeat(q0, m + 2, axis=0)
            if i == 1:
                q1[:, :2] += dt * options[top[0], 0]  # robot 0's chosen move, the one message
            q1[:, 2 * i:2 * i + 2] += dt * options[:, i]
            score = np.where(np.isfinite(priority[:, i]) & checker.motion_valid(q0, q1), priority[:, i], -np.inf)
            top[i] = int(np.argmax(score))
            if not np.isfinite(score[top[i]]):
                raise RuntimeError(f"no valid move for robot {i} from {positions.tolist()} (an invalid state?)")
        return top - 1, options[top, [0, 1]]
    top = priority.argmax(axis=0)  # each robot's first option
    velocity = options[top, [0, 1]]
    if checker.motion_valid(q0, q0 + dt * velocity.reshape(1, 4))[0]:
        return top - 1, velocity
    k = m + 2
    a, b = np.divmod(np.arange(k * k), k)
    keep = np.isfinite(priority[a, 0]) & np.isfinite(priority[b, 1])
    a, b = a[keep], b[keep]
    q1 = q0 + dt * np.concatenate([options[a, 0], options[b, 1]], axis=1)
    score = np.where(checker.motion_valid(q0, q1), priority[a, 0] + priority[b, 1], -np.inf)
    best = int(np.argmax(score))
    if not np.isfinite(score[best]):
        raise RuntimeError(f"no valid pair of moves from {positions.tolist()} (an invalid state?)")
    top = np.array([a[best], b[best]])
    return top - 1, options[top, [0, 1]]
