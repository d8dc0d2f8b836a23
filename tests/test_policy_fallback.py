"""The policy with a local fallback (``policy+fallback``, :mod:`narrowpass.pipelines.policy_fallback`):
the stall detector on synthetic traces, the window crop against brute force, local goals, the joint
plan driven through the simulator on corridor maps where the robots cannot pass without it, and the
headline policy left as it was."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.maps.grid import OccupancyGrid  # noqa: E402
from narrowpass.pipelines.policy_fallback import (  # noqa: E402
    FallbackConfig,
    PolicyFallbackPlanner,
    StallDetector,
    crop_window,
    local_goals,
    sees_each_other,
    shared_window,
    shortest_path,
    solo_path,
    solo_stall_update,
    stall_update,
)
from narrowpass.pipelines.policy_planner import DrivenSteps, PolicyPlanner, goal_snap  # noqa: E402
from narrowpass.planning import make_planner  # noqa: E402
from narrowpass.planning.space import PlanningProblem, ValidityChecker  # noqa: E402
from narrowpass.world.geodesic import guidance_distance, real_robot_distance  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402

SHARED_MAPS = Path(__file__).resolve().parents[2] / "shared" / "maps"


# --- the stall detector ---------------------------------------------------------------------------

def _reference_stalls(distance: np.ndarray, see: np.ndarray, progress: float, patience: int) -> np.ndarray:
    """The detector's definition, one world and one step at a time: ``(T,)`` stalled flags."""
    best = [np.inf, np.inf]
    idle = 0
    out = []
    for d, s in zip(distance, see, strict=True):
        if not s:
            best, idle = [d[0], d[1]], 0
        else:
            moved = False
            for i in range(2):
                if d[i] < best[i] - progress:
                    best[i], moved = d[i], True
            idle = 0 if moved else idle + 1
        out.append(idle >= patience)
    return np.array(out)


def test_stall_detector_stalls_after_exactly_patience_steps_without_progress():
    """Two robots standing still in view: no stall before K idle steps, a stall at the K-th."""
    k = 7
    detector = StallDetector(k, 0.05, view_size=6.0, robot_size=0.4)
    positions = np.array([[[0.0, 0.0], [2.0, 0.0]]])
    flags = [bool(detector.update(positions, np.array([[5.0, 4.0]]))[0]) for _ in range(k + 3)]
    # the first update starts the watch (its best was inf); the k-th idle step after it stalls
    assert flags == [False] * k + [True] * 3


def test_stall_update_matches_its_definition_on_random_traces():
    """Batch-first, pure: N random traces at once give what the step-by-step definition gives,
    and the inputs are left as they were."""
    rng = np.random.default_rng(3)
    n, t, k, progress = 64, 80, 5, 0.05
    # distances that mostly hover (noise below the threshold), sometimes drop, sometimes rise (backing out)
    steps = rng.choice([0.0, -0.2, 0.1, 0.02, -0.03], p=[0.5, 0.1, 0.15, 0.15, 0.1], size=(t, n, 2))
    distance = 10 + np.cumsum(steps, axis=0)
    see = rng.random((t, n)) < 0.9
    best, idle = np.full((n, 2), np.inf), np.zeros(n, dtype=np.int64)
    got = []
    for step in range(t):
        before = best.copy(), idle.copy()
        new_best, new_idle, stalled = stall_update(best, idle, distance[step], see[step], progress, k)
        assert np.array_equal(best, before[0]) and np.array_equal(idle, before[1])
        best, idle = new_best, new_idle
        got.append(stalled)
    got = np.array(got)
    for w in range(n):
        assert np.array_equal(got[:, w], _reference_stalls(distance[:, w], see[:, w], progress, k)), w
    assert got.any() and not got.all()  # the traces exercise both outcomes


def test_progress_of_either_robot_or_losing_sight_resets_the_watch():
    k = 3
    best, idle = np.full((1, 2), np.inf), np.zeros(1, dtype=np.int64)
    trace = [([5, 5], True), ([5, 5], True), ([5, 5], True), ([5, 4.9], True),  # robot 1 progresses by 0.1
             ([5.04, 4.9], True), ([4.96, 4.92], True), ([5, 4.9], True),  # wobbles under 0.05: idle
             ([5, 4.9], False),  # out of sight: a new watch
             ([5, 4.9], True), ([5, 4.9], True), ([5, 4.9], True)]
    flags = []
    for d, s in trace:
        best, idle, stalled = stall_update(best, idle, np.array([d], float), np.array([s]), 0.05, k)
        flags.append(bool(stalled[0]))
    assert flags == [False, False, False, False, False, False, True, False, False, False, True]


def test_oscillating_robots_do_not_count_as_progress():
    """Backing and forth returns to distances already reached: the best so far does not improve."""
    k = 4
    best, idle = np.full((1, 2), np.inf), np.zeros(1, dtype=np.int64)
    flags = []
    for step in range(12):
        d = 6.0 + (0.3 if step % 2 else 0.0)
        best, idle, stalled = stall_update(best, idle, np.array([[d, d]]), np.array([True]), 0.05, k)
        flags.append(bool(stalled[0]))
    assert flags.index(True) == k


def test_sight_is_the_other_footprint_overlapping_the_view_box():
    """Against brute force: points of the other robot's footprint tested inside the view square."""
    rng = np.random.default_rng(0)
    view, size = 6.0, 0.4
    pos = np.zeros((400, 2, 2))
    pos[:, 1] = rng.uniform(-4, 4, size=(400, 2))
    got = sees_each_other(pos, view, size)
    u = np.linspace(-size / 2 + 1e-6, size / 2 - 1e-6, 41)
    pts = pos[:, 1, None, None, :] + np.stack(np.meshgrid(u, u), axis=-1)[None]
    inside = (np.abs(pts - pos[:, 0, None, None, :]) < view / 2).all(axis=-1).any(axis=(1, 2))
    far = np.abs(np.abs(pos[:, 1]) - (view + size) / 2).min(axis=1) > 1e-2  # off the sampling's resolution
    assert np.array_equal(got[far], inside[far])
    assert got.any() and not got.all()


def test_fallback_config_refuses_bad_values_by_name():
    for field, value in (("patience", 0), ("progress", -1.0), ("margin", float("nan")), ("planner_time", 0),
                         ("max_fallbacks", -1), ("planners", ()), ("planners", "mstar"), ("planners", ("policy",))):
        with pytest.raises(ConfigError, match=field):
            FallbackConfig(**{field: value})


# --- the window --------------------------------------------------------------------------------------

def test_window_crop_maps_world_coordinates_and_cells_both_ways():
    """Every cell of the crop is the map's cell at the offset, and world points have the same cell
    and occupancy in both (brute force over cells and random points)."""
    rng = np.random.default_rng(1)
    grid = OccupancyGrid(rng.random((37, 53)) < 0.3, 0.25, (-3.0, 1.5))
    window = crop_window(grid, np.array([-1.1, 2.0]), np.array([6.3, 9.9]))
    crop = window.grid
    assert crop.resolution == grid.resolution
    for r in range(crop.height):
        for c in range(crop.width):
            assert crop.occupied[r, c] == grid.occupied[r + window.row0, c + window.col0]
            mr, mc = window.to_map_cells(np.array([r, c]))
            assert np.allclose(crop.cell_to_world(np.array([r, c])), grid.cell_to_world(np.array([mr, mc])))
            assert np.array_equal(window.to_window_cells(np.array([mr, mc])), [r, c])
    # the crop covers the box, on whole cells, and no more than one cell beyond it
    xmin, xmax, ymin, ymax = crop.extent
    assert xmin <= -1.1 < xmin + 0.25 and xmax - 0.25 < 6.3 <= xmax and ymin <= 2.0 < ymin + 0.25
    assert ymax - 0.25 < 9.9 <= ymax
    pts = np.stack([rng.uniform(xmin + 1e-6, xmax - 1e-6, 2000), rng.uniform(ymin + 1e-6, ymax - 1e-6, 2000)], axis=1)
    assert np.array_equal(window.to_map_cells(crop.world_to_cell(pts)), grid.world_to_cell(pts))
    assert np.array_equal(crop.occupied_at(pts), grid.occupied_at(pts))
    # a box past the map's edge is clipped to it; one off the map is refused
    whole = crop_window(grid, np.array([-50.0, -50.0]), np.array([50.0, 50.0]))
    assert whole.grid == grid and (whole.row0, whole.col0) == (0, 0)
    with pytest.raises(ConfigError, match="window"):
        crop_window(grid, np.array([100.0, 100.0]), np.array([101.0, 101.0]))


def test_shared_window_is_the_union_of_both_views_grown_by_the_margin():
    grid = OccupancyGrid(np.zeros((200, 200), bool), 0.1)
    window = shared_window(grid, np.array([[5.0, 5.0], [9.0, 7.0]]), 6.0, 1.0)
    assert np.allclose(window.grid.extent, (1.0, 13.0, 1.0, 11.0))


# --- corridor maps ------------------------------------------------------------------------------------

def corridor_map(length: float = 6.0, offset: float = 0.0, niche_x: float | None = 3.0) -> OccupancyGrid:
    """A single-lane corridor 0.5 m wide along x (centre line y = 0.75 + ``offset``) with one dead-end
    niche 0.5 m wide and deep above it at ``niche_x``: two 0.4 m robots pass only by one backing into
    the niche. 0.05 m cells."""
    res = 0.05
    h, w = 30, int(round(length / res))
    free = np.zeros((h, w), bool)
    y = (np.arange(h) + 0.5) * res
    x = (np.arange(w) + 0.5) * res
    free[(y > 0.5 + offset) & (y < 1.0 + offset), :] = True
    if niche_x is not None:
        free[np.ix_((y > 1.0 + offset) & (y < 1.5), (x > niche_x - 0.25) & (x < niche_x + 0.25))] = True
    return OccupancyGrid(~free, res, name="corridor")


class StopPolicy:
    """The policy stub that always stands still (the head-on deadlock, forced): everything but the
    decision is the real controller's."""

    def __init__(self, inner):
        self._inner = inner
        self._stop = int(np.flatnonzero((inner.velocities == 0).all(axis=1))[0])

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __call__(self, images, goal, mask, rng):
        return np.full(mask.shape[:-1], self._stop)


def stopped(planner):
    planner.masked = StopPolicy(planner.masked)
    return planner


def independent_check(path: np.ndarray, problem: PlanningProblem) -> None:
    """The path from the starts to exactly the goals, valid under a collision model of its own, and
    each step within the simulator's step length per axis (what the simulator can drive)."""
    model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
    assert np.allclose(path[0], problem.q_start) and np.allclose(path[-1], problem.q_goal)
    assert model.path_valid(path)
    assert not model.footprint_collides(path.reshape(-1, 2)).any()
    assert (np.abs(np.diff(path[:-1], axis=0)).max() <= 0.1 + 1e-9)


def test_the_stopped_policy_alone_fails_and_the_fallback_solves_the_head_on_crossing():
    grid = corridor_map()
    problem = PlanningProblem(grid, np.array([[1.5, 0.75], [4.5, 0.75]]), np.array([[4.5, 0.75], [1.5, 0.75]]))
    alone = stopped(PolicyPlanner(max_steps=300)).solve(problem, 10.0, seed=5)
    assert not alone.solved
    planner = stopped(PolicyFallbackPlanner(max_steps=300, patience=10))
    result = planner.solve(problem, 10.0, seed=5)
    assert result.solved, result.message
    independent_check(result.path, problem)
    s = result.stats
    assert s["fallbacks"] == 1 and s["fallback_failed"] == 0 and s["fallback_aborted"] == 0
    assert s["fallback_by_mstar"] == 1  # the first of the chain, on a lattice that fits the corridor
    assert s["fallback_first_step"] == 10  # the watch starts at step 0; step 10 is its 10th idle one
    assert s["policy_steps"] == 10 and s["fallback_steps"] == s["steps"] - 10
    assert s["fallback_seconds"] > 0


def test_the_chain_goes_on_to_the_next_planner_when_one_fails():
    """Corridor off M*'s 0.25 m lattice: M* cannot join the robots to it, prioritized A* (0.1 m) solves."""
    grid = corridor_map(offset=0.1, niche_x=2.0)
    problem = PlanningProblem(grid, np.array([[1.5, 0.85], [4.5, 0.85]]), np.array([[4.5, 0.85], [1.5, 0.85]]))
    result = stopped(PolicyFallbackPlanner(max_steps=300, patience=10)).solve(problem, 10.0, seed=5)
    assert result.solved, result.message
    independent_check(result.path, problem)
    assert result.stats["fallback_by_prioritized"] == 1 and "fallback_by_mstar" not in result.stats


def test_a_failed_fallback_hands_back_to_the_policy_and_is_counted():
    """No niche: the crossing has no solution; every attempt fails, the policy goes on, up to the cap."""
    grid = corridor_map(niche_x=None)
    problem = PlanningProblem(grid, np.array([[1.5, 0.75], [4.5, 0.75]]), np.array([[4.5, 0.75], [1.5, 0.75]]))
    planner = stopped(PolicyFallbackPlanner(max_steps=120, patience=10, planners=("mstar",), max_fallbacks=3))
    result = planner.solve(problem, 10.0, seed=5)
    assert not result.solved
    assert result.stats["fallbacks"] == 3 and result.stats["fallback_failed"] == 3
    assert result.stats["fallback_steps"] == 0 and result.stats["policy_steps"] == result.stats["steps"] == 120


def test_a_robot_parked_on_its_goal_in_the_corridor_makes_room():
    """Robot 0 starts on its goal, under the niche: the plan takes it off its goal into the niche
    and back, through the simulator (its absorbing goal would otherwise hold it there)."""
    grid = corridor_map()
    problem = PlanningProblem(grid, np.array([[3.0, 0.75], [0.5, 0.75]]), np.array([[3.0, 0.75], [5.5, 0.75]]))
    result = stopped(PolicyFallbackPlanner(max_steps=300, patience=10)).solve(problem, 10.0, seed=5)
    assert result.solved, result.message
    independent_check(result.path, problem)
    assert result.path[:, 1].max() > 1.0  # robot 0 went up into the niche


def test_local_goals_on_a_long_corridor_stop_where_the_path_leaves_the_window():
    """A 40 m corridor: the goals are outside the shared window; each local goal is on the robot's own
    shortest path, inside the window, and the farthest such point (a lattice step on leaves it);
    in a follow the one behind stops short of the one ahead."""
    grid = corridor_map(length=40.0, niche_x=20.0)
    model = CollisionModel(grid, 0.4)
    geo = guidance_distance(model)
    for positions, goals in (([[18.0, 0.75], [22.0, 0.75]], [[38.0, 0.75], [2.0, 0.75]]),  # swap
                             ([[20.0, 0.75], [18.5, 0.75]], [[38.0, 0.75], [36.5, 0.75]])):  # follow
        positions, goals = np.array(positions), np.array(goals)
        window = shared_window(grid, positions, 6.0, 1.0)
        wmodel = CollisionModel(window.grid, 0.4)
        paths = [shortest_path(geo, positions[i], goals[i]) for i in range(2)]
        for i in range(2):
            assert np.allclose(paths[i][0], positions[i]) and np.allclose(paths[i][-1], goals[i])
            assert (np.abs(paths[i][:, 1] - 0.75) <= 0.05 + 1e-9).all()  # down the corridor
        local = local_goals(window, wmodel, paths, goals)
        assert local is not None and wmodel.state_valid(local.reshape(1, 4))[0]
        xmin, xmax = window.grid.extent[:2]
        heading = np.sign(goals[:, 0] - positions[:, 0])
        follow = heading[0] == heading[1]
        ahead = int(np.argmax(positions[:, 0] * heading[0]))
        for i in range(2):
            if follow and i != ahead:
                continue
            edge = xmax if heading[i] > 0 else xmin
            assert -1e-9 <= (edge - local[i, 0]) * heading[i] - 0.2 <= 0.1 + 1e-9  # the farthest lattice node in
        if follow:  # the one behind stops at least a robot short of the one ahead
            assert (local[ahead, 0] - local[1 - ahead, 0]) * heading[0] >= 0.4 - 1e-9


def test_the_shipped_policy_is_the_same_with_the_hook_and_the_hybrid_follows_it_until_its_first_stall():
    """``policy`` is unchanged by the hook (the hybrid with no fallback gives its path step for step),
    and the hybrid's path is the policy's up to the first plan."""
    grid = corridor_map(length=8.0, niche_x=4.0)
    problem = PlanningProblem(grid, np.array([[0.5, 0.75], [7.5, 0.75]]), np.array([[7.5, 0.75], [0.5, 0.75]]))
    policy = make_planner("policy", max_steps=400).solve(problem, 10.0, seed=11)
    none = PolicyFallbackPlanner(max_steps=400, max_fallbacks=0).solve(problem, 10.0, seed=11)
    assert np.array_equal(policy.path, none.path) and none.stats["fallbacks"] == 0
    assert none.stats["policy_steps"] == policy.stats["steps"]
    # the states each rollout's hook saw, step by step (the paths drop standing steps)
    seen = {PolicyPlanner: [], PolicyFallbackPlanner: []}
    for cls in seen:
        class Spy(cls):
            def _override(self, sim, action, _log=seen[cls]):
                _log.append(sim.positions[0].copy())
                return super()._override(sim, action)
        result = Spy(max_steps=400).solve(problem, 10.0, seed=11)
    hybrid = result
    first = int(hybrid.stats["fallback_first_step"])
    assert 0 < first < len(seen[PolicyPlanner])
    assert np.array_equal(seen[PolicyFallbackPlanner][: first + 1], seen[PolicyPlanner][: first + 1])
    assert hybrid.solved, hybrid.message
    independent_check(hybrid.path, problem)


@pytest.mark.skipif(not (SHARED_MAPS / "movingai" / "maze-32-32-2.map").exists(), reason="shared/maps not beside the repository")
def test_the_hybrid_solves_a_maze_swap_through_the_registry():
    from narrowpass.pipelines.evaluate import held_out_problems

    problem = held_out_problems("swap", 1, 1000, str(SHARED_MAPS / "movingai" / "maze-32-32-2.map"), {"cell_size": 0.25})[0]
    result = make_planner("policy+fallback", scaled_limit=True).solve(problem, 10.0, seed=1000)
    assert result.solved, result.message
    independent_check(result.path, problem)


def test_without_sight_the_detector_watches_robots_out_of_view_too():
    far = np.array([[[0.0, 0.0], [20.0, 0.0]]])
    for sight, expected in ((True, False), (False, True)):
        detector = StallDetector(3, 0.05, view_size=6.0, robot_size=0.4, sight=sight)
        flags = [bool(detector.update(far, np.array([[5.0, 4.0]]))[0]) for _ in range(4)]
        assert flags[-1] is expected and not any(flags[:-1])
    with pytest.raises(ConfigError, match="sight"):
        FallbackConfig(sight=1)


# --- the solo watch, the goal snap and the step limit ---------------------------------------------

def test_solo_stall_update_matches_its_definition_on_random_traces():
    rng = np.random.default_rng(3)
    for _ in range(20):
        t, patience, progress = 60, int(rng.integers(1, 6)), 0.05
        distance = np.cumsum(rng.choice([0.0, -0.1, 0.1], size=(t, 2), p=[0.6, 0.2, 0.2]), axis=0) + 5.0
        alone = rng.random((t, 2)) < 0.8
        best, idle = np.full((1, 2), np.inf), np.zeros((1, 2), np.int64)
        ref_best, ref_idle = [np.inf, np.inf], [0, 0]
        for k in range(t):
            best, idle, stuck = solo_stall_update(best, idle, distance[k][None], alone[k][None], progress, patience)
            for i in range(2):
                if alone[k, i] and not distance[k, i] < ref_best[i] - progress:
                    ref_idle[i] += 1
                else:
                    ref_best[i], ref_idle[i] = distance[k, i], 0
            assert stuck[0].tolist() == [n >= patience for n in ref_idle]
    _, _, never = solo_stall_update(np.zeros((1, 2)), np.full((1, 2), 99), np.ones((1, 2)), np.ones((1, 2), bool), 0.05, 0)
    assert not never.any()  # patience 0: no solo watch


def gap_map() -> OccupancyGrid:
    """12 x 4 m, a wall across x < 8 m at y = 1.9-2.1 m with a 0.35 m gap at x = 1.0-1.35 m: the guidance
    robot (0.4 m shrunk by the guidance slack, 0.28 m) passes the gap, the real one goes round the wall's end."""
    res = 0.05
    occ = np.zeros((80, 240), bool)
    y = (np.arange(80) + 0.5) * res
    x = (np.arange(240) + 0.5) * res
    occ[np.ix_((y > 1.9) & (y < 2.1), x < 8.0)] = True
    occ[np.ix_((y > 1.9) & (y < 2.1), (x > 1.0) & (x < 1.35))] = False
    return OccupancyGrid(occ, res, name="gap")


def test_a_robot_alone_that_guidance_sends_to_a_gap_it_cannot_pass_drives_round_on_the_real_field():
    grid = gap_map()
    model = CollisionModel(grid, 0.4)
    start, goal = np.array([1.175, 1.0]), np.array([1.175, 3.0])
    guide, real = guidance_distance(model), real_robot_distance(model)
    assert guide(start, goal)[0] < 2.5 < 12.0 < real(start, goal)[0]  # the premise: only the shrunk robot fits the gap
    path = solo_path(real, start, goal)
    assert path is not None and np.allclose(path[0], start) and np.allclose(path[-1], goal)
    assert not model.footprint_collides(path).any() and path[:, 0].max() > 8.0  # round the wall's end
    assert solo_path(real, start, np.array([11.5, 3.9])) is None  # no node the real robot fits there
    # robot 1 parked on its goal far out of sight; the stopped policy never moves robot 0: the solo watch does
    problem = PlanningProblem(grid, np.array([start, [11.5, 0.5]]), np.array([goal, [11.5, 0.5]]))
    planner = stopped(PolicyFallbackPlanner(max_steps=2000, solo_patience=5, max_fallbacks=20))
    result = planner.solve(problem, 30.0, seed=2)
    assert result.solved, result.message
    independent_check(result.path, problem)
    s = result.stats
    assert s["fallbacks"] == 0 and s["fallback_solo"] == 1 and s["fallback_solo_steps"] > 0
    assert s["policy_steps"] + s["fallback_solo_steps"] == s["steps"]
    alone = stopped(PolicyFallbackPlanner(max_steps=300, solo_patience=0)).solve(problem, 30.0, seed=2)
    assert not alone.solved and alone.stats["fallback_solo"] == 0


def test_goal_snap_goes_one_coordinate_at_a_time_round_a_wall_corner():
    occ = np.zeros((40, 40), bool)
    occ[10, 10] = True  # the cell [1.0, 1.1] x [1.0, 1.1]
    checker = ValidityChecker(CollisionModel(OccupancyGrid(occ, 0.1), 0.4))
    q, q_goal = np.array([0.85, 0.79, 3.0, 3.0]), np.array([0.79, 1.25, 3.0, 3.0])
    assert checker.model.state_valid(np.stack([q, q_goal])).all()
    assert not checker.motion_valid(q[None], q_goal[None])[0]  # the straight sweep clips the corner
    ways = goal_snap(checker, q, q_goal)
    assert ways is not None and np.array_equal(ways[-1], q_goal)
    legs = np.concatenate([q[None], ways])
    assert checker.motion_valid(legs[:-1], legs[1:]).all()
    assert (np.count_nonzero(np.diff(legs, axis=0), axis=1) <= 1).all()  # one coordinate per leg
    assert np.array_equal(goal_snap(checker, q, q + [0.01, 0, 0, 0]), (q + [0.01, 0, 0, 0])[None])  # straight when valid
    occ2 = occ.copy()
    occ2[:, 9:12] = True  # a wall between: no way
    assert goal_snap(ValidityChecker(CollisionModel(OccupancyGrid(occ2, 0.1), 0.4)), q, q + [0.5, 0, 0, 0]) is None


def test_the_step_limit_counts_the_policy_s_steps_not_a_joint_plan_s():
    grid = corridor_map()
    problem = PlanningProblem(grid, np.array([[1.5, 0.75], [4.5, 0.75]]), np.array([[4.5, 0.75], [1.5, 0.75]]))
    result = stopped(PolicyFallbackPlanner(max_steps=15, patience=10)).solve(problem, 10.0, seed=5)
    assert result.solved, result.message
    s = result.stats
    assert s["step_limit"] == 15 and s["steps"] > 15 and s["policy_steps"] <= 15


def test_the_convention_is_one_rule_for_both_robots():
    from narrowpass.world.actions import convention_order

    rng = np.random.default_rng(0)
    for positions in rng.uniform(0, 10, (200, 2, 2)):
        first = int(convention_order(positions)[0])
        assert convention_order(positions[::-1]) == ("01" if first == 1 else "10")  # swapped robots, the same robot first
        d = np.abs(positions[1] - positions[0])
        axis = 0 if d[0] >= d[1] else 1
        assert positions[first, axis] >= positions[1 - first, axis]  # ahead along the axis they are further apart on
    assert convention_order(np.array([[1.0, 5.0], [3.0, 0.0]])) == "01"  # further apart in y: the northern robot
    tie = np.array([[0.0, 0.0], [0.5, -0.5]])  # as far apart in x as in y: x decides, the eastern robot
    assert convention_order(tie) == "10" and convention_order(tie[::-1]) == "01"


def test_with_the_convention_the_robot_behind_yields_whatever_its_number():
    grid = corridor_map()
    yielder = {}
    for convention in (False, True):
        for west in (0, 1):
            starts = np.array([[1.5, 0.75], [4.5, 0.75]])[[west, 1 - west]]
            problem = PlanningProblem(grid, starts, starts[::-1].copy())
            result = stopped(PolicyFallbackPlanner(max_steps=300, patience=10, convention=convention)).solve(
                problem, 10.0, seed=5)
            assert result.solved, result.message
            independent_check(result.path, problem)
            in_niche = (result.path.reshape(-1, 2, 2)[:, :, 1] > 1.0).any(axis=0)
            assert in_niche.sum() == 1
            yielder[convention, west] = "west" if in_niche[west] else "east"
    assert yielder[True, 0] == yielder[True, 1] == "west"  # the rule: the robot behind along x yields
    assert yielder[False, 0] != yielder[False, 1]  # without it, who yields follows the robots' numbers
    with pytest.raises(ConfigError, match="convention"):
        FallbackConfig(convention=1)


def test_the_compiled_decision_gives_the_fallback_and_its_labels_what_the_calls_one_by_one_give() -> None:
    """Through the loop's hook (the local fallback drives the robots and its steps are recorded as
    labels), the compiled decision and the calls one by one give the same path and the same labels."""
    grid = corridor_map(length=8.0, niche_x=4.0)
    problem = PlanningProblem(grid, np.array([[0.5, 0.75], [7.5, 0.75]]), np.array([[7.5, 0.75], [0.5, 0.75]]))
    runs = []
    for fused in (True, False):
        planner = PolicyFallbackPlanner(max_steps=400, patience=10)
        planner.FUSED, planner.driven = fused, DrivenSteps()
        runs.append((planner.solve(problem, 60.0, seed=11), planner.driven))
    (fused, fused_labels), (composed, composed_labels) = runs
    assert fused.stats["fallbacks"] >= 1 and len(fused_labels) > 0
    np.testing.assert_array_equal(fused.path, composed.path)
    shapes = (4, 25, 5, 25)  # channels, view pixels, goal size, actions
    for key, value in fused_labels.arrays(*shapes).items():
        np.testing.assert_array_equal(value, composed_labels.arrays(*shapes)[key])
