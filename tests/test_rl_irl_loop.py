"""Tests of the RL-IRL loop (narrowpass.pipelines.rl_irl_loop): the masked policy's rollouts and their exact
probabilities, the sets offered to the expert and its Boltzmann choice, the conditional-logit
loss of observed choices, reward updates with those choices and a trust region, and the loop
itself (runs, resumes, refuses)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.irl.features import NUM_FEATURES  # noqa: E402
from narrowpass.irl.loss import ChoiceRecords, trajectory_reward  # noqa: E402
from narrowpass.irl.networks import reward_network  # noqa: E402
from narrowpass.maps import narrow_passage  # noqa: E402
from narrowpass.pipelines.config import LoopConfig  # noqa: E402
from narrowpass.pipelines.policy_proposal import MaskedPolicyRollouts  # noqa: E402
from narrowpass.pipelines.rl_irl_loop import expert_choices, importance_stratum_ess, offered_sets  # noqa: E402
from narrowpass.rl.config import FastPPOConfig, MaskedPolicyConfig  # noqa: E402
from narrowpass.rl.masked_policy import MaskedPolicy, MaskedPolicyController  # noqa: E402
from narrowpass.world.actions import valid_action_mask  # noqa: E402
from narrowpass.world.sim import SimConfig, TwoRobotSim  # noqa: E402

# short problems in the reference map's left room (free positions of its held-out queries)
STARTS = np.array([[[1.33, 5.85], [1.49, 2.92]], [[2.19, 4.43], [1.04, 3.9]]])
GOALS = np.array([[[2.19, 4.43], [1.04, 3.9]], [[1.33, 5.85], [1.49, 2.92]]])


def _policy(guidance: bool = False, seed: int = 0) -> MaskedPolicy:
    torch.manual_seed(seed)
    return MaskedPolicy(MaskedPolicyConfig(guidance=guidance)).eval()


def _replayed_log_q(policy, grid, cfg, pos, goals, guidance):
    """Recover each robot's action from its move (under the mask no valid move is refused) and sum
    the policy's log-probabilities of those actions along the recorded states."""
    from narrowpass.world.geodesic import guidance_distance

    controller = MaskedPolicyController(policy)
    actions = policy.config.actions
    m = len(pos)
    sim = TwoRobotSim(grid, cfg, num_envs=m)
    sim.reset(pos[:, 0], goals)
    geo = guidance_distance(sim.collision_model)
    expected = np.zeros(m)
    for t in range(pos.shape[1] - 1):
        active = sim.active.copy()
        images, goal3 = sim.observe()
        goal = np.concatenate([goal3, geo.guide(sim.positions.reshape(-1, 2), sim.goals.reshape(-1, 2)).reshape(m, 2, 2)],
                              axis=-1) if guidance else goal3
        mask = valid_action_mask(sim.collision_model, sim.positions, active, actions, cfg.step_length)
        lp = controller.log_probs(images, goal, mask)
        index = actions.nearest((pos[:, t + 1] - pos[:, t]) / cfg.dt, cfg.vmax)
        assert np.isfinite(lp[active][np.arange(active.sum()), index[active]]).all()  # a valid action
        expected += np.where(active, np.take_along_axis(lp, index[..., None], axis=-1)[..., 0], 0.0).sum(axis=1)
        sim.step(actions.velocities[index] * cfg.vmax)
        np.testing.assert_allclose(sim.positions, pos[:, t + 1], atol=1e-9)
    return expected


@pytest.mark.parametrize("guidance", [False, True])
def test_masked_rollouts_carry_the_exact_probability_of_their_actions(guidance):
    grid = narrow_passage()
    cfg = SimConfig()
    policy = _policy(guidance)
    pos, log_q, reached = MaskedPolicyRollouts(policy, cfg).sample(grid, STARTS, GOALS, 3, 12, np.random.default_rng(4))
    assert pos.shape == (6, 13, 2, 2) and log_q.shape == (6,) and reached.shape == (6,)
    np.testing.assert_array_equal(pos[:, 0], np.repeat(STARTS, 3, axis=0))
    again = MaskedPolicyRollouts(policy, cfg).sample(grid, STARTS, GOALS, 3, 12, np.random.default_rng(4))
    np.testing.assert_array_equal(again[0], pos)  # the same seed, the same rollouts
    goals = np.repeat(GOALS, 3, axis=0)
    np.testing.assert_allclose(log_q, _replayed_log_q(policy, grid, cfg, pos, goals, guidance), rtol=1e-4)  # float32 logits
    at_goal = (np.linalg.norm(pos[:, -1] - goals, axis=-1) <= cfg.goal_tolerance).all(-1)
    np.testing.assert_array_equal(reached, at_goal)


def test_masked_rollouts_of_a_policy_with_memory_stack_each_robots_own_views():
    """A one-view policy widened to three views (older views' weights zero) rolls out exactly as
    the one-view policy: the stack feeds the policy its own newest view first."""
    from narrowpass.rl.masked_policy import expand_frames

    grid, cfg, policy = narrow_passage(), SimConfig(), _policy(True)
    one = MaskedPolicyRollouts(policy, cfg).sample(grid, STARTS, GOALS, 2, 10, np.random.default_rng(2))
    three = MaskedPolicyRollouts(expand_frames(policy, 3), cfg).sample(grid, STARTS, GOALS, 2, 10, np.random.default_rng(2))
    np.testing.assert_array_equal(one[0], three[0])
    np.testing.assert_allclose(one[1], three[1], rtol=1e-6)


def test_masked_rollouts_in_chunks_keep_each_rollout_with_its_own_probability(monkeypatch):
    grid = narrow_passage()
    cfg = SimConfig()
    policy = _policy(True)
    monkeypatch.setattr(MaskedPolicyRollouts, "CHUNK", 1)  # one problem at a time
    pos, log_q, reached = MaskedPolicyRollouts(policy, cfg).sample(grid, STARTS, GOALS, 2, 8, np.random.default_rng(1))
    goals = np.repeat(GOALS, 2, axis=0)
    np.testing.assert_array_equal(pos[:, 0], np.repeat(STARTS, 2, axis=0))
    np.testing.assert_allclose(log_q, _replayed_log_q(policy, grid, cfg, pos, goals, True), rtol=1e-4)
    np.testing.assert_array_equal(reached, (np.linalg.norm(pos[:, -1] - goals, axis=-1) <= cfg.goal_tolerance).all(-1))


def test_a_geodesic_cache_too_small_for_one_call_says_so():
    from narrowpass.world.geodesic import GeodesicDistance
    from narrowpass.world.geometry import CollisionModel

    geo = GeodesicDistance(CollisionModel(narrow_passage(), 0.4), step=0.2, capacity=2)
    goals = np.array([[1.33, 5.85], [1.49, 2.92], [2.19, 4.43]])
    with pytest.raises(ValueError, match="more distinct goals than the 2"):
        geo.guide(goals + 0.3, goals)


def test_offered_sets_hold_the_reaching_rollouts_and_distinct_planner_draws():
    rng = np.random.default_rng(0)
    t = 4
    rollouts = np.arange(3 * 3 * (t + 1) * 4, dtype=float).reshape(3, 3, t + 1, 2, 2)
    reached = np.array([[True, False, True], [False, False, False], [True, True, True]])
    planner = -1.0 - np.arange(3 * 6 * (t + 1) * 4, dtype=float).reshape(3, 6, t + 1, 2, 2)
    sets, problem, from_policy = offered_sets(rollouts, reached, planner, 3, rng)
    np.testing.assert_array_equal(problem, [0, 2])  # problem 1 has no reaching rollout
    assert sets.shape == (2, 3, t + 1, 2, 2)
    for n, p in enumerate(problem):
        own = sets[n][from_policy[n]]
        draws = sets[n][~from_policy[n]]
        assert (own >= 0).all() and (draws < 0).all()
        assert len(own) == min(reached[p].sum(), 2)  # at most size - 1 rollouts, the rest planner draws
        assert {tuple(x.ravel()) for x in own} <= {tuple(x.ravel()) for x in rollouts[p][reached[p]]}
        assert len({tuple(x.ravel()) for x in draws}) == len(draws)  # without replacement
        assert {tuple(x.ravel()) for x in draws} <= {tuple(x.ravel()) for x in planner[p]}


def test_the_expert_chooses_by_boltzmann_on_the_true_cost():
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.irl.metrics import true_returns
    from narrowpass.world.geometry import CollisionModel

    grid = narrow_passage()
    model = CollisionModel(grid, 0.4)
    cfg = SimConfig()
    # three straight joint paths to the same goals at different speeds: the slower one waits
    t = 40
    sets = np.zeros((1, 3, t + 1, 2, 2))
    for k, steps in enumerate((10, 20, 35)):
        frac = np.minimum(np.arange(t + 1) / steps, 1.0)[:, None, None]
        sets[0, k] = STARTS[0] + frac * (GOALS[0] - STARTS[0])
    sets[0, 2, 5:12] = sets[0, 2, 5]  # and stands still for a while
    cost = ExpertCost()
    c = -true_returns(sets, GOALS[:1], model, cost, cfg.goal_tolerance)[0]
    beta = 2.0
    picks = expert_choices(np.repeat(sets, 4000, axis=0), np.repeat(GOALS[:1], 4000, axis=0), model, cost,
                           cfg.goal_tolerance, beta, np.random.default_rng(3))
    freq = np.bincount(picks, minlength=3) / len(picks)
    p = np.exp(-beta * (c - c.min()))
    p /= p.sum()
    np.testing.assert_allclose(freq, p, atol=0.03)
    best = expert_choices(sets, GOALS[:1], model, cost, cfg.goal_tolerance, 1e6, np.random.default_rng(0))
    assert best[0] == int(np.argmin(c))


def test_choice_records_loss_is_the_conditional_logit():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(5, 4, 7, 2, NUM_FEATURES)).astype(np.float32)
    feats[..., -1] = 0.0  # not at the goal: every step counts
    chosen = np.array([0, 3, 1, 1, 2])
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 8, "mlp")
    records = ChoiceRecords(feats, chosen)
    loss, ess = records.loss(net)
    with torch.no_grad():
        r = trajectory_reward(net, torch.as_tensor(feats)).numpy().astype(np.float64)
    log_p = r[np.arange(5), chosen] - np.log(np.exp(r).sum(axis=1))
    assert float(loss.detach()) == pytest.approx(-log_p.mean(), rel=1e-5)
    w = np.exp(r - r.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(ess.numpy(), 1.0 / (w**2).sum(axis=1), rtol=1e-5)
    with pytest.raises(ValueError, match="outside its set"):
        ChoiceRecords(feats, np.array([0, 4, 1, 1, 2]))
    with pytest.raises(ValueError, match="one choice per record"):
        ChoiceRecords(feats, chosen[:3])


def test_a_rounds_training_success_is_the_share_of_its_last_fresh_episodes():
    from narrowpass.pipelines.rl_irl_loop import training_success

    update = {"update_steps": 10, "policy_loss": 0.1}
    episodes = [{"steps": i, "success": i % 4 == 0} for i in range(200)]  # the last 100: 25 solved
    curve = [update, *episodes, {"steps": 201, "success": False, "demo_start": True}, update]
    assert training_success(curve) == 0.25 and training_success(curve, last=4) == 0.25
    assert training_success([update]) is None


def test_importance_stratum_ess_is_one_for_a_dominant_rollout_and_n_for_equal_weights():
    r = np.zeros((2, 4))
    log_q = np.array([[0.0, 0.0, 0.0, 0.0], [-40.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(importance_stratum_ess(r, log_q), [4.0, 1.0], atol=1e-9)


def _choice_reward(tiny_demos, tmp_path):
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.maxent import train
    from narrowpass.irl.samples import build_problems

    ds, path = tiny_demos
    cfg = IRLConfig(samples_per_problem=4, iterations=3, hidden=8, architecture="additive", pin_shaping=True,
                    estimator="choice", proposal="planner", choice_candidates=3, choice_sets=4)
    ps = build_problems(ds, cfg, [0, 1, 2], progress=False)
    meta = {"demos": str(path), "train": [0], "validation": [1], "test": [2]}
    train(ps.subset([0]), cfg, tmp_path / "r.pt", progress=False, validation=ps.subset([1]), meta=meta)
    return ds, path, cfg, ps


def test_a_trust_region_keeps_the_reward_at_its_anchor(tiny_demos, tmp_path):
    import shutil

    from narrowpass.irl.checkpoint import load_reward
    from narrowpass.irl.maxent import train

    _, _, cfg, ps = _choice_reward(tiny_demos, tmp_path)
    records = ChoiceRecords(ps.sample_feats[:1, :3], np.array([2]))
    net, _ = load_reward(tmp_path / "r.pt")
    anchor = {k: v.detach().clone() for k, v in net.named_parameters()}
    more = cfg.__class__(**{**cfg.__dict__, "iterations": 13})
    moved = {}
    for weight in (1e6, 0.0):
        shutil.copy(tmp_path / "r.pt", tmp_path / f"w{weight}.pt")
        out = train(ps.subset([0]), more, tmp_path / f"w{weight}.pt", progress=False, choices=records, anchor=anchor,
                    trust_region=weight, meta={"train": [0]})
        moved[weight] = max(float((p.detach() - anchor[k]).abs().max()) for k, p in out.net.named_parameters())
    # Adam's steps are about lr whatever the gradient's scale: held within one step of the anchor,
    # against about one step per update without the term
    assert moved[1e6] <= cfg.lr < 3 * cfg.lr < moved[0.0], moved
    with pytest.raises(ValueError, match="anchor"):
        train(ps.subset([0]), cfg, progress=False, trust_region=1.0)


def test_the_combined_loss_weighs_each_record_as_one_problem(tiny_demos, tmp_path):
    from narrowpass.irl.loss import irl_loss, loss_inputs, random_choice_sets
    from narrowpass.irl.maxent import train
    from narrowpass.irl.networks import reward_network as make

    ds, _, cfg, ps = _choice_reward(tiny_demos, tmp_path)
    feats = ps.sample_feats[:1, :3]
    records = ChoiceRecords(np.repeat(feats, 2, axis=0), np.array([0, 2]))
    one = cfg.__class__(**{**cfg.__dict__, "iterations": 1})
    res = train(ps.subset([0]), one, progress=False, choices=records)
    torch.manual_seed(cfg.seed)
    net = make(NUM_FEATURES, cfg.hidden, cfg.architecture, cfg.pin_shaping)
    with torch.no_grad():
        demo = float(irl_loss(net, *loss_inputs(ps.subset([0])), "choice", random_choice_sets(cfg))[0])
        rec = float(records.loss(net)[0])
    assert res.history[0]["loss"] == pytest.approx((1 * demo + 2 * rec) / 3, rel=1e-5)


def _learner(demos: str = "d", reward: str = "r", **fields) -> FastPPOConfig:
    return FastPPOConfig(reward="learned", reward_checkpoint=reward, demos=demos, **fields)


def test_loop_config_refuses_bad_values():
    with pytest.raises(ConfigError, match="rounds"):
        LoopConfig(ppo=_learner(), rounds=0)
    with pytest.raises(ConfigError, match="trust_region"):
        LoopConfig(ppo=_learner(), trust_region=-1.0)
    with pytest.raises(ConfigError, match="reward_checkpoint"):
        LoopConfig(ppo=_learner(reward=""))
    with pytest.raises(ConfigError, match="demos: the loop needs the dataset"):
        LoopConfig(ppo=_learner(demos=""))
    with pytest.raises(ConfigError, match="reward: the loop trains PPO on the reward it learns"):
        LoopConfig(ppo=FastPPOConfig(reward="true", demos="d"))


def test_each_rounds_learner_is_the_loops_with_the_rounds_reward_start_steps_and_seed():
    """What the command line did before (goal bonus 'auto', demonstrations only where PPO reads
    them) is the library's: LoopConfig and round_learner."""
    from narrowpass.pipelines.rl_irl_loop import round_learner

    config = LoopConfig(ppo=_learner(goal_bonus="auto", normalize_reward=True), ppo_timesteps=64, seed=2)
    assert config.calibrates_goal_bonus and not LoopConfig(ppo=_learner()).calibrates_goal_bonus
    learner = round_learner(config, 3, "r2.pt", "p2.pt", 1.5)
    assert learner == _learner(reward="r2.pt", demos="", goal_bonus=1.5, normalize_reward=True, init_policy="p2.pt",
                               total_timesteps=64, seed=2_003)
    with_resets = LoopConfig(ppo=_learner(demo_resets=0.5))
    assert round_learner(with_resets, 1, "r.pt", "", 0.0).demos == "d"


@pytest.mark.slow
def test_the_loop_records_choices_aggregates_them_resumes_and_refuses(tiny_demos, tmp_path, monkeypatch):
    from narrowpass.irl.checkpoint import load_checkpoint
    from narrowpass.pipelines.rl_irl_loop import rl_irl_loop

    ds, path, cfg, ps = _choice_reward(tiny_demos, tmp_path)
    # A policy this small reaches no goal in a few steps; its rollouts are stood in for by the
    # demonstrations themselves, so that every problem offers the expert a set and makes a record.
    demo_of = {tuple(np.round(ps.demo_positions[p, 0].ravel(), 9)): ps.demo_positions[p] for p in range(len(ps))}

    def demonstrations(self, grid, starts, goals, n, horizon, rng):
        pos = np.stack([demo_of[tuple(np.round(s.ravel(), 9))] for s in starts])
        return np.repeat(pos, n, axis=0), -np.arange(len(starts) * n, dtype=float), np.ones(len(starts) * n, bool)

    monkeypatch.setattr(MaskedPolicyRollouts, "sample", demonstrations)
    cache = tmp_path / "expert"
    cache.mkdir()
    for sc in ("swap", "follow"):  # the expert's reference of the evaluation query, cached (no planning here)
        (cache / f"expert_{sc}_300000_3.json").write_text(json.dumps({"lengths": [5.0, 5.0, 5.0], "costs": [6.0, 6.0, 6.0]}))
    ppo = _learner(str(path), str(tmp_path / "r.pt"), num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=1,
                   max_steps=30, checkpoint_every=64, policy=MaskedPolicyConfig(guidance=True))
    config = LoopConfig(ppo=ppo, rounds=1, policy_samples=2, irl_updates=2, ppo_timesteps=64, eval_queries=1)
    loop = tmp_path / "loop"

    def log():  # strict JSON: no NaN or Infinity
        return json.loads((loop / "loop.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in loop.json"))

    out = rl_irl_loop(config, loop, progress=False, expert_cache=cache)
    assert out == loop.resolve() / "round_1" / "ppo" / "policy.pt" and out.exists()
    assert [r["round"] for r in log()["rounds"]] == [0, 1]
    rec = log()["rounds"][1]
    assert rec["records"] == 1 and rec["records_total"] == 1 and rec["rollouts_reached"] == 1.0
    for key in ("spearman_pooled", "dard", "epic", "records_ess", "importance_ess", "log_pi_std", "policy"):
        assert key in rec
    assert set(rec["policy"]) == {"swap", "follow"}
    offered = np.load(loop / "round_1" / "choices.npz")
    assert offered["train_sets"].shape[:2] == (1, 3) and offered["train_from_policy"].sum() == 2  # 2 rollouts, 1 draw
    assert offered["validation_sets"].shape[0] == 1
    # two rounds: the first is not redone, its records count in the second's reward updates
    mtime = out.stat().st_mtime_ns
    two = LoopConfig(**{**config.__dict__, "rounds": 2})
    rl_irl_loop(two, loop, progress=False, expert_cache=cache)
    assert out.stat().st_mtime_ns == mtime
    second = log()["rounds"][2]
    assert second["records"] == 1 and second["records_total"] == 2
    assert load_checkpoint(loop / "round_2" / "reward.pt")["iteration"] == 3 + 2 + 2
    # interrupted after PPO and the rollouts: the rerun makes the same choices and the same reward
    full = log()
    full["rounds"].pop()
    (loop / "loop.json").write_text(json.dumps(full))
    (loop / "round_2" / "choices.npz").unlink()
    (loop / "round_2" / "reward.pt").unlink()
    rl_irl_loop(two, loop, progress=False, expert_cache=cache)
    again = log()["rounds"][2]
    for key in ("records_total", "spearman_pooled", "dard", "records_ess", "importance_ess"):
        assert again[key] == second[key], key
    assert rl_irl_loop(two, loop, progress=False, expert_cache=cache) == loop.resolve() / "round_2" / "ppo" / "policy.pt"
    with pytest.raises(ConfigError, match=r"other settings \(loop.trust_region\)"):
        rl_irl_loop(LoopConfig(**{**config.__dict__, "trust_region": 2.0}), loop, progress=False)
    from dataclasses import replace

    for changed, setting in (({"goal_bonus": "auto"}, "loop.calibrate_goal_bonus"),
                             ({"init_policy": "p.pt"}, "loop.init_policy"), ({"n_steps": 8}, "ppo.n_steps")):
        with pytest.raises(ConfigError, match=rf"other settings \({setting}\)"):
            rl_irl_loop(replace(config, ppo=replace(ppo, **changed)), loop, progress=False)
    # a log written before a setting existed: the setting counts as its default; one written before
    # the learner's configs nested (flat policy and discriminator fields; gail_reward, disc_reward's old name),
    # and before the learner's config nested in the loop's (the learner's demos, none where PPO read none)
    older = log()
    del older["loop"]["select_queries"]
    older["ppo"]["demos"] = ""
    disc = older["ppo"].pop("discriminator")
    older["ppo"].update({k: v for k, v in older["ppo"].pop("policy").items() if k not in ("features", "hidden")},
                        disc_hidden=disc["hidden"], disc_epochs=disc["epochs"], gail_reward=disc["reward_form"])
    (loop / "loop.json").write_text(json.dumps(older))
    assert rl_irl_loop(two, loop, progress=False, expert_cache=cache) == loop.resolve() / "round_2" / "ppo" / "policy.pt"
    with pytest.raises(ConfigError, match=r"other settings \(loop.select_queries\)"):
        rl_irl_loop(LoopConfig(**{**two.__dict__, "select_queries": 5}), loop, progress=False)
    # a reward of another estimator is refused before any work
    ck = torch.load(tmp_path / "r.pt", weights_only=True)
    ck["config"] = json.dumps({**json.loads(ck["config"]), "estimator": "importance"})
    import io

    buf = io.BytesIO()
    torch.save(ck, buf)
    (tmp_path / "imp.pt").write_bytes(buf.getvalue())
    with pytest.raises(ConfigError, match="estimator"):
        rl_irl_loop(LoopConfig(ppo=replace(ppo, reward_checkpoint=str(tmp_path / "imp.pt"))), tmp_path / "loop2",
                    progress=False)


def test_the_policy_selection_keeps_the_previous_policy_where_the_new_one_is_worse(tiny_demos, tmp_path, monkeypatch):
    from narrowpass.pipelines import rl_irl_loop as loop_module
    from narrowpass.pipelines.rl_irl_loop import rl_irl_loop

    ds, path, cfg, ps = _choice_reward(tiny_demos, tmp_path)
    monkeypatch.setattr(MaskedPolicyRollouts, "sample", lambda self, grid, starts, goals, n, horizon, rng: (
        np.repeat(ps.demo_positions[:len(starts)], n, axis=0), np.zeros(len(starts) * n), np.ones(len(starts) * n, bool)))
    # round 1's policy: 80 / 50 % on the validation queries; round 2's: better on swap, worse in all
    scores = {"round_1": {"swap": 0.8, "follow": 0.5}, "round_2": {"swap": 0.9, "follow": 0.3}}
    asked = []

    def success(policy_path, queries, first_seed, progress=True):
        asked.append((Path(policy_path).parent.parent.name, queries, first_seed))
        return scores[Path(policy_path).parent.parent.name]

    monkeypatch.setattr(loop_module, "selection_success", success)
    cache = tmp_path / "expert"
    cache.mkdir()
    for sc in ("swap", "follow"):
        (cache / f"expert_{sc}_300000_1.json").write_text(json.dumps({"lengths": [5.0], "costs": [6.0]}))
    ppo = _learner(str(path), str(tmp_path / "r.pt"), num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=1,
                   max_steps=30, checkpoint_every=64)
    config = LoopConfig(ppo=ppo, rounds=2, policy_samples=1, irl_updates=1, ppo_timesteps=64, eval_queries=1,
                        select_queries=7, select_first_seed=20_000)
    loop = tmp_path / "loop"
    out = rl_irl_loop(config, loop, progress=False, expert_cache=cache)
    first = loop.resolve() / "round_1" / "ppo" / "policy.pt"
    assert out == first  # round 2's new policy solved fewer: round 1's stays
    rounds = json.loads((loop / "loop.json").read_text())["rounds"]
    assert rounds[1]["selection"]["kept"] == "candidate" and rounds[1]["selection"]["incumbent_success"] is None
    sel = rounds[2]["selection"]
    assert sel["kept"] == "incumbent" and sel["incumbent_success"] == scores["round_1"]
    assert sel["candidate_success"] == scores["round_2"] and rounds[2]["policy_path"] == str(first)
    assert json.loads((loop / "round_2" / "selection.json").read_text()) == sel
    # each policy is scored once, on the validation queries; round 1's score is read back in round 2
    assert asked == [("round_1", 7, 20_000), ("round_2", 7, 20_000)]
    # a third round starts PPO from the kept policy
    three = LoopConfig(**{**config.__dict__, "rounds": 3})
    scores["round_3"] = {"swap": 1.0, "follow": 0.3}  # fewer on follow, more in all: kept
    from narrowpass.rl.masked_policy import load_masked_policy

    assert rl_irl_loop(three, loop, progress=False, expert_cache=cache) == loop.resolve() / "round_3" / "ppo" / "policy.pt"
    assert json.loads((loop / "round_3" / "selection.json").read_text())["kept"] == "candidate"
    _, meta = load_masked_policy(loop / "round_3" / "ppo" / "policy.pt")
    assert meta["config"]["init_policy"] == str(first)
    # a log whose paths were written from another directory: the kept policies are found under --out
    moved = json.loads((loop / "loop.json").read_text())
    for rec in moved["rounds"][1:]:
        rec["policy_path"] = "elsewhere/" + Path(rec["policy_path"]).name
    (loop / "loop.json").write_text(json.dumps(moved))
    assert rl_irl_loop(config, loop, progress=False, expert_cache=cache) == first  # round 2 kept round 1's
    with pytest.raises(ConfigError, match="select_first_seed"):  # validation queries that are held-out ones
        LoopConfig(ppo=_learner(), select_queries=10, select_first_seed=300_050)


def test_the_rl_irl_command_builds_its_learner_config(tmp_path, capsys):
    """``narrowpass rl-irl --guidance``: the learner's config is built (the policy's nested in it)
    before the loop refuses the missing files in one line."""
    from narrowpass.cli import main

    assert main(["rl-irl", "--demos", str(tmp_path / "d.h5"), "--reward-checkpoint", str(tmp_path / "r.pt"),
                 "--guidance", "--out", str(tmp_path / "loop")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "d.h5" in err and "Traceback" not in err, err
