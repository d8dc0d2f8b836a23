"""Tests of GAIL on the fast learner (narrowpass.rl.gail): the expert's step features, the
discriminator's loss and reward, the discriminators as PPO's reward hook, exact resume (GAIL's and
AIRL's), and the refusals."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.irl.features import FEATURE_NAMES, robot_features  # noqa: E402
from narrowpass.rl.airl import AIRLReward  # noqa: E402
from narrowpass.rl.config import DiscriminatorConfig  # noqa: E402
from narrowpass.rl.gail import GAILReward, expert_step_features  # noqa: E402
from narrowpass.rl.reward import Rollout  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402

HOOKS = {"gail": GAILReward.for_training, "airl": AIRLReward.for_training}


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
    disc = GAILReward(path, model, cfg, DiscriminatorConfig(lr=3e-3, epochs=4, minibatch_size=64), seed=0)
    rng = np.random.default_rng(0)
    ep = ds.episodes[0]
    # random-walk steps from the demonstration's states: the "policy"
    prev = np.repeat(ep.positions[:-1], 4, axis=0)
    goals = np.repeat(ep.goals[None], len(prev), axis=0)
    for _ in range(30):
        step = rng.uniform(-cfg.step_length, cfg.step_length, size=prev.shape)
        disc.reward(prev, prev + step, goals)  # prices and keeps the steps
        # as PPO's reward hook: it learns after the rollout and leaves the rewards as priced
        added, stats = disc.relabel(Rollout(np.zeros((1, 2 * len(prev))), np.ones((1, 2 * len(prev)), bool), None))
        assert added is None and not disc.pending
    assert stats["disc_expert_acc"] > 0.8 and stats["disc_policy_acc"] > 0.8, stats
    expert_r = disc.reward(ep.positions[:-1], ep.positions[1:], np.repeat(ep.goals[None], len(ep.positions) - 1, axis=0))
    random_step = prev + rng.uniform(-cfg.step_length, cfg.step_length, size=prev.shape)
    random_r = disc.reward(prev, random_step, goals)
    assert expert_r.mean() > random_r.mean() + 1.0
    disc.config = replace(disc.config, reward_form="logit")
    logit = disc.reward(prev, random_step, goals)
    np.testing.assert_allclose(np.maximum(-np.logaddexp(0.0, -logit), -disc.config.clip), random_r, atol=1e-6)
    disc.pending = []
    # the state round-trips
    other = GAILReward(path, model, cfg, seed=5)
    other.set_state(disc.state())
    f = torch.as_tensor(expert_step_features(path)[:50])
    with torch.no_grad():
        assert torch.equal(other.net(f), disc.net(f))


def _tiny(**kw):
    from narrowpass.rl.config import FastPPOConfig

    return FastPPOConfig(**{"num_worlds": 2, "n_steps": 16, "minibatch_size": 32, "n_epochs": 2, "max_steps": 30,
                            "checkpoint_every": 64, "total_timesteps": 64, **kw})


@pytest.mark.parametrize("reward, extra", [("gail", {}),
                                           ("airl", {"guidance": True, "normalize_reward": True, "geodesic_shaping": 10.0})])
def test_a_discriminator_reward_on_the_fast_learner_resumes_exactly(tiny_demos, tmp_path, reward, extra):
    """GAIL's and AIRL's (narrowpass.rl.airl.AIRLReward) runs: interrupted and resumed, the same
    policy and discriminator as one run."""
    from narrowpass.rl.config import MaskedPolicyConfig
    from narrowpass.rl.fast_ppo import train_fast_ppo
    from narrowpass.rl.masked_policy import load_masked_policy

    _, path = tiny_demos
    policy = MaskedPolicyConfig(guidance=extra.pop("guidance", False))
    cfg = _tiny(reward=reward, demos=str(path), policy=policy, **extra)
    hook = {"reward_hook": HOOKS[reward]}
    train_fast_ppo(replace(cfg, total_timesteps=128), tmp_path / "once", progress=False, **hook)
    train_fast_ppo(cfg, tmp_path / "twice", progress=False, **hook)
    train_fast_ppo(replace(cfg, total_timesteps=128), tmp_path / "twice", progress=False, **hook)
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
    # a state saved before the discriminator's config nested (flat disc_* fields, and disc_reward
    # under its first name, gail_reward) resumes with those settings
    st = torch.load(tmp_path / "once" / "state.pt", weights_only=True)
    old = json.loads(st["config"])
    disc = old.pop("discriminator")
    old.update(disc_hidden=disc["hidden"], disc_lr=disc["lr"], disc_epochs=disc["epochs"], gail_reward=disc["reward_form"])
    st["config"] = json.dumps(old)
    torch.save(st, tmp_path / "once" / "state.pt")
    train_fast_ppo(replace(cfg, total_timesteps=128), tmp_path / "once", progress=False, **hook)  # finished: nothing to do
    with pytest.raises(ConfigError, match="discriminator.reward_form='log_d', not 'logit'"):
        train_fast_ppo(replace(cfg, total_timesteps=192, discriminator=DiscriminatorConfig(reward_form="logit")),
                       tmp_path / "once", progress=False, **hook)
    with pytest.raises(ConfigError, match="pass its reward_hook"):  # the discriminator is the caller's to give
        train_fast_ppo(cfg, tmp_path / "none", progress=False)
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
        GAILReward(path, model, replace(ds.sim_config, robot_size=0.5))
    with pytest.raises(ConfigError, match="demos"):
        _tiny(reward="gail")
    with pytest.raises(ConfigError, match="maps"):
        _tiny(reward="gail", demos=str(path), maps="mix")
    with pytest.raises(ConfigError, match="discriminator.epochs"):
        DiscriminatorConfig(epochs=0)
    base = ["train", "--reward", "gail", "--demos", str(path), "--out", str(tmp_path / "g")]
    assert main([*base, "--goal-bonus", "auto"]) == 1
    assert "calibrates on a fixed reward" in capsys.readouterr().err
    assert main(["train", "--reward", "true", "--disc-reward", "logit", "--out", str(tmp_path / "t")]) == 1
    assert "--disc-reward" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="reward_form"):
        DiscriminatorConfig(reward_form="sqrt")
    from narrowpass.rl.fast_ppo import make_training_env

    with pytest.raises(ConfigError, match="serves reward='airl', not 'gail'"):
        AIRLReward.for_training(_tiny(reward="gail", demos=str(path)), None)
    with pytest.raises(ConfigError, match="takes no reward_hook"):
        make_training_env(_tiny(reward="true"), GAILReward.for_training)


def test_gail_and_airl_share_one_base_and_ppo_imports_neither():
    """Both discriminators are AdversarialReward's (its training loop, their logits), and PPO meets
    them only as a reward hook: rl/fast_ppo.py imports neither module."""
    import ast
    import inspect

    from narrowpass.rl import fast_ppo
    from narrowpass.rl.adversarial import AdversarialReward

    assert issubclass(GAILReward, AdversarialReward) and issubclass(AIRLReward, AdversarialReward)
    for cls in (GAILReward, AIRLReward):  # one loop: neither overrides it
        assert cls.train_on is AdversarialReward.train_on and cls.policy_reward is AdversarialReward.policy_reward
    imported = set()
    for node in ast.walk(ast.parse(inspect.getsource(fast_ppo))):
        if isinstance(node, ast.ImportFrom):
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert not {"narrowpass.rl.gail", "narrowpass.rl.airl"} & imported, imported
