"""Labels from the local fallback (:mod:`narrowpass.pipelines.fallback_labels`) and the fast learner's
imitation term on them (``FastPPOConfig.imitation``): the nearest valid action against brute force,
the driven steps of a forced head-on crossing, resume and refusal of label folders, unreadable label
files, and the term's value and effect."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.pipelines import fallback_labels as fl  # noqa: E402
from narrowpass.pipelines.policy_fallback import PolicyFallbackPlanner  # noqa: E402
from narrowpass.pipelines.policy_planner import DEFAULT_POLICY, DrivenSteps, PolicyPlanner  # noqa: E402
from narrowpass.planning.space import PlanningProblem  # noqa: E402
from narrowpass.rl.bc import STEP_FIELDS, LabelFileError, load_labelled_steps  # noqa: E402
from narrowpass.rl.config import FastPPOConfig, MaskedPolicyConfig  # noqa: E402
from narrowpass.rl.fast_ppo import ImitationSteps, imitation_steps, train_fast_ppo  # noqa: E402
from narrowpass.rl.masked_policy import MaskedPolicy, load_masked_policy, masked_log_probs  # noqa: E402
from narrowpass.world.actions import ActionSet, nearest_valid_action  # noqa: E402
from test_policy_fallback import corridor_map, stopped  # noqa: E402

ACTIONS = ActionSet()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_nearest_valid_action_is_the_brute_force_one(seed):
    rng = np.random.default_rng(seed)
    velocity = rng.uniform(-1.5, 1.5, (7, 2))
    mask = rng.random((7, ACTIONS.size)) < 0.4
    mask[:, ACTIONS.stop] = True  # standing still is always valid
    got = nearest_valid_action(ACTIONS.velocities, velocity, mask)
    for v, m, a in zip(velocity, mask, got):
        assert m[a]
        best = min(np.linalg.norm(ACTIONS.velocities[b] - v) for b in np.flatnonzero(m))
        assert np.linalg.norm(ACTIONS.velocities[a] - v) == pytest.approx(best, abs=1e-12)


def test_the_fallback_s_driven_steps_are_labelled_with_each_robot_s_own_inputs():
    grid = corridor_map()
    problem = PlanningProblem(grid, np.array([[1.5, 0.75], [4.5, 0.75]]), np.array([[4.5, 0.75], [1.5, 0.75]]))
    planner = stopped(PolicyFallbackPlanner(max_steps=300, patience=10))
    planner.driven = DrivenSteps()
    result = planner.solve(problem, 10.0, seed=5)
    assert result.solved
    cfg = planner.masked.policy.config
    rows = planner.driven.arrays(cfg.channels, cfg.view_pixels, cfg.goal_size, cfg.actions.size)
    steps = int(result.stats["fallback_steps"])
    # both robots on every driven step until the first is parked on its goal, none of the policy's 10 steps
    assert steps < len(rows["target"]) <= 2 * steps
    assert rows["image"].shape[1:] == (cfg.channels, cfg.view_pixels, cfg.view_pixels) and rows["image"].dtype == np.uint8
    assert rows["mask"][np.arange(len(rows["target"])), rows["target"]].all()  # every label one of its own valid moves
    # one robot backs into the niche and waits there: the labels hold moves and standing still
    assert (rows["target"] == ACTIONS.stop).any() and (rows["target"] != ACTIONS.stop).any()
    assert (np.abs(rows["goal"][:, 3:]).sum(axis=1) > 0).all()  # the guidance input, as the policy read it
    alone = PolicyPlanner(max_steps=50)
    alone.driven = DrivenSteps()
    alone.solve(problem, 5.0, seed=5)
    assert len(alone.driven) == 0  # the policy alone drives nothing itself
    # a driven move the robot's own mask refuses is counted, not labelled with its nearest valid action
    kept = DrivenSteps()
    mask = np.zeros((2, ACTIONS.size), dtype=bool)
    mask[:, ACTIONS.stop] = True
    mask[1, 0] = True
    kept.add(np.zeros((2, 4, 25, 25), np.uint8), np.zeros((2, 5), np.float32), mask, ACTIONS.velocities[[0, 0]],
             np.array([True, True]), ACTIONS)
    assert kept.outside_mask == 1 and kept.rows["target"] == [0]
    assert DrivenSteps().arrays(4, 25, 5, 25)["image"].shape == (0, 4, 25, 25)


def _config(**kw):
    return fl.FallbackLabelsConfig(**{"families": ("puzzle",), "map_seeds": range(0, 2), "queries_per_map": 2,
                                      "time_budget": 2.0, **kw})


def test_labels_are_written_per_map_resume_and_refuse_other_settings(tmp_path, monkeypatch):
    summary = fl.generate_fallback_labels(_config(), tmp_path, progress=False)
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == ["puzzle-0.npz", "puzzle-1.npz"]
    assert summary["totals"]["queries"] == 4 and set(summary["maps"]) == {"puzzle:0", "puzzle:1"}
    steps = load_labelled_steps(tmp_path)
    assert len(steps["target"]) == summary["totals"]["labels"]
    assert fl.label_counts(summary, ["puzzle"])["puzzle"] == summary["totals"]
    (tmp_path / "puzzle-1.npz").unlink()

    labelled = []

    def fake(job):
        labelled.append(job.suite_map.label)
        return job.suite_map.label, {k: v[:0] for k, v in {**steps, "solved": np.zeros(0, bool)}.items()}, \
            {"queries": 2, "solved": 2, "with_labels": 0, "labels": 0}

    monkeypatch.setattr(fl, "label_map", fake)
    fl.generate_fallback_labels(_config(), tmp_path, progress=False)
    assert labelled == ["puzzle:1"]  # only the map without a file
    with pytest.raises(ConfigError, match="labels of other settings"):
        fl.generate_fallback_labels(_config(queries_per_map=4), tmp_path, progress=False)
    with pytest.raises(ConfigError, match="family"):
        _config(families=("castles",))


def _steps(n=40, goal=5, seed=0):
    rng = np.random.default_rng(seed)
    mask = rng.random((n, ACTIONS.size)) < 0.5
    mask[:, 0] = True
    return {"image": rng.integers(0, 256, (n, 4, 25, 25), dtype=np.uint8),
            "goal": rng.uniform(-1, 1, (n, goal)).astype(np.float32), "mask": mask,
            "target": np.zeros(n, dtype=np.int64)}


def test_unreadable_or_foreign_label_files_are_refused_by_name(tmp_path):
    good = _steps()
    np.savez(tmp_path / "a.npz", **good)
    assert len(load_labelled_steps(tmp_path / "a.npz")["target"]) == 40
    (tmp_path / "t.npz").write_bytes((tmp_path / "a.npz").read_bytes()[:500])
    with pytest.raises(LabelFileError, match="t.npz"):
        load_labelled_steps(tmp_path / "t.npz")
    np.savez(tmp_path / "b.npz", **{**good, "target": np.full(40, ACTIONS.size, dtype=np.int64)})
    with pytest.raises(LabelFileError, match="b.npz: a target that is not one of its row's valid actions"):
        load_labelled_steps(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", **_steps(goal=3))
    with pytest.raises(LabelFileError, match="c.npz: rows of views, goal inputs and masks"):
        load_labelled_steps([tmp_path / "a.npz", tmp_path / "c.npz"])
    np.savez(tmp_path / "e.npz", **{**good, "mask": good["mask"].astype(np.int8)})
    with pytest.raises(LabelFileError, match="e.npz: mask of another type"):
        load_labelled_steps(tmp_path / "e.npz")
    np.savez(tmp_path / "d.npz", **{k: v for k, v in good.items() if k != "mask"})
    with pytest.raises(LabelFileError, match="d.npz"):
        load_labelled_steps(tmp_path / "d.npz")
    with pytest.raises(LabelFileError, match="nothing-here: not a readable label file"):
        load_labelled_steps(tmp_path / "nothing-here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LabelFileError, match="empty: no label file"):
        load_labelled_steps(tmp_path / "empty")
    assert set(STEP_FIELDS) == set(good)


def test_the_imitation_term_is_the_masked_cross_entropy_of_the_drawn_steps(tmp_path):
    steps = _steps()
    steps["target"] = np.array([np.flatnonzero(m)[-1] for m in steps["mask"]])
    policy = MaskedPolicy(MaskedPolicyConfig(guidance=True))
    term = ImitationSteps(steps)
    gen = torch.Generator().manual_seed(3)
    got = term.loss(policy, 16, gen)
    idx = torch.randint(40, (16,), generator=torch.Generator().manual_seed(3))
    logits, _ = policy(torch.from_numpy(steps["image"])[idx], torch.from_numpy(steps["goal"])[idx])
    want = -masked_log_probs(logits, torch.from_numpy(steps["mask"])[idx]).gather(
        1, torch.from_numpy(steps["target"])[idx][:, None]).mean()
    assert float(got.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    np.savez(tmp_path / "s.npz", **steps)
    with pytest.raises(ConfigError, match="imitation.*goal rows are \\(5,\\), this run's policy reads \\(3,\\)"):
        imitation_steps(FastPPOConfig(imitation=str(tmp_path / "s.npz")))
    for kw, match in (({"imitation_coef": -1.0}, "imitation_coef"), ({"imitation_batch": 0}, "imitation_batch"),
                      ({"imitation": "x", "reward": "gail", "demos": "d.h5"}, "imitation")):
        with pytest.raises(ConfigError, match=match):
            FastPPOConfig(**kw)


def test_ppo_with_the_imitation_term_raises_the_labels_likelihood(tmp_path):
    policy, _ = load_masked_policy(DEFAULT_POLICY)
    steps = _steps(goal=policy.config.goal_size)
    steps["target"] = np.array([np.flatnonzero(m)[-1] for m in steps["mask"]])  # a rule PPO's reward knows nothing of
    np.savez(tmp_path / "labels.npz", **steps)

    def likelihood(p):
        with torch.no_grad():
            logits, _ = p(torch.from_numpy(steps["image"]), torch.from_numpy(steps["goal"]))
            return float(masked_log_probs(logits, torch.from_numpy(steps["mask"])).gather(
                1, torch.from_numpy(steps["target"])[:, None]).mean())

    base = FastPPOConfig(num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=2, max_steps=30, total_timesteps=128,
                         policy=policy.config, init_policy=str(DEFAULT_POLICY), maps="mix", map_mix=replace(
                             FastPPOConfig().map_mix, families=("puzzle",)), reward="hand")
    for name, cfg in (("plain", base), ("imitating", replace(base, imitation=str(tmp_path), imitation_coef=5.0))):
        train_fast_ppo(cfg, tmp_path / name, progress=False)
    plain, _ = load_masked_policy(tmp_path / "plain" / "policy.pt")
    imitating, meta = load_masked_policy(tmp_path / "imitating" / "policy.pt")
    assert likelihood(imitating) > likelihood(plain) + 0.5
    curve = (tmp_path / "imitating" / "curve.json").read_text()
    assert "imitation_loss" in curve and "imitation_loss" not in (tmp_path / "plain" / "curve.json").read_text()


def test_ppo_with_the_imitation_term_resumes_exactly_and_refuses_other_steps(tmp_path):
    policy, _ = load_masked_policy(DEFAULT_POLICY)
    steps = _steps(goal=policy.config.goal_size)
    np.savez(tmp_path / "labels.npz", **steps)
    cfg = FastPPOConfig(num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=2, max_steps=30, total_timesteps=128,
                        checkpoint_every=64, policy=policy.config, init_policy=str(DEFAULT_POLICY), maps="mix",
                        map_mix=replace(FastPPOConfig().map_mix, families=("puzzle",)), imitation=str(tmp_path / "labels.npz"))
    train_fast_ppo(cfg, tmp_path / "once", progress=False)
    train_fast_ppo(replace(cfg, total_timesteps=64), tmp_path / "twice", progress=False)
    train_fast_ppo(cfg, tmp_path / "twice", progress=False)
    a, _ = load_masked_policy(tmp_path / "once" / "policy.pt")
    b, _ = load_masked_policy(tmp_path / "twice" / "policy.pt")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    np.savez(tmp_path / "labels.npz", **_steps(goal=policy.config.goal_size, seed=1))
    with pytest.raises(ConfigError, match="imitation.*trained on the imitation steps 40 steps, sha256"):
        train_fast_ppo(replace(cfg, total_timesteps=192), tmp_path / "twice", progress=False)
    with pytest.raises(ConfigError, match="imitation.*nowhere.npz: not a readable label file"):
        train_fast_ppo(replace(cfg, imitation=str(tmp_path / "nowhere.npz")), tmp_path / "third", progress=False)


def test_the_labels_command_prints_the_counts_and_train_reads_its_folder(tmp_path, capsys):
    from narrowpass.cli import main

    out = tmp_path / "labels"
    assert main(["labels", "--families", "puzzle", "--map-seeds", "0:1", "--queries-per-map", "2", "--convention",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "puzzle" in printed and f"--imitation {out}" in printed
    summary = (out / "labels.json").read_text()
    assert '"convention": true' in summary and '"map_seeds": "0:1"' in summary
    assert main(["labels", "--families", "castles", "--out", str(out)]) == 1  # refused in one line, by its option
    assert "--families: unknown map family 'castles'" in capsys.readouterr().err
