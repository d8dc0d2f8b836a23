"""Tests of AIRL on the fast learner (narrowpass.rl.airl.AIRLReward): the demonstrations' observations
and log pi(a_E | o_E), the discriminator's logit and the rollout's rewards, the refusals (exact
resume: tests/test_gail.py, with GAIL's)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.irl.features import step_features  # noqa: E402
from narrowpass.rl.airl import AIRLReward  # noqa: E402
from narrowpass.rl.config import DiscriminatorConfig, MaskedPolicyConfig  # noqa: E402
from narrowpass.rl.masked_policy import MaskedPolicy, masked_log_probs  # noqa: E402
from narrowpass.rl.reward import Rollout  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402


def _airl(tiny_demos, guidance=True, **kw):
    ds, path = tiny_demos
    cfg = ds.sim_config
    model = CollisionModel(ds.grid, cfg.robot_size, cfg.margin)
    pc = MaskedPolicyConfig(guidance=guidance)
    return AIRLReward(path, model, cfg, pc, config=DiscriminatorConfig(**kw)), pc, ds, model


def test_the_demonstrations_are_seen_as_the_training_env_shows_them(tiny_demos):
    """Each demonstration step's image and goal input (guidance included) are the training env's
    observation of that state, its features those of its transition, its action a valid one."""
    from narrowpass.rl.bc import masked_demonstration_samples
    from narrowpass.rl.vec_env import RobotSlotVecEnv

    airl, pc, ds, model = _airl(tiny_demos)
    cfg = ds.sim_config
    index = masked_demonstration_samples(ds, list(range(len(ds))), pc.actions, pc.view_pixels, pc.mask_rule, True)[4]
    assert len(index) == len(airl.expert["action"])
    rng = np.random.default_rng(0)
    for row in rng.choice(len(index), size=6, replace=False):
        e, t, i = index[row]
        ep = ds.episodes[e]
        env = RobotSlotVecEnv(problems=[(ep.positions[t], ep.goals)], num_worlds=1, guidance=True,
                              config=replace(cfg, view_pixels=pc.view_pixels))
        obs = env.reset()
        np.testing.assert_array_equal(airl.expert["image"][row].numpy(), obs["image"][i])
        np.testing.assert_allclose(airl.expert["goal"][row].numpy(), obs["goal"][i], atol=1e-6)
        s, st = step_features(model, ep.positions[t][None], ep.positions[t + 1][None], ep.goals[None], cfg.step_length,
                              cfg.goal_tolerance)
        np.testing.assert_allclose(airl.expert["state"][row].numpy(), s[0, i], atol=1e-6)
        np.testing.assert_allclose(airl.expert["step"][row].numpy(), st[0, i], atol=1e-6)
        np.testing.assert_array_equal(airl.expert["mask"][row].numpy(), env.action_masks(pc.actions, pc.mask_rule)[i])


def test_expert_log_pi_is_the_masked_categorical_of_the_demonstrated_action(tiny_demos):
    airl, pc, _, _ = _airl(tiny_demos)
    torch.manual_seed(3)
    policy = MaskedPolicy(pc).eval()
    idx = torch.arange(0, len(airl.expert["action"]), 7)
    got = airl.expert_log_probs(policy, idx)
    e = airl.expert
    for j, k in enumerate(idx[:5].tolist()):  # one at a time, by hand
        logits, _ = policy(e["image"][k:k + 1], e["goal"][k:k + 1])
        logp = torch.log_softmax(logits.masked_fill(~e["mask"][k:k + 1], -torch.inf), dim=-1)
        assert torch.allclose(got[j], logp[0, e["action"][k]], atol=1e-6)
    assert torch.isfinite(got).all() and (got <= 0).all()
    with torch.no_grad():
        assert torch.allclose(got, masked_log_probs(policy(e["image"][idx], e["goal"][idx])[0], e["mask"][idx])
                              .gather(1, e["action"][idx, None]).squeeze(1))


def test_relabel_learns_to_tell_the_expert_and_prices_steps_by_its_logit(tiny_demos):
    airl, pc, ds, model = _airl(tiny_demos, lr=3e-3, epochs=4, minibatch_size=64)
    cfg = ds.sim_config
    torch.manual_seed(0)
    policy = MaskedPolicy(pc).eval()
    rng = np.random.default_rng(0)
    ep = ds.episodes[0]
    prev = np.repeat(ep.positions[:-1][:16], 2, axis=0)  # 32 worlds = 64 slots a step
    goals = np.repeat(ep.goals[None], len(prev), axis=0)
    t_len = 4
    for _ in range(25):  # random steps from demonstrated states, at a uniform policy's log pi
        for _ in range(t_len):
            r = airl.reward(prev, prev + rng.uniform(-cfg.step_length, cfg.step_length, size=prev.shape), goals)
            assert r.shape == (32, 2) and not r.any()  # priced after the rollout
        live = rng.random((t_len, 64)) < 0.9
        log_pi = np.full((t_len, 64), -np.log(pc.actions.size))
        rewards, stats = airl.relabel(Rollout(log_pi, live, policy))
        assert not airl.pending
    assert stats["disc_expert_acc"] > 0.8 and stats["disc_policy_acc"] > 0.8, stats
    assert rewards.shape == (t_len, 64) and not rewards[~live].any() and (rewards <= 0).all()
    # the rewards are log sigmoid(f(s, s') - log pi) of the updated discriminator, per slot (world-major)
    steps = [prev + rng.uniform(-cfg.step_length, cfg.step_length, size=prev.shape) for _ in range(t_len)]
    for st in steps:
        airl.reward(prev, st, goals)
    before = {k: v.clone() for k, v in airl.net.state_dict().items()}
    for group in airl.optimizer.param_groups:  # no change: the rewards are the current discriminator's
        group["lr"] = 0.0
    live = np.ones((t_len, 64), bool)
    log_pi = rng.uniform(-3, 0, size=(t_len, 64))
    rewards, _ = airl.relabel(Rollout(log_pi, live, policy))
    for k, v in airl.net.state_dict().items():
        assert torch.equal(v, before[k])
    s, f = step_features(model, prev, steps[2], goals, cfg.step_length, cfg.goal_tolerance)
    with torch.no_grad():
        logit = airl.net.f(torch.as_tensor(s.reshape(-1, s.shape[-1])), torch.as_tensor(f.reshape(-1, f.shape[-1])))
    expected = -np.logaddexp(0.0, -(logit.numpy().astype(np.float64) - log_pi[2]))
    np.testing.assert_allclose(rewards[2], np.maximum(expected, -airl.config.clip), rtol=1e-4, atol=1e-5)
    # the logit form, clipped
    airl.config = replace(airl.config, reward_form="logit")
    for st in steps:
        airl.reward(prev, st, goals)
    logits, _ = airl.relabel(Rollout(log_pi, live, policy))
    np.testing.assert_allclose(np.maximum(-np.logaddexp(0.0, -logits), -airl.config.clip), rewards, rtol=1e-4, atol=1e-5)
    with pytest.raises(RuntimeError, match="kept"):  # a rollout whose steps it did not see
        airl.relabel(Rollout(log_pi, live, policy))


def test_airl_refuses_what_it_cannot_do(tiny_demos, tmp_path, capsys):
    from narrowpass.cli import main
    from narrowpass.rl.config import FastPPOConfig

    ds, path = tiny_demos
    model = CollisionModel(ds.grid, 0.4)
    with pytest.raises(ConfigError, match="robot_size"):
        AIRLReward(path, model, replace(ds.sim_config, robot_size=0.5), MaskedPolicyConfig())
    with pytest.raises(ConfigError, match="reward_form"):
        AIRLReward(path, model, ds.sim_config, MaskedPolicyConfig(), config=DiscriminatorConfig(reward_form="sqrt"))
    with pytest.raises(ConfigError, match="vmax"):  # the policy would see other velocities than the expert's
        AIRLReward(path, model, replace(ds.sim_config, vmax=2.0), MaskedPolicyConfig())
    with pytest.raises(ConfigError, match="valid_actions_only"):  # log pi of another distribution than the expert's
        FastPPOConfig(reward="airl", demos=str(path), valid_actions_only=False)
    with pytest.raises(ConfigError, match="demos"):
        FastPPOConfig(reward="airl")
    with pytest.raises(ConfigError, match="maps"):
        FastPPOConfig(reward="airl", demos=str(path), maps="mix")
    base = ["train", "--reward", "airl", "--demos", str(path), "--out", str(tmp_path / "a")]
    assert main([*base, "--goal-bonus", "auto"]) == 1
    assert "AIRL's changes" in capsys.readouterr().err
