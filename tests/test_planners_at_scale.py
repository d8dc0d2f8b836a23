"""Planners at scale: RRT* seeded by RRT-Connect, M* against joint A*, three timings, iteration budgets."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.demos import GenerationSpec, generate, load_dataset
from narrowpass.experts.expert import ExpertConfig
from narrowpass.maps import narrow_passage
from narrowpass.maps.builtin import tiled_narrow_passage
from narrowpass.pipelines.evaluate import held_out_problems
from narrowpass.planning import JointStateSpace, MStar, PlanningProblem, RRTConnect, RRTStar, make_planner
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.lattice import search_lattice
from narrowpass.world.problems import draw_problem, resolve_map

GRID = narrow_passage()


def _problem(spec: str, seed: int) -> PlanningProblem:
    drawn = draw_problem(spec, "swap", seed)
    return PlanningProblem(drawn.grid, drawn.starts, drawn.goals)


def test_tiled_maps_are_copies_of_the_reference_map_and_bad_specs_are_named():
    grid, spec = resolve_map("tiled:3x2")
    assert spec is None and grid.occupied.shape == (2 * GRID.height, 3 * GRID.width)
    np.testing.assert_array_equal(grid.occupied[GRID.height:, 2 * GRID.width:], GRID.occupied)
    assert grid.size_m == pytest.approx((3 * GRID.size_m[0], 2 * GRID.size_m[1]))  # 30 x 14 m
    for bad in ("tiled:3", "tiled:ax2", "tiled:3x-1"):
        with pytest.raises(ConfigError, match="tiled:CxR"):
            resolve_map(bad)
    with pytest.raises(ConfigError, match="columns"):
        tiled_narrow_passage(0, 2)


def test_rrtstar_starts_from_rrtconnect_and_never_ends_above_it():
    """The first phase is RRT-Connect's search with the same samples: the same first path, at most
    its smoothed cost at the end; the classic RRT* (first_phase='none') is another search."""
    for p in held_out_problems("swap", 3):
        connect = RRTConnect(max_iterations=20_000).solve(p, 60.0, seed=5)
        star = RRTStar(max_iterations=connect.iterations + 3_000).solve(p, 60.0, seed=5)
        assert connect.solved and star.solved
        assert star.stats["first_phase_iterations"] == connect.iterations
        assert star.cost_history[1][1] == pytest.approx(connect.cost)  # its smoothed first path is RRT-Connect's
        assert star.cost <= connect.cost + 1e-9
        assert star.time_to_first_solution <= star.cost_history[1][0] <= star.planning_time
        assert all(b[1] < a[1] for a, b in zip(star.cost_history, star.cost_history[1:]))
        assert CollisionModel(p.grid, 0.4).path_valid(star.path)
    classic = RRTStar(max_iterations=3_000, first_phase="none").solve(held_out_problems("swap", 1)[0], 60.0, seed=5)
    assert "first_phase_iterations" not in classic.stats
    with pytest.raises(ConfigError, match="first_phase"):
        RRTStar(first_phase="bidirectional")


def test_rrtstar_finds_the_far_corridor_of_a_large_map_as_rrtconnect_does():
    p = _problem("tiled:3x3", 2)
    connect = RRTConnect(max_iterations=50_000).solve(p, 60.0, seed=0)
    star = RRTStar(max_iterations=connect.iterations + 2_000).solve(p, 60.0, seed=0)
    classic = RRTStar(max_iterations=connect.iterations + 2_000, first_phase="none").solve(p, 60.0, seed=0)
    assert connect.solved and star.solved and star.cost <= connect.cost
    assert not classic.solved  # the same iterations from the start alone do not reach the goal


@pytest.mark.parametrize("spec,seeds", [("narrow_passage", range(4)), ("tiled:2x1", range(3))])
def test_mstar_is_optimal_on_the_lattice_like_joint_astar(spec, seeds):
    for seed in seeds:
        p = _problem(spec, seed)
        astar = make_planner("astar").solve(p, 120.0, seed=0)
        mstar = make_planner("mstar").solve(p, 120.0, seed=0)
        assert astar.solved and mstar.solved, (spec, seed, astar.message, mstar.message)
        assert mstar.cost == pytest.approx(astar.cost, abs=1e-9), (spec, seed)
        assert mstar.stats["generated"] < astar.stats["generated"]
        assert CollisionModel(p.grid, 0.4).path_valid(mstar.path)
        assert np.allclose(mstar.path[0], p.q_start) and np.allclose(mstar.path[-1], p.q_goal)


def test_mstar_couples_nothing_where_the_robots_never_meet():
    """Both robots cross the open left part of the map, far apart: each follows its own shortest
    path, one successor per expansion, and the cost is the sum of the two single-robot optima."""
    p = PlanningProblem(GRID, np.array([[0.5, 0.5], [0.5, 6.5]]), np.array([[2.0, 2.5], [2.0, 4.5]]))
    r = MStar().solve(p, 30.0, seed=0)
    assert r.solved and r.stats["coupled"] == 0 and r.stats["generated"] == r.stats["expanded"] + 1
    lattice = search_lattice(CollisionModel(GRID, 0.4), 0.25)
    from narrowpass.planning.astar import RobotGraph

    alone = sum(RobotGraph(lattice, p.starts[i], p.goals[i]).heuristic[lattice.num_nodes] for i in range(2))
    assert r.cost == pytest.approx(alone)


def test_mstar_couples_where_the_robots_meet_in_the_corridor():
    p = held_out_problems("swap", 1)[0]
    r = MStar().solve(p, 60.0, seed=0)
    assert r.solved and r.stats["coupled"] > 0


def test_three_timings_add_up_and_the_map_preparation_is_paid_once():
    from narrowpass.world import lattice

    grid = tiled_narrow_passage(1, 2)  # a map no other test prepared
    p = PlanningProblem(grid, np.array([[1.0, 1.0], [9.0, 13.0]]), np.array([[9.0, 1.0], [1.0, 13.0]]))
    held = list(lattice._LATTICES.values())  # held, so that no id below is reused by a new lattice
    before = {id(v) for v in held}
    first = make_planner("astar").solve(p, 30.0, seed=0)
    built = {id(v) for v in lattice._LATTICES.values()} - before
    second = make_planner("astar").solve(p, 30.0, seed=0)
    assert first.solved and second.solved and first.cost == second.cost
    # the lattice is built once per map (by structure, not by timing: CI machines differ in speed)
    assert len(built) == 1 and {id(v) for v in lattice._LATTICES.values()} - before == built
    assert first.preparation_time > 0 and second.preparation_time >= 0
    for name in ("rrtconnect", "rrtstar"):
        r = make_planner(name).solve(p, 0.5, seed=0)
        assert 0 < r.time_to_first_solution <= r.planning_time and r.preparation_time >= 0


def test_plan_prints_the_three_timings(capsys):
    from narrowpass.cli import main

    assert main(["plan", "--planner", "rrtconnect", "--map", "tiled:2x1", "--scenario", "swap", "--time", "2"]) == 0
    out = capsys.readouterr().out
    assert "first solution" in out and "whole solve()" in out and "(smoothing included)" in out
    assert "map preparation" in out


def test_policy_steps_option_limits_the_policy_and_is_refused_for_search_planners(capsys):
    from narrowpass.cli import main

    assert main(["plan", "--planner", "policy", "--policy-steps", "20"]) == 3
    assert "iterations 20" in capsys.readouterr().out
    assert main(["plan", "--planner", "rrtconnect", "--policy-steps", "20"]) == 1
    assert "--policy-steps" in capsys.readouterr().err


def test_iteration_budgets_are_checked():
    for cls in (RRTConnect, RRTStar):
        with pytest.raises(ConfigError, match="max_iterations"):
            cls(max_iterations=0)
    with pytest.raises(ConfigError, match="iterations"):
        ExpertConfig(planner="astar", iterations=100)
    with pytest.raises(ConfigError, match="iterations"):
        ExpertConfig(iterations=-3)
    p = held_out_problems("swap", 1)[0]
    r = RRTConnect(max_iterations=3).solve(p, 30.0, seed=0)
    assert not r.solved and r.iterations == 3 and "3 iterations" in r.message


_LOADER = "import time\nt = time.time() + {seconds}\nwhile time.time() < t:\n    pass\n"


def test_demos_on_an_iteration_budget_are_the_same_on_any_worker_count_and_load(tmp_path):
    """RRT* is anytime: on a time budget its candidates depend on how fast the machine runs. On an
    iteration budget the dataset is the same with one worker, two workers, and two workers while
    two other processes keep the cores busy."""
    expert = ExpertConfig(candidates=2, planner="rrtstar", iterations=1_500, smoothing_rounds=5).to_dict()
    spec = GenerationSpec(n=4, chunk_size=1, seed=11, expert=expert)
    a = generate(spec, tmp_path / "a.h5", workers=1, progress=False)
    b = generate(spec, tmp_path / "b.h5", workers=2, progress=False)
    loaders = [subprocess.Popen([sys.executable, "-c", _LOADER.format(seconds=120)]) for _ in range(2)]
    try:
        c = generate(spec, tmp_path / "c.h5", workers=2, progress=False)
    finally:
        for proc in loaders:
            proc.kill()
    assert len(a) == 4
    for other in (b, c, load_dataset(tmp_path / "c.h5")):
        assert len(other) == len(a) and other.skipped == a.skipped
        for x, y in zip(a.episodes, other.episodes):
            np.testing.assert_array_equal(x.positions, y.positions)
            np.testing.assert_array_equal(x.candidate_costs, y.candidate_costs)
            assert x.cost == y.cost and x.chosen == y.chosen
    assert load_dataset(tmp_path / "a.h5").expert["iterations"] == 1_500


def test_cost_of_subdivided_seed_chain_is_the_path_cost():
    from narrowpass.planning.simplify import subdivide

    path = np.array([[0.0, 0, 5, 5], [3.0, 4, 5, 5], [3.0, 4, 1, 2]])
    chain = subdivide(path, 0.5)
    assert np.all(np.linalg.norm(np.diff(chain, axis=0), axis=1) <= 0.5 + 1e-12)
    assert JointStateSpace.path_cost(chain) == pytest.approx(JointStateSpace.path_cost(path))
    np.testing.assert_array_equal(chain[[0, -1]], path[[0, -1]])


def test_prioritized_says_when_its_budget_ran_out_rather_than_that_no_path_exists():
    p = _problem("tiled:3x3", 1)
    short = make_planner("prioritized").solve(p, 0.001, seed=0)
    assert not short.solved and "time budget ran out" in short.message and "found no path" not in short.message


def test_a_passage_that_the_lattice_misses_is_named_as_such():
    """A 0.45 m corridor whose centre line (y = 3.6 m) lies between the 0.25 m lattice's rows:
    robot 0 crosses it by its straight start-goal edge, robot 1 has only the lattice, and the
    lattice planners say that the lattice does not resolve its passage; a sampling planner finds
    the way."""
    grid = narrow_passage(corridor_width=0.45, passage_y=3.6)
    p = PlanningProblem(grid, np.array([[1.0, 3.6], [9.0, 1.0]]), np.array([[9.0, 3.6], [1.0, 1.0]]))
    for name in ("astar", "mstar"):
        r = make_planner(name).solve(p, 10.0, seed=0)
        assert not r.solved and "robot 1's goal is not reachable from its start on the 0.25 m lattice" in r.message
        assert r.planning_time < 1.0  # no search was started
    assert make_planner("rrtconnect").solve(p, 10.0, seed=0).solved
