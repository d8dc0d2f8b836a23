"""The policy's runtimes (issue 31, fast decisions): the compiled masked sampling against the NumPy
arithmetic it replaced, ONNX Runtime's logits and actions against the NumPy forward pass, and the
runtime as an option of the policy planner and the command line."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys

import numpy as np
import pytest

from narrowpass.cli.planner_options import PolicyPlannerOptions
from narrowpass.core.errors import ConfigError
from narrowpass.core.options import specs
from narrowpass.pipelines.policy_planner import DrivenSteps
from narrowpass.planning.space import PlanningProblem
from narrowpass.rl.config import POLICY_RUNTIMES
from narrowpass.rl.export import policy_forward, record_inputs
from narrowpass.rl.masked_policy import (
    SMALL_BATCH,
    MaskedPolicyController,
    NumpyForward,
    load_masked_policy,
    masked_choice,
)
from narrowpass.world.problems import draw_problem

HAS_ONNX = importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None
needs_onnx = pytest.mark.skipif(not HAS_ONNX, reason="needs the onnx extra (pip install 'narrowpass[onnx]')")


def reference_choice(logits: np.ndarray, mask: np.ndarray, use_mask: bool, deterministic: bool,
                     u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The controller's sampling as NumPy array operations (its code before issue 31)."""
    z = logits.astype(np.float64)
    if use_mask:
        z = np.where(mask, z, -np.inf)
    z = z - z.max(axis=1, keepdims=True)
    lp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    if deterministic:
        return lp.argmax(axis=1), np.zeros(len(lp))
    cdf = np.cumsum(np.exp(lp), axis=1)
    index = np.minimum((cdf <= u[:, None] * cdf[:, -1:]).sum(axis=1), lp.shape[1] - 1)
    return index, lp[np.arange(len(lp)), index]


@pytest.mark.parametrize("use_mask", [True, False])
@pytest.mark.parametrize("deterministic", [False, True])
def test_masked_choice_draws_what_the_numpy_arithmetic_draws(use_mask: bool, deterministic: bool) -> None:
    rng = np.random.default_rng(7)
    n, k = 20_000, 25
    logits = (rng.standard_normal((n, k)) * rng.uniform(0.1, 8.0, (n, 1))).astype(np.float32)
    mask = rng.random((n, k)) < 0.6
    mask[:, k // 2] = True  # standing still is always valid
    u = rng.random(n)
    index, log_prob = np.empty(n, dtype=np.int64), np.empty(n)
    masked_choice(logits, mask, use_mask, deterministic, u, index, log_prob)
    want_index, want_lp = reference_choice(logits, mask, use_mask, deterministic, u)
    np.testing.assert_array_equal(index, want_index)
    np.testing.assert_allclose(log_prob, want_lp, rtol=0, atol=1e-12)
    if use_mask:
        assert mask[np.arange(n), index].all()


def test_the_controller_draws_one_uniform_per_robot_from_the_callers_generator() -> None:
    policy, _ = load_masked_policy(_checkpoint())
    controller = MaskedPolicyController(policy)
    inputs = _recorded(policy, 8)
    images, goal = inputs.view.reshape(4, 2, *inputs.view.shape[1:]), inputs.network_goal().reshape(4, 2, -1)
    mask = inputs.mask.reshape(4, 2, -1)
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    index, _ = controller.act(images, goal, mask, a)
    want, _ = reference_choice(NumpyForward(policy)(inputs.view, inputs.network_goal()), inputs.mask, True, False,
                               b.random(8))
    np.testing.assert_array_equal(index.reshape(-1), want)
    assert a.random() == b.random()  # the same number of draws taken


def test_unknown_runtime_is_refused_naming_the_field() -> None:
    policy, _ = load_masked_policy(_checkpoint())
    with pytest.raises(ConfigError, match="runtime"):
        policy_forward(policy, "tensorrt")


def test_the_command_lines_runtimes_are_the_policys() -> None:
    [field] = [f for f in dataclasses.fields(PolicyPlannerOptions) if f.name == "runtime"]
    assert tuple(field.metadata["choices"]) == POLICY_RUNTIMES
    assert "policy_runtime" in {s.dest for s in specs(PolicyPlannerOptions)}


@needs_onnx
def test_onnx_runtime_gives_the_numpy_logits_and_the_same_actions() -> None:
    policy, _ = load_masked_policy(_checkpoint())
    inputs = _recorded(policy, 128)
    view, goal = inputs.view, inputs.network_goal()
    onnx_forward = policy_forward(policy, "onnx")
    gap = np.abs(onnx_forward(view, goal) - NumpyForward(policy)(view, goal)).max()
    assert gap <= 1e-5
    w = len(view) // 2
    shaped = (view.reshape(w, 2, *view.shape[1:]), goal.reshape(w, 2, -1), inputs.mask.reshape(w, 2, -1))
    got = MaskedPolicyController(policy, forward=onnx_forward).act(*shaped, np.random.default_rng(11))[0]
    want = MaskedPolicyController(policy).act(*shaped, np.random.default_rng(11))[0]
    np.testing.assert_array_equal(got, want)


@needs_onnx
def test_the_policy_planner_on_onnx_runtime_plans_what_numpy_plans() -> None:
    from narrowpass.pipelines.evaluate import held_out_problems
    from narrowpass.pipelines.policy_planner import PolicyPlanner

    problem = held_out_problems("swap", 1)[0]
    paths = []
    for runtime in POLICY_RUNTIMES:
        result = PolicyPlanner(runtime=runtime).solve(problem, time_budget=30.0, seed=5)
        paths.append(result.path)
    np.testing.assert_array_equal(paths[0], paths[1])


def _checkpoint():
    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY

    return DEFAULT_POLICY


def _recorded(policy, count: int):
    problems = [PlanningProblem(d.grid, d.starts, d.goals)
                for d in (draw_problem("narrow_passage", scenario, 21) for scenario in ("swap", "follow"))]
    return record_inputs(policy, problems, count, 21)


def test_onnx_runtime_without_the_extra_says_which_extra_in_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from narrowpass.core.errors import MissingDependencyError

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if not installed
    policy, _ = load_masked_policy(_checkpoint())
    with pytest.raises(MissingDependencyError) as info:
        policy_forward(policy, "onnx")
    assert "onnx" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("batch", [1, 2, SMALL_BATCH, SMALL_BATCH + 1, 3 * SMALL_BATCH])
def test_the_compiled_numpy_forward_gives_torchs_logits_on_both_sides_of_its_small_batch_loop(batch: int) -> None:
    """``NumpyForward``'s dense layers multiply in their own loop up to ``SMALL_BATCH`` rows and by BLAS above
    it: both give the torch network's logits to 1e-5 of their scale, on views with empty and full pixels."""
    import torch

    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY

    policy, _ = load_masked_policy(DEFAULT_POLICY)
    rng = np.random.default_rng(batch)
    p = policy.config.view_pixels
    views = rng.integers(0, 256, (batch, policy.config.channels, p, p), dtype=np.uint8)
    views[0] = 0  # an empty view: every first-layer input zero
    goal = rng.standard_normal((batch, policy.config.goal_size)).astype(np.float32) * 3
    with torch.no_grad():
        want = policy(torch.from_numpy(views), torch.from_numpy(goal))[0].numpy()
    got = NumpyForward(policy)(views, goal)
    assert got.dtype == np.float32 and got.shape == want.shape
    assert np.abs(got - want).max() <= 1e-5 * max(1.0, np.abs(want).max())


def _fused_and_composed(planner_class, checkpoint, problem, seed: int, **kwargs):
    """The same query with the decision in one compiled call and with its calls one by one."""
    results = []
    for fused in (True, False):
        planner = planner_class(checkpoint, **kwargs)
        planner.FUSED = fused
        planner.driven = DrivenSteps()
        results.append((planner.solve(problem, time_budget=60.0, seed=seed), planner.driven))
    return results


@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize("checkpoint", ["policy.pt", "policy_reference.pt"])  # guided, and not
def test_the_compiled_decision_plans_what_its_calls_one_by_one_plan(checkpoint: str, deterministic: bool) -> None:
    """The policy planner's decision in one compiled call (``_decision_kernel``) renders, guides, masks,
    runs the network and draws as the separate calls do: the same path, refused moves and steps, on the
    reference map and on a generated corridor map, with and without guidance, sampled and deterministic."""
    from narrowpass.pipelines.evaluate import held_out_problems
    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY, PolicyPlanner

    problems = [*held_out_problems("follow", 2, 31), *held_out_problems("swap", 1, 7, "generated:corridors:11")]
    for k, problem in enumerate(problems):
        (fused, _), (composed, _) = _fused_and_composed(PolicyPlanner, DEFAULT_POLICY.with_name(checkpoint), problem,
                                                        seed=k, deterministic=deterministic, max_steps=300)
        np.testing.assert_array_equal(fused.path, composed.path)
        keys = [key for key in fused.stats if "blocked" in key or key == "steps"]
        assert {key: fused.stats[key] for key in keys} == {key: composed.stats[key] for key in keys}



def test_the_compiled_decision_keeps_each_goals_own_field_when_the_second_lookup_starts_the_cache_afresh() -> None:
    """A full field cache: the first goal's field is in it, the second goal's lookup starts it afresh and
    writes its field where the first one's was. Each robot still gets its own goal's field and carrots."""
    from narrowpass.pipelines.evaluate import held_out_problems
    from narrowpass.pipelines.policy_planner import PolicyDecision, PolicyPlanner
    from narrowpass.world.geodesic import GUIDE_SLACK, GUIDE_STEP, GeodesicDistance
    from narrowpass.world.sim import TwoRobotSim

    problem = held_out_problems("follow", 1, 31)[0]
    planner = PolicyPlanner()
    sim = TwoRobotSim(problem.grid, dataclasses.replace(planner.config, robot_size=problem.robot_size))
    sim.reset(problem.starts[None], problem.goals[None])
    def small_cache() -> GeodesicDistance:
        return GeodesicDistance(sim.collision_model, GUIDE_STEP, clearance_slack=GUIDE_SLACK, exact=False, capacity=2)
    geodesic, fresh = small_cache(), small_cache()
    geodesic.route(problem.goals[0])
    geodesic.route(problem.goals[0] + np.array([0.5, 0.0]))  # full: the next new goal starts it afresh
    decide = PolicyDecision(planner.masked, sim, geodesic)
    assert decide.fused
    for i in range(2):
        field, carrots = fresh.route(problem.goals[i])
        np.testing.assert_array_equal(decide.fields[i], field)
        np.testing.assert_array_equal(decide.carrots[i], carrots)


def test_the_planners_preparation_does_not_depend_on_its_configs_robot() -> None:
    """``prepare`` compiles the decision on a small map of its own; a configured robot larger than it
    is the query's business (each query takes the problem's robot)."""
    from narrowpass.pipelines.policy_planner import PolicyPlanner
    from narrowpass.planning.space import ValidityChecker
    from narrowpass.world.geometry import CollisionModel
    from narrowpass.world.sim import SimConfig

    problem = draw_problem("narrow_passage", "swap", 0)
    PolicyPlanner(config=SimConfig(robot_size=1.6)).prepare(ValidityChecker(CollisionModel(problem.grid, 0.4)))
