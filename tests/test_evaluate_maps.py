"""Many maps in one evaluation (``narrowpass.pipelines.map_suite``, ``narrowpass evaluate --map generated
--map-seeds A:B`` / ``--map real[:DIR]``): the seed rule, resume, the table's arithmetic, a real folder's
discovery and its random fallback, and the refusals in the options' terms."""

from __future__ import annotations

import math
from dataclasses import asdict, replace

import numpy as np
import pytest

import narrowpass.pipelines.map_suite as map_suite
from narrowpass.cli import main
from narrowpass.core.errors import ConfigError, Interrupted, InvalidStateError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.maps.io import save_ros_map
from narrowpass.pipelines.evaluate import EvaluationConfig, QueryResult
from narrowpass.pipelines.map_suite import (
    CROSSINGS,
    MapRows,
    MapSuiteConfig,
    draw_map_queries,
    evaluate_maps,
    format_suite,
    suite_totals,
)
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.problems import resolve_map
from narrowpass.world.scenarios import CrossingScenario, sample_problem

FAST = EvaluationConfig(methods="rrtconnect", first_seed=1_000, time_budget=1.0)
WALL_CLOCK = ("seconds", "time_to_first_solution", "cost_history", "seconds_per_step")

# at 0.5 m per cell: two 2 m x 2 m rooms joined by a 2 m corridor one cell (0.5 m) wide: a crossing
CORRIDOR = """type octile
height 6
width 14
map
@@@@@@@@@@@@@@
@....@@@@....@
@............@
@....@@@@....@
@....@@@@....@
@@@@@@@@@@@@@@
"""


def generated(seeds: range, queries: int = 2, evaluation: EvaluationConfig = FAST) -> MapSuiteConfig:
    return MapSuiteConfig(maps="generated", map_seeds=seeds, queries_per_map=queries, evaluation=evaluation)


@pytest.fixture
def real_folder(tmp_path):
    """A folder of two maps: a MovingAI corridor map (in a sub-folder) that holds a crossing, and a ROS
    map of one open 3 m x 3 m room, which holds none; and a file that is no map."""
    (tmp_path / "grids").mkdir()
    (tmp_path / "grids" / "corridor.map").write_text(CORRIDOR)
    occupied = np.ones((70, 70), dtype=bool)
    occupied[5:65, 5:65] = False  # 0.05 m cells: 3 m of free floor, no single-lane place
    save_ros_map(OccupancyGrid(occupied, 0.05, name="room"), tmp_path / "room.yaml")
    (tmp_path / "README.md").write_text("not a map")
    return tmp_path


def without_clock(blocks: list[MapRows]) -> list[tuple]:
    return [(b.map, b.kind, b.method, [{k: v for k, v in asdict(r).items() if k not in WALL_CLOCK} for r in b.rows])
            for b in blocks]


def test_seed_rule_gives_every_query_of_a_run_its_own_seed_and_alternates_crossings():
    config = generated(range(1_000_100, 1_000_105), queries=3)
    maps = config.suite_maps()
    seeds = [m.first_seed + i for m in maps for i in range(3)]
    assert seeds == list(range(1_000, 1_015))  # first_seed + k K + i: disjoint, in order
    assert [m.source for m in maps] == [f"generated:walls:{s}" for s in range(1_000_100, 1_000_105)]
    assert [(m.label, m.source) for m in MapSuiteConfig(maps="generated:puzzle", map_seeds=range(7, 9)).suite_maps()] == \
        [("puzzle:7", "generated:puzzle:7"), ("puzzle:8", "generated:puzzle:8")]
    k, queries = draw_map_queries((1, maps[1], 3))
    assert k == 1 and queries.kind == "crossing"
    grid, _ = resolve_map(maps[1].source)
    model = CollisionModel(grid, 0.4)
    for i, p in enumerate(queries.problems):  # the same draw, recomputed from the rule
        starts, goals = sample_problem(model, CrossingScenario(CROSSINGS[i % 2]), np.random.default_rng(1_003 + i))
        np.testing.assert_array_equal(p.starts, starts)
        np.testing.assert_array_equal(p.goals, goals)
        # swap: robot 1 starts near robot 0's goal; follow: near robot 0's start (partner_radius 1.5 m, a box)
        partner = p.goals[0] if i % 2 == 0 else p.starts[0]
        assert np.abs(p.starts[1] - partner).max() <= 1.5
    # a default count per kind, and the last query seed must still be a seed
    assert MapSuiteConfig(maps="generated", map_seeds=range(3), evaluation=FAST).queries == 2
    with pytest.raises(ConfigError, match="first_seed"):
        generated(range(3), evaluation=EvaluationConfig(methods="rrtconnect", first_seed=2**63 - 3))


def test_a_stopped_run_resumes_to_the_same_table(tmp_path, monkeypatch):
    config = generated(range(1_000_100, 1_000_103))
    whole = evaluate_maps(config, out=tmp_path / "whole", progress=False)
    calls = []
    answer = map_suite.answer_query

    def stopping(job):
        calls.append(job.index)
        if len(calls) == 3:  # the first map's two queries are in, its rows saved; stop inside the second map
            raise KeyboardInterrupt
        return answer(job)

    monkeypatch.setattr(map_suite, "answer_query", stopping)
    with pytest.raises(Interrupted, match="1 of 3 map x method blocks are saved"):
        evaluate_maps(config, out=tmp_path / "stopped", progress=False)
    assert sorted(p.name for p in (tmp_path / "stopped").iterdir()) == ["walls_1000100.rrtconnect.json"]
    calls.clear()
    monkeypatch.setattr(map_suite, "answer_query", lambda job: calls.append(job.index) or answer(job))
    resumed = evaluate_maps(config, out=tmp_path / "stopped", progress=False)
    assert sorted(calls) == [2, 3, 4, 5]  # the saved map is read, not answered again
    assert without_clock(resumed) == without_clock(whole)
    # the table from the saved rows alone is the one printed at the end of the resumed run
    again = evaluate_maps(config, out=tmp_path / "stopped", progress=False)
    assert format_suite(again) == format_suite(resumed) == (tmp_path / "stopped" / "table.md").read_text().strip()
    # rows saved under other settings are refused, not mixed in
    with pytest.raises(ConfigError, match="time_budget: 1.0 there, 2.0 now"):
        evaluate_maps(generated(range(1_000_100, 1_000_103), evaluation=EvaluationConfig(
            methods="rrtconnect", first_seed=1_000, time_budget=2.0)), out=tmp_path / "stopped", progress=False)


def row(success: bool, ratio: float, seconds: float, instance: int = 0) -> QueryResult:
    length = 10.0 * ratio if success else math.inf
    return QueryResult("m", instance, success, 0, length, ratio if success else math.inf, 1.0, seconds, 0.0, [])


def test_per_map_rows_and_the_total_pool_every_query():
    a = MapRows("a", "crossing", "m", [row(True, 1.0, 0.1), row(True, 1.2, 0.3), row(False, 0, 5.0), row(True, 1.6, 0.2)])
    b = MapRows("b", "random", "m", [row(False, 0, 4.0), row(True, 2.0, 0.5), row(False, 0, 6.0), row(False, 0, 7.0)])
    other = MapRows("a", "crossing", "n", [row(True, 1.1, 0.01)] * 4)
    [total, total_n] = suite_totals([a, other, b])
    assert (total["method"], total["queries"], total["maps"], total["crossing_maps"], total["random_maps"]) == \
        ("m", 8, 2, 1, 1)
    assert total["success_rate"] == 4 / 8
    assert total["relative_length"] == pytest.approx(1.4)  # median of the solved: 1.0, 1.2, 1.6, 2.0
    assert total["seconds"] == pytest.approx(2.25)  # median of every query: 0.1 0.2 0.3 0.5 | 4 5 6 7
    assert total_n["queries"] == 4 and total_n["success_rate"] == 1.0
    lines = format_suite([a, other, b]).splitlines()
    assert lines[2] == "| a | crossing | m | 3/4 (75.0 %) | 1.200 | 0.2500 |"
    assert lines[4] == "| b | random | m | 1/4 (25.0 %) | 2.000 | 5.0000 |"
    assert lines[5] == "| **total, 2 maps** | 1 crossing, 1 random | **m** | 4/8 (50.0 %) | 1.400 | 2.2500 |"
    assert lines[6].startswith("| **total, 1 map** | 1 crossing, 0 random | **n** | 4/4 (100.0 %) | 1.100 |")
    unsolved = MapRows("c", "crossing", "m", [row(False, 0, 1.0)])
    assert format_suite([unsolved]).splitlines()[2] == "| c | crossing | m | 0/1 (0.0 %) | – | 1.0000 |"


def test_a_real_folder_is_every_map_file_in_it_and_a_map_without_a_crossing_says_random(real_folder, tmp_path):
    config = MapSuiteConfig(maps=f"real:{real_folder}", queries_per_map=2, evaluation=FAST)
    maps = config.suite_maps()
    assert [(m.label, m.cell_size) for m in maps] == [("grids/corridor", 0.5), ("room", None)]
    assert [m.first_seed for m in maps] == [1_000, 1_002]
    blocks = evaluate_maps(config, out=tmp_path / "rows", progress=False)
    assert [(b.map, b.kind, len(b.rows)) for b in blocks] == [("grids/corridor", "crossing", 2), ("room", "random", 2)]
    assert all(r.success for b in blocks for r in b.rows)
    table = format_suite(blocks)
    assert "| room | random | rrtconnect |" in table and "1 crossing, 1 random" in table
    # a MovingAI map named in CELL_SIZES keeps its own scale; the run's cell size is every other's
    (real_folder / "grids" / "maze-32-32-2.map").write_text(CORRIDOR)
    scaled = MapSuiteConfig(maps=f"real:{real_folder}", cell_size=0.6, evaluation=FAST).suite_maps()
    assert [(m.label, m.cell_size) for m in scaled] == [("grids/corridor", 0.6), ("grids/maze-32-32-2", 0.25),
                                                        ("room", None)]
    assert MapSuiteConfig(maps=f"real:{real_folder}", evaluation=FAST).queries == 40
    # a map the robots fit nowhere on is refused by name, not evaluated on random queries
    (tmp_path / "cell").mkdir()
    (tmp_path / "cell" / "cell.map").write_text("type octile\nheight 3\nwidth 3\nmap\n@@@\n@.@\n@@@\n")
    [cell] = MapSuiteConfig(maps=f"real:{tmp_path / 'cell'}", evaluation=FAST).suite_maps()
    with pytest.raises(InvalidStateError, match="fit nowhere on map 'cell'"):
        draw_map_queries((0, replace(cell, cell_size=0.3), 2))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no MovingAI .map or ROS map_server .yaml file"):
        MapSuiteConfig(maps=f"real:{tmp_path / 'empty'}", evaluation=FAST).suite_maps()


@pytest.mark.parametrize(("argv", "message"), [
    (["--map-seeds", "5:3"], "--map-seeds: 5:3 holds no map: the range is half-open"),
    (["--map-seeds", "5:5"], "--map-seeds: 5:5 holds no map"),
    (["--map-seeds", "1:x"], "argument --map-seeds: must be A:B, two integer map seeds"),
    (["--map-seeds", "7"], "argument --map-seeds: must be A:B"),
    ([], "--map-seeds: --map generated needs the seeds of its maps"),
    (["--map", "generated:bogus", "--map-seeds", "0:2"], "--map: unknown map family 'bogus'; choose one of walls, corridors"),
    (["--map-seeds", "0:2", "--queries-per-map", "0"], "argument --queries-per-map: must be a positive integer"),
    (["--map-seeds", "0:2", "--scenario", "follow"], "--scenario: is for one map"),
    (["--map-seeds", "0:2", "--instances", "5"], "--instances: is for one map; on many maps give --queries-per-map"),
    (["--map-seeds", "0:2", "--cell-size", "0.3"], "--cell-size: is for a real folder's MovingAI maps"),
    (["--map", "generated:3", "--map-seeds", "0:2"], "--map-seeds: is for many maps"),
    (["--map", "narrow_passage", "--queries-per-map", "2"], "--queries-per-map: is for many maps"),
    (["--map", "real", "--map-seeds", "0:2"], "--map-seeds: is for generated maps"),
    (["--map", "real:/no/such/folder"], "--map: /no/such/folder: no such folder"),
])
def test_bad_inputs_give_one_line_naming_the_option(argv, message, capsys, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("maps were drawn before the options were checked")

    monkeypatch.setattr(map_suite, "draw_map_queries", no_work)
    argv = argv if "--map" in argv else ["--map", "generated", *argv]
    try:
        code = main(["evaluate", "--methods", "rrtconnect", *argv])
    except SystemExit as exc:  # what argparse refuses
        code = exc.code
    assert code in (1, 2)
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_the_command_prints_each_map_and_the_total(tmp_path, capsys):
    argv = ["evaluate", "--map", "generated", "--map-seeds", "1000100:1000102", "--queries-per-map", "2",
            "--methods", "rrtconnect", "--time", "1", "--out", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("2 maps (generated, map seeds 1000100..1000101), 2 queries each (query seeds 10000..10003)")
    assert "| walls:1000100 | crossing | rrtconnect |" in out and "| walls:1000101 | crossing | rrtconnect |" in out
    assert "| **total, 2 maps** | 2 crossing, 0 random | **rrtconnect** |" in out
    assert (tmp_path / "table.md").read_text().strip() in out


@pytest.mark.slow
def test_the_policy_and_two_workers_give_the_rows_of_one(tmp_path):
    pytest.importorskip("torch")
    from narrowpass.core.parallel import ParallelConfig

    config = generated(range(1_000_100, 1_000_102), evaluation=EvaluationConfig(methods="rrtconnect,policy",
                                                                                first_seed=1_000, time_budget=1.0))
    one = evaluate_maps(config, progress=False)
    two = evaluate_maps(config, parallel=ParallelConfig(workers=2), progress=False)
    assert without_clock(one) == without_clock(two)
    assert [b.method for b in one] == ["rrtconnect", "policy"] * 2
    assert all(math.isfinite(r.seconds_per_step) for b in one if b.method == "policy" for r in b.rows)


def test_every_solved_query_records_its_true_cost_and_the_cost_table_pairs_runs(tmp_path, capsys, monkeypatch):
    """On generated maps each solved query's row holds ``c*`` of its path (length plus penalties, so at
    least the length); ``benchmarks/protocol_table.py --cost`` compares runs on the queries all of them solved."""
    import importlib.util
    import sys
    from pathlib import Path

    blocks = evaluate_maps(generated(range(1_000_100, 1_000_102)), out=tmp_path / "run", progress=False)
    rows = [r for b in blocks for r in b.rows]
    assert any(r.success for r in rows)
    assert all(math.isfinite(r.true_cost) == r.success for r in rows)
    assert all(r.true_cost >= r.length * (1 - 1e-9) for r in rows if r.success)
    common = [r.true_cost for r in rows if r.success]
    spec = importlib.util.spec_from_file_location(
        "protocol_table", Path(__file__).resolve().parents[1] / "benchmarks" / "protocol_table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    monkeypatch.setattr(sys, "argv", ["protocol_table.py", "--run", f"walls={tmp_path / 'run'}=first",
                                      "--run", f"walls={tmp_path / 'run'}=second", "--cost"])
    table.main()
    out = capsys.readouterr().out
    penalty = [r.true_cost - r.length for r in rows if r.success]
    cell = f"{np.mean(common):.2f} · {np.mean(penalty):.2f} ({len(common)})"
    assert f"| first | {cell} |" in out and f"| second | {cell} |" in out


def test_the_expert_is_a_method_on_many_maps_and_the_reference_of_the_cost_table(tmp_path, capsys, monkeypatch):
    """``--methods expert,...``: the expert's rows hold its length, ``c*``, time and makespan, resume like a
    method's, and ``protocol_table.py --cost`` relates the other rows' ``c*`` to them query by query."""
    import importlib.util
    import sys
    from pathlib import Path

    config = generated(range(1_000_100, 1_000_102), evaluation=EvaluationConfig(methods="expert,rrtconnect",
                                                                                  first_seed=1_000, time_budget=1.0))
    blocks = evaluate_maps(config, out=tmp_path / "run", progress=False)
    expert = [r for b in blocks if b.method == "expert" for r in b.rows]
    assert len(expert) == 4 and any(r.success for r in expert)
    for r in expert:
        assert r.method == "expert" and r.seconds > 0 and math.isfinite(r.true_cost) == r.success
        if r.success:
            assert r.true_cost >= r.length * (1 - 1e-9) and r.makespan > 0 and r.relative_length >= 1 - 1e-6
    monkeypatch.setattr(map_suite, "answer_query", lambda job: pytest.fail("answered again"))
    assert without_clock(evaluate_maps(config, out=tmp_path / "run", progress=False)) == without_clock(blocks)
    spec = importlib.util.spec_from_file_location(
        "protocol_table", Path(__file__).resolve().parents[1] / "benchmarks" / "protocol_table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    monkeypatch.setattr(sys, "argv", ["protocol_table.py", "--run", f"walls={tmp_path / 'run'}", "--cost"])
    table.main()
    out = capsys.readouterr().out
    planner = {(b.map, r.instance): r for b in blocks if b.method == "rrtconnect" for r in b.rows}
    both = [(planner[b.map, r.instance].true_cost, r.true_cost) for b in blocks if b.method == "expert"
            for r in b.rows if r.success and planner[b.map, r.instance].success]
    assert both and f"| rrtconnect | {np.mean([a / e for a, e in both]):.3f} ({len(both)}) |" in out


def test_one_map_refuses_the_expert_as_a_method(capsys):
    assert main(["evaluate", "--methods", "expert,rrtconnect", "--instances", "1"]) == 1
    assert "'expert' is a method on many maps" in capsys.readouterr().err
