"""The learned policy as a planner: each robot runs the shared policy on its own observation in
the simulator (decentralized execution), and the executed joint trajectory is the plan.

The policy is a masked policy (:mod:`narrowpass.rl.masked_policy`, the fast learner's, shipped as
:data:`DEFAULT_POLICY`): each robot acts on its own view with its own valid-action mask
(:func:`narrowpass.world.actions.valid_action_mask`, the rule it was trained with), its actions drawn
from the query's generator; ``mask=False`` runs it without the mask, to show what the mask does.
``result.stats["seconds_per_step"]`` is one decision of both robots, the simulator's step included.
A policy trained with guidance (``MaskedPolicyConfig.guidance``) gets each robot's own guidance
direction every step (:meth:`narrowpass.world.geodesic.GeodesicDistance.guide`); the map's guidance
lattice is built in :meth:`PolicyPlanner.prepare` (per map, cached), the two goal fields in the query.
A policy with memory (``MaskedPolicyConfig.frames = k``) gets each robot's own last ``k`` views
(:class:`~narrowpass.rl.frame_stack.FrameStack`, started afresh with the query).

Planning time is the whole rollout's inference and simulation. The trajectory is valid by
construction (the simulator blocks colliding moves) and is re-validated like every other
planner's path; when both robots end within the goal tolerance, the last tiny move onto the
exact goals is appended if it is a valid motion, so a solved query has status ``exact``.

The planner lives above the policy (the planning layer imports nothing from RL) and is made by
:func:`narrowpass.planning.make_planner` under ``"policy"``, declared in the package's
``narrowpass.planners`` entry point (pyproject.toml), so no import registers it. A rollout changes no global state:
its action noise comes from the query's generator, and it leaves torch's thread count to the
caller (one intra-op thread suits a batch of two observations best; the benchmarks and the
command line set it).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.planning.planner import Planner
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.rl.export import policy_forward
from narrowpass.rl.frame_stack import FrameStack
from narrowpass.rl.masked_policy import (
    MaskedPolicyController,
    NumpyForward,
    load_masked_policy,
    logits_kernel,
    masked_choice,
)
from narrowpass.world.actions import ActionSet, _valid_action_kernel, valid_action_mask
from narrowpass.world.geodesic import GeodesicDistance, _guide_kernel, guidance_distance, guidance_geodesic
from narrowpass.world.scenarios import scaled_step_limit
from narrowpass.world.sim import COLLISION_NAMES, NUM_CHANNELS, SimConfig, TwoRobotSim, _render_kernel

DEFAULT_POLICY = Path(__file__).resolve().parent.parent / "data" / "policy.pt"
"""The shipped policy: the fast learner's masked policy (``data/policy.json`` says how it was made)."""


class PolicyPlanner(Planner):
    """Roll out a masked-policy checkpoint (default: the one shipped with the package) for ``max_steps``
    (``scaled_limit=True``: for the problem's own limit, :func:`~narrowpass.world.scenarios.scaled_step_limit`
    of the robots' geodesic distances, as in training across maps).

    By default actions are sampled from the policy (seeded by the query's seed): the sampled
    policy is the one PPO trained, and its noise breaks the symmetric stand-offs in which the
    deterministic policy (each robot's most probable valid action) can leave two robots facing
    each other.

    ``runtime`` runs the network (:data:`~narrowpass.rl.config.POLICY_RUNTIMES`): ``"numpy"``
    (the default) or ``"onnx"`` (ONNX Runtime, the ``onnx`` extra; the same actions for the same
    seed wherever the two runtimes' logits, within 1e-5 of each other, do not straddle a draw).
    """

    FUSED = True
    """Decide in one compiled call per step (:class:`PolicyDecision`) where the network runs in NumPy and the
    policy has no memory; ``False`` makes the same calls one by one (the same actions, tested)."""

    def __init__(self, checkpoint: str | Path | None = None, max_steps: int = 400, deterministic: bool = False,
                 config: SimConfig | None = None, simplify: bool = False, mask: bool = True,
                 scaled_limit: bool = False, runtime: str = "numpy") -> None:
        super().__init__(simplify=simplify)
        if not isinstance(mask, bool):
            raise ConfigError("mask", f"must be True or False, got {mask!r}")
        self.checkpoint = Path(checkpoint) if checkpoint is not None else DEFAULT_POLICY
        self.max_steps = int(max_steps)
        self.scaled_limit = bool(scaled_limit)
        policy, self.meta = load_masked_policy(self.checkpoint)
        self.masked = MaskedPolicyController(policy, deterministic=deterministic, use_mask=mask,
                                             forward=policy_forward(policy, runtime))
        self.config = replace(config or SimConfig(), view_pixels=policy.config.view_pixels)
        self._decision_ready = False
        self._sim: TwoRobotSim | None = None  # the last query's simulator: the next one on its map and config reuses it
        self.driven: DrivenSteps | None = None
        """Set to a :class:`DrivenSteps` to collect the robot steps that :meth:`_override` took instead of the
        policy, each with that robot's own inputs (the local fallback's labels, :mod:`narrowpass.pipelines.fallback_labels`)."""

    @property
    def name(self) -> str:
        """``policy``, or ``policy + no mask`` (results, evaluation tables and pictures show it)."""
        return "policy" if self.masked.use_mask else "policy + no mask"

    @property
    def guided(self) -> bool:
        """Whether the policy takes each robot's guidance direction (:mod:`narrowpass.world.geodesic`)."""
        return self.masked.policy.config.guidance

    def prepare(self, checker: ValidityChecker) -> None:
        super().prepare(checker)
        if self.scaled_limit:  # the map's guidance lattice: per-map preparation, like a roadmap
            guidance_distance(checker.model)
        if self.guided:  # the field the policy's guidance follows (the same one for a policy on the shrunk field)
            guidance_geodesic(checker.model, self.masked.policy.config.guidance_field)
        # compile (or load) the mask kernel and warm the forward pass, outside the query
        p = self.config.view_pixels
        valid_action_mask(checker.model, np.zeros((1, 2, 2)), np.ones((1, 2), bool), self.masked.actions, 0.1)
        goal = np.zeros((1, 2, self.masked.policy.config.goal_size), np.float32)
        self.masked(np.zeros((1, 2, self.masked.policy.config.channels, p, p), np.uint8), goal,
                    np.ones((1, 2, self.masked.actions.size), bool), np.random.default_rng(0))
        if not self._decision_ready:  # the compiled decision, on a small open map: its types are any map's
            grid = OccupancyGrid(np.zeros((12, 12), dtype=bool), 0.25)
            sim = TwoRobotSim(grid, replace(self.config, robot_size=0.4, margin=0.0))  # the queries set their own
            sim.reset(np.array([[0.75, 0.75], [2.25, 2.25]]), np.array([[2.25, 0.75], [0.75, 2.25]]))
            geodesic = guidance_geodesic(sim.collision_model, self.masked.policy.config.guidance_field) \
                if self.guided else None
            PolicyDecision(self.masked, sim, geodesic, fused=self.FUSED)(np.random.default_rng(0))
            self._decision_ready = True

    def _override(self, sim: TwoRobotSim, action: np.ndarray) -> np.ndarray:
        """The velocities ``(1, 2, 2)`` both robots take this step, given the policy's ``action``: the
        rollout loop's one hook, called every step after the policy decided and before the simulator
        steps. Here the policy's action, unchanged; a subclass may act instead (and may set
        ``sim.active``), keeping the loop in one place: the policy with a local fallback
        (:mod:`narrowpass.pipelines.policy_fallback`) drives a joint plan through it."""
        return action

    def _driven_robots(self) -> np.ndarray:
        """``bool (2,)``: the robots whose velocity the last :meth:`_override` chose instead of the policy (none here)."""
        return np.zeros(2, dtype=bool)

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        max_steps = self.max_steps
        if self.scaled_limit:  # the goal fields are part of the query's time
            max_steps = scaled_step_limit(guidance_distance(checker.model)(problem.starts, problem.goals),
                                          self.config.step_length)
        result.stats["step_limit"] = float(max_steps)
        cfg = replace(self.config, robot_size=problem.robot_size, margin=problem.margin,
                      absorbing_goal=self.masked.policy.config.parked_at_goal,
                      max_steps=max_steps)
        sim = self._sim
        if sim is None or sim.config != cfg or sim.grid is not problem.grid:  # else the last query's, placed afresh
            sim = self._sim = TwoRobotSim(problem.grid, cfg, num_envs=1)
        sim.reset(problem.starts[None], problem.goals[None])
        guide = guidance_geodesic(checker.model, self.masked.policy.config.guidance_field) if self.guided else None
        decide = PolicyDecision(self.masked, sim, guide, fused=self.FUSED)
        trail = [sim.positions[0].reshape(4).copy()]
        collisions = 0
        by_kind = [[0] * len(COLLISION_NAMES) for _ in range(2)]  # refused moves per robot and kind
        speeds = self.masked.velocities * cfg.vmax
        running = sim.active[0]  # a view: the simulator parks and stops its robots in place
        loop_start = time.perf_counter()
        while (running[0] or running[1]) and time.perf_counter() < deadline:
            # each robot on its own view, guidance and mask; samples from the query's rng
            action = speeds[decide(rng)]
            # the override may unpark a robot: its mask above is a parked one's
            acting = sim.active[0].copy() if self.driven is not None else None
            action = self._override(sim, action)  # the loop's one hook: the policy's action here
            if acting is not None:
                self.driven.add(decide.views[0], decide.inputs[0], decide.masks[0], action[0] / cfg.vmax,
                                self._driven_robots() & acting, self.masked.actions)
            out = sim.step(action)
            kind0, kind1 = out.collisions[0].tolist()  # plain numbers: a fancy index costs 5 us a step
            by_kind[0][kind0] += 1
            by_kind[1][kind1] += 1
            collisions += (kind0 != 0) + (kind1 != 0)
            trail.append(sim.positions[0].reshape(4).copy())
            result.iterations += 1
        # one decision: both robots observe, mask and act, and the world steps
        result.stats["seconds_per_step"] = (time.perf_counter() - loop_start) / max(result.iterations, 1)
        path = np.asarray(trail)
        at_goal = np.linalg.norm(sim.positions[0] - problem.goals, axis=-1) <= cfg.goal_tolerance
        result.stats["blocked_moves"] = float(collisions)
        for i in range(2):
            for code, kind in enumerate(COLLISION_NAMES[1:], start=1):
                result.stats[f"robot{i}_blocked_{kind}"] = float(by_kind[i][code])
        result.stats["steps"] = float(len(path) - 1)
        snap = goal_snap(checker, path[-1], problem.q_goal) if at_goal.all() else None
        if snap is not None:
            path = np.concatenate([path, snap])
            result.time_to_first_solution = time.perf_counter() - t0
        else:
            result.message = (f"robots {np.flatnonzero(~at_goal).tolist()} did not reach their goals in "
                              f"{len(path) - 1} steps")
        keep = np.concatenate([[True], np.abs(np.diff(path, axis=0)).max(axis=1) > 0])
        result.path = path[keep]


class PolicyDecision:
    """Both robots' actions of one step of a query, each on its own inputs: its view (and, with memory,
    its last views), its goal vector and guidance direction, its valid-action mask, the network and the
    draw (:meth:`MaskedPolicyController.act`). ``fused`` (where the controller is a
    :class:`MaskedPolicyController`, its network a :class:`NumpyForward`, and the policy has no memory): all of
    it in one compiled call, :func:`_decision_kernel`, on the simulator's own arrays; else the same calls one
    by one. Called with the query's generator, it returns the action
    indices ``(1, 2)``; :attr:`views`, :attr:`inputs` and :attr:`masks` are what the robots saw."""

    def __init__(self, masked: MaskedPolicyController, sim: TwoRobotSim, geodesic: GeodesicDistance | None,
                 fused: bool = True) -> None:
        cfg, policy = sim.config, masked.policy.config
        self.masked, self.sim, self.geodesic = masked, sim, geodesic
        self.images = np.empty((1, 2, NUM_CHANNELS, cfg.view_pixels, cfg.view_pixels), np.uint8)
        self.goal = np.empty((1, 2, 3), np.float32)
        self.inputs = np.empty((1, 2, policy.goal_size), np.float32) if geodesic is not None else self.goal
        self.masks = np.empty((1, 2, masked.actions.size), dtype=bool)
        self.views = self.images
        self.stack = FrameStack(2, policy.frames, self.images.shape[2:]) if policy.frames > 1 else None
        # a controller or network of another class (a subclass, a test's stand-in) acts through its own calls
        self.fused = (fused and self.stack is None and type(masked) is MaskedPolicyController
                      and type(masked.logits) is NumpyForward)
        if self.fused:
            if geodesic is not None:  # the two goals' fields, each copied at once: the next lookup may start the
                routes = [tuple(a.copy() for a in geodesic.route(g)) for g in sim.goals[0]]  # cache afresh
                self.fields = np.stack([f for f, _ in routes])
                self.carrots = np.stack([c for _, c in routes])
                lattice = geodesic.lattice_args
            else:
                self.fields, self.carrots = np.zeros((2, 1)), np.zeros((2, 1), dtype=np.int64)
                lattice = (np.zeros(1, dtype=bool), np.zeros((1, 2)), 0.0, 0.0, 1.0, 1, 1)
            self.args = (sim.render_kernel_args(self.images, self.goal),
                         sim.mask_kernel_args(masked.actions, policy.mask_rule, self.masks), lattice,
                         self.fields, self.carrots, masked.logits.kernel_args, geodesic is not None,
                         sim.positions, sim.goals, self.images, self.goal, self.inputs[0], self.masks,
                         np.empty((2, 2)), masked.use_mask, masked.deterministic)
            self.draws = np.zeros(2)
            self.index, self.log_prob = np.empty(2, dtype=np.int64), np.empty(2)

    def __call__(self, rng: np.random.Generator) -> np.ndarray:
        masked, sim = self.masked, self.sim
        if self.fused:  # the draws as MaskedPolicyController.choose takes them
            draws = self.draws if masked.deterministic else rng.random(2)
            _decision_kernel(*self.args, draws, self.index, self.log_prob)
            return self.index.reshape(1, 2)
        sim.observe(self.images, self.goal)
        if self.stack is not None:  # each robot's own last views, newest first (rl/frame_stack.py)
            self.views = self.stack.push(self.images[0])[None]
        sim.valid_action_mask(masked.actions, masked.policy.config.mask_rule, out=self.masks)
        if self.geodesic is not None:  # each robot's own way to its own goal, nothing of the other's plan
            self.inputs[..., :3] = self.goal
            self.inputs[0, :, 3:] = self.geodesic.guide(sim.positions[0], sim.goals[0])
        return masked(self.views, self.inputs, self.masks, rng)


@numba.njit(cache=True)
def _decision_kernel(render: tuple, mask: tuple, lattice: tuple, fields: np.ndarray, carrots: np.ndarray,
                     network: tuple, guided: bool, positions: np.ndarray, goals: np.ndarray, images: np.ndarray,
                     goal: np.ndarray, inputs: np.ndarray, masks: np.ndarray, guide: np.ndarray, use_mask: bool,
                     deterministic: bool, draws: np.ndarray, index: np.ndarray, log_prob: np.ndarray) -> None:
    """One decision of both robots of a one-world simulator, in one compiled call of the kernels that
    :class:`PolicyDecision` otherwise calls one by one: render the views and goal vectors (``render``:
    :meth:`TwoRobotSim.render_kernel_args`, into ``images`` and ``goal``), the masks (``mask``:
    :meth:`TwoRobotSim.mask_kernel_args`, into ``masks``), with ``guided`` each robot's guidance direction
    to its goal (:meth:`GeodesicDistance.guide` on the goals' ``fields`` and ``carrots``, rows 0 and 1,
    and the ``lattice``, through ``guide (2, 2)``) appended to its goal vector in ``inputs (2, G)``, the
    network's logits (``network``: :attr:`NumpyForward.kernel_args`) and each robot's action drawn at
    ``draws (2,)`` (:func:`masked_choice`) into ``index (2,)`` and ``log_prob (2,)``.

    Numba's cache checks this module's source only: after editing one of the kernels it calls, in another
    module, clear ``__pycache__`` (the tests comparing it with the calls one by one fail on a stale one)."""
    _render_kernel(*render)
    _valid_action_kernel(*mask)
    g = goal.shape[2]
    for i in range(2):
        for c in range(g):
            inputs[i, c] = goal[0, i, c]
    if guided:
        _guide_kernel(positions[0], goals[0], np.arange(2), fields, carrots, *lattice, guide)
        for i in range(2):
            inputs[i, g] = guide[i, 0]
            inputs[i, g + 1] = guide[i, 1]
    views = images.reshape(2, images.shape[2] * images.shape[3] * images.shape[4])
    logits = logits_kernel(views, inputs, *network)
    masked_choice(logits, masks.reshape(2, masks.shape[2]), use_mask, deterministic, draws, index, log_prob)


class DrivenSteps:
    """Robot steps another driver took instead of the policy (:attr:`PolicyPlanner.driven`): each robot's own
    inputs as the policy saw them (``image`` uint8 ``(C, P, P)``, ``goal (G,)``, its own valid-action
    ``mask (K,)``) and, as ``target``, the action nearest to the velocity it was driven at (of all actions,
    :meth:`~narrowpass.world.actions.ActionSet.nearest`), the rows of a labelled state as behaviour
    cloning and DAgger read them (:func:`~narrowpass.rl.bc.fit_masked_steps`). A step whose nearest action
    the robot's own mask refuses is not kept, only counted (``outside_mask``): a joint plan moves the robots
    at close range where the mask, safe whatever the other robot does, refuses the move, and its nearest
    valid action (often standing still) would teach the opposite of the move."""

    def __init__(self) -> None:
        self.rows: dict[str, list[np.ndarray]] = {"image": [], "goal": [], "mask": [], "target": []}
        self.outside_mask = 0

    def __len__(self) -> int:
        return len(self.rows["target"])

    def add(self, images: np.ndarray, goals: np.ndarray, masks: np.ndarray, velocity: np.ndarray, robots: np.ndarray,
            actions: ActionSet) -> None:
        """Rows for the ``robots (2,)`` (bool) of one step: both robots' inputs ``images (2, C, P, P)``, ``goals
        (2, G)``, ``masks (2, K)`` of ``actions``, and their ``velocity (2, 2)`` in units of ``vmax``."""
        targets = actions.nearest(velocity, 1.0)
        for i in np.flatnonzero(robots):
            target = int(targets[i])
            if not masks[i, target]:
                self.outside_mask += 1
                continue
            self.rows["image"].append(images[i].copy())
            self.rows["goal"].append(goals[i].copy())
            self.rows["mask"].append(masks[i].copy())
            self.rows["target"].append(np.int64(target))

    def arrays(self, channels: int, pixels: int, goal_size: int, actions: int) -> dict[str, np.ndarray]:
        """The rows as arrays (empty ones of the given shapes when there are none)."""
        shapes = {"image": (channels, pixels, pixels), "goal": (goal_size,), "mask": (actions,), "target": ()}
        types = {"image": np.uint8, "goal": np.float32, "mask": bool, "target": np.int64}
        return {k: (np.stack(v).astype(types[k]) if v else np.zeros((0, *shapes[k]), types[k]))
                for k, v in self.rows.items()}


_AXIS_ORDERS = np.array(list(itertools.permutations(range(4))))


def goal_snap(checker: ValidityChecker, q: np.ndarray, q_goal: np.ndarray) -> np.ndarray | None:
    """``(K, 4)`` waypoints from ``q`` (both robots within the goal tolerance) ending exactly at ``q_goal``,
    each motion valid: the straight joint motion when it is, else one coordinate at a time (the
    first valid of the 24 orders; a goal pressed against a wall corner can need that: the straight
    sweep clips the corner where an axis-aligned one does not); ``None`` when none is valid."""
    q, q_goal = np.asarray(q, dtype=np.float64), np.asarray(q_goal, dtype=np.float64)
    if checker.motion_valid(q[None], q_goal[None])[0]:
        return q_goal[None].copy()
    ways = np.repeat(q[None, None], len(_AXIS_ORDERS), axis=0).repeat(4, axis=1)  # (24, 4 waypoints, 4)
    for k in range(4):  # waypoint k has coordinates order[:k+1] at the goal
        for j in range(k, 4):
            ways[np.arange(len(_AXIS_ORDERS)), j, _AXIS_ORDERS[:, k]] = q_goal[_AXIS_ORDERS[:, k]]
    starts = np.concatenate([np.repeat(q[None, None], len(ways), axis=0), ways[:, :-1]], axis=1)
    ok = checker.motion_valid(starts.reshape(-1, 4), ways.reshape(-1, 4)).reshape(len(ways), 4).all(axis=1)
    return ways[int(np.argmax(ok))] if ok.any() else None
