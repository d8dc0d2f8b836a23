"""The baselines' table (issue 19): the true cost relative to the expert, and what each run used."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np

from narrowpass.maps.grid import OccupancyGrid
from narrowpass.planning import PlanningProblem


def _benchmark():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "learning_vs_planning.py"
    spec = importlib.util.spec_from_file_location("learning_vs_planning", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_true_cost_is_the_length_in_the_open_and_more_near_a_wall():
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.pipelines.evaluate import evaluate_method, format_summary, path_true_cost, summarize

    occupied = np.zeros((100, 100), dtype=bool)
    occupied[:, :3] = True  # a wall along x = 0 .. 0.3 m
    grid = OccupancyGrid(occupied, 0.1)
    open_problem = PlanningProblem(grid, np.array([[3.0, 2.0], [3.0, 8.0]]), np.array([[7.0, 2.0], [7.0, 8.0]]))
    path = np.concatenate([open_problem.starts.reshape(1, 4), open_problem.goals.reshape(1, 4)])
    assert math.isclose(path_true_cost(open_problem, path), 8.0, rel_tol=1e-9)  # 2 x 4 m, no penalty
    hugging = PlanningProblem(grid, np.array([[0.55, 2.0], [3.0, 8.0]]), np.array([[0.55, 6.0], [7.0, 8.0]]))
    path = np.concatenate([hugging.starts.reshape(1, 4), hugging.goals.reshape(1, 4)])
    # 40 steps of 0.1 m; robot 0's edge 0.05 m from the wall in each of the 40 states after the start
    expected = 8.0 + 40 * ExpertCost().w_clearance * (0.15 - 0.05) ** 2
    assert math.isclose(path_true_cost(hugging, path), expected, rel_tol=1e-6)

    rows = evaluate_method("rrtconnect", [open_problem], np.array([8.0]), 2.0, progress=False,
                           expert_costs=np.array([8.0]))
    assert rows[0].success and math.isclose(rows[0].relative_cost, rows[0].relative_length, rel_tol=1e-9)
    table = format_summary([summarize(rows)])
    assert "c* / expert (median)" in table
    # where the expert found no path nothing is relative to it (no 0 that would pull a median down)
    (row,) = evaluate_method("rrtconnect", [open_problem], np.array([math.inf]), 2.0, progress=False,
                             expert_costs=np.array([math.inf]))
    assert row.success and math.isnan(row.relative_length) and math.isnan(row.relative_cost)
    assert summarize([row])["relative_length"] == math.inf and summarize([row])["relative_cost"] == math.inf
    assert "c* /" not in format_summary([summarize(evaluate_method("rrtconnect", [open_problem], np.array([8.0]), 2.0,
                                                                   progress=False))])


def test_each_runs_environment_steps_and_wall_clock_come_from_its_own_record(tmp_path):
    lvp = _benchmark()
    ppo = tmp_path / "ppo"
    ppo.mkdir()
    rows = [{"steps": 10, "success": True}, {"update_steps": 4096, "steps_per_s": 2048.0},
            {"update_steps": 8192, "steps_per_s": 1024.0}]
    (ppo / "curve.json").write_text(json.dumps(rows))
    assert lvp.training_used(str(ppo / "policy.pt")) == {"env_steps": 8192.0, "train_seconds": 6.0}
    dagger = tmp_path / "dagger"
    dagger.mkdir()
    (dagger / "dagger.json").write_text(json.dumps([{"iteration": 0, "fit_s": 2.0},
                                                    {"iteration": 1, "rollout_s": 1.0, "expert_s": 3.0, "fit_s": 1.0,
                                                     "env_steps_total": 512}]))
    assert lvp.training_used(str(dagger / "policy.pt")) == {"env_steps": 512.0, "train_seconds": 7.0}
    from narrowpass.rl.masked_policy import MaskedPolicy, save_masked_policy

    save_masked_policy(tmp_path / "bc" / "policy.pt", MaskedPolicy(), {"algo": "bc", "fit_s": 5.0})
    assert lvp.training_used(str(tmp_path / "bc" / "policy.pt")) == {"env_steps": 0.0, "train_seconds": 5.0}
    save_masked_policy(tmp_path / "other" / "policy.pt", MaskedPolicy(), {"algo": "ppo"})
    none = lvp.training_used(str(tmp_path / "other" / "policy.pt"))
    assert math.isnan(none["env_steps"]) and math.isnan(none["train_seconds"])
    summaries = [{"method": f"policy: m/s{k}", "success_rate": r, "collisions": 0, "relative_length": 1.1,
                  "relative_cost": c} for k, (r, c) in enumerate([(1.0, 1.2), (0.9, 1.4)])]
    training = {"policy: m/s0": {"env_steps": 100.0, "train_seconds": 60.0},
                "policy: m/s1": {"env_steps": 300.0, "train_seconds": 180.0}}
    (group,) = lvp.seed_groups(summaries, training)
    assert group["seeds"] == 2 and group["success_min"] == 90.0 and group["env_steps"] == 200.0
    assert np.allclose(group["relative_cost"], (1.3, np.std([1.2, 1.4], ddof=1)))


def test_the_expert_reference_cache_answers_fewer_queries_from_the_same_first_seed(tmp_path, monkeypatch):
    import narrowpass.pipelines.evaluate as ev

    (tmp_path / "expert_swap_7_5.json").write_text(json.dumps({"lengths": [1.0, 2.0, 3.0, 4.0, 5.0],
                                                               "costs": [1.5, 2.5, 3.5, 4.5, 5.5]}))
    problems = [object()] * 3  # the cache is read, nothing is planned

    def no_planning(*args, **kwargs):
        raise AssertionError("the expert ran although the cache answers")

    monkeypatch.setattr(ev, "expert_reference", no_planning)
    lengths, costs = ev.cached_expert_reference(problems, "swap", 7, tmp_path)
    np.testing.assert_array_equal(lengths, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(costs, [1.5, 2.5, 3.5])
    # another first seed, or more queries than cached: the expert runs, and its answer is kept
    monkeypatch.setattr(ev, "expert_reference", lambda p, with_costs, parallel: (np.arange(len(p), dtype=float),
                                                                                 np.arange(len(p), dtype=float) + 0.5))
    lengths, _ = ev.cached_expert_reference([object()] * 6, "swap", 7, tmp_path)
    np.testing.assert_array_equal(lengths, np.arange(6.0))
    assert json.loads((tmp_path / "expert_swap_7_6.json").read_text())["costs"][-1] == 5.5
    ev.cached_expert_reference([object()] * 2, "follow", 7, tmp_path)
    assert (tmp_path / "expert_follow_7_2.json").exists()
