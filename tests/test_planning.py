"""Planners: success rates, dense re-validation, anytime behaviour, optimality, statuses, smoothing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from narrowpass.core.errors import ConfigError
from narrowpass.maps import OccupancyGrid, narrow_passage
from narrowpass.planning import (
    PathSimplifier,
    PlannerStatus,
    PlanningProblem,
    RRTConnect,
    RRTStar,
    ValidityChecker,
    make_planner,
    time_parameterize,
)
from narrowpass.planning.astar import JointAStar, RobotGraph
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.lattice import SearchLattice
from narrowpass.world.scenarios import narrow_passage_scenario, sample_problem

GRID = narrow_passage()
MODEL = CollisionModel(GRID, 0.4)
OUR_PLANNERS = ["rrt", "rrtconnect", "rrtstar", "astar", "prioritized"]


def swap_problem(seed: int, scenario: str = "swap") -> PlanningProblem:
    starts, goals = sample_problem(MODEL, narrow_passage_scenario(scenario), np.random.default_rng(seed))
    return PlanningProblem(GRID, starts, goals)


def densely_valid(model: CollisionModel, path: np.ndarray, spacing: float) -> bool:
    """Independent dense re-check: footprints and robot overlap at points ``spacing`` apart (per axis)."""
    for a, b in zip(path[:-1], path[1:]):
        n = max(2, int(np.ceil(np.abs(b - a).max() / spacing)) + 1)
        q = a + np.linspace(0, 1, n)[:, None] * (b - a)
        if model.footprint_collides(q[:, :2]).any() or model.footprint_collides(q[:, 2:]).any():
            return False
        if model.h2h_collision(q[:, :2], q[:, 2:]).any():
            return False
    return True


def check_solution(problem: PlanningProblem, result) -> None:
    assert result.status is PlannerStatus.EXACT, result.message
    path = result.path
    np.testing.assert_allclose(path[0], problem.q_start)
    np.testing.assert_allclose(path[-1], problem.q_goal)
    assert MODEL.path_valid(path)
    assert densely_valid(MODEL, path, GRID.resolution / 20)
    assert result.cost == pytest.approx(
        float(np.sum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1) + np.linalg.norm(np.diff(path[:, 2:], axis=0), axis=1)))
    )


@pytest.mark.parametrize(("name", "seeds", "budget", "min_rate"),
                         [("rrtconnect", 12, 5.0, 1.0), ("rrt", 6, 5.0, 5 / 6), ("prioritized", 4, 10.0, 1.0)])
def test_success_rate_within_budget(name, seeds, budget, min_rate):
    planner = make_planner(name)
    solved = 0
    for seed in range(seeds):
        problem = swap_problem(100 + seed, "swap" if seed % 3 else "follow")
        result = planner.solve(problem, budget, seed)
        if result.solved:
            check_solution(problem, result)
            solved += 1
    assert solved / seeds >= min_rate


def test_rrtstar_cost_never_increases_and_improves():
    problem = swap_problem(7)
    result = RRTStar(max_iterations=40_000).solve(problem, 120.0, seed=3)  # iteration-bound: machine-independent
    assert result.iterations == 40_000
    check_solution(problem, result)
    times, costs = zip(*result.cost_history)
    assert list(times) == sorted(times)
    assert all(c1 <= c0 + 1e-9 for c0, c1 in zip(costs, costs[1:]))
    assert result.cost_at(result.cost_history[0][0]) >= result.cost_at(1e9) == pytest.approx(result.cost)
    assert len(costs) >= 2  # it kept improving after the first solution


def test_same_seed_same_path():
    problem = swap_problem(3)
    a = RRTConnect().solve(problem, 5.0, seed=11)
    b = RRTConnect().solve(problem, 5.0, seed=11)
    np.testing.assert_array_equal(a.path, b.path)
    c = RRTStar(max_iterations=5000).solve(problem, 60.0, seed=2)
    d = RRTStar(max_iterations=5000).solve(problem, 60.0, seed=2)
    np.testing.assert_array_equal(c.path, d.path)
    assert [x[1] for x in c.cost_history] == [x[1] for x in d.cost_history]


def never_searching(planner, monkeypatch):
    """``planner`` with its search (``_solve``, what spends the budget) replaced by a failure: a
    query refused up front must never reach it. Wall-clock times: ``benchmarks/planners.py --refusals``."""
    def search(*args, **kwargs):
        pytest.fail(f"{planner.name} started searching a query that should be refused up front")

    monkeypatch.setattr(planner, "_solve", search)
    return planner


@pytest.mark.parametrize("name", OUR_PLANNERS)
def test_invalid_start_and_goal_reported_immediately(name, monkeypatch):
    planner = never_searching(make_planner(name), monkeypatch)
    ok = swap_problem(0)
    bad_start = PlanningProblem(GRID, np.array([[3.0, 1.0], ok.starts[1]]), ok.goals)
    r = planner.solve(bad_start, 5.0, 0)
    assert r.status is PlannerStatus.INVALID_START and "start" in r.message
    assert r.iterations == 0 and r.path is None and r.cost_history == []
    bad_goal = PlanningProblem(GRID, ok.starts, np.array([ok.goals[0], [5.0, 1.0]]))
    r = planner.solve(bad_goal, 5.0, 0)
    assert r.status is PlannerStatus.INVALID_GOAL and "goal" in r.message
    assert r.iterations == 0 and r.path is None and r.cost_history == []


@pytest.mark.parametrize("name", OUR_PLANNERS)
def test_closed_corridor_is_unreachable_without_spending_the_budget(name, monkeypatch):
    closed = narrow_passage(corridor_width=0.6)
    occ = closed.occupied.copy()
    occ[:, 45] = True  # close the left corridor
    grid = OccupancyGrid(occ, closed.resolution, closed.origin, name="closed")
    ok = swap_problem(0)
    r = never_searching(make_planner(name), monkeypatch).solve(PlanningProblem(grid, ok.starts, ok.goals), 5.0, 0)
    assert r.status is PlannerStatus.FAILED and "cannot reach its goal" in r.message
    assert r.iterations == 0 and r.path is None
    # and the same query with the corridor open is searched (the stand-in search is reached)
    with pytest.raises(pytest.fail.Exception, match="started searching"):
        never_searching(make_planner(name), monkeypatch).solve(PlanningProblem(closed, ok.starts, ok.goals), 5.0, 0)


def tiny_problem() -> PlanningProblem:
    # 2.0 m x 1.2 m, a wall across the middle with a one-robot gap: the robots must take turns.
    occ = np.zeros((6, 10), dtype=bool)
    occ[:, 5] = True
    occ[2:4, 5] = False
    grid = OccupancyGrid(occ, 0.2, name="tiny")
    return PlanningProblem(grid, np.array([[0.3, 0.6], [1.7, 0.6]]), np.array([[1.7, 0.6], [0.3, 0.6]]), robot_size=0.3)


def test_joint_astar_is_optimal_against_brute_force_dijkstra():
    problem = tiny_problem()
    model = CollisionModel(problem.grid, problem.robot_size)
    resolution = 0.2
    result = JointAStar(resolution).solve(problem, 30.0, 0)
    assert result.solved, result.message
    # Brute force: every joint state, every joint move, every validity check, then Dijkstra.
    lattice = SearchLattice(model, resolution)
    graphs = [RobotGraph(lattice, problem.starts[i], problem.goals[i]) for i in range(2)]
    m = lattice.num_nodes + 2
    checker = ValidityChecker(model)
    rows, cols, weights = [], [], []
    for a in range(m):
        na, la = graphs[0].moves(a)
        for b in range(m):
            nb, lb = graphs[1].moves(b)
            A, B = np.meshgrid(np.arange(len(na)), np.arange(len(nb)), indexing="ij")
            A, B = A.ravel()[1:], B.ravel()[1:]
            q0 = np.concatenate([graphs[0].positions[a], graphs[1].positions[b]])
            q1 = np.concatenate([graphs[0].positions[na[A]], graphs[1].positions[nb[B]]], axis=1)
            ok = checker.state_valid(q0)[0] & checker.motion_valid(np.broadcast_to(q0, q1.shape), q1)
            rows += [a * m + b] * int(ok.sum())
            cols += (na[A] * m + nb[B])[ok].tolist()
            weights += (la[A] + lb[B])[ok].tolist()
    graph = csr_matrix((weights, (rows, cols)), shape=(m * m, m * m))
    dist = dijkstra(graph, indices=graphs[0].start_id * m + graphs[1].start_id)
    optimum = dist[graphs[0].goal_id * m + graphs[1].goal_id]
    assert np.isfinite(optimum)
    assert result.cost == pytest.approx(optimum, abs=1e-9)


def test_prioritized_solves_the_tiny_turn_taking_problem():
    problem = tiny_problem()
    r = make_planner("prioritized", resolution=0.1).solve(problem, 10.0, 0)
    assert r.solved, r.message
    assert CollisionModel(problem.grid, problem.robot_size).path_valid(r.path)


def test_time_parameterization_respects_the_velocity_limit():
    problem = swap_problem(4)
    path = RRTConnect().solve(problem, 5.0, 0).path
    steps = time_parameterize(path, 0.1)
    assert np.abs(np.diff(steps, axis=0)).max() <= 0.1 + 1e-12
    np.testing.assert_array_equal(steps[0], path[0])
    np.testing.assert_array_equal(steps[-1], path[-1])
    assert MODEL.path_valid(steps)
    with pytest.raises(ConfigError, match="step_length"):
        time_parameterize(path, 0.0)


def test_shortcut_keeps_validity_and_never_lengthens():
    problem = swap_problem(5)
    raw = RRTConnect(simplify=False).solve(problem, 5.0, 0)
    checker = ValidityChecker(MODEL)
    short = PathSimplifier(checker).shortcut(raw.path, np.random.default_rng(0))
    assert MODEL.path_valid(short) and densely_valid(MODEL, short, GRID.resolution / 20)
    from narrowpass.planning import JointStateSpace

    assert JointStateSpace.path_cost(short) <= JointStateSpace.path_cost(raw.path) + 1e-9
    np.testing.assert_array_equal(short[[0, -1]], raw.path[[0, -1]])


def test_unknown_planner_and_bad_budget():
    with pytest.raises(ConfigError, match="planner"):
        make_planner("dijkstra9")
    with pytest.raises(ConfigError, match="time_budget"):
        RRTConnect().solve(swap_problem(0), time_budget=0)
    with pytest.raises(ConfigError, match="starts"):
        PlanningProblem(GRID, np.zeros(3), np.zeros((2, 2)))


def test_no_kernel_is_compiled_twice_so_none_compiles_inside_a_timed_query():
    """Numba compiles one version per argument type; read-only arrays (frozen problems,
    broadcast views) are a different type. Every planner must reuse the version its
    ``prepare()`` compiled before the clock started, or a cold cache eats the time budget."""
    from narrowpass.planning.rrt import _rrtconnect_chunk
    from narrowpass.planning.rrt_star import _rrtstar_chunk
    from narrowpass.world.geometry import _joint_motion_valid_kernel, _relative_sweep_collides_kernel, _sweep_collides_kernel

    problem = swap_problem(1)
    for name in OUR_PLANNERS:
        make_planner(name).solve(problem, 1.0, 0)
    for kernel in (_joint_motion_valid_kernel, _sweep_collides_kernel, _relative_sweep_collides_kernel,
                   _rrtconnect_chunk, _rrtstar_chunk):
        assert len(kernel.signatures) == 1, (kernel.__name__, kernel.signatures)
