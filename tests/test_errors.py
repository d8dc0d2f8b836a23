"""The one validation helper of configuration values (:func:`narrowpass.core.errors.check_number`,
:func:`~narrowpass.core.errors.check_choice`) and the config classes that use it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError, check_choice, check_number
from narrowpass.experts.cost import ExpertCost
from narrowpass.experts.expert import ExpertConfig
from narrowpass.irl.config import IRLConfig
from narrowpass.world.sim import RewardConfig, SimConfig


@pytest.mark.parametrize("value,kwargs", [
    (0.5, {}), (-3, {}), (0, {"nonnegative": True}), (2, {"positive": True, "integer": True}),
    (np.int64(4), {"positive": True, "integer": True}), (np.float32(0.25), {"positive": True}),
    (1.0, {"positive": True, "at_most": 1.0}), (7, {"integer": True}),
])
def test_check_number_accepts(value, kwargs):
    check_number("x", value, **kwargs)


@pytest.mark.parametrize("value,kwargs,message", [
    (math.nan, {}, "x: must be a finite number, got nan"),
    (math.inf, {"positive": True}, "x: must be a positive number, got inf"),
    ("1", {}, "x: must be a finite number, got '1'"),
    (None, {"nonnegative": True}, "x: must be a non-negative number, got None"),
    (True, {"positive": True}, "x: must be a positive number, got True"),
    (0.0, {"positive": True}, "x: must be a positive number, got 0.0"),
    (-1e-9, {"nonnegative": True}, "x: must be a non-negative number, got -1e-09"),
    (2.0, {"positive": True, "integer": True}, "x: must be a positive integer, got 2.0"),
    (0, {"positive": True, "integer": True}, "x: must be a positive integer, got 0"),
    (-1, {"nonnegative": True, "integer": True}, "x: must be a non-negative integer, got -1"),
    (1.5, {"integer": True}, "x: must be an integer, got 1.5"),
    (1.5, {"positive": True, "at_most": 1.0}, "x: must be a positive number at most 1, got 1.5"),
    (-2, {"positive": True, "unit": "metres"}, "x: must be a positive number of metres, got -2"),
])
def test_check_number_names_the_field_the_rule_and_the_value(value, kwargs, message):
    with pytest.raises(ConfigError) as info:
        check_number("x", value, **kwargs)
    assert str(info.value) == message and info.value.field == "x"
    assert isinstance(info.value, ValueError)


def test_check_number_refuses_contradictory_rules():
    with pytest.raises(ValueError, match="exclude each other"):
        check_number("x", 1, positive=True, nonnegative=True)


def test_check_choice():
    check_choice("mode", "best", ("boltzmann", "best"))
    with pytest.raises(ConfigError, match=r"^mode: must be 'boltzmann' or 'best', got 'worst'$"):
        check_choice("mode", "worst", ("boltzmann", "best"))
    with pytest.raises(ConfigError, match=r"^e: must be 'a', 'b' or 'c', got 3$"):
        check_choice("e", 3, ("a", "b", "c"))
    with pytest.raises(ConfigError, match=r"^one: must be 'x', got 'y'$"):
        check_choice("one", "y", ("x",))


@pytest.mark.parametrize("make,message", [
    (lambda: SimConfig(dt=0.0), "dt: must be a positive number, got 0.0"),
    (lambda: SimConfig(margin=-0.1), "margin: must be a non-negative number, got -0.1"),
    (lambda: SimConfig(max_steps=2.5), "max_steps: must be a positive integer, got 2.5"),
    (lambda: SimConfig(collision="bounce"), "collision: must be 'block' or 'terminate', got 'bounce'"),
    (lambda: RewardConfig(goal_bonus=math.inf), "reward.goal_bonus: must be a finite number, got inf"),
    (lambda: ExpertCost(w_clearance=-1.0), "cost.w_clearance: must be a non-negative number, got -1.0"),
    (lambda: ExpertConfig(speed_fraction=1.5), "speed_fraction: must be a positive number at most 1, got 1.5"),
    (lambda: ExpertConfig(candidates=0), "candidates: must be a positive integer, got 0"),
    (lambda: ExpertConfig(time_budget=math.nan), "time_budget: must be a positive number, got nan"),
    (lambda: IRLConfig(hidden=True), "hidden: must be a positive integer, got True"),
    (lambda: IRLConfig(demo_rollouts=-1), "demo_rollouts: must be a non-negative integer, got -1"),
    (lambda: IRLConfig(weight_decay=-1e-4), "weight_decay: must be a non-negative number, got -0.0001"),
    (lambda: IRLConfig(estimator="mle"), "estimator: must be 'importance', 'unweighted' or 'choice', got 'mle'"),
])
def test_config_classes_word_the_same_fault_the_same_way(make, message):
    with pytest.raises(ConfigError) as info:
        make()
    assert str(info.value) == message
