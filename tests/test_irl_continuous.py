"""Building blocks of continuous MaxEnt IRL: features, proposal densities, estimator, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.geometry import CollisionModel  # noqa: E402
from narrowpass.irl.features import NUM_FEATURES, pad_absorbing, robot_features  # noqa: E402
from narrowpass.irl.maxent import (  # noqa: E402
    CheckpointError,
    IRLConfig,
    irl_loss,
    load_checkpoint,
    load_reward,
    reward_network,
    train,
    trajectory_reward,
)
from narrowpass.irl.proposals import PathTrackerMixture  # noqa: E402
from narrowpass.maps import narrow_passage  # noqa: E402
from narrowpass.planning import PlanningProblem, make_planner, time_parameterize  # noqa: E402
from narrowpass.scenarios import narrow_passage_scenario, sample_problem  # noqa: E402
from narrowpass.sim import SimConfig  # noqa: E402

GRID = narrow_passage()
MODEL = CollisionModel(GRID, 0.4)
CFG = SimConfig()


def test_features_by_hand():
    pos = np.array([[[1.0, 1.0], [1.5, 1.0]], [[1.1, 1.0], [1.5, 1.0]]])  # (T+1=2, 2, 2)
    goals = np.array([[2.0, 1.0], [1.5, 1.0]])
    f = robot_features(MODEL, pos, goals, CFG.step_length, CFG.goal_tolerance, safety_radius=0.6)
    assert f.shape == (1, 2, 2, NUM_FEATURES) and f.dtype == np.float32
    np.testing.assert_allclose(f[0, 1, 0], [0.9 / 5, 1.0, min(1.0, MODEL.clearance(pos[1, :1])[0] - 0.2), 0.4 / 5,
                                            (0.6 - 0.4) ** 2 / 0.36, 1.0, 0.0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f[0, 0, :, 1], 0.0)  # no progress or speed at t = 0
    assert f[0, 1, 1, 6] == 1.0 and f[0, 1, 1, 5] == 0.0  # robot 1 sits on its goal


def test_pad_absorbing():
    p = np.arange(12, dtype=float).reshape(3, 2, 2)
    out = pad_absorbing(p, 5)
    assert out.shape == (6, 2, 2)
    np.testing.assert_array_equal(out[3:], np.repeat(p[-1:], 3, axis=0))
    with pytest.raises(ValueError, match="horizon"):
        pad_absorbing(p, 1)


@pytest.fixture(scope="module")
def mixture_and_samples():
    rng = np.random.default_rng(3)
    starts, goals = sample_problem(MODEL, narrow_passage_scenario("swap"), rng)
    problem = PlanningProblem(GRID, starts, goals)
    paths = [time_parameterize(make_planner("rrtconnect").solve(problem, 5.0, s).path, 0.9 * CFG.step_length)
             for s in range(3)]
    mix = PathTrackerMixture(paths, CFG, sigma=0.3)
    return mix, mix.sample(GRID, starts, goals, 24, 300, rng), goals


def test_proposal_density_is_exact(mixture_and_samples):
    mix, s, goals = mixture_and_samples
    # Recompute one sample's log density step by step from the definition.
    j = 5
    per_comp = []
    for k in range(mix.num_components):
        total = 0.0
        path, n = mix.paths[k], 0
        last = len(path) - 1
        for t in range(s.u.shape[1]):
            for _ in range(4):  # the shared waypoint index advances while both robots are near the next one
                if n < last and np.abs(s.positions[j, t] - path[n + 1]).max() <= 0.5 * CFG.step_length:
                    n += 1
            target = path[min(n + 1, last)]
            for i in range(2):
                if not s.active[j, t, i]:
                    continue
                for ax in range(2):
                    v = (target[i, ax] - s.positions[j, t, i, ax]) / (CFG.vmax * CFG.dt)
                    mu = math.atanh(min(max(v, -0.995), 0.995))
                    u = s.u[j, t, i, ax]
                    total += (-0.5 * ((u - mu) / 0.3) ** 2 - math.log(0.3) - 0.5 * math.log(2 * math.pi)
                              - math.log(CFG.vmax * (1 - math.tanh(u) ** 2)))
        per_comp.append(total)
    expected = np.logaddexp.reduce(np.array(per_comp) - math.log(mix.num_components))
    assert s.log_q[j] == pytest.approx(expected, rel=1e-9, abs=1e-6)


def test_proposal_samples_are_valid_and_park_at_their_goals(mixture_and_samples):
    mix, s, goals = mixture_and_samples
    for j in range(len(s.positions)):
        assert MODEL.path_valid(s.positions[j].reshape(-1, 4))
    # A parked robot never moves again, and has no action.
    for j in range(len(s.positions)):
        for i in range(2):
            parked = np.flatnonzero(~s.active[j, :, i])
            if len(parked):
                assert (s.positions[j, parked[0]:, i] == s.positions[j, parked[0], i]).all()
                assert (s.u[j, parked, i] == 0).all()


def test_importance_loss_is_bounded_below_by_the_demo_term():
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 8)
    demo = torch.randn(3, 11, 2, NUM_FEATURES)
    samp = torch.randn(3, 5, 11, 2, NUM_FEATURES)
    log_q, demo_log_q = torch.randn(3, 5) * 10, torch.randn(3) * 10
    loss, ess = irl_loss(net, demo, samp, log_q, demo_log_q)
    # log mean exp >= (R_demo - log q_demo) - log(J + 1), so the loss >= -mean(log q_demo) - log(J + 1).
    assert float(loss.detach()) >= float(-demo_log_q.mean()) - math.log(6) - 1e-4
    assert ((ess >= 1 - 1e-6) & (ess <= 6 + 1e-6)).all()
    # With a zero reward the estimator is exactly log mean 1/q.
    for p in net.parameters():
        p.data.zero_()
    loss0, _ = irl_loss(net, demo, samp, log_q, demo_log_q)
    logw = torch.cat([-log_q, -demo_log_q[:, None]], dim=1)
    assert float(loss0.detach()) == pytest.approx(float((torch.logsumexp(logw, 1) - math.log(6)).mean()), rel=1e-6)


def test_checkpoint_round_trip_resume_and_corruption(tmp_path):
    from narrowpass.irl.maxent import ProblemSet

    rng = np.random.default_rng(0)
    p, j, t = 2, 4, 6
    problems = ProblemSet(
        demo_feats=rng.normal(size=(p, t + 1, 2, NUM_FEATURES)).astype(np.float32),
        sample_feats=rng.normal(size=(p, j, t + 1, 2, NUM_FEATURES)).astype(np.float32),
        log_q=rng.normal(size=(p, j)), demo_log_q=rng.normal(size=p), sample_positions=np.zeros((p, j, t + 1, 2, 2)),
        demo_positions=np.zeros((p, t + 1, 2, 2)), goals=np.zeros((p, 2, 2)),
        rollout_feats=np.zeros((p, 0, t + 1, 2, NUM_FEATURES), np.float32), rollout_log_q=np.zeros((p, 0)))
    cfg = IRLConfig(iterations=10, checkpoint_every=5, hidden=8)
    out = tmp_path / "reward.pt"
    full = train(problems, cfg, out, progress=False)
    ck = load_checkpoint(out)
    assert ck["iteration"] == 10 and len(ck["history"]) == 10
    # Interrupted after 5 updates, then resumed: the same result as one run.
    half = tmp_path / "half.pt"
    train(problems, IRLConfig(iterations=5, checkpoint_every=5, hidden=8), half, progress=False)
    ck5 = torch.load(half, weights_only=True)
    ck5["config"] = ck["config"].__class__.__name__ and __import__("json").dumps(__import__("dataclasses").asdict(cfg))
    buf = __import__("io").BytesIO()
    torch.save(ck5, buf)
    half.write_bytes(buf.getvalue())
    resumed = train(problems, cfg, half, progress=False)
    feats = torch.as_tensor(problems.sample_feats)
    with torch.no_grad():
        np.testing.assert_allclose(trajectory_reward(resumed.net, feats).numpy(),
                                   trajectory_reward(full.net, feats).numpy(), rtol=1e-5, atol=1e-5)
    net, cfg2 = load_reward(out)
    assert cfg2 == cfg
    data = out.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.pt"):
        load_reward(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_reward(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="other settings"):
        train(problems, IRLConfig(iterations=10, checkpoint_every=5, hidden=8, lr=0.1), out, progress=False)


def test_component_sampling_draws_from_one_component(mixture_and_samples):
    mix, _, goals = mixture_and_samples
    rng = np.random.default_rng(0)
    s = mix.sample(GRID, mix.paths[0][0], goals, 4, 300, rng, component=2)
    assert (s.component == 2).all()
    np.testing.assert_allclose(s.log_q, mix.log_density(s.positions, s.u, s.active))  # still the mixture's density
    with pytest.raises(Exception, match="component"):
        mix.sample(GRID, mix.paths[0][0], goals, 1, 10, rng, component=3)


def test_loss_with_several_demonstrations_per_problem():
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 8)
    demos = torch.randn(3, 4, 11, 2, NUM_FEATURES)
    samp = torch.randn(3, 5, 11, 2, NUM_FEATURES)
    log_q, demo_log_q = torch.randn(3, 5), torch.randn(3, 4)
    loss, ess = irl_loss(net, demos, samp, log_q, demo_log_q)
    r_d, r_s = trajectory_reward(net, demos), trajectory_reward(net, samp)
    logw = torch.cat([r_s - log_q, r_d - demo_log_q], dim=1)
    expected = (torch.logsumexp(logw, 1) - math.log(9) - r_d.mean(1)).mean()
    assert float(loss.detach()) == pytest.approx(float(expected.detach()), rel=1e-6)
    # One demonstration given as (P, T + 1, 2, F) is the M = 1 case.
    one, _ = irl_loss(net, demos[:, 0], samp, log_q, demo_log_q[:, 0])
    same, _ = irl_loss(net, demos[:, :1], samp, log_q, demo_log_q[:, :1])
    assert float(one.detach()) == pytest.approx(float(same.detach()), rel=1e-6)


def test_planner_base_measure_recovers_a_boltzmann_choice():
    """Demonstrations chosen ∝ p_plan(tau) exp(-beta c(tau)) among draws of a 'planner' p_plan, and
    samples drawn from p_plan with log q = 0 (relative to that base measure): the fitted reward
    is -beta c up to a constant (relative-entropy IRL's estimator, Boularias et al. 2011)."""
    rng = np.random.default_rng(0)
    beta, p, j, k = 2.0, 400, 40, 6
    c_paths = np.linspace(0.0, 2.5, k)  # six 'paths' of known cost
    p_plan = np.array([0.3, 0.25, 0.2, 0.1, 0.1, 0.05])  # the planner does not draw them uniformly
    demo_prob = p_plan * np.exp(-beta * c_paths)
    demo_prob /= demo_prob.sum()

    def feats(idx):  # one step, robot 0 carries the cost in feature 0
        f = np.zeros(idx.shape + (2, 2, NUM_FEATURES), np.float32)
        f[..., 1, 0, 0] = c_paths[idx]
        return torch.as_tensor(f)

    demos = feats(rng.choice(k, size=p, p=demo_prob))
    samples = feats(rng.choice(k, size=(p, j), p=p_plan))
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 16)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    zeros = torch.zeros(p, j), torch.zeros(p)
    for _ in range(400):
        opt.zero_grad()
        loss, _ = irl_loss(net, demos, samples, zeros[0], zeros[1])
        loss.backward()
        opt.step()
    with torch.no_grad():
        r = trajectory_reward(net, feats(np.arange(k))).numpy()
    slope = np.polyfit(c_paths, r, 1)[0]
    assert np.corrcoef(r, -c_paths)[0, 1] > 0.98 and slope == pytest.approx(-beta, rel=0.25), (r, slope)


def test_training_with_validation_keeps_the_best_state(tmp_path):
    from narrowpass.irl.maxent import ProblemSet

    rng = np.random.default_rng(1)

    def problems(p):
        j, t = 6, 5
        return ProblemSet(
            demo_feats=rng.normal(size=(p, t + 1, 2, NUM_FEATURES)).astype(np.float32),
            sample_feats=rng.normal(size=(p, j, t + 1, 2, NUM_FEATURES)).astype(np.float32),
            log_q=np.zeros((p, j)), demo_log_q=np.zeros(p), sample_positions=np.zeros((p, j, t + 1, 2, 2)),
            demo_positions=np.zeros((p, t + 1, 2, 2)), goals=np.zeros((p, 2, 2)),
            rollout_feats=np.zeros((p, 0, t + 1, 2, NUM_FEATURES), np.float32), rollout_log_q=np.zeros((p, 0)))

    train_set, val_set = problems(4), problems(4)  # pure noise: fitting the training set overfits
    cfg = IRLConfig(iterations=60, checkpoint_every=20, hidden=16, lr=3e-2)
    out = tmp_path / "r.pt"
    result = train(train_set, cfg, out, progress=False, validation=val_set)
    val = [h["val_loss"] for h in result.history]
    best = int(np.argmin(val))  # record k holds the loss of the state after k updates
    assert best < 59 and val[-1] > min(val)  # it did overfit, so early stopping matters here
    ck = load_checkpoint(out)
    assert ck["best"]["iteration"] == best
    net, _ = load_reward(out)
    with torch.no_grad():
        vt = (torch.as_tensor(val_set.demo_feats), torch.as_tensor(val_set.sample_feats),
              torch.zeros(4, 6), torch.zeros(4))
        assert float(irl_loss(net, *vt)[0]) == pytest.approx(min(val), rel=1e-5)
        assert float(irl_loss(result.net, *vt)[0]) == pytest.approx(min(val), rel=1e-5)
