"""Tests of the exact tabular MaxEnt / MCE IRL reference (:mod:`narrowpass.irl.tabular`).

Soft value iteration is checked against brute-force enumeration of every action sequence, the
visitation against Monte-Carlo sampling, the lattice MDPs against the collision model they are
built from, and MCE IRL against its optimality condition and a known reward.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp

from narrowpass.irl.tabular import (
    MOVES,
    TabularMDP,
    empirical_feature_counts,
    exact_log_likelihood_and_gradient,
    expected_visitation,
    feasible,
    feature_expectations,
    mce_irl,
    sample_trajectories,
    soft_value_iteration,
    soft_values,
    trajectory_log_prob,
)
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geometry import CollisionModel


# --- tiny hand-made MDPs ---------------------------------------------------------------------
def chain_mdp() -> TabularMDP:
    """0 - 1 - 2 (goal); actions: stay, right, left."""
    ns = np.array([[0, 1, -1], [1, 2, 0], [2, -1, -1]])
    return TabularMDP(ns, goal=2, start=0)


def grid_2x3_mdp() -> TabularMDP:
    """A 2 x 3 grid (state = 3 * row + col), stay + 4 neighbours, the move 1 -> 4 blocked; goal 5."""
    ns = np.full((6, 5), -1)
    for s in range(6):
        r, c = divmod(s, 3)
        ns[s, 0] = s
        for a, (dr, dc) in enumerate([(0, 1), (1, 0), (0, -1), (-1, 0)], start=1):
            if 0 <= r + dr < 2 and 0 <= c + dc < 3:
                ns[s, a] = 3 * (r + dr) + (c + dc)
    ns[1, 2] = -1
    ns[5] = -1
    ns[5, 0] = 5
    return TabularMDP(ns, goal=5, start=0)


def enumerate_trajectories(mdp: TabularMDP, T: int):
    """Every feasible (state sequence, action sequence) of length T from the start."""
    out = []

    def rec(states, actions):
        if len(actions) == T:
            out.append((tuple(states), tuple(actions)))
            return
        s = states[-1]
        for a in range(mdp.n_actions):
            if mdp.next_state[s, a] >= 0:
                rec(states + [int(mdp.next_state[s, a])], actions + [a])

    rec([mdp.start], [])
    return out


@pytest.mark.parametrize("make, T", [(chain_mdp, 5), (grid_2x3_mdp, 4), (grid_2x3_mdp, 6)])
def test_soft_value_iteration_matches_brute_force(make, T):
    mdp = make()
    rng = np.random.default_rng(0)
    reward = rng.normal(size=mdp.n_states)
    log_policy, V = soft_value_iteration(mdp, reward, T)
    assert log_policy.shape == (T, mdp.n_states, mdp.n_actions) and V.shape == (T + 1, mdp.n_states)
    assert np.all(np.isneginf(log_policy[:, ~mdp.valid]))
    np.testing.assert_allclose(logsumexp(log_policy, axis=2), 0.0, atol=1e-12)
    np.testing.assert_array_equal(V[T], 0.0)
    np.testing.assert_allclose(soft_values(mdp, reward, T), V, rtol=0, atol=1e-12)

    trajs = enumerate_trajectories(mdp, T)
    states = np.array([s for s, _ in trajs])
    actions = np.array([a for _, a in trajs])
    R = reward[states[:, 1:]].sum(axis=1)  # R(zeta) = sum_{t=1..T} r(s_t)
    log_z = logsumexp(R)
    assert V[0, mdp.start] == pytest.approx(log_z, abs=1e-10)
    # Distinct available actions lead to distinct states: action and state sequences are 1:1.
    assert len(set(map(tuple, states))) == len(trajs)

    log_p = R - log_z
    np.testing.assert_allclose(trajectory_log_prob(mdp, reward, T, states), log_p, atol=1e-10)
    assert trajectory_log_prob(mdp, reward, T, states[0]) == pytest.approx(log_p[0], abs=1e-10)
    # The causal (soft-optimal) policy induces the MaxEnt distribution.
    t = np.arange(T)
    log_p_policy = log_policy[t, states[:, :-1], actions].sum(axis=1)
    np.testing.assert_allclose(log_p_policy, log_p, atol=1e-10)

    D = expected_visitation(mdp, log_policy, T)
    p = np.exp(log_p)
    D_brute = np.zeros((T + 1, mdp.n_states))
    for k in range(T + 1):
        np.add.at(D_brute[k], states[:, k], p)
    np.testing.assert_allclose(D, D_brute, atol=1e-12)
    features = rng.normal(size=(mdp.n_states, 3))
    expected_counts = (p[:, None] * features[states[:, 1:]].sum(axis=1)).sum(axis=0)
    np.testing.assert_allclose(feature_expectations(D, features), expected_counts, atol=1e-10)


def test_trajectory_log_prob_rejects_infeasible():
    mdp = grid_2x3_mdp()
    reward = np.zeros(6)
    T = 3
    assert trajectory_log_prob(mdp, reward, T, [0, 1, 4, 5]) == -np.inf  # 1 -> 4 is blocked
    assert trajectory_log_prob(mdp, reward, T, [0, 2, 2, 2]) == -np.inf  # 0 -> 2 is not a move
    assert trajectory_log_prob(mdp, reward, T, [1, 2, 5, 5]) == -np.inf  # wrong start
    assert trajectory_log_prob(mdp, reward, T, [0, 3, 4, 5]) > -np.inf
    assert not feasible(mdp, [0, 1, 4, 5]) and feasible(mdp, [0, 3, 4, 5])
    with pytest.raises(ValueError, match="infeasible"):
        exact_log_likelihood_and_gradient(np.zeros(1), mdp, np.ones((6, 1)), [[0, 1, 4, 5]], T)


@pytest.mark.parametrize("ns", [
    [[0, 1], [-1, -1]],        # a state without actions
    [[0, 0], [1, -1]],         # two actions to the same state
    [[0, 1], [1, 0]],          # goal (1) with two actions
    [[1, -1], [0, -1]],        # goal (1) not looping
])
def test_mdp_validation(ns):
    with pytest.raises(ValueError):
        TabularMDP(np.array(ns), goal=1, start=0)


def test_expected_visitation_matches_monte_carlo():
    mdp = grid_2x3_mdp()
    T = 6
    reward = np.array([0.0, -0.5, 0.3, -1.0, 0.2, 1.0])
    log_policy, _ = soft_value_iteration(mdp, reward, T)
    D = expected_visitation(mdp, log_policy, T)
    n = 40_000
    samples = sample_trajectories(mdp, log_policy, T, n, np.random.default_rng(1))
    assert samples.shape == (n, T + 1) and np.all(feasible(mdp, samples))
    freq = np.stack([np.bincount(samples[:, t], minlength=mdp.n_states) / n for t in range(T + 1)])
    se = np.sqrt(D * (1 - D) / n)
    assert np.all(np.abs(freq - D) <= 5 * se + 1e-12)
    assert np.all(freq[D == 0] == 0)


# --- the single-robot lattice ----------------------------------------------------------------
def wall_with_gap_model() -> CollisionModel:
    """10 x 6 cells at 0.1 m (1.0 x 0.6 m); a wall at column 5 with a two-cell gap at rows 2-3."""
    occ = np.zeros((6, 10), dtype=bool)
    occ[:, 5] = True
    occ[2:4, 5] = False
    return CollisionModel(OccupancyGrid(occ, 0.1), robot_size=0.15)


def single_robot_mdp() -> TabularMDP:
    return TabularMDP.single_robot(wall_with_gap_model(), 0.1, start_xy=(0.1, 0.1), goal_xy=(0.9, 0.5))


def test_single_robot_lattice_matches_collision_model():
    model = wall_with_gap_model()
    mdp = single_robot_mdp()
    pos = mdp.positions
    assert pos.shape == (mdp.n_states, 2) and mdp.n_actions == 9
    assert not model.footprint_collides(pos).any()
    # Nodes at x = 0.1 .. 0.9, y = 0.1 .. 0.5; the wall (x in [0.5, 0.6]) removes x = 0.5 and 0.6
    # except in the middle of the gap.
    on_wall = np.isclose(pos[:, 0], 0.5) | np.isclose(pos[:, 0], 0.6)
    np.testing.assert_allclose(pos[on_wall], [[0.5, 0.3], [0.6, 0.3]])
    assert mdp.n_states == 9 * 5 - 2 * 5 + 2
    np.testing.assert_allclose(pos[mdp.start], [0.1, 0.1])
    np.testing.assert_allclose(pos[mdp.goal], [0.9, 0.5])
    # The goal is absorbing: only "stay", looping.
    assert mdp.valid[mdp.goal].tolist() == [True] + [False] * 8 and mdp.next_state[mdp.goal, 0] == mdp.goal
    # Every other (state, move): available iff the straight move is collision-free, and it lands there.
    states = np.setdiff1d(np.arange(mdp.n_states), [mdp.goal])
    s, a = np.meshgrid(states, np.arange(1, 9), indexing="ij")
    s, a = s.ravel(), a.ravel()
    p0 = pos[s]
    p1 = p0 + MOVES[a] * 0.1
    free = ~model.sweep_collides(p0, p1)
    np.testing.assert_array_equal(mdp.valid[s, a], free)
    np.testing.assert_allclose(pos[mdp.next_state[s, a][free]], p1[free], atol=1e-12)
    assert mdp.valid[:, 0].all() and np.all(mdp.next_state[:, 0] == np.arange(mdp.n_states))
    # Some moves between free nodes are refused (corner cutting at the wall), and the gap connects.
    n_free_targets = sum(int(np.any(np.all(np.isclose(pos, q), axis=1))) for q in p1)
    assert n_free_targets > free.sum()
    reward = -10.0 * np.linalg.norm(pos - pos[mdp.goal], axis=1)
    log_policy, _ = soft_value_iteration(mdp, reward, 12)
    assert expected_visitation(mdp, log_policy, 12)[12, mdp.goal] > 0.5


def test_single_robot_snaps_to_nearest_node():
    mdp = TabularMDP.single_robot(wall_with_gap_model(), 0.1, (0.12, 0.07), (0.88, 0.52), anchor=(0.0, 0.0))
    np.testing.assert_allclose(mdp.positions[mdp.start], [0.1, 0.1])
    np.testing.assert_allclose(mdp.positions[mdp.goal], [0.9, 0.5])
    with pytest.raises(ValueError):
        TabularMDP.single_robot(wall_with_gap_model(), 0.1, (0.1, 0.1), (np.nan, 0.5))
    with pytest.raises(ValueError):  # the robot fits nowhere
        TabularMDP.single_robot(CollisionModel(OccupancyGrid(np.zeros((2, 2)), 0.1), 0.5), 0.1, (0.1, 0.1), (0.1, 0.1))


# --- MCE IRL -----------------------------------------------------------------------------------
def irl_problem():
    """Features [distance to goal (m), near a wall or obstacle, 1] on the wall-with-gap lattice.

    The constant feature is not identifiable: every trajectory has exactly T rewarded steps (the
    goal is absorbing and the horizon fixed), so a constant reward cancels between R(zeta) and
    log Z; its gradient is identically zero. Only theta[:2] can be recovered.
    """
    model = wall_with_gap_model()
    mdp = single_robot_mdp()
    dist = np.linalg.norm(mdp.positions - mdp.positions[mdp.goal], axis=1)
    near_wall = (model.clearance(mdp.positions) < 0.1 + 1e-9).astype(float)
    features = np.stack([dist, near_wall, np.ones(mdp.n_states)], axis=1)
    return mdp, features


def test_mce_irl_matches_feature_counts_and_recovers_theta():
    mdp, features = irl_problem()
    assert 0 < features[:, 1].mean() < 1
    T = 14
    theta_true = np.array([-3.0, -1.0, 0.7])
    log_policy, _ = soft_value_iteration(mdp, features @ theta_true, T)
    n = 4000
    demos = sample_trajectories(mdp, log_policy, T, n, np.random.default_rng(2))

    theta, history = mce_irl(mdp, features, demos, T, tol=1e-10)
    assert np.all(np.diff(history) > -1e-9) and history[-1] > history[0]
    # MaxEnt optimality: the model's expected feature counts equal the demonstrations'.
    log_policy_hat, _ = soft_value_iteration(mdp, features @ theta, T)
    expected = feature_expectations(expected_visitation(mdp, log_policy_hat, T), features)
    empirical = empirical_feature_counts(features, demos)
    np.testing.assert_allclose(expected, empirical, rtol=1e-7, atol=1e-7)
    assert expected[2] == pytest.approx(T) and abs(theta[2]) < 1e-10  # the constant never moves

    # theta[:2] approaches the truth: within 4 standard errors from the exact Fisher information
    # (the Hessian of the mean log-likelihood, by central differences of the exact gradient).
    h = 1e-5
    H = np.empty((2, 2))
    for k in range(2):
        e = np.zeros(3)
        e[k] = h
        gp = exact_log_likelihood_and_gradient(theta + e, mdp, features, demos, T)[1]
        gm = exact_log_likelihood_and_gradient(theta - e, mdp, features, demos, T)[1]
        H[:, k] = (gp - gm)[:2] / (2 * h)
    se = np.sqrt(np.diag(np.linalg.inv(-H)) / n)
    assert np.all(se < 0.1)
    assert np.all(np.abs(theta[:2] - theta_true[:2]) < 4 * se), (theta, theta_true, se)


def test_mce_irl_l2_and_gradient_ascent():
    mdp, features = irl_problem()
    T = 10
    log_policy, _ = soft_value_iteration(mdp, features @ np.array([-2.0, -0.5, 0.0]), T)
    demos = sample_trajectories(mdp, log_policy, T, 200, np.random.default_rng(3))
    l2 = 0.5
    theta, _ = mce_irl(mdp, features, demos, T, l2=l2, tol=1e-10)
    _, grad = exact_log_likelihood_and_gradient(theta, mdp, features, demos, T, l2=l2)
    assert np.max(np.abs(grad)) < 1e-6  # empirical - expected = l2 * theta at the optimum
    theta_gd, hist_gd = mce_irl(mdp, features, demos, T, l2=l2, method="gd", lr=0.01, iters=3000, tol=1e-8)
    assert np.all(np.diff(hist_gd) > -1e-12)
    np.testing.assert_allclose(theta_gd, theta, atol=1e-4)


def test_gradient_matches_finite_differences():
    mdp, features = irl_problem()
    T = 9
    rng = np.random.default_rng(4)
    log_policy, _ = soft_value_iteration(mdp, features @ np.array([-1.0, 0.5, 0.0]), T)
    demos = sample_trajectories(mdp, log_policy, T, 50, rng)
    for l2 in (0.0, 0.3):
        theta = rng.normal(size=3)
        _, grad = exact_log_likelihood_and_gradient(theta, mdp, features, demos, T, l2=l2)
        h = 1e-6
        fd = np.array([
            (exact_log_likelihood_and_gradient(theta + h * e, mdp, features, demos, T, l2=l2)[0]
             - exact_log_likelihood_and_gradient(theta - h * e, mdp, features, demos, T, l2=l2)[0]) / (2 * h)
            for e in np.eye(3)
        ])
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)
        # The log-likelihood is the mean exact trajectory log-probability (minus the penalty).
        ll, _ = exact_log_likelihood_and_gradient(theta, mdp, features, demos, T, l2=l2)
        lp = trajectory_log_prob(mdp, features @ theta, T, demos)
        assert ll == pytest.approx(lp.mean() - 0.5 * l2 * theta @ theta, abs=1e-10)


# --- two robots --------------------------------------------------------------------------------
def two_robot_model() -> CollisionModel:
    """10 x 4 cells at 0.1 m with a 2-cell block in the top row: the robots can swap sides only by
    one waiting in a top corner (y = 0.3) while the other passes below it (y = 0.1)."""
    occ = np.zeros((4, 10), dtype=bool)
    occ[3, 4:6] = True
    return CollisionModel(OccupancyGrid(occ, 0.1), robot_size=0.15)


def test_two_robots_consistent_with_collision_model():
    model = two_robot_model()
    starts = [(0.1, 0.1), (0.9, 0.3)]
    goals = [(0.9, 0.1), (0.1, 0.3)]
    mdp = TabularMDP.two_robots(model, 0.1, starts, goals)
    single = TabularMDP.single_robot(model, 0.1, starts[0], goals[0])
    q = mdp.positions
    assert mdp.n_actions == 81 and q.shape == (mdp.n_states, 4)
    # Joint states: every non-overlapping ordered pair of single-robot nodes.
    n1 = single.n_states
    pairs = np.array(list(itertools.product(range(n1), repeat=2)))
    ok = ~model.h2h_collision(single.positions[pairs[:, 0]], single.positions[pairs[:, 1]])
    assert mdp.n_states == ok.sum()
    assert not model.h2h_collision(q[:, :2], q[:, 2:]).any()
    assert model.state_valid(q).all()
    np.testing.assert_allclose(q[mdp.start], np.ravel(starts))
    np.testing.assert_allclose(q[mdp.goal], np.ravel(goals))
    assert mdp.valid[mdp.goal].sum() == 1 and mdp.next_state[mdp.goal, 0] == mdp.goal
    # Every other (state, joint move): available iff the joint motion is valid, and it lands there.
    states = np.setdiff1d(np.arange(mdp.n_states), [mdp.goal])
    s, a = np.meshgrid(states, np.arange(81), indexing="ij")
    s, a = s.ravel(), a.ravel()
    q0 = q[s]
    q1 = q0 + mdp.moves[a]
    free = model.joint_motion_valid(q0, q1)
    np.testing.assert_array_equal(mdp.valid[s, a], free)
    np.testing.assert_allclose(q[mdp.next_state[s, a][free]], q1[free], atol=1e-12)
    assert not model.h2h_sweep_collides(q0[free, :2], q1[free, :2], q0[free, 2:], q1[free, 2:]).any()
    # Some joint moves are refused only because the robots would meet.
    solo_ok = ~model.sweep_collides(q0[:, :2], q1[:, :2]) & ~model.sweep_collides(q0[:, 2:], q1[:, 2:])
    assert np.any(solo_ok & ~free)

    T = 20  # the shortest swap takes 14 joint steps
    reward = -np.linalg.norm(q[:, :2] - q[mdp.goal, :2], axis=1) - np.linalg.norm(q[:, 2:] - q[mdp.goal, 2:], axis=1)
    reward = 3.0 * reward + 5.0 * (np.arange(mdp.n_states) == mdp.goal)  # shaped, plus a goal bonus per step
    log_policy, V = soft_value_iteration(mdp, reward, T)
    assert np.all(np.isfinite(V))
    D = expected_visitation(mdp, log_policy, T)
    np.testing.assert_allclose(D.sum(axis=1), 1.0)
    samples = sample_trajectories(mdp, log_policy, T, 50, np.random.default_rng(5))
    assert feasible(mdp, samples).all()
    traj = q[samples]  # (n, T+1, 4): every sampled step is a valid joint motion
    assert model.joint_motion_valid(traj[:, :-1].reshape(-1, 4), traj[:, 1:].reshape(-1, 4)).all()
    assert D[T, mdp.goal] > 0.99  # the robots swap sides


def test_two_robots_limits():
    model = two_robot_model()
    with pytest.raises(ValueError, match="max_states"):
        TabularMDP.two_robots(model, 0.1, [(0.1, 0.1), (0.9, 0.3)], [(0.9, 0.1), (0.1, 0.3)], max_states=10)
    with pytest.raises(ValueError, match="overlap"):
        TabularMDP.two_robots(model, 0.1, [(0.1, 0.1), (0.1, 0.2)], [(0.9, 0.1), (0.1, 0.3)])


# --- the sample-based estimator against the exact solution ------------------------------------
def test_importance_sampled_estimator_converges_to_the_exact_gradient():
    """``irl_loss`` (irl/loss.py) on a tabular problem: its gradient approaches the exact one as the
    number of samples grows, while the seed's unweighted softmax stays biased (docs/irl.md)."""
    torch = pytest.importorskip("torch")
    from narrowpass.irl.loss import irl_loss

    mdp, features = irl_problem()
    features = features[:, :2]  # the identifiable part
    T = 12
    theta = np.array([-3.0, -1.0])
    log_policy, V = soft_value_iteration(mdp, features @ theta, T)
    demos = sample_trajectories(mdp, log_policy, T, 40, np.random.default_rng(0))
    _, exact_grad = exact_log_likelihood_and_gradient(theta, mdp, features, demos, T)
    # The proposal: the soft-optimal policy of a different reward (a reasonable but wrong sampler).
    q_policy, _ = soft_value_iteration(mdp, features @ (theta + np.array([0.6, -0.4])), T)

    net = torch.nn.Sequential(torch.nn.Linear(2, 1, bias=False), torch.nn.Flatten(-2))
    net[0].weight.data[:] = torch.as_tensor(theta, dtype=torch.float32)
    demo_f = torch.as_tensor(features[demos][:, :, None, :], dtype=torch.float32)  # (N, T+1, 1, F)

    def estimator_grad(n_samples: int, estimator: str) -> np.ndarray:
        samples = sample_trajectories(mdp, q_policy, T, n_samples, np.random.default_rng(n_samples))
        actions_logq = np.zeros(n_samples)
        for t in range(T):  # the density of each sampled trajectory under the uniform policy
            s = samples[:, t]
            actions_logq += q_policy[t][s, np.argmax(mdp.next_state[s] == samples[:, t + 1, None], axis=1)]
        samp_f = torch.as_tensor(features[samples][:, :, None, :], dtype=torch.float32)
        samp_f = samp_f[None].expand(len(demos), *samp_f.shape)
        log_q = torch.as_tensor(actions_logq, dtype=torch.float32)[None].expand(len(demos), n_samples)
        demo_log_q = torch.as_tensor(
            [sum(q_policy[t][d[t], np.argmax(mdp.next_state[d[t]] == d[t + 1])] for t in range(T)) for d in demos],
            dtype=torch.float32)
        net.zero_grad()
        loss, _ = irl_loss(net, demo_f, samp_f, log_q, demo_log_q, estimator)
        loss.backward()
        return -net[0].weight.grad.numpy().ravel().astype(np.float64)  # gradient of the log-likelihood

    errors = [np.linalg.norm(estimator_grad(n, "importance") - exact_grad) for n in (30, 300, 30000)]
    assert errors[2] < errors[0] and errors[2] < 0.5 * np.linalg.norm(exact_grad), errors
    biased = np.linalg.norm(estimator_grad(30000, "unweighted") - exact_grad)
    assert biased > 5 * errors[2], (biased, errors)


@pytest.mark.slow
def test_two_robots_learned_reward_approaches_the_exact_mce_solution():
    """Two robots on the joint lattice (they must coordinate to swap): the reward fitted by the
    sample-based importance estimator of ``loss.irl_loss`` approaches the exact MCE IRL solution
    as the number of samples grows; the unweighted seed variant converges to something else."""
    torch = pytest.importorskip("torch")
    from narrowpass.irl.loss import irl_loss

    model = two_robot_model()
    starts, goals = [(0.1, 0.1), (0.9, 0.3)], [(0.9, 0.1), (0.1, 0.3)]
    mdp = TabularMDP.two_robots(model, 0.1, starts, goals)
    q = mdp.positions
    g = q[mdp.goal]
    d_goal = np.linalg.norm(q[:, :2] - g[:2], axis=1) + np.linalg.norm(q[:, 2:] - g[2:], axis=1)
    d_rr = np.linalg.norm(q[:, :2] - q[:, 2:], axis=1)
    features = np.stack([d_goal, np.maximum(0.0, 0.35 - d_rr) ** 2 / 0.35**2], axis=1)
    T = 18
    theta_true = np.array([-4.0, -2.0])
    log_policy, _ = soft_value_iteration(mdp, features @ theta_true, T)
    demos = sample_trajectories(mdp, log_policy, T, 300, np.random.default_rng(1))
    theta_exact, _ = mce_irl(mdp, features, demos, T, tol=1e-9)
    # A reasonable but wrong sampler: the soft-optimal policy of another reward.
    q_policy, _ = soft_value_iteration(mdp, features @ np.array([-2.5, 0.0]), T)

    def log_density(traj: np.ndarray) -> np.ndarray:
        out = np.zeros(len(traj))
        for t in range(T):
            s = traj[:, t]
            a = np.argmax(mdp.next_state[s] == traj[:, t + 1, None], axis=1)
            out += q_policy[t][s, a]
        return out

    # float64 throughout: L-BFGS's line search must not depend on float32 rounding (thread count)
    demo_f = torch.as_tensor(features[demos][:, :, None, :], dtype=torch.float64)
    demo_log_q = torch.as_tensor(log_density(demos), dtype=torch.float64)

    def fit(n_samples: int, estimator: str, seed: int = 0) -> np.ndarray:
        samples = sample_trajectories(mdp, q_policy, T, n_samples, np.random.default_rng([seed, n_samples]))
        samp_f = torch.as_tensor(features[samples][:, :, None, :], dtype=torch.float64)
        samp_f = samp_f[None].expand(len(demos), *samp_f.shape)
        log_q = torch.as_tensor(log_density(samples), dtype=torch.float64)[None].expand(len(demos), n_samples)
        net = torch.nn.Sequential(torch.nn.Linear(2, 1, bias=False), torch.nn.Flatten(-2)).double()
        net[0].weight.data.zero_()
        opt = torch.optim.LBFGS(net.parameters(), lr=1.0, max_iter=200, tolerance_grad=1e-7,
                                line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss, _ = irl_loss(net, demo_f, samp_f, log_q, demo_log_q, estimator)
            loss.backward()
            return loss

        opt.step(closure)
        return net[0].weight.detach().numpy().ravel().astype(np.float64)

    small = np.mean([np.linalg.norm(fit(20, "importance", seed) - theta_exact) for seed in range(6)])
    large = np.linalg.norm(fit(3000, "importance") - theta_exact)
    assert large < 0.6 * small and large < 0.1 * np.linalg.norm(theta_exact), (small, large, theta_exact)
    biased = np.linalg.norm(fit(3000, "unweighted") - theta_exact)
    assert biased > 5 * large, (biased, large)
