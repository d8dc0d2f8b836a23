"""Library calls leave global state alone: the policy planner draws its noise from the query's
generator and leaves the caller's thread count; IRL training seeds its initial weights without
touching the caller's random state; PPO training gives the caller its random states and thread
count back. Results stay deterministic for a given seed."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.irl.config import IRLConfig  # noqa: E402
from narrowpass.irl.loss import trajectory_reward  # noqa: E402
from narrowpass.irl.maxent import train  # noqa: E402
from narrowpass.pipelines.evaluate import held_out_problems  # noqa: E402
from narrowpass.pipelines.policy_planner import DEFAULT_POLICY, PolicyPlanner  # noqa: E402


@pytest.fixture(scope="module")
def query():
    return held_out_problems("swap", 1)[0]


@pytest.fixture
def caller_threads():
    """The caller runs torch on 2 intra-op threads (restored afterwards)."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield 2
    torch.set_num_threads(before)


def test_policy_planner_leaves_threads_and_the_global_generators_alone(query, caller_threads):
    planner = PolicyPlanner(checkpoint=DEFAULT_POLICY, max_steps=15)
    torch.manual_seed(1234)
    np.random.seed(1234)
    torch_state, numpy_state = torch.random.get_rng_state(), np.random.get_state()[1].copy()
    result = planner.solve(query, 30.0, seed=5)
    assert torch.equal(torch.random.get_rng_state(), torch_state)
    np.testing.assert_array_equal(np.random.get_state()[1], numpy_state)
    assert torch.get_num_threads() == caller_threads
    assert result.path is not None and result.iterations == 15


def test_policy_planner_results_depend_on_the_query_seed_only(query):
    planner = PolicyPlanner(checkpoint=DEFAULT_POLICY, max_steps=15)
    torch.manual_seed(0)
    np.random.seed(0)
    first = planner.solve(query, 30.0, seed=5).path
    torch.manual_seed(1)  # the global generators play no part
    np.random.seed(1)
    again = planner.solve(query, 30.0, seed=5).path
    other = planner.solve(query, 30.0, seed=6).path
    np.testing.assert_array_equal(first, again)
    assert first.shape != other.shape or not np.array_equal(first, other)


def test_irl_training_is_seeded_and_leaves_the_global_generator_alone(random_problem_set):
    problems = random_problem_set(np.random.default_rng(0), 2, 4, 5)
    cfg = IRLConfig(iterations=3, hidden=8)
    torch.manual_seed(77)
    state = torch.random.get_rng_state()
    first = train(problems, cfg, progress=False).net
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.manual_seed(78)
    again = train(problems, cfg, progress=False).net
    feats = torch.as_tensor(problems.sample_feats)
    with torch.no_grad():
        np.testing.assert_array_equal(trajectory_reward(first, feats).numpy(), trajectory_reward(again, feats).numpy())


def test_ppo_training_gives_the_caller_its_random_states_and_threads_back(tmp_path, caller_threads):
    import random

    from narrowpass.rl.fast_ppo import FastPPOConfig, train_fast_ppo
    from narrowpass.rl.masked_policy import load_masked_policy

    cfg = FastPPOConfig(reward="hand", total_timesteps=64, num_worlds=1, n_steps=32, minibatch_size=32, n_epochs=1)
    random.seed(5)
    np.random.seed(5)
    torch.manual_seed(5)
    states = random.getstate(), np.random.get_state()[1].copy(), torch.random.get_rng_state()
    train_fast_ppo(cfg, tmp_path / "a", progress=False)  # on one thread (its default), then the caller's again
    assert random.getstate() == states[0]
    np.testing.assert_array_equal(np.random.get_state()[1], states[1])
    assert torch.equal(torch.random.get_rng_state(), states[2])
    assert torch.get_num_threads() == caller_threads
    # ... and the run itself depends on its seed only, not on the caller's states.
    torch.manual_seed(6)
    np.random.seed(6)
    random.seed(6)
    train_fast_ppo(cfg, tmp_path / "b", progress=False)
    a, b = (load_masked_policy(tmp_path / r / "policy.pt")[0].state_dict() for r in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
