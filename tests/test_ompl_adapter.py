"""OMPLPlanner: OMPL 2.0 planners on our joint space, checker and result pipeline."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.maps import narrow_passage
from narrowpass.planning import PlannerStatus, PlanningProblem
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.scenarios import narrow_passage_scenario, sample_problem

GRID = narrow_passage()
MODEL = CollisionModel(GRID, 0.4)


@pytest.fixture(scope="module")
def planner_cls():
    pytest.importorskip("ompl")
    from narrowpass.planning.ompl_adapter import OMPLPlanner

    return OMPLPlanner


def swap_problem(seed: int) -> PlanningProblem:
    starts, goals = sample_problem(MODEL, narrow_passage_scenario("swap"), np.random.default_rng(seed))
    return PlanningProblem(GRID, starts, goals)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rrtconnect_solves_swap_with_exact_valid_paths(planner_cls, seed):
    problem = swap_problem(seed)
    r = planner_cls("RRTConnect").solve(problem, time_budget=10.0, seed=seed)
    assert r.status is PlannerStatus.EXACT, r.message
    assert r.planner == "ompl-rrtconnect"
    assert r.time_to_first_solution <= r.planning_time
    assert MODEL.path_valid(r.path)
    np.testing.assert_array_equal(r.path[0], problem.q_start)
    np.testing.assert_array_equal(r.path[-1], problem.q_goal)
    assert r.cost == pytest.approx(sum(np.linalg.norm(np.diff(r.path[:, k:k + 2], axis=0), axis=1).sum()
                                       for k in (0, 2)))


def test_same_seed_same_path(planner_cls):
    problem = swap_problem(3)
    a, b = (planner_cls("RRTConnect", simplify=False).solve(problem, 5.0, seed=7) for _ in range(2))
    assert a.solved and b.solved
    np.testing.assert_array_equal(a.path, b.path)


def test_rrtstar_cost_history_is_non_increasing(planner_cls):
    r = planner_cls("RRTstar").solve(swap_problem(1), time_budget=2.0, seed=1)
    assert r.status is PlannerStatus.EXACT, r.message
    assert MODEL.path_valid(r.path)
    times, costs = np.array(r.cost_history).T
    assert len(costs) >= 2 and np.all(np.diff(times) > 0) and np.all(np.diff(costs) <= 0)
    assert r.time_to_first_solution == times[0] and times[-1] <= r.planning_time
    assert r.cost == pytest.approx(costs[-1]) and r.cost == pytest.approx(r.cost_at(r.planning_time))


@pytest.mark.parametrize("algorithm", ["RRT", "InformedRRTstar", "BITstar", "PRMstar"])
def test_other_algorithms_return_valid_paths(planner_cls, algorithm):
    problem = swap_problem(1)
    r = planner_cls(algorithm).solve(problem, time_budget=2.0, seed=1)
    assert r.planner == f"ompl-{algorithm.lower()}"
    assert r.status is PlannerStatus.EXACT, r.message
    assert MODEL.path_valid(r.path) and r.iterations > 0
    if algorithm != "RRT":
        assert r.cost_history and r.time_to_first_solution == r.cost_history[0][0]


def test_invalid_start_is_rejected_immediately(planner_cls, monkeypatch):
    good = swap_problem(0)
    starts = good.starts.copy()
    starts[0] = (3.0, 1.0)  # inside the wall
    planner = planner_cls("RRTConnect")

    def search(*args, **kwargs):  # OMPL's search: what spends the budget (timed in benchmarks/planners.py --refusals)
        pytest.fail("OMPL was started on a query that should be refused up front")

    monkeypatch.setattr(planner, "_solve", search)
    r = planner.solve(PlanningProblem(GRID, starts, good.goals), time_budget=5.0)
    assert r.status is PlannerStatus.INVALID_START and r.path is None and "start" in r.message
    assert r.iterations == 0 and r.cost_history == []


def test_bad_configuration_raises_config_error(planner_cls):
    with pytest.raises(ConfigError, match="RRTConnect") as e:
        planner_cls("AStar")
    assert e.value.field == "algorithm"
    with pytest.raises(ConfigError):
        planner_cls("PRMstar", range=1.0)  # PRM* has no range
    with pytest.raises(ConfigError):
        planner_cls("RRT", no_such_setting=1)
    assert planner_cls("RRT", range=0.5, goal_bias=0.1).solve(swap_problem(0), 5.0).solved


def test_discrete_motion_checks_never_leak_invalid_paths(planner_cls):
    """OMPL's own discrete checks (half a cell) may accept a motion our exact check rejects: the
    base class must then discard the path. Count how often that happens (no number asserted)."""
    discarded = 0
    for seed in range(4):
        r = planner_cls("RRTConnect", exact_motion=False, simplify=False).solve(swap_problem(seed), 5.0, seed=seed)
        if r.path is None:
            assert r.status is PlannerStatus.FAILED and r.message
            discarded += "re-validation" in r.message
        else:
            assert r.status in (PlannerStatus.EXACT, PlannerStatus.APPROXIMATE)
            assert MODEL.path_valid(r.path)
    print(f"OMPL discrete-checked RRTConnect paths discarded by the exact re-check: {discarded}/4")


def test_module_imports_without_ompl():
    code = (
        "import sys; sys.modules['ompl'] = None\n"
        "import narrowpass.planning.ompl_adapter as m\n"
        "try:\n    m.OMPLPlanner()\nexcept ImportError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "pip install 'narrowpass[ompl]'" in out.stdout
