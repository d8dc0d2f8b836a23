"""DAgger's joint teacher and its rollouts across map families (issue 31): the teacher's chain, the
labels of a robot that must back out, the families' map ids, a run from a checkpoint that resumes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from narrowpass.core.errors import ConfigError
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.planning.space import PlanningProblem, ValidityChecker
from narrowpass.world.actions import ActionSet
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig

ACTIONS = ActionSet(5)
SHIPPED = "src/narrowpass/data/policy.pt"


def _corridor_with_pocket() -> OccupancyGrid:
    """A 10 x 3 m map: a single-lane corridor (y in [1.2, 1.8]) with a pocket above x in [6.7, 7.3]."""
    occupied = np.ones((30, 100), dtype=bool)
    occupied[12:18, 5:95] = False
    occupied[18:27, 67:73] = False
    return OccupancyGrid(occupied, 0.1)


def test_the_teacher_makes_the_robot_nearer_the_pocket_back_out_to_it():
    """Head-on in a single-lane corridor: robot 0 at x = 3 bound for x = 8.5, robot 1 at x = 5.5
    bound for x = 1.5. The only place to pass is the pocket at x = 7, behind robot 1: the teacher's
    plan is valid and its label sends robot 1 away from its goal (+x), robot 0 on (+x)."""
    from narrowpass.experts.expert import teacher_plan
    from narrowpass.rl.dagger import expert_action_labels

    grid = _corridor_with_pocket()
    starts = np.array([[3.0, 1.5], [5.5, 1.5]])
    goals = np.array([[8.5, 1.5], [1.5, 1.5]])
    plan = teacher_plan(PlanningProblem(grid, starts, goals, 0.4, 0.0), 5.0, seed=0)
    assert not isinstance(plan, str), plan
    checker = ValidityChecker(CollisionModel(grid, 0.4))
    assert checker.path_valid(plan.path)
    np.testing.assert_allclose(plan.path[0], starts.reshape(4))
    np.testing.assert_allclose(plan.path[-1], goals.reshape(4))
    assert plan.path[:, 3].max() > 1.9  # robot 1's y: it enters the pocket
    targets, failures, solved_by = expert_action_labels(
        grid, SimConfig(), starts[None], goals[None], np.ones((1, 2), bool), np.ones((1, 2, ACTIONS.size), bool),
        ACTIONS.velocities, 1, 10, 20_000, np.random.default_rng(0), teacher="joint")
    assert failures == 0 and sum(solved_by.values()) == 1
    assert ACTIONS.velocities[targets[0, 1], 0] > 0  # robot 1 backs out, away from its goal
    assert ACTIONS.velocities[targets[0, 0], 0] >= 0


def test_the_teacher_says_why_when_no_planner_of_its_chain_solves():
    from narrowpass.experts.expert import TEACHER_CHAIN, teacher_plan

    grid = _corridor_with_pocket()  # no pocket on the left: a swap between x = 1 and x = 3 has no room
    occupied = grid.occupied.copy()
    occupied[18:27, 67:73] = True
    closed = OccupancyGrid(occupied, 0.1)
    problem = PlanningProblem(closed, np.array([[1.0, 1.5], [3.0, 1.5]]), np.array([[3.0, 1.5], [1.0, 1.5]]), 0.4, 0.0)
    reason = teacher_plan(problem, 0.5, seed=0)
    assert isinstance(reason, str)
    for name in TEACHER_CHAIN:
        assert name in reason


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["walls", "corridors", "rooms", "warehouse", "puzzle"]), st.integers(0, 2**40 - 1))
def test_a_family_map_id_names_its_family_and_seed_and_walls_keep_their_seed(family, seed):
    from narrowpass.rl.config import REFERENCE, family_and_seed, family_map_id

    map_id = family_map_id(family, seed)
    assert family_and_seed(map_id) == (family, seed)
    assert map_id != REFERENCE
    assert (map_id == seed) == (family == "walls")


def test_a_mix_of_walls_alone_draws_what_it_drew_before_families():
    from narrowpass.rl.config import REFERENCE, MapMix

    mix = MapMix()
    rng, old = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(50):  # the draw of the code before families: reference with p 0.25, else a seed
        expected = REFERENCE if old.random() < 0.25 else int(old.integers(0, 400))
        assert mix.draw(rng) == expected
    drawn = {MapMix(families=("corridors", "puzzle"), reference_fraction=0.0).draw(rng) for _ in range(200)}
    from narrowpass.rl.config import family_and_seed
    assert {family_and_seed(d)[0] for d in drawn} == {"corridors", "puzzle"}


@pytest.mark.parametrize("families, match", [((), "one or more"), (("walls", "walls"), "distinct"),
                                             (("mazes",), "unknown map family")])
def test_a_mix_refuses_bad_families(families, match):
    from narrowpass.rl.config import MapMix

    with pytest.raises(ConfigError, match=match):
        MapMix(families=families)


def test_the_aggregate_holds_a_failed_episodes_labels_failure_repeat_times():
    from narrowpass.rl.config import DAggerConfig
    from narrowpass.rl.dagger import VALIDATION_EVERY, _split_labels

    n = 3 * VALIDATION_EVERY
    labels = (np.arange(n), np.arange(n), np.arange(n), np.arange(n))
    failed = np.arange(n) % 3 == 0
    config = DAggerConfig(init_policy=SHIPPED, failure_repeat=4)
    train, val = _split_labels(labels, failed, config, hold_out=True)
    held = np.arange(n)[np.arange(n) % VALIDATION_EVERY == VALIDATION_EVERY - 1]
    np.testing.assert_array_equal(val[3], held)
    kept = np.setdiff1d(np.arange(n), held)
    assert len(train[3]) == len(kept) + 3 * int(failed[kept].sum())
    assert set(train[3].tolist()) == set(kept.tolist())  # nothing held out is trained on
    train, val = _split_labels(labels, failed, dataclasses.replace(config, failure_repeat=1), hold_out=False)
    assert val is None and len(train[3]) == n


def test_dagger_across_families_from_a_checkpoint_resumes_exactly(tmp_path):
    from narrowpass.rl.config import DAggerConfig, MapMix
    from narrowpass.rl.dagger import train_dagger
    from narrowpass.rl.masked_policy import load_masked_policy

    config = DAggerConfig(init_policy=SHIPPED, maps="mix", teacher="joint", iterations=2, rollout_steps=128,
                          num_worlds=2, label_every=8, epochs=1, failure_repeat=2,
                          map_mix=MapMix(seeds=(0, 50), families=("warehouse", "puzzle"), reference_fraction=0.0))
    straight = train_dagger(config, tmp_path / "straight", progress=False)
    train_dagger(dataclasses.replace(config, iterations=1), tmp_path / "parts", progress=False)
    resumed = train_dagger(config, tmp_path / "parts", progress=False)
    a, meta = load_masked_policy(straight)
    b, _ = load_masked_policy(resumed)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)
    records = meta["history"]
    assert [r["iteration"] for r in records] == [0, 1, 2] and records[0]["init_policy"] == SHIPPED
    for r in records[1:]:
        assert r["labels"] > 0 and r["validation"] > 0 and r["maps"] >= 1
        assert sum(r["solved_by"].values()) + r["expert_failures"] == r["labelled_states"]
    with pytest.raises(ConfigError, match="holds another run"):
        train_dagger(dataclasses.replace(config, failure_repeat=3), tmp_path / "parts", progress=False)


def test_dagger_config_needs_a_guided_checkpoint_across_maps():
    from narrowpass.rl.config import DAggerConfig

    with pytest.raises(ConfigError, match="needs --init-policy"):
        DAggerConfig(maps="mix", bc=dataclasses.replace(DAggerConfig(init_policy=SHIPPED).bc, demos="d.h5"))
    with pytest.raises(ConfigError, match="demonstrations"):
        DAggerConfig()
    with pytest.raises(ConfigError, match="teacher_time"):
        DAggerConfig(init_policy=SHIPPED, teacher_time=0.0)


def test_a_config_record_written_before_the_new_fields_reads_as_the_run_it_was():
    import json

    from narrowpass.rl.config import DAggerConfig
    from narrowpass.rl.dagger import _config_record

    config = DAggerConfig(bc=dataclasses.replace(DAggerConfig(init_policy=SHIPPED).bc, demos="d.h5"))
    record = json.loads(json.dumps(dataclasses.asdict(config)))
    for name in ("init_policy", "maps", "map_mix", "teacher", "teacher_time", "failure_repeat"):
        del record[name]
    del record["bc"]["policy"]["frames"]
    assert _config_record(record) == _config_record(config)
    record["bc"]["policy"]["frames"] = 2
    assert _config_record(record) != _config_record(config)
