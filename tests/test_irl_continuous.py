"""Building blocks of continuous MaxEnt IRL: features, proposal densities, estimator, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from narrowpass.irl.checkpoint import CheckpointError, load_checkpoint, load_reward  # noqa: E402
from narrowpass.irl.config import IRLConfig  # noqa: E402
from narrowpass.irl.features import NUM_FEATURES, pad_absorbing, robot_features  # noqa: E402
from narrowpass.irl.loss import irl_loss, trajectory_reward  # noqa: E402
from narrowpass.irl.maxent import train  # noqa: E402
from narrowpass.irl.networks import reward_network  # noqa: E402
from narrowpass.irl.proposals import PathTrackerMixture  # noqa: E402
from narrowpass.maps import narrow_passage  # noqa: E402
from narrowpass.planning import PlanningProblem, make_planner, time_parameterize  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402
from narrowpass.world.scenarios import narrow_passage_scenario, sample_problem  # noqa: E402
from narrowpass.world.sim import SimConfig  # noqa: E402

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


def test_packed_trajectories_give_the_dense_reward_and_gradient():
    from narrowpass.irl.loss import PackedTrajectories

    rng = np.random.default_rng(0)
    t1 = 12
    feats = rng.normal(size=(3, 4, t1, 2, NUM_FEATURES)).astype(np.float32)
    tails = rng.integers(0, t1, size=(3, 4))  # constant from step t1 - 1 - tail on (tail t1 - 1: all constant)
    tails[0, 0], tails[0, 1] = 0, t1 - 1
    for (i, j), k in np.ndenumerate(tails):
        feats[i, j, t1 - 1 - k:] = feats[i, j, -1]
    feats[1, 2, 5] = feats[1, 2, -1]  # a step equal to the final one inside the moving part
    packed = PackedTrajectories(feats)
    assert len(packed.rows) < 3 * 4 * (t1 - 1)
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 8)
    dense = trajectory_reward(net, torch.as_tensor(feats))
    fast = trajectory_reward(net, packed)
    assert fast.shape == (3, 4)
    torch.testing.assert_close(fast, dense, rtol=1e-5, atol=1e-4)
    g_dense = torch.autograd.grad(dense.sum(), list(net.parameters()))
    g_fast = torch.autograd.grad(trajectory_reward(net, packed).sum(), list(net.parameters()))
    for a, b in zip(g_fast, g_dense):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    demo = PackedTrajectories(feats[:, 0])
    log_q, demo_log_q = torch.zeros(3, 4), torch.zeros(3)
    loss_p, _ = irl_loss(net, demo, packed, log_q, demo_log_q)
    loss_d, _ = irl_loss(net, torch.as_tensor(feats[:, 0]), torch.as_tensor(feats), log_q, demo_log_q)
    assert float(loss_p.detach()) == pytest.approx(float(loss_d.detach()), rel=1e-5)


def test_absorbed_steps_earn_nothing_and_stuck_robots_keep_earning():
    from narrowpass.irl.features import FEATURE_NAMES
    from narrowpass.irl.loss import PackedTrajectories, live_steps

    at = FEATURE_NAMES.index("at_goal")
    t1 = 8
    f = np.zeros((2, t1, 2, NUM_FEATURES), np.float32)
    f[..., 2] = 0.4
    f[0, 3:, 0, at] = 1.0  # trajectory 0: robot 0 arrives at t = 3, robot 1 at t = 5
    f[0, 5:, 1, at] = 1.0
    f[1, 3:, 0, at] = 1.0  # trajectory 1: robot 1 never arrives (stuck from t = 5)
    live = live_steps(f)
    assert live[0].tolist() == [True] * 5 + [False] * 2  # steps 1..5 count; 6 and 7 are absorbed
    assert live[1].all()

    class Const(torch.nn.Module):
        def forward(self, x):
            return torch.ones(x.shape[:-1])

    r = trajectory_reward(Const(), torch.as_tensor(f))
    assert r.tolist() == [10.0, 14.0]  # 5 live steps x 2 robots; 7 x 2
    assert trajectory_reward(Const(), PackedTrajectories(f)).tolist() == [10.0, 14.0]


def test_true_returns_are_the_expert_cost_of_the_executed_demonstration(tmp_path):
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.irl.metrics import true_returns

    grid = narrow_passage()
    model = CollisionModel(grid, 0.4)
    cost = ExpertCost()
    starts = np.array([[2.0, 2.0], [2.0, 4.0]])
    steps = np.linspace(0.0, 1.0, 6)[:, None, None] * np.array([[1.0, 0.0], [0.0, -0.8]])
    traj = starts + steps  # robot 0 arrives last, at step 5
    goals = traj[-1]
    expected = -cost.trajectory_cost(model, traj.reshape(-1, 4))
    padded = pad_absorbing(traj, 20)
    got = true_returns(padded[None, None], goals[None], model, cost, 0.1)
    assert got.shape == (1, 1) and got[0, 0] == pytest.approx(expected)
    # a robot that stops short of its goal keeps paying its state cost for the whole horizon
    short = padded.copy()
    short[3:, 0] = short[3, 0]
    full = -cost.trajectory_cost(model, short.reshape(-1, 4))
    assert true_returns(short[None], goals[None], model, cost, 0.1)[0] == pytest.approx(full)


def test_checkpoint_round_trip_resume_and_corruption(tmp_path, random_problem_set):

    problems = random_problem_set(np.random.default_rng(0), 2, 4, 6, random_log_q=True)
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


@pytest.mark.slow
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


def test_tilted_planner_samples_have_exact_densities_and_need_the_weights():
    from narrowpass.core.errors import ConfigError
    from narrowpass.irl.config import estimator_label
    from narrowpass.irl.loss import returns_loss
    from narrowpass.irl.samples import tilt_planner_samples

    # four 'paths' of both robots' length 1, 2, 3, 4 m (robot 0 moves in two steps, robot 1 stays)
    lengths = np.array([1.0, 2.0, 3.0, 4.0])
    pos = np.zeros((4, 3, 2, 2))
    pos[:, 1, 0, 0] = lengths / 2
    pos[:, 2, 0, 0] = lengths
    demo = pos[1].copy()
    demo[2, 0, 0] = 2.5  # a demonstration of length 2.5 m
    tilt = 0.7
    p_expected = np.exp(-tilt * lengths) / np.exp(-tilt * lengths).sum()
    rng = np.random.default_rng(0)
    counts = np.zeros(4)
    for _ in range(3000):
        drawn, log_q, demo_lq = tilt_planner_samples(pos, demo, tilt, rng)
        picked = np.rint(drawn[:, 2, 0, 0]).astype(int) - 1
        np.testing.assert_allclose(log_q, np.log(4 * p_expected[picked]))
        counts += np.bincount(picked, minlength=4)
    np.testing.assert_allclose(counts / counts.sum(), p_expected, atol=0.01)
    assert demo_lq == pytest.approx(-tilt * 2.5 - np.log(np.mean(np.exp(-tilt * lengths))))

    # A Boltzmann choice relative to a planner, samples tilted towards low cost c with a known q:
    # the importance-weighted loss is minimal near the true beta, the unweighted one near beta - tilt.
    rng = np.random.default_rng(1)
    beta, problems, j = 2.0, 300, 64
    c = np.linspace(0.0, 3.0, 7)
    p_plan = np.full(7, 1 / 7)
    demo_prob = p_plan * np.exp(-beta * c)
    demo_idx = rng.choice(7, size=problems, p=demo_prob / demo_prob.sum())
    pool = rng.choice(7, size=(problems, j), p=p_plan)
    logits = -tilt * c[pool]
    log_mean = np.log(np.mean(np.exp(logits), axis=1, keepdims=True))
    q = np.exp(logits - log_mean) / j
    samp = np.stack([rng.choice(pool[i], size=j, p=q[i]) for i in range(problems)])
    samp_lq = -tilt * c[samp] - log_mean
    demo_lq = -tilt * c[demo_idx] - log_mean[:, 0]
    thetas = np.linspace(0.5, 3.5, 61)
    best = {}
    for estimator in ("importance", "unweighted"):
        losses = [float(returns_loss(torch.as_tensor(-t * c[demo_idx]), torch.as_tensor(-t * c[samp]),
                                     torch.as_tensor(samp_lq), torch.as_tensor(demo_lq), estimator)[0])
                  for t in thetas]
        best[estimator] = thetas[int(np.argmin(losses))]
    assert best["importance"] == pytest.approx(beta, abs=0.3), best
    assert best["unweighted"] < beta - 0.5 * tilt, best  # it learns about R + tilt c
    with pytest.raises(ConfigError, match="proposal_tilt"):
        IRLConfig(proposal_tilt=0.5)  # tracker proposals
    with pytest.raises(ConfigError, match="proposal_tilt"):
        IRLConfig(proposal="planner", estimator="choice", proposal_tilt=0.5)
    assert "tilted 0.5/m" in estimator_label(IRLConfig(proposal="planner", proposal_tilt=0.5))


@pytest.mark.slow
def test_choice_estimator_recovers_a_finite_candidate_boltzmann_expert():
    """The expert of the demonstrations issue draws K candidates from its planner and picks one
    with probability softmax(-beta c): the choice estimator (random choice sets of K - 1 planner
    samples) recovers -beta c, while the K -> infinity tilt model underestimates beta."""
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.loss import random_choice_sets

    rng = np.random.default_rng(0)
    beta, p, j, k, n_paths = 2.0, 2000, 24, 3, 6
    c_paths = np.linspace(0.0, 2.5, n_paths)
    p_plan = np.array([0.3, 0.25, 0.2, 0.1, 0.1, 0.05])
    cand = rng.choice(n_paths, size=(p, k), p=p_plan)
    logits = -beta * c_paths[cand]
    prob = np.exp(logits - logits.max(1, keepdims=True))
    prob /= prob.sum(1, keepdims=True)
    chosen = cand[np.arange(p), [rng.choice(k, p=row) for row in prob]]

    def feats(idx):
        f = np.zeros(idx.shape + (2, 2, NUM_FEATURES), np.float32)
        f[..., 1, 0, 0] = c_paths[idx]
        return torch.as_tensor(f)

    demos, samples = feats(chosen), feats(rng.choice(n_paths, size=(p, j), p=p_plan))
    zeros = torch.zeros(p, j), torch.zeros(p)
    sets = random_choice_sets(IRLConfig(estimator="choice", proposal="planner", samples_per_problem=j,
                                        choice_candidates=k, choice_sets=64))
    assert sets.shape == (64, k - 1) and all(len(set(row)) == k - 1 for row in sets) and sets.max() < j
    slopes = {}
    for estimator in ("choice", "importance"):
        torch.manual_seed(0)
        net = reward_network(NUM_FEATURES, 16)
        opt = torch.optim.Adam(net.parameters(), lr=1e-2)
        for _ in range(400):
            opt.zero_grad()
            loss, _ = irl_loss(net, demos, samples, *zeros, estimator=estimator, choice_sets=sets)
            loss.backward()
            opt.step()
        with torch.no_grad():
            r = trajectory_reward(net, feats(np.arange(n_paths))).numpy()
        assert np.corrcoef(r, -c_paths)[0, 1] > 0.98, (estimator, r)
        slopes[estimator] = np.polyfit(c_paths, r, 1)[0]
    assert slopes["choice"] == pytest.approx(-beta, rel=0.2), slopes
    assert abs(slopes["importance"]) < 0.85 * beta, slopes  # the tilt model is too warm for K = 3
    # a flat reward has log-likelihood 0 relative to the base measure under the choice model
    flat = reward_network(NUM_FEATURES, 4)
    for prm in flat.parameters():
        prm.data.zero_()
    flat_loss, _ = irl_loss(flat, demos, samples, *zeros, estimator="choice", choice_sets=sets)
    assert float(flat_loss.detach()) == pytest.approx(0.0, abs=1e-6)


def test_additive_reward_is_a_sum_of_one_feature_terms():
    from narrowpass.irl.networks import AdditiveReward

    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 8, "additive")
    assert isinstance(net, AdditiveReward)
    f = 0.1 + 0.4 * torch.rand(5, 3, NUM_FEATURES)  # inside every feature's range
    torch.testing.assert_close(net(f), net.terms(f).sum(-1) + net.b3)
    g = f.clone()
    g[..., 2] += 0.4  # change one feature: only its term moves
    moved = (net.terms(g) - net.terms(f)).abs() > 1e-7
    assert moved[..., 2].all() and not moved[..., [k for k in range(NUM_FEATURES) if k != 2]].any()


def test_pinned_shaping_removes_only_the_unidentified_progress_slope():
    from narrowpass.core.errors import ConfigError
    from narrowpass.irl.config import estimator_label
    from narrowpass.irl.features import FEATURE_NAMES, FEATURE_RANGES

    k = FEATURE_NAMES.index("goal_progress")
    torch.manual_seed(0)
    free = reward_network(NUM_FEATURES, 8, "additive")
    pinned = reward_network(NUM_FEATURES, 8, "additive", pin_shaping=True)
    pinned.load_state_dict(free.state_dict())  # the same parameters
    v_free, v_pin = free.knot_values().detach().double(), pinned.knot_values().detach().double()
    others = [i for i in range(NUM_FEATURES) if i != k]
    torch.testing.assert_close(v_pin[others], v_free[others])
    x = torch.linspace(*FEATURE_RANGES[k], v_pin.shape[1], dtype=torch.float64)
    xc = x - x.mean()
    assert abs(float((v_pin[k] * xc).sum())) < 1e-4 * float(v_free[k].abs().sum())  # no linear trend left
    d = v_free[k] - v_pin[k]  # what was removed is a line
    slope = float((d * xc).sum() / (xc * xc).sum())
    assert abs(slope) > 1e-3
    torch.testing.assert_close(d, d.mean() + slope * xc)

    # why only that direction: a linear progress term adds w (d_0 - d_T) / (vmax dt) to every
    # trajectory, the same for all trajectories of a problem that end at the goal up to d_T, which
    # the absorbing goal leaves anywhere within the goal tolerance
    start, goal = np.array([[1.0, 1.0], [1.0, 2.0]]), np.array([[3.0, 1.5], [2.5, 2.5]])
    returns = []
    for bend in (0.0, 0.6, -0.4):
        mid = (start + goal) / 2 + np.array([0.0, bend])
        legs = [np.linspace(start, mid, 15, endpoint=False), np.linspace(mid, goal, 15 + int(10 * abs(bend)))]
        f = robot_features(MODEL, pad_absorbing(np.concatenate(legs), 60), goal, CFG.step_length, CFG.goal_tolerance)
        f = torch.as_tensor(f)
        line = torch.zeros(NUM_FEATURES)
        line[k] = 1.0
        returns.append(float(trajectory_reward(lambda g, line=line: g @ line, f)[0]))
    expected = float(np.linalg.norm(start - goal, axis=1).sum()) / CFG.step_length
    slack = 2 * CFG.goal_tolerance / CFG.step_length
    assert all(expected - slack - 1e-4 <= r <= expected + 1e-4 for r in returns), (returns, expected)
    assert max(returns) - min(returns) > 1e-3  # a real spread, within the slack: "almost" unidentified

    assert "pinned" in estimator_label(IRLConfig(architecture="additive", pin_shaping=True))
    with pytest.raises(ConfigError, match="pin_shaping"):
        IRLConfig(pin_shaping=True)  # the MLP has no separate progress term to pin
    with pytest.raises(ConfigError, match="pin_shaping"):
        reward_network(NUM_FEATURES, 8, "mlp", pin_shaping=True)


def test_additive_terms_plot():
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.irl.plots import plot_additive_terms
    from narrowpass.world.sim import SimConfig

    fig = plot_additive_terms(reward_network(NUM_FEATURES, 4, "additive"), ExpertCost(), SimConfig(), beta=2.0)
    lines = [ax for ax in fig.axes if ax.lines]
    assert len(lines) == NUM_FEATURES and all(len(ax.lines) == 2 for ax in lines)


def test_choice_estimator_settings_are_checked():
    from narrowpass.core.errors import ConfigError
    from narrowpass.irl.config import IRLConfig

    with pytest.raises(ConfigError, match="proposal='planner'"):
        IRLConfig(estimator="choice")
    with pytest.raises(ConfigError, match="choice_candidates"):
        IRLConfig(estimator="choice", proposal="planner", samples_per_problem=4, choice_candidates=6)
    with pytest.raises(ConfigError, match="architecture"):
        IRLConfig(architecture="transformer")


def test_training_with_validation_keeps_the_best_state(tmp_path, random_problem_set):
    rng = np.random.default_rng(1)

    # pure noise: fitting the training set overfits
    train_set, val_set = random_problem_set(rng, 4, 6, 5), random_problem_set(rng, 4, 6, 5)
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
