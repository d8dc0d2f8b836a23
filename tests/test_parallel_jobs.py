"""Evaluation and DAgger's expert labelling on N workers (issue 30): the same answers whatever N."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.core.parallel import ParallelConfig
from narrowpass.pipelines.evaluate import QueryResult, evaluate_method, evaluate_methods, held_out_problems
from narrowpass.planning import make_planner

TWO = ParallelConfig(workers=2)


def _without_clock(row: QueryResult) -> QueryResult:
    """``row`` with its wall-clock fields zeroed (the costs of its anytime history kept)."""
    return replace(row, seconds=0.0, time_to_first_solution=0.0, seconds_per_step=0.0,
                   cost_history=[cost for _, cost in row.cost_history])


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _assert_same_rows(rows_a: list[QueryResult], rows_b: list[QueryResult]) -> None:
    assert [r.instance for r in rows_a] == list(range(len(rows_a)))  # in query order
    for a, b in zip(rows_a, rows_b, strict=True):
        a, b = _without_clock(a), _without_clock(b)
        for name in a.__dataclass_fields__:
            x, y = getattr(a, name), getattr(b, name)
            assert _same(x, y) if isinstance(x, float) else x == y, (a.method, a.instance, name, x, y)


def test_evaluation_rows_and_the_expert_reference_do_not_depend_on_the_workers():
    pytest.importorskip("torch")
    problems = held_out_problems("swap", 3)
    methods = [("rrtconnect", {}), ("policy", {})]
    one = evaluate_methods(methods, problems, 5.0, parallel=ParallelConfig(), progress=False)
    two = evaluate_methods(methods, problems, 5.0, parallel=TWO, progress=False)
    for x, y in zip(one[:2], two[:2], strict=True):  # the expert's lengths and c*, query by query
        np.testing.assert_array_equal(x, y)
    assert np.isfinite(one[0]).all() and np.isfinite(one[1]).all()
    for rows_a, rows_b in zip(one[2], two[2], strict=True):
        _assert_same_rows(rows_a, rows_b)
    assert [rows[0].method for rows in two[2]] == ["rrtconnect", "policy"]
    assert all(r.success and math.isfinite(r.relative_cost) for rows in two[2] for r in rows)
    # one method on its own, against a given reference, answers as in the run of all
    alone = evaluate_method("rrtconnect", problems, one[0], 5.0, expert_costs=one[1], progress=False, parallel=TWO)
    _assert_same_rows(alone, one[2][0])


def test_the_geodesic_reference_leaves_c_star_out():
    problems = held_out_problems("follow", 2)
    lengths, costs, [rows] = evaluate_methods([("rrtconnect", {})], problems, 5.0, "geodesic", progress=False)
    assert costs is None and np.isfinite(lengths).all()
    assert all(math.isnan(r.relative_cost) and r.relative_length == r.length / lengths[r.instance] for r in rows)
    with pytest.raises(ConfigError, match="reference"):
        evaluate_methods([("rrtconnect", {})], problems, 5.0, "bogus", progress=False)


def test_workers_make_their_own_planner_from_its_name():
    problems = held_out_problems("swap", 1)
    with pytest.raises(ConfigError, match="planner: workers make their own planner"):
        evaluate_method(make_planner("rrtconnect"), problems, np.ones(1), 5.0, progress=False, parallel=TWO)
    with pytest.raises(ConfigError, match="unknown planner"):  # refused here, before any worker starts
        evaluate_methods([("bogus", {})], problems, 5.0, parallel=TWO, progress=False)


def test_the_evaluate_command_prints_the_same_table_with_two_workers(capsys):
    from narrowpass.cli import main

    tables = []
    for workers in ("1", "2"):
        assert main(["evaluate", "--methods", "rrtconnect", "--instances", "2", "--workers", workers]) == 0
        out = capsys.readouterr().out
        assert f"{workers} worker(s) (local)" in out
        row = next(line for line in out.splitlines() if line.startswith("| rrtconnect"))
        tables.append(row.split("|")[:-3])  # the planning time and time per step are the clock's
    assert tables[0] == tables[1]
    assert main(["evaluate", "--methods", "rrtconnect", "--address", "127.0.0.1:1"]) == 1
    assert "--address: is a Ray cluster's: it needs backend='ray'" in capsys.readouterr().err


def test_dagger_expert_labels_do_not_depend_on_the_workers():
    from narrowpass.rl.dagger import expert_action_labels
    from narrowpass.world.actions import ActionSet

    actions = ActionSet(5)
    problems = held_out_problems("swap", 3) + held_out_problems("follow", 3)
    positions = np.stack([p.starts for p in problems])
    goals = np.stack([p.goals for p in problems])
    active = np.ones((len(problems), 2), dtype=bool)
    active[1] = False  # nothing to label
    active[4, 1] = False  # robot 1 parked away from its goal: the expert's path moves it, no label
    goals[4, 1] = positions[4, 1]
    masks = np.ones((len(problems), 2, actions.size), dtype=bool)
    grid = problems[0].grid
    from narrowpass.world.sim import SimConfig

    def labels(parallel: ParallelConfig | None, teacher: str = "expert") -> tuple[np.ndarray, int, dict]:
        return expert_action_labels(grid, SimConfig(), positions, goals, active, masks, actions.velocities, 1, 5,
                                    20_000, np.random.default_rng([3, 1]), parallel, teacher=teacher)

    targets, failures, solved_by = labels(None)
    assert (targets[1] == -1).all() and (targets[[0, 2, 3, 5]] >= 0).all()
    assert solved_by == {"expert": 5 - failures}
    two_targets, two_failures, _ = labels(TWO)
    np.testing.assert_array_equal(targets, two_targets)
    assert failures == two_failures
    # the joint teacher (M* first) labels the same states whatever the workers
    joint, joint_failures, joint_by = labels(None, "joint")
    assert (joint[1] == -1).all() and (joint[[0, 2, 3, 5]] >= 0).all() and sum(joint_by.values()) == 5 - joint_failures
    np.testing.assert_array_equal(joint, labels(TWO, "joint")[0])


def test_the_train_command_gives_daggers_expert_labelling_its_workers(tmp_path, monkeypatch):
    from narrowpass.cli import main
    from narrowpass.cli import train as train_command

    given = []
    monkeypatch.setattr(train_command, "train_dagger", lambda config, out, command, parallel: given.append(parallel) or out)
    assert main(["train", "--algo", "dagger", "--demos", "d.h5", "--workers", "2", "--out", str(tmp_path / "x")]) == 0
    assert given == [TWO]
