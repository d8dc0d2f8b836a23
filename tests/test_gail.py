"""Tests of GAIL on the fast learner (narrowpass.rl.gail): the expert's step features, the
discriminator's loss and reward, exact resume (GAIL's and AIRL's), and the refusals."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.errors import ConfigError  # noqa: E402
from narrowpass.geometry import CollisionModel  # noqa: E402
from narrowpass.irl.features import FEATURE_NAMES, robot_features  # noqa: E402
from narrowpass.rl.gail import Discriminator, expert_step_features  # noqa: E402


def test_expert_step_features_are_every_robot_step_before_both_arrive(tiny_demos):
    ds, path = tiny_demos
    rows = expert_step_features(path)
    cfg = ds.sim_config
    model = CollisionModel(ds.grid, cfg.robot_size, cfg.margin)
    expected = []
    for ep in ds.episodes:
        f = robot_features(model, ep.positions[None], ep.goals[None], cfg.step_length, cfg.goal_tolerance)[0]
        at_goal = f[:, :, FEATURE_NAMES.index("at_goal")] > 0.5
        for t in range(1, len(f)):
            if not at_goal[t - 1].all():
                expected.extend(f[t])
    np.testing.assert_array_equal(rows, np.asarray(expected, dtype=np.float32))


def test_the_discriminator_tells_the_expert_from_random_steps_and_rewards_the_expert(tiny_demos):
    ds, path = tiny_demos
    cfg = ds.sim_config
    model = CollisionModel(ds.grid, cfg.robot_size, cfg.margin)
    disc = Discriminator(path, model, cfg, lr=3e-3, epochs=4, minibatch_size=64, seed=0)
    rng = np.random.default_rng(0)
    ep = ds.episodes[0]
    # random-walk steps from the demonstration's states: the "policy"
    prev = np.repeat(ep.positions[:-1], 4, axis=0)
    goals = np.repeat(ep.goals[None], len(prev), axis=0)
    for _ in range(30):
        step = rng.uniform(-cfg.step_length, cfg.step_length, size=prev.shape)
        disc.reward(prev, prev + step, goals)  # prices and keeps the steps
        stats = disc.update()
        assert not disc.pending
    assert stats["disc_expert_acc"] > 0.8 and stats["disc_policy_acc"] > 0.8, stats
    expert_r = disc.reward(ep.positions[:-1], ep.positions[1:], np.repeat(ep.goals[None], len(ep.positions) - 1, axis=0))
    random_step = prev + rng.uniform(-cfg.step_length, cfg.step_length, size=prev.shape)
    random_r = disc.reward(prev, random_step, goals)
    assert expert_r.mean() > random_r.mean() + 1.0
    disc.form = "logit"
    logit = disc.reward(prev, random_step, goals)
    np.testing.assert_allclose(np.maximum(-np.logaddexp(0.0, -logit), -disc.clip), random_r, atol=1e-6)
    disc.pending = []
    # the state round-trips
    other = Discriminator(path, model, cfg, seed=5)
    other.set_state(disc.state())
    f = torch.as_tensor(expert_step_features(path)[:50])
    with torch.no_grad():
        assert torch.equal(other.net(f), disc.net(f))


def _tiny(**kw):
    from narrowpass.rl.fast_ppo import FastPPOConfig

    return FastPPOConfig(**{"num_worlds": 2, "n_steps": 16, "minibatch_size": 32, "n_epochs": 2, "max_steps": 30,
                            "checkpoint_every": 64, "total_timesteps": 64, **kw})


@pytest.mark.parametrize("reward, extra", [("gail", {}),
                                           ("airl", {"guidance": True, "normalize_reward": True, "geodesic_shaping": 10.0})])
def test_a_discriminator_reward_on_the_fast_learner_resumes_exactly(tiny_demos, tmp_path, reward, extra):
    """GAIL's and AIRL's (narrowpass.rl.airl.FastAIRL) runs: interrupted and resumed, the same
    policy and discriminator as one run."""
    from narrowpass.rl.fast_ppo import train_fast_ppo
    from narrowpass.rl.masked_policy import load_masked_policy

    _, path = tiny_demos
    cfg = _tiny(reward=reward, demos=str(path), **extra)
    train_fast_ppo(replace(cfg, total_timesteps=128), tmp_path / "once", progress=False)
    train_fast_ppo(cfg, tmp_path / "twice", progress=False)
    train_fast_ppo(replace(cfg, total_timesteps=128), tmp_path / "twice", progress=False)
    a, _ = load_masked_policy(tmp_path / "once" / "policy.pt")
    b, _ = load_masked_policy(tmp_path / "twice" / "policy.pt")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    rows = [r for r in json.loads((tmp_path / "once" / "curve.json").read_text()) if "update_steps" in r]
    assert len(rows) == 2 and all("disc_loss" in r and 0.0 <= r["disc_policy_acc"] <= 1.0 for r in rows)
    st_once = torch.load(tmp_path / "once" / "state.pt", weights_only=True)["discriminator"]["net"]
    st_twice = torch.load(tmp_path / "twice" / "state.pt", weights_only=True)["discriminator"]["net"]
    for k, v in st_once.items():
        assert torch.equal(v, st_twice[k]), k
    # a state saved before disc_reward had its name (gail_reward) resumes with that setting
    st = torch.load(tmp_path / "once" / "state.pt", weights_only=True)
    old = json.loads(st["config"])
    old["gail_reward"] = old.pop("disc_reward")
    st["config"] = json.dumps(old)
    torch.save(st, tmp_path / "once" / "state.pt")
    train_fast_ppo(replace(cfg, total_timesteps=128), tmp_path / "once", progress=False)  # finished: nothing to do
    with pytest.raises(ConfigError, match="disc_reward='log_d', not 'logit'"):
        train_fast_ppo(replace(cfg, total_timesteps=192, disc_reward="logit"), tmp_path / "once", progress=False)
    if reward == "airl":
        from narrowpass.irl.checkpoint import load_checkpoint, load_reward

        assert all(r["airl_reward"] <= 0.0 for r in rows)  # log D
        g, _ = load_reward(tmp_path / "once" / "reward.pt")  # AIRL's g, a reward checkpoint
        assert load_checkpoint(tmp_path / "once" / "reward.pt")["iteration"] == 2  # one update per rollout
        for k, v in g.state_dict().items():
            assert torch.equal(v, st_once[f"g.{k}"]), k


def test_gail_refuses_what_it_cannot_do(tiny_demos, tmp_path, capsys):
    from narrowpass.cli import main

    ds, path = tiny_demos
    model = CollisionModel(ds.grid, 0.4)
    with pytest.raises(ConfigError, match="robot_size"):  # demonstrations of another robot than the training world's
        Discriminator(path, model, replace(ds.sim_config, robot_size=0.5))
    with pytest.raises(ConfigError, match="demos"):
        _tiny(reward="gail")
    with pytest.raises(ConfigError, match="maps"):
        _tiny(reward="gail", demos=str(path), maps="mix")
    with pytest.raises(ConfigError, match="disc_epochs"):
        _tiny(reward="gail", demos=str(path), disc_epochs=0)
    base = ["train", "--reward", "gail", "--demos", str(path), "--out", str(tmp_path / "g")]
    assert main([*base, "--goal-bonus", "auto"]) == 1
    assert "calibrates on a fixed reward" in capsys.readouterr().err
    assert main([*base, "--learner", "sb3"]) == 1
    assert "--learner fast" in capsys.readouterr().err
    assert main(["train", "--reward", "true", "--disc-reward", "logit", "--out", str(tmp_path / "t")]) == 1
    assert "--disc-reward" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="disc_reward"):
        _tiny(reward="gail", demos=str(path), disc_reward="sqrt")
