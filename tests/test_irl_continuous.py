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
        demo_positions=np.zeros((p, t + 1, 2, 2)), goals=np.zeros((p, 2, 2)))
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
