"""The policy with a local fallback (``policy+fallback``): the shipped policy runs decentralized,
and when the two robots stall in front of each other they solve their local crossing jointly.

This is its own method, never the headline (design section 9: "policy with a local fallback"; the
headline figure is the policy alone, :class:`~narrowpass.pipelines.policy_planner.PolicyPlanner`).
What it knows at run time beyond the policy's own inputs: when a stall is declared, both robots'
positions and goals and the map around them (the window they share), as two robots that see each
other and talk would.

A step of :class:`PolicyFallbackPlanner`:

1. **The policy acts**, exactly as in :class:`~narrowpass.pipelines.policy_planner.PolicyPlanner`
   (the same rollout loop, the same draws from the query's generator; the planner overrides only
   its one hook, :meth:`~narrowpass.pipelines.policy_planner.PolicyPlanner._override`).
2. **The stall detector** (:class:`StallDetector`, a pure batch-first update :func:`stall_update`)
   watches each robot's geodesic distance to its goal (:func:`~narrowpass.world.geodesic.guidance_distance`,
   the field the policy's guidance comes from by default; a policy on the real robot's field,
   ``guidance_field="real"``, is watched on it too: its way round a gap the shrunk robot passes counts as no
   progress). A robot *progresses* when its distance
   falls ``progress`` metres below the best it had since the watch began; the robots *stall* when
   they see each other (the other's footprint overlaps the ``view_size`` box of the policy's view)
   and neither progressed for ``patience`` steps in a row. A robot parked at its goal never
   progresses, so a robot held up by one parked in its way stalls too.
3. **On a stall, a local joint plan** (:func:`plan_crossing`): the map is cropped to the window
   the robots share (:func:`shared_window`: the union of their two views grown by ``margin``,
   clipped to the map, on whole cells, so world coordinates stay the same and every state valid
   in the window is valid on the map). Each robot's *local goal* (:func:`local_goals`) is its goal
   if the window holds it, else the last point of its own shortest path (the guidance field's
   descent) before that path first leaves the window; where the robots would overlap at their
   local goals, the one with the longer way to its local goal (in a follow, the one behind) stops
   earlier on its path. The chain of
   ``planners`` (M*, then prioritized, then RRT-Connect by default: in order of optimality, the
   first that returns an exact plan within ``planner_time`` seconds wins) plans from the robots'
   current positions to the local goals on the window.
4. **Execution through the same simulator**: the plan is time-parameterized into steps of at most
   the simulator's step length per axis (:func:`~narrowpass.planning.simplify.time_parameterize`)
   and fed to the rollout's own simulator step by step, as velocities, so every move is checked
   by the exact collision model and recorded in the path like the policy's. A robot parked at its
   goal (the simulator's absorbing goal) that the plan moves is taken off its goal for that step
   (it parks again when it comes back). A move the simulator blocks ends the plan early
   (``fallback_aborted``). Then the policy takes over again; the detector starts a new watch.
   If no planner of the chain solves, the policy goes on (``fallback_failed``) and may stall again;
   at most ``max_fallbacks`` attempts per query. The query's step limit counts the policy's steps:
   a driven plan's steps are a planner's, bounded by the plan's length and the query's time budget
   as the planners' own rows are (a crossing where one robot backs out of a dead end takes more than
   the limit's slack of 4 x the longer robot's own shortest way, measured on puzzle maps).
5. **A robot stuck alone** (the *solo watch*, :func:`solo_stall_update`): a robot out of the other's
   sight, not parked at its goal, that makes no progress for ``solo_patience`` steps in a row
   pursues its own shortest way (:func:`solo_path`) on the field of the *real* robot
   (:func:`~narrowpass.world.geodesic.real_robot_distance`), by its own valid moves, until it
   arrives or sees the other robot, then hands back to the policy. No planner and no message: it
   uses only what the robot has (its view, its mask, the map its guidance already comes from). Why: the
   guidance field shrinks the robot so that no corridor falls between its lattice nodes, and its
   way may then lead through a gap the real robot cannot pass, where the policy, following its
   guidance, stops for good (``fallback_solo``, ``fallback_solo_steps``).

Why local goals and not the true goals: a plan to the true goals on the whole map would make the
method a centralized planner after the first stall (design section 9 names that one apart, the
"centralized hybrid"). The window is the robots' shared neighbourhood; where it covers the whole
map (small maps), the local goals are the true goals and the plan ends the query.

The query's time is the whole rollout, the fallbacks' planning included; the policy also
decides (and draws from the generator) on the steps the plan drives, so the policy's random
stream, and so its every step before the first stall, is the policy alone's. The path passes the
same re-validation as every planner's. ``result.stats``: ``fallbacks`` (attempts),
``fallback_failed``, ``fallback_aborted`` (plans the simulator did not follow, solo drives left
with no valid move), ``fallback_seconds`` (planning time of all attempts), ``fallback_solo`` (solo
drives), ``fallback_steps``, ``fallback_solo_steps`` and ``policy_steps`` (simulator steps driven
by each), ``fallback_first_step`` (the policy's steps before the first joint plan drove; the whole
path when none did) and ``fallback_by_<planner>`` (which planner solved).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from narrowpass.core.errors import ConfigError, check_number
from narrowpass.experts.expert import CHAIN_OPTIONS, TEACHER_CHAIN, first_plan
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.pipelines.policy_planner import PolicyPlanner
from narrowpass.planning import make_planner
from narrowpass.planning.planner import Planner
from narrowpass.planning.simplify import time_parameterize
from narrowpass.planning.space import JointStateSpace, PlanningProblem, PlanResult, ValidityChecker
from narrowpass.world.actions import convention_order, valid_action_mask
from narrowpass.world.geodesic import GeodesicDistance, guidance_distance, real_robot_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import TwoRobotSim

SOLO_STEPS_PER_WAYPOINT = 3
"""A solo drive's steps per waypoint of its path at most (the lattice's hops are one step or less)."""

FALLBACK_PLANNERS = TEACHER_CHAIN
"""The default chain, DAgger's teacher's (:data:`~narrowpass.experts.expert.TEACHER_CHAIN`), in order of
optimality: M* (optimal on its lattice), prioritized A* (fast, incomplete), RRT-Connect (probabilistically
complete, off-lattice)."""


@dataclass(frozen=True)
class FallbackConfig:
    """When the robots stall and how they plan their crossing (module docstring).

    ``patience``: K, the steps in a row without progress of either robot, while they see each
    other, that make a stall; ``progress``: metres of geodesic distance below a robot's best that
    count as progress; ``margin``: metres the union of the two views grows by to make the window;
    ``planners``: the chain, registry names tried in order; ``planner_time``: seconds each
    planner of the chain gets (capped by what is left of the query's budget); ``max_fallbacks``:
    attempts per query; ``sight``: a stall needs the robots to see each other (``False``: a watch
    over both robots wherever they are, so that two robots each stuck alone out of sight also plan
    jointly on the window they span, which needs a message between them); ``solo_patience``: the
    steps in a row without progress that make a robot, alone (out of the other's sight and not
    parked at its goal), *stuck*: it then pursues its own shortest way on the real robot's field
    until it arrives or sees the other robot (:func:`solo_path`), no planner and no message (0: no
    solo watch); ``convention``: a stall's joint plan follows, where it can, a rule both robots read
    from their own views (:func:`~narrowpass.world.actions.convention_order`): the robot ahead along the axis they are further
    apart on keeps its way and the other yields, by prioritized planning in that order first, then the
    chain with that robot as its robot 0 (M*'s and the other planners' ties go to robot 0). Without it
    who yields follows the robots' numbers, which neither robot sees: the local fallback's labels
    (:mod:`narrowpass.pipelines.fallback_labels`) then show the same meeting solved both ways.
    """

    patience: int = 20
    progress: float = 0.05
    margin: float = 1.0
    planners: tuple[str, ...] = FALLBACK_PLANNERS
    planner_time: float = 1.0
    max_fallbacks: int = 8
    sight: bool = True
    solo_patience: int = 40
    convention: bool = False

    def __post_init__(self) -> None:
        check_number("patience", self.patience, positive=True, integer=True)
        check_number("progress", self.progress, nonnegative=True, unit="metres")
        check_number("margin", self.margin, nonnegative=True, unit="metres")
        check_number("planner_time", self.planner_time, positive=True)
        check_number("max_fallbacks", self.max_fallbacks, nonnegative=True, integer=True)
        check_number("solo_patience", self.solo_patience, nonnegative=True, integer=True)
        for name in ("sight", "convention"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"must be True or False, got {getattr(self, name)!r}")
        if isinstance(self.planners, str) or not self.planners or not all(isinstance(p, str) for p in self.planners):
            raise ConfigError("planners", f"must be a non-empty sequence of planner names, got {self.planners!r}")
        if any(p.startswith("policy") for p in self.planners):
            raise ConfigError("planners", f"must be search planners, not a policy, got {self.planners!r}")
        object.__setattr__(self, "planners", tuple(self.planners))


# --- the stall detector ---------------------------------------------------------------------------

def sees_each_other(positions: np.ndarray, view_size: float, robot_size: float) -> np.ndarray:
    """``bool (N,)``: whether, in each world, each robot's footprint overlaps the other's view, the
    ``view_size`` square centred on it (symmetric: the same for both robots); ``positions (N, 2, 2)``."""
    positions = np.asarray(positions, dtype=np.float64)
    gap = np.abs(positions[:, 0] - positions[:, 1])
    return (gap < 0.5 * (view_size + robot_size)).all(axis=1)


def stall_update(best: np.ndarray, idle: np.ndarray, distance: np.ndarray, see: np.ndarray, progress: float,
                 patience: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the stall detector for ``N`` worlds; pure (new arrays, the inputs untouched).

    ``best (N, 2)``: each robot's least geodesic distance to its goal since the watch began
    (``inf`` at its start); ``idle (N,)``: steps in a row in which the robots saw each other and
    neither progressed; ``distance (N, 2)``: this step's distances; ``see (N,)``: whether they see
    each other now. A robot progresses when ``distance < best - progress`` (then that is its new
    best). Where they do not see each other the watch starts afresh (``best = distance``, idle 0).
    Returns ``(best, idle, stalled)``, ``stalled (N,)`` being ``idle >= patience``.
    """
    best = np.asarray(best, dtype=np.float64)
    distance = np.asarray(distance, dtype=np.float64)
    see = np.asarray(see, dtype=bool)
    improved = distance < best - progress
    new_best = np.where(improved | ~see[:, None], distance, best)
    new_idle = np.where(see & ~improved.any(axis=1), np.asarray(idle) + 1, 0)
    return new_best, new_idle, new_idle >= patience


def solo_stall_update(best: np.ndarray, idle: np.ndarray, distance: np.ndarray, alone: np.ndarray,
                      progress: float, patience: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the solo watch for ``N`` worlds, each robot on its own; pure.

    ``best (N, 2)`` and ``idle (N, 2)`` per robot, ``distance (N, 2)`` as in :func:`stall_update`;
    ``alone (N, 2)``: the robot is watched now (out of the other's sight and not parked at its goal).
    A watched robot's idle count grows on every step it does not progress (``distance < best -
    progress``); progress or not being watched starts its watch afresh. Returns ``(best, idle,
    stuck)``, ``stuck (N, 2)`` being ``idle >= patience`` (never with ``patience`` 0)."""
    best = np.asarray(best, dtype=np.float64)
    distance = np.asarray(distance, dtype=np.float64)
    alone = np.asarray(alone, dtype=bool)
    improved = distance < best - progress
    new_best = np.where(improved | ~alone, distance, best)
    new_idle = np.where(alone & ~improved, np.asarray(idle) + 1, 0)
    return new_best, new_idle, (new_idle >= patience) if patience > 0 else np.zeros_like(alone)


class StallDetector:
    """:func:`stall_update` and :func:`solo_stall_update` with their state, for ``num_envs`` worlds
    (one for a policy rollout)."""

    def __init__(self, patience: int, progress: float, view_size: float, robot_size: float, num_envs: int = 1,
                 sight: bool = True, solo_patience: int = 0) -> None:
        check_number("patience", patience, positive=True, integer=True)
        check_number("progress", progress, nonnegative=True, unit="metres")
        check_number("solo_patience", solo_patience, nonnegative=True, integer=True)
        self.patience, self.progress, self.solo_patience = int(patience), float(progress), int(solo_patience)
        self.view_size, self.robot_size = float(view_size), float(robot_size)
        self.sight = bool(sight)  # False: the robots count as in sight wherever they are
        self.best = np.full((num_envs, 2), np.inf)
        self.idle = np.zeros(num_envs, dtype=np.int64)
        self.solo_best = np.full((num_envs, 2), np.inf)
        self.solo_idle = np.zeros((num_envs, 2), dtype=np.int64)
        self.stuck = np.zeros((num_envs, 2), dtype=bool)  # the solo watch's verdict after the last update

    def reset(self, worlds: np.ndarray | slice = slice(None)) -> None:
        """Start new watches (joint and solo) in ``worlds`` (all by default)."""
        self.best[worlds] = np.inf
        self.idle[worlds] = 0
        self.solo_best[worlds] = np.inf
        self.solo_idle[worlds] = 0
        self.stuck[worlds] = False

    def update(self, positions: np.ndarray, distance: np.ndarray, moving: np.ndarray | None = None) -> np.ndarray:
        """``bool (N,)``: the worlds stalled after this step (``positions (N, 2, 2)``, ``distance (N, 2)``);
        with ``moving (N, 2)`` (the robots not parked at their goals) also the solo watch, whose
        verdict is :attr:`stuck` ``(N, 2)``."""
        in_view = sees_each_other(positions, self.view_size, self.robot_size)
        see = in_view if self.sight else np.ones(len(positions), bool)
        self.best, self.idle, stalled = stall_update(self.best, self.idle, distance, see, self.progress, self.patience)
        if moving is not None:
            alone = np.asarray(moving, dtype=bool) & ~in_view[:, None]
            self.solo_best, self.solo_idle, self.stuck = solo_stall_update(
                self.solo_best, self.solo_idle, distance, alone, self.progress, self.solo_patience)
        return stalled


# --- the window and the local goals --------------------------------------------------------------

@dataclass(frozen=True)
class Window:
    """A crop of a map: ``grid`` holds the cells ``rows x cols`` of the map (``row0``, ``col0`` its
    first cell there) with its origin moved to match, so a world point has the same coordinates in
    both, and cell ``(r, c)`` of ``grid`` is cell ``(r + row0, c + col0)`` of the map."""

    grid: OccupancyGrid
    row0: int
    col0: int

    def to_map_cells(self, rc: np.ndarray) -> np.ndarray:
        """The map's cell indices of window cells ``rc (..., 2)``."""
        return np.asarray(rc, dtype=np.int64) + np.array([self.row0, self.col0])

    def to_window_cells(self, rc: np.ndarray) -> np.ndarray:
        """The window's cell indices of map cells ``rc (..., 2)`` (outside the window: out of range)."""
        return np.asarray(rc, dtype=np.int64) - np.array([self.row0, self.col0])


def crop_window(grid: OccupancyGrid, low: np.ndarray, high: np.ndarray) -> Window:
    """The smallest whole-cell crop of ``grid`` covering the world box ``low``-``high`` (each
    ``(x, y)``), clipped to the map."""
    res = grid.resolution
    x0, y0 = grid.origin
    lo = np.floor((np.asarray(low, dtype=np.float64) - (x0, y0)) / res).astype(np.int64)
    hi = np.ceil((np.asarray(high, dtype=np.float64) - (x0, y0)) / res).astype(np.int64)
    c0, r0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    c1, r1 = min(int(hi[0]), grid.width), min(int(hi[1]), grid.height)
    if c1 <= c0 or r1 <= r0:
        raise ConfigError("window", f"the box {np.round(low, 3).tolist()}-{np.round(high, 3).tolist()} misses the map")
    crop = OccupancyGrid(grid.occupied[r0:r1, c0:c1], res, (x0 + c0 * res, y0 + r0 * res), name=f"{grid.name}[window]")
    return Window(crop, r0, c0)


def shared_window(grid: OccupancyGrid, positions: np.ndarray, view_size: float, margin: float) -> Window:
    """The window two robots at ``positions (2, 2)`` share: the union of their ``view_size`` views
    grown by ``margin`` on every side (:func:`crop_window`)."""
    positions = np.asarray(positions, dtype=np.float64).reshape(2, 2)
    half = 0.5 * view_size + margin
    return crop_window(grid, positions.min(axis=0) - half, positions.max(axis=0) + half)


def shortest_path(geodesic: GeodesicDistance, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``(T, 2)``: one robot's own shortest way from ``start`` to ``goal`` on the guidance lattice
    (its entry node, then steepest descent of the goal's field, node by node), ending at ``goal``;
    just ``[start, goal]`` when ``start`` cannot be joined to the lattice or the goal is not reached."""
    start, goal = np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    field, succ = geodesic.tree(goal)
    lat = geodesic.lattice
    ids, d = lat.attach(start)
    if len(ids) == 0 or not np.isfinite(field[ids] + d).any():
        return np.stack([start, goal])
    node = int(ids[np.argmin(field[ids] + d)])
    nodes = [node]
    while succ[node] != node and len(nodes) <= len(succ):
        node = int(succ[node])
        nodes.append(node)
    return np.concatenate([start[None], lat.positions[nodes], goal[None]])


def solo_path(geodesic: GeodesicDistance, position: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
    """``(T, 2)``: a stuck robot's own shortest way (:func:`shortest_path`) from ``position`` to its
    ``goal`` on ``geodesic`` (the real robot's field,
    :func:`~narrowpass.world.geodesic.real_robot_distance`); ``None`` when the goal is unreachable on
    it. What the robot pursues when the solo watch finds it stuck."""
    position = np.asarray(position, dtype=np.float64)
    if not np.isfinite(geodesic(position, goal)[0]):
        return None
    return shortest_path(geodesic, position, goal)


def local_goals(window: Window, model: CollisionModel, paths: list[np.ndarray], goals: np.ndarray) -> np.ndarray | None:
    """``(2, 2)``: each robot's local goal in ``window`` (module docstring), from its own shortest
    ``paths`` (each ``(T_i, 2)``, from its position to its goal ``goals[i]``); ``model`` is the
    window's collision model (the robots' size and margin). ``None`` when no valid pair is found."""
    goals = np.asarray(goals, dtype=np.float64).reshape(2, 2)
    candidates = []  # per robot: the points it may stop at, the preferred last
    for i in range(2):
        path = np.asarray(paths[i], dtype=np.float64)
        fits = ~model.footprint_collides(path)
        if fits[-1] and np.allclose(path[-1], goals[i]):
            candidates.append(path[fits])  # the goal is in the window: ends there
            continue
        out = np.flatnonzero(model.wall_collision(path))
        first_out = int(out[0]) if len(out) else len(path)
        inside = path[:first_out][fits[:first_out]]
        if len(inside) == 0:
            return None
        candidates.append(inside)
    picks = [len(c) - 1 for c in candidates]
    # the robot with the longer way inside the window (in a follow, the one behind) stops earlier first
    order = np.argsort([-len(c) for c in candidates], kind="stable")
    for i in order:
        while picks[i] >= 0:
            q = np.concatenate([candidates[0][picks[0]], candidates[1][picks[1]]])
            if model.state_valid(q[None])[0]:
                return q.reshape(2, 2)
            picks[i] -= 1
        picks[i] = len(candidates[i]) - 1
    return None


def plan_crossing(grid: OccupancyGrid, geodesic: GeodesicDistance, positions: np.ndarray, goals: np.ndarray,
                  robot_size: float, margin: float, view_size: float, config: FallbackConfig,
                  planners: list[Planner], deadline: float, seed: int,
                  real: GeodesicDistance | None = None) -> tuple[np.ndarray | None, str]:
    """The local joint plan of two stalled robots (module docstring, step 3): ``(path (T, 4), the
    planner that solved)``, or ``(None, why)``. ``planners`` are the chain's, made from
    ``config.planners``; each runs for ``config.planner_time`` seconds at most, and none after
    ``deadline`` (a :func:`time.perf_counter` time). The local goals lie on each robot's shortest
    way on ``real`` (:func:`~narrowpass.world.geodesic.real_robot_distance`'s field, where it reaches the goal), else on
    ``geodesic`` (the guidance field, whose way may pass a gap the real robot does not)."""
    positions = np.asarray(positions, dtype=np.float64).reshape(2, 2)
    window = shared_window(grid, positions, view_size, config.margin)
    model = CollisionModel(window.grid, robot_size, margin)
    reach = real(positions, goals) if real is not None else np.full(2, np.inf)
    paths = [shortest_path(real if np.isfinite(reach[i]) else geodesic, positions[i], goals[i]) for i in range(2)]
    local = local_goals(window, model, paths, goals)
    if local is None:
        return None, "no valid pair of local goals in the window"
    chain = list(zip(config.planners, planners, strict=True))
    order = [0, 1]
    if config.convention:  # the robot with priority first: prioritized as the rule says, and the chain's ties broken so
        order = [int(c) for c in convention_order(positions)]
        options = CHAIN_OPTIONS["prioritized"]
        # the chain's own prioritized planning tries only the other order: the rule's has just been tried
        chain = [("convention", make_planner("prioritized", order="01", **options))] + [
            (name, make_planner("prioritized", order="10", **options) if name == "prioritized" else planner)
            for name, planner in chain]
    problem = PlanningProblem(window.grid, positions[order], local[order], robot_size, margin)
    plan = first_plan(problem, chain, config.planner_time, seed, deadline)
    if isinstance(plan, str):
        return None, plan
    return plan.path.reshape(-1, 2, 2)[:, order].reshape(-1, 4), plan.planner


# --- the method ---------------------------------------------------------------------------------

class PolicyFallbackPlanner(PolicyPlanner):
    """The policy with a local fallback (module docstring): :class:`PolicyPlanner`'s options (``policy``,
    passed on as they are), and the :class:`FallbackConfig` fields as keywords (``patience``, ``progress``, ``window_margin``
    for its ``margin``, ``planners``, ``planner_time``, ``max_fallbacks``, ``sight``, ``solo_patience``, ``convention``)."""

    def __init__(self, *, patience: int = FallbackConfig.patience, progress: float = FallbackConfig.progress,
                 window_margin: float = FallbackConfig.margin, planners: tuple[str, ...] = FALLBACK_PLANNERS,
                 planner_time: float = FallbackConfig.planner_time, max_fallbacks: int = FallbackConfig.max_fallbacks,
                 sight: bool = FallbackConfig.sight, solo_patience: int = FallbackConfig.solo_patience,
                 convention: bool = FallbackConfig.convention, **policy: Any) -> None:
        self.fallback = FallbackConfig(patience, progress, window_margin, tuple(planners), planner_time, max_fallbacks,
                                       sight, solo_patience, convention)
        super().__init__(**policy)
        self.chain = [make_planner(name, **CHAIN_OPTIONS.get(name, {})) for name in self.fallback.planners]
        self._query: _Query | None = None

    def prepare(self, checker: ValidityChecker) -> None:
        """The policy's preparation, and the real robot's field of the map
        (:func:`~narrowpass.world.geodesic.real_robot_distance`): per-map preparation, like the
        guidance field, outside the query's time."""
        super().prepare(checker)
        real_robot_distance(checker.model)

    @property
    def name(self) -> str:
        """``policy+fallback`` (or ``policy+fallback + no mask``)."""
        return "policy+fallback" if self.masked.use_mask else "policy+fallback + no mask"

    def _solve(self, problem: PlanningProblem, space: JointStateSpace, checker: ValidityChecker,
               rng: np.random.Generator, deadline: float, t0: float, result: PlanResult) -> None:
        query = _Query(problem, guidance_distance(checker.model), deadline, result,
                       StallDetector(self.fallback.patience, self.fallback.progress, self.config.view_size,
                                     problem.robot_size, sight=self.fallback.sight,
                                     solo_patience=self.fallback.solo_patience))
        self._query = query
        try:
            super()._solve(problem, space, checker, rng, deadline, t0, result)
        finally:
            self._query = None
        result.stats.update(fallbacks=float(query.attempts), fallback_failed=float(query.failed),
                            fallback_aborted=float(query.aborted), fallback_seconds=query.seconds,
                            fallback_steps=float(query.steps), fallback_solo=float(query.solo_plans),
                            fallback_solo_steps=float(query.solo_steps),
                            fallback_first_step=float(result.iterations if query.first_step is None else query.first_step),
                            policy_steps=float(result.iterations - query.steps - query.solo_steps))
        for name, count in query.solved_by.items():
            result.stats[f"fallback_by_{name}"] = float(count)

    def _override(self, sim: TwoRobotSim, action: np.ndarray) -> np.ndarray:
        """The plan's next step while one runs; else the stall detector's watch, and a plan on a stall
        (a solo drive for a robot stuck alone)."""
        q = self._query
        if q is None:  # not inside a query of this planner's (a caller of the hook alone)
            return action
        q.driven[:] = False
        positions = sim.positions[0]
        if q.expect is not None:
            if not np.allclose(positions, q.expect, rtol=0, atol=1e-9):
                q.aborted += 1  # the simulator did not follow the plan's last step: the policy takes over
                q.end_plan()
            q.expect = None
        if q.plan is None:
            # on its way: neither parked nor, kept controlled (MaskedPolicyConfig.parked_at_goal), waiting at its goal
            on_way = sim.active & (np.linalg.norm(sim.positions - sim.goals, axis=-1) > self.config.goal_tolerance)
            stalled = q.detector.update(sim.positions, q.geodesic(positions, sim.goals[0])[None], on_way)[0]
            if not stalled and q.detector.stuck[0].any() and q.solo_plans < self.fallback.max_fallbacks:
                return self._start_solo(q, sim, action, int(np.argmax(q.detector.stuck[0])))
            if not stalled or q.attempts >= self.fallback.max_fallbacks:
                return action
            q.attempts += 1
            started = time.perf_counter()
            seed = int(np.random.SeedSequence([0 if q.result.seed is None else q.result.seed, q.attempts])
                       .generate_state(1)[0])
            path, note = plan_crossing(q.problem.grid, q.geodesic, positions, sim.goals[0], q.problem.robot_size,
                                       q.problem.margin, self.config.view_size, self.fallback, self.chain,
                                       q.deadline, seed, real_robot_distance(sim.collision_model))
            q.seconds += time.perf_counter() - started
            if path is None:
                q.failed += 1
                q.detector.reset()
                return action
            steps = time_parameterize(path, self.config.step_length)
            if len(steps) < 2:  # the robots are at their local goals already: nothing to drive
                q.failed += 1
                q.detector.reset()
                return action
            q.solved_by[note] = q.solved_by.get(note, 0) + 1
            q.plan, q.next = steps, 1
            if q.first_step is None:
                q.first_step = q.result.iterations
        if q.solo is not None:
            return self._drive_solo(q, sim, action)
        target = q.plan[q.next].reshape(2, 2)
        q.next += 1
        q.steps += 1
        q.expect = target
        sim.active[0] |= np.abs(target - positions).max(axis=1) > 0  # a robot parked on its goal that the plan moves
        # the step limit is the policy's: a joint plan's steps are a planner's, bounded by the plan and the budget
        sim.steps[0] -= 1
        if q.next >= len(q.plan):
            q.end_plan()
        q.driven[:] = True
        return np.clip((target - positions) / self.config.dt, -self.config.vmax, self.config.vmax)[None]

    def _start_solo(self, q: _Query, sim: TwoRobotSim, action: np.ndarray, robot: int) -> np.ndarray:
        """Robot ``robot`` is stuck alone: it pursues its own shortest way to its goal (:func:`solo_path`)."""
        q.solo_plans += 1
        path = solo_path(real_robot_distance(sim.collision_model), sim.positions[0, robot], sim.goals[0, robot])
        if path is None:
            q.detector.reset()
            return action
        q.plan, q.next, q.solo = path, 1, robot
        q.solo_left = SOLO_STEPS_PER_WAYPOINT * len(path)
        return self._drive_solo(q, sim, action)

    def _drive_solo(self, q: _Query, sim: TwoRobotSim, action: np.ndarray) -> np.ndarray:
        """The policy's ``action`` with the solo robot's replaced by its pursuit of the path: of its own
        valid moves (its mask, as the policy's; standing still excluded), the one ending nearest the
        path's next waypoint not yet within a step. The moves are the policy's quantized velocities
        and the path's waypoints the lattice's, so the nearest move may not get nearer (a robot
        0.025 m off the lattice at a wall's end first steps along it): the drive ends at the path's
        end, where no move is valid, when the robots come into each other's sight (the joint watch
        takes over), or after :data:`SOLO_STEPS_PER_WAYPOINT` steps a waypoint. A drive that ended
        short leaves the robot on the real robot's way: the guidance from there may differ from the
        way that led it to the gap."""
        assert q.plan is not None and q.solo is not None
        i, step = q.solo, self.config.step_length
        position = sim.positions[0, i]
        last = len(q.plan) - 1

        def passed(k: int) -> bool:  # a waypoint within a step; the goal itself within the goal tolerance
            if k == last:
                return bool(np.linalg.norm(q.plan[k] - position) <= self.config.goal_tolerance)
            return bool(np.abs(q.plan[k] - position).max() <= step)

        while q.next <= last and passed(q.next):
            q.next += 1
        in_sight = sees_each_other(sim.positions[:1], self.config.view_size, q.problem.robot_size)[0]
        if q.next > last or q.solo_left <= 0 or in_sight or not sim.active[0, i]:
            q.end_plan()  # arrived (parked, with the absorbing goal), out of steps, or the other robot in sight
            return action
        mask = valid_action_mask(sim.collision_model, sim.positions, sim.active, self.masked.actions, step,
                                 self.masked.policy.config.mask_rule)[0, i]
        moves = self.masked.velocities * self.config.vmax
        gap = np.linalg.norm(position + moves * self.config.dt - q.plan[q.next], axis=1)
        gap[~mask | (np.abs(moves).max(axis=1) == 0)] = np.inf  # standing still is no drive
        best = int(np.argmin(gap))
        if not np.isfinite(gap[best]):
            q.aborted += 1  # no valid move: the policy takes over
            q.end_plan()
            return action
        q.solo_left -= 1
        q.solo_steps += 1
        out = np.array(action, dtype=np.float64, copy=True)
        out[0, i] = moves[best]
        q.driven[i] = True
        return out

    def _driven_robots(self) -> np.ndarray:
        """``bool (2,)``: the robots the last step's joint plan or solo drive moved."""
        return np.zeros(2, dtype=bool) if self._query is None else self._query.driven.copy()


@dataclass
class _Query:
    """One query's fallback state (:class:`PolicyFallbackPlanner`) and its counters."""

    problem: PlanningProblem
    geodesic: GeodesicDistance
    deadline: float
    result: PlanResult
    detector: StallDetector
    plan: np.ndarray | None = None  # (K, 4) time-parameterized steps being driven
    next: int = 0  # the index in plan of the next step
    expect: np.ndarray | None = None  # (2, 2): where the step just given should have put the robots
    attempts: int = 0
    failed: int = 0
    aborted: int = 0
    steps: int = 0
    solo: int | None = None  # the robot a solo drive moves (the plan is then (T, 2), its path's waypoints)
    solo_left: int = 0  # steps the solo drive may still take
    solo_plans: int = 0
    solo_steps: int = 0
    seconds: float = 0.0
    first_step: int | None = None  # the loop's steps before the first plan drove
    solved_by: dict[str, int] = field(default_factory=dict)
    driven: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=bool))  # robots the last step's plan moved

    def end_plan(self) -> None:
        """The plan is over (driven to its end, or left): a new watch begins."""
        self.plan = None
        self.next = 0
        self.solo = None
        self.detector.reset()
