"""Tests of memory as a stack of past views (narrowpass.rl.frame_stack, ``MaskedPolicyConfig.frames``):
the ring buffer and the wrapped training env against brute-force lists of each slot's past views
over random episode ends, ``frames=1`` unchanged (the stacking at one view is the identity in PPO),
``expand_frames`` acting exactly as the policy it widens (logits, the planner's path), checkpoints
and their old format, the configs' refusals, PPO with two views resuming exactly, and the ONNX
export of a three-view policy against torch and NumPy."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.pipelines.evaluate import held_out_problems  # noqa: E402
from narrowpass.pipelines.policy_planner import DEFAULT_POLICY, PolicyPlanner  # noqa: E402
from narrowpass.rl import fast_ppo  # noqa: E402
from narrowpass.rl.config import BCConfig, FastPPOConfig, MaskedPolicyConfig  # noqa: E402
from narrowpass.rl.frame_stack import FrameStack, FrameStackVecEnv, stack_frames  # noqa: E402
from narrowpass.rl.masked_policy import (  # noqa: E402
    MaskedPolicy,
    NumpyForward,
    expand_frames,
    load_masked_policy,
    save_masked_policy,
)
from narrowpass.rl.vec_env import RobotSlotVecEnv  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402
from narrowpass.world.sim import SimConfig  # noqa: E402

SHIPPED, _ = load_masked_policy(DEFAULT_POLICY)


def _brute_force(history: list[np.ndarray], frames: int) -> np.ndarray:
    """A slot's input from the list of its episode's views so far: the newest first, the first view
    repeated where the episode is shorter than ``frames``."""
    picks = [history[max(len(history) - 1 - j, 0)] for j in range(frames)]
    return np.concatenate(picks, axis=0)


@pytest.mark.parametrize("frames", [1, 2, 3, 5])
def test_the_ring_buffer_is_each_slots_own_past_views_over_random_episode_ends(frames):
    rng = np.random.default_rng(frames)
    slots, shape = 6, (4, 3, 3)
    stack = FrameStack(slots, frames, shape)
    views = rng.integers(0, 256, (slots, *shape), dtype=np.uint8)
    got = stack.reset(views)
    histories = [[v] for v in views]
    np.testing.assert_array_equal(got, np.stack([_brute_force(h, frames) for h in histories]))
    for _ in range(40):
        views = rng.integers(0, 256, (slots, *shape), dtype=np.uint8)
        ended = rng.random(slots) < 0.2
        ends = np.flatnonzero(ended)
        if ends.size:  # the last view of an episode, stacked with that episode's earlier ones
            np.testing.assert_array_equal(stack.peek(views[ends], ends),
                                          np.stack([_brute_force(histories[k] + [views[k]], frames) for k in ends]))
            views = views.copy()
            views[ends] = rng.integers(0, 256, (len(ends), *shape), dtype=np.uint8)  # the next episode's first
        got = stack.push(views, reset=ended)
        for k in range(slots):
            histories[k] = [views[k]] if ended[k] else histories[k] + [views[k]]
        assert got.shape == (slots, 4 * frames, 3, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, np.stack([_brute_force(h, frames) for h in histories]))
    copy = FrameStack(slots, frames, shape)
    copy.set_state(stack.state())
    np.testing.assert_array_equal(copy.stacked(), stack.stacked())


def test_the_wrapped_env_stacks_each_slots_own_views_and_restarts_them_with_its_episodes():
    """Against the same env unwrapped: every observation (terminal ones too) is the brute-force stack
    of the slot's own views in its episode; episodes end every few steps (max_steps=5)."""
    frames = 3

    def env():
        return RobotSlotVecEnv(scenario=("swap", "follow"), num_worlds=3, seed=4, config=SimConfig(max_steps=5, view_pixels=25))

    raw, stacked = env(), stack_frames(env(), frames)
    assert isinstance(stacked, FrameStackVecEnv) and stack_frames(raw, 1) is raw
    assert stacked.observation_space["image"].shape == (12, 25, 25)
    assert stacked.observation_space["goal"] == raw.observation_space["goal"]
    obs_raw, obs = raw.reset(), stacked.reset()
    histories = [[v] for v in obs_raw["image"]]
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(14):
        np.testing.assert_array_equal(obs["image"], np.stack([_brute_force(h, frames) for h in histories]))
        np.testing.assert_array_equal(obs["goal"], obs_raw["goal"])
        assert stacked.observation_space.contains({k: v[0] for k, v in obs.items()})
        actions = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
        obs_raw, _, dones_raw, infos_raw = raw.step(actions)
        obs, _, dones, infos = stacked.step(actions)
        np.testing.assert_array_equal(dones, dones_raw)
        for k in range(6):
            if dones[k]:
                ends += 1
                terminal = infos_raw[k]["terminal_observation"]["image"]
                np.testing.assert_array_equal(infos[k]["terminal_observation"]["image"],
                                              _brute_force(histories[k] + [terminal], frames))
                histories[k] = [obs_raw["image"][k]]
            else:
                histories[k].append(obs_raw["image"][k])
    assert ends >= 6
    # a state restores the stack: both go on alike
    state = stacked.state()
    other = stack_frames(env(), frames)
    restored = other.set_state(state)
    np.testing.assert_array_equal(restored["image"], obs["image"])
    actions = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
    np.testing.assert_array_equal(other.step(actions)[0]["image"], stacked.step(actions)[0]["image"])
    with pytest.raises(ValueError, match="newest views"):
        other.set_state({**state, "frame_stack.buffer": np.zeros_like(state["frame_stack.buffer"])})


def test_expand_frames_gives_the_policy_it_widens_exactly():
    wide = expand_frames(SHIPPED, 3)
    assert wide.config == replace(SHIPPED.config, frames=3) and wide.config.channels == 12
    rng = np.random.default_rng(1)
    views = np.where(rng.random((32, 12, 25, 25)) < 0.2, 255, 0).astype(np.uint8)  # older views unlike the newest
    goal = rng.uniform(-1, 1, (32, 5)).astype(np.float32)
    np.testing.assert_array_equal(NumpyForward(wide)(views, goal), NumpyForward(SHIPPED)(views[:, :4], goal))
    with torch.no_grad():
        got = wide(torch.from_numpy(views), torch.from_numpy(goal))
        want = SHIPPED(torch.from_numpy(np.ascontiguousarray(views[:, :4])), torch.from_numpy(goal))
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    with pytest.raises(ConfigError, match="init_policy"):
        expand_frames(wide, 2)


def test_checkpoints_record_frames_and_old_ones_read_as_one_view(tmp_path):
    assert SHIPPED.config.frames == 1  # written before the field existed
    policy = MaskedPolicy(MaskedPolicyConfig(frames=3))
    save_masked_policy(tmp_path / "p.pt", policy, {})
    back, _ = load_masked_policy(tmp_path / "p.pt")
    assert back.config.frames == 3 and back.conv[0].weight.shape[1] == 12
    with pytest.raises(ConfigError, match="frames"):
        MaskedPolicyConfig(frames=0)
    with pytest.raises(ConfigError, match="frames"):
        BCConfig(demos="demos.h5", policy=MaskedPolicyConfig(frames=2))
    with pytest.raises(ConfigError, match="frames"):
        FastPPOConfig(reward="airl", demos="demos.h5", policy=MaskedPolicyConfig(frames=2))


def test_a_policy_with_memory_solves_a_reference_query_as_the_policy_it_widens(tmp_path):
    """The planner feeds a three-view policy its stacked views; widened from the shipped policy it
    takes the shipped policy's path exactly, valid and exact."""
    save_masked_policy(tmp_path / "p3.pt", expand_frames(SHIPPED, 3), {})
    problem = held_out_problems("swap", 1)[0]
    one = PolicyPlanner(DEFAULT_POLICY).solve(problem, 30.0, seed=3)
    three = PolicyPlanner(tmp_path / "p3.pt").solve(problem, 30.0, seed=3)
    model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
    assert three.status.name == "EXACT" and model.path_valid(np.asarray(three.path, dtype=np.float64))
    np.testing.assert_allclose(three.path[[0, -1]], [problem.q_start, problem.q_goal])
    np.testing.assert_array_equal(three.path, one.path)


def _tiny(**kw):
    return FastPPOConfig(**{"num_worlds": 2, "n_steps": 16, "minibatch_size": 32, "n_epochs": 2, "max_steps": 30,
                            "checkpoint_every": 64, "total_timesteps": 64, **kw})


def test_one_view_trains_as_before_the_stack_existed(tmp_path, monkeypatch):
    """``frames=1`` wraps nothing; forcing the stack of one view around the env gives the same parameters."""
    config = _tiny(total_timesteps=128)
    assert fast_ppo.make_training_env(config)[1].__class__ is RobotSlotVecEnv
    a, _ = load_masked_policy(fast_ppo.train_fast_ppo(config, tmp_path / "plain", progress=False))
    monkeypatch.setattr(fast_ppo, "stack_frames", FrameStackVecEnv)
    assert isinstance(fast_ppo.make_training_env(config)[1], FrameStackVecEnv)
    b, _ = load_masked_policy(fast_ppo.train_fast_ppo(config, tmp_path / "stacked", progress=False))
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_ppo_with_two_views_resumes_exactly(tmp_path):
    policy = MaskedPolicyConfig(frames=2)
    fast_ppo.train_fast_ppo(_tiny(policy=policy, total_timesteps=256), tmp_path / "once", progress=False)
    fast_ppo.train_fast_ppo(_tiny(policy=policy, total_timesteps=128), tmp_path / "twice", progress=False)
    st = torch.load(tmp_path / "twice" / "state.pt", weights_only=True)
    assert st["env"]["frame_stack.buffer"].shape == (4, 2, 4, 25, 25)
    fast_ppo.train_fast_ppo(_tiny(policy=policy, total_timesteps=256), tmp_path / "twice", progress=False)
    a, _ = load_masked_policy(tmp_path / "once" / "policy.pt")
    b, meta = load_masked_policy(tmp_path / "twice" / "policy.pt")
    assert a.config.frames == 2 and meta["num_timesteps"] == 256
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    curves = [[c for c in json.loads((tmp_path / run / "curve.json").read_text()) if "success" in c]
              for run in ("once", "twice")]
    assert curves[0] == curves[1] and len(curves[0]) >= 4  # episodes ended, so stacks restarted


def test_ppo_from_a_policy_of_one_view_starts_as_it(tmp_path):
    """``init_policy`` of one view for a run of three: widened by expand_frames, the same first actions."""
    save_masked_policy(tmp_path / "one.pt", load_masked_policy(
        Path(__file__).resolve().parent.parent / "src" / "narrowpass" / "data" / "policy_reference.pt")[0], {})
    worker = fast_ppo.PPOWorker(_tiny(init_policy=str(tmp_path / "one.pt"), policy=MaskedPolicyConfig(frames=3)))
    start, _ = load_masked_policy(tmp_path / "one.pt")
    assert worker.policy.config.frames == 3 and worker.obs["image"].shape[1] == 12
    with torch.no_grad():
        got = worker.policy(torch.from_numpy(worker.obs["image"]), torch.from_numpy(worker.obs["goal"]))[0]
        want = start(torch.from_numpy(np.ascontiguousarray(worker.obs["image"][:, :4])),
                     torch.from_numpy(worker.obs["goal"]))[0]
    assert torch.equal(got, want)


@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None, reason="needs the onnx extra")
def test_onnx_export_of_three_views_gives_torchs_and_numpys_logits(tmp_path):
    from narrowpass.planning.space import PlanningProblem
    from narrowpass.rl.export import OnnxPolicy, export_onnx, policy_contract, record_inputs
    from narrowpass.world.problems import draw_problem

    policy = expand_frames(SHIPPED, 3)
    with torch.no_grad():  # weights on the older views, so that the check sees them wired
        w = policy.conv[0].weight
        w[:, 4:] = torch.from_numpy(np.random.default_rng(2).normal(0.0, 0.1, tuple(w[:, 4:].shape)).astype(np.float32))
    save_masked_policy(tmp_path / "p3.pt", policy, {})
    runner = OnnxPolicy(export_onnx(tmp_path / "p3.pt", tmp_path / "p3.onnx", check_observations=64))
    assert runner.config.frames == 3 and runner.contract["frames"] == 3 == policy_contract(policy.config)["frames"]
    problems = [PlanningProblem(d.grid, d.starts, d.goals) for d in (draw_problem("narrow_passage", s, 5)
                                                                     for s in ("swap", "follow"))]
    inputs = record_inputs(policy, problems, 200, seed=1)
    assert inputs.view.shape == (200, 12, 25, 25)
    assert (inputs.view[:, :4] != inputs.view[:, 4:8]).any()  # the robots moved: older views differ
    got = runner.run(inputs.view, inputs.goal, inputs.mask, inputs.guidance)
    with torch.no_grad():
        want = policy(torch.from_numpy(inputs.view), torch.from_numpy(inputs.network_goal()))[0].numpy()
    assert np.abs(got.logits - want).max() <= 1e-5
    assert np.abs(NumpyForward(policy)(inputs.view, inputs.network_goal()) - want).max() <= 1e-5
    with pytest.raises(ConfigError, match="view"):
        runner.run(inputs.view[:, :4], inputs.goal, inputs.mask, inputs.guidance)
