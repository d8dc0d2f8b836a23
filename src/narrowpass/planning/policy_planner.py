"""The learned policy as a planner: each robot runs the shared policy on its own observation in
the simulator (decentralized execution), and the executed joint trajectory is the plan.

Planning time is the whole rollout's inference and simulation. The trajectory is valid by
construction (the simulator blocks colliding moves) and is re-validated like every other
planner's path; when both robots end within the goal tolerance, the last tiny move onto the
exact goals is appended if it is a valid motion, so a solved query has status ``exact``.

``escape_steps = k > 0`` adds a randomized escape from the states where the policy gets stuck,
as the randomized path planner of Barraquand & Latombe (1991) escapes the local minima of its
potential field: when a robot's move is blocked (``TwoRobotSim.motion``'s flag), it moves for the next ``k`` steps with one
random velocity (uniform in ``[-vmax, vmax]^2``, drawn from the query's generator), then the
policy acts again. A memoryless policy pressed against a wall sees the same observation step
after step and repeats the refused move; this is where most held-out queries fail (README).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.planning.space import JointStateSpace, Planner, PlanResult, PlanningProblem, ValidityChecker
from narrowpass.sim import COLLISION_NAMES, SimConfig, TwoRobotSim

DEFAULT_POLICY = Path(__file__).resolve().parent.parent / "data" / "policy.pt"


class PolicyPlanner(Planner):
    """Roll out a policy checkpoint (default: the one shipped with the package) for ``max_steps``.

    By default actions are sampled from the policy (seeded by the query's seed): the sampled
    policy is the one PPO trained, and its noise breaks the symmetric stand-offs in which the
    deterministic ``tanh(mean)`` policy can leave two robots pushing against each other.
    """

    name = "policy"

    def __init__(self, checkpoint: str | Path | None = None, max_steps: int = 400, deterministic: bool = False,
                 config: SimConfig | None = None, simplify: bool = False, escape_steps: int = 0):
        super().__init__(simplify=simplify)
        if not (isinstance(escape_steps, int) and not isinstance(escape_steps, bool) and escape_steps >= 0):
            raise ConfigError("escape_steps", f"must be a non-negative integer, got {escape_steps!r}")
        self.escape_steps = escape_steps
        from narrowpass.rl.policy import PolicyController, load_policy

        self.checkpoint = Path(checkpoint) if checkpoint is not None else DEFAULT_POLICY
        policy, self.meta = load_policy(self.checkpoint)
        self.controller = PolicyController(policy, deterministic=deterministic)
        self.max_steps = int(max_steps)
        self.config = config or SimConfig()

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        p = self.config.view_pixels
        self.controller(np.zeros((1, 2, 4, p, p), np.uint8), np.zeros((1, 2, 3), np.float32), 1.0,
                        np.zeros((1, 2, 3), np.float32))

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        cfg = replace(self.config, robot_size=problem.robot_size, margin=problem.margin, absorbing_goal=True,
                      max_steps=self.max_steps)
        if not self.controller.deterministic:
            import torch

            torch.manual_seed(int(rng.integers(2**31)))  # the same seed, the same sampled actions
        escape_left = np.zeros(2, dtype=np.int64)  # steps of the current escape left, per robot
        escape_velocity = np.zeros((2, 2))
        if self.escape_steps:
            result.stats["escape_steps"] = 0.0
        sim = TwoRobotSim(problem.grid, cfg, num_envs=1)
        sim.reset(problem.starts[None], problem.goals[None])
        images = np.empty((1, 2, 4, cfg.view_pixels, cfg.view_pixels), np.uint8)
        goal = np.empty((1, 2, 3), np.float32)
        trail = [sim.positions[0].reshape(4).copy()]
        collisions = 0
        by_kind = np.zeros((2, len(COLLISION_NAMES)), dtype=np.int64)  # refused moves per robot and kind
        while not sim.done[0] and time.perf_counter() < deadline:
            sim.observe(images, goal)
            motion = sim.motion
            action = self.controller(images, goal, cfg.vmax, motion)
            if self.escape_steps:
                start = (motion[0, :, 2] > 0) & (escape_left == 0)  # blocked last step, not escaping yet
                escape_left[start] = self.escape_steps
                escape_velocity[start] = rng.uniform(-cfg.vmax, cfg.vmax, size=(int(start.sum()), 2))
                escaping = escape_left > 0
                action[0, escaping] = escape_velocity[escaping]
                escape_left[escaping] -= 1
                result.stats["escape_steps"] += float((escaping & sim.active[0]).sum())  # parked: no effect
            out = sim.step(action)
            collisions += int((out.collisions[0] != 0).sum())
            by_kind[[0, 1], out.collisions[0]] += 1
            trail.append(sim.positions[0].reshape(4).copy())
            result.iterations += 1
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
