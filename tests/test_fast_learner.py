"""Tests of the fast learner: the action set and each robot's own valid-action mask (against the
simulator), the masked categorical's log-probabilities and entropy (against brute force), the
NumPy forward pass (against torch), the update's channels-last forward pass and its gradients
(against the plain one), the vectorized geodesic distance (against the per-position
reference), scenario mixtures, GAE and the PPO loss (on numbers worked by hand), PPO's exact resume
(after Ctrl-C too) and its refusal of damaged states, behaviour cloning and the masked policy as a
planner."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.maps import narrow_passage  # noqa: E402
from narrowpass.maps.grid import OccupancyGrid  # noqa: E402
from narrowpass.rl.config import MaskedPolicyConfig  # noqa: E402
from narrowpass.rl.masked_policy import (  # noqa: E402
    MaskedPolicy,
    MaskedPolicyController,
    PolicyCheckpointError,
    load_masked_policy,
    masked_entropy,
    masked_log_probs,
    save_masked_policy,
)
from narrowpass.world.actions import ActionSet, convention_order, valid_action_mask  # noqa: E402
from narrowpass.world.geometry import CollisionModel  # noqa: E402
from narrowpass.world.sim import COLLISION_NONE, SimConfig, TwoRobotSim  # noqa: E402

GRID = narrow_passage()
MODEL = CollisionModel(GRID, 0.4)
ACTIONS = ActionSet(5)


def test_action_set_holds_every_pair_of_speeds_and_standing_still():
    v = ACTIONS.velocities
    assert v.shape == (25, 2) and len({tuple(r) for r in v.tolist()}) == 25
    assert set(np.unique(v)) == {-1.0, -0.5, 0.0, 0.5, 1.0}
    assert np.array_equal(v[ACTIONS.stop], [0.0, 0.0])
    np.testing.assert_array_equal(ACTIONS.nearest(v * 0.8, 0.8), np.arange(25))  # in m/s at vmax 0.8
    assert ACTIONS.velocities[ACTIONS.nearest(np.array([0.95, -0.3]), 1.0)].tolist() == [1.0, -0.5]
    for bad in (4, 1, 2.5, True):
        with pytest.raises(ConfigError, match="levels"):
            ActionSet(bad)


def _near_walls(rng: np.random.Generator, n: int) -> np.ndarray:
    """Valid joint states, many of them close to the wall, the corridor and each other."""
    out = []
    while len(out) < n:
        a = np.array([rng.uniform(0.2, 9.8), rng.uniform(0.2, 6.8)])
        if rng.random() < 0.6:  # around the corridor and its entrances
            a = np.array([rng.uniform(2.0, 8.0), rng.uniform(2.8, 4.2)])
        b = a + rng.uniform(-0.7, 0.7, 2)
        q = np.concatenate([a, b])
        if MODEL.state_valid(q[None])[0]:
            out.append(q.reshape(2, 2))
    return np.stack(out)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_mask_is_the_simulators_verdict_with_the_other_robot_standing(seed):
    """Brute force: every action of every robot stepped in the simulator, the other robot standing."""
    rng = np.random.default_rng(seed)
    pos = _near_walls(rng, 6)
    active = rng.random((6, 2)) < 0.85
    mask = valid_action_mask(MODEL, pos, active, ACTIONS, 0.1, other="standing")
    k = ACTIONS.size
    sim = TwoRobotSim(GRID, SimConfig(absorbing_goal=False), num_envs=6 * 2 * k)
    starts = np.repeat(pos, 2 * k, axis=0)
    sim.positions[:] = starts
    sim.goals[:] = starts + 100.0  # far away: nobody arrives
    sim.active[:] = True
    vel = np.zeros((6, 2, k, 2, 2))
    for i in range(2):
        vel[:, i, :, i, :] = ACTIONS.velocities[None]  # robot i tries action a, the other stands
    out = sim.step(vel.reshape(-1, 2, 2))
    codes = out.collisions.reshape(6, 2, k, 2)
    for i in range(2):
        expected = codes[:, i, :, i] == COLLISION_NONE
        expected[~active[:, i]] = False
        expected[~active[:, i], ACTIONS.stop] = True  # parked: standing still only
        np.testing.assert_array_equal(mask[:, i], expected)
    assert mask[:, :, ACTIONS.stop].all()
    # "any": a subset of "standing"; every move it allows is safe against every move of the other robot
    # (brute force over 21 x 21 speeds per axis; standing once it is parked), so no pair of masked
    # actions is ever refused (checked in the simulator)
    safe = valid_action_mask(MODEL, pos, active, ACTIONS, 0.1)
    assert not (safe & ~mask).any()
    grid = np.linspace(-1, 1, 21)
    others = np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2)
    model = sim.collision_model
    for w in range(6):
        for i in range(2):
            for a in np.flatnonzero(safe[w, i]):
                if a == ACTIONS.stop:
                    continue
                moves = others if active[w, 1 - i] else np.zeros((1, 2))
                a0 = np.repeat(pos[w, i][None], len(moves), 0)
                b0 = np.repeat(pos[w, 1 - i][None], len(moves), 0)
                hit = model.h2h_sweep_collides(a0, a0 + 0.1 * ACTIONS.velocities[a], b0, b0 + 0.1 * moves)
                assert not hit.any(), (w, i, a)
    _no_pair_refused(pos, active, safe)
    # "convention": the robot with the way (the rule both read) as under "standing", the other as under
    # "any"; so no pair of its masked actions is refused either
    way = valid_action_mask(MODEL, pos, active, ACTIONS, 0.1, other="convention")
    for w in range(6):
        first = int(convention_order(pos[w])[0])
        np.testing.assert_array_equal(way[w, first], mask[w, first])
        np.testing.assert_array_equal(way[w, 1 - first], safe[w, 1 - first])
    _no_pair_refused(pos, active, way)


def test_the_convention_mask_gives_the_way_to_one_robot():
    """Head-on in the corridor and on the diagonal where the rule flips: the robot with the way (the larger
    x, also on a tie) has its "standing" mask, the other its "any" mask, and the two rules differ there."""
    for pos in (np.array([[[4.6, 3.5], [5.1, 3.5]]]), np.array([[[1.5, 5.5], [2.0, 5.0]]])):
        active = np.ones((1, 2), bool)
        way = valid_action_mask(MODEL, pos, active, ACTIONS, 0.1, other="convention")[0]
        standing = valid_action_mask(MODEL, pos, active, ACTIONS, 0.1, other="standing")[0]
        safe = valid_action_mask(MODEL, pos, active, ACTIONS, 0.1, other="any")[0]
        assert convention_order(pos[0]) == "10"
        np.testing.assert_array_equal(way[1], standing[1])
        np.testing.assert_array_equal(way[0], safe[0])
        assert not np.array_equal(standing[1], safe[1])
        swapped = valid_action_mask(MODEL, pos[:, ::-1], active, ACTIONS, 0.1, other="convention")[0]
        np.testing.assert_array_equal(swapped, way[::-1])  # the same robot has the way whatever its number
        _no_pair_refused(pos, active, way[None])


def _no_pair_refused(pos: np.ndarray, active: np.ndarray, mask: np.ndarray) -> None:
    """Every pair of the two robots' masked actions, stepped at once in the simulator: none refused."""
    pairs = [(w, a, b) for w in range(len(pos)) for a in np.flatnonzero(mask[w, 0]) for b in np.flatnonzero(mask[w, 1])]
    both = TwoRobotSim(GRID, SimConfig(absorbing_goal=False), num_envs=len(pairs))
    idx = np.array(pairs)
    both.positions[:] = pos[idx[:, 0]]
    both.goals[:] = both.positions + 100.0
    both.active[:] = active[idx[:, 0]]
    vel = np.stack([ACTIONS.velocities[idx[:, 1]], ACTIONS.velocities[idx[:, 2]]], axis=1)
    assert (both.step(vel).collisions == COLLISION_NONE).all()


def test_the_mask_needs_only_what_the_robot_sees():
    """Decentralized: changing the map outside the robot's 6 m view, or moving the other robot out of
    it, leaves the robot's mask as it was; the other robot next to it does change it."""
    rng = np.random.default_rng(4)
    pos = np.array([[[3.0, 3.5], [3.45, 3.5]]])
    here = valid_action_mask(MODEL, pos, np.ones((1, 2), bool), ACTIONS, 0.1)[0, 0]
    assert not here[ACTIONS.nearest(np.array([0.5, 0.0]), 1.0)]  # 0.05 m from the contact the other could close
    occ = GRID.occupied.copy()
    xs = GRID.origin[0] + (np.arange(occ.shape[1]) + 0.5) * GRID.resolution
    ys = GRID.origin[1] + (np.arange(occ.shape[0]) + 0.5) * GRID.resolution
    far = (np.abs(xs[None, :] - 3.0) > 3.1) | (np.abs(ys[:, None] - 3.5) > 3.1)
    occ[far] = rng.random(int(far.sum())) < 0.5
    other = CollisionModel(OccupancyGrid(occ, GRID.resolution, GRID.origin), 0.4)
    np.testing.assert_array_equal(valid_action_mask(other, pos, np.ones((1, 2), bool), ACTIONS, 0.1)[0, 0], here)
    away = np.array([[[3.0, 3.5], [8.5, 3.5]]])
    alone = valid_action_mask(MODEL, away, np.ones((1, 2), bool), ACTIONS, 0.1)[0, 0]
    assert not np.array_equal(alone, here)  # the neighbour blocked the moves towards it
    assert alone[ACTIONS.nearest(np.array([1.0, 0.0]), 1.0)] and not here[ACTIONS.nearest(np.array([1.0, 0.0]), 1.0)]


def _brute_force(logits: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.zeros_like(logits)
    for b in range(len(logits)):
        z = sum(np.exp(logits[b, a]) for a in range(logits.shape[1]) if mask[b, a])
        for a in range(logits.shape[1]):
            p[b, a] = np.exp(logits[b, a]) / z if mask[b, a] else 0.0
    entropy = np.array([-sum(q * np.log(q) for q in row if q > 0) for row in p])
    return p, entropy


def test_masked_log_probabilities_and_entropy_match_brute_force():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(7, 9)) * 2
    mask = rng.random((7, 9)) < 0.5
    mask[:, 4] = True
    p, entropy = _brute_force(logits, mask)
    lp = masked_log_probs(torch.tensor(logits), torch.tensor(mask))
    np.testing.assert_allclose(lp.exp().numpy(), p, atol=1e-12)
    assert torch.isinf(lp[torch.tensor(~mask)]).all()
    np.testing.assert_allclose(masked_entropy(lp).numpy(), entropy, atol=1e-12)
    # the gradient stays finite where actions are masked (-inf log-probabilities)
    t = torch.tensor(logits, requires_grad=True)
    (masked_entropy(masked_log_probs(t, torch.tensor(mask))).sum()
     + masked_log_probs(t, torch.tensor(mask))[:, 4].sum()).backward()
    assert torch.isfinite(t.grad).all() and (t.grad[torch.tensor(~mask)] == 0).all()


def test_ppo_samples_from_the_distribution_whose_log_probability_it_uses():
    """Draw as the rollout does (torch.multinomial of exp(masked log-probs)) and compare the
    frequencies with the brute-force masked categorical: masked actions never come up."""
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(1, 25))
    mask = rng.random((1, 25)) < 0.4
    mask[0, 12] = True
    p, _ = _brute_force(logits, mask)
    lp = masked_log_probs(torch.tensor(logits), torch.tensor(mask))
    g = torch.Generator().manual_seed(0)
    draws = torch.multinomial(lp.exp().expand(200_000, -1), 1, replacement=True, generator=g).squeeze(1).numpy()
    freq = np.bincount(draws, minlength=25) / len(draws)
    assert freq[~mask[0]].sum() == 0
    np.testing.assert_allclose(freq, p[0], atol=4e-3)
    # the controller's NumPy sampler draws from the same distribution
    policy = MaskedPolicy(MaskedPolicyConfig())
    ctrl = MaskedPolicyController(policy)
    ctrl.logits = lambda images, goal: np.repeat(logits.astype(np.float32), len(images), axis=0)
    idx = ctrl(np.zeros((20_000, 2, 4, 25, 25), np.uint8), np.zeros((20_000, 2, 3), np.float32),
               np.broadcast_to(mask, (20_000 * 2, 25)).reshape(20_000, 2, 25), np.random.default_rng(2))
    freq = np.bincount(idx.reshape(-1), minlength=25) / idx.size
    assert freq[~mask[0]].sum() == 0
    np.testing.assert_allclose(freq, p[0], atol=6e-3)


@pytest.mark.parametrize("encoder, pixels", [("small", 25), ("nature", 100), ("nature", 50)])
def test_numpy_forward_pass_gives_the_torch_models_logits(encoder, pixels):
    torch.manual_seed(3)
    policy = MaskedPolicy(MaskedPolicyConfig(view_pixels=pixels, encoder=encoder)).eval()
    with torch.no_grad():  # non-trivial last layer (it starts near zero)
        policy.actor[-1].weight.normal_()
    sim = TwoRobotSim(GRID, SimConfig(view_pixels=pixels), num_envs=3)
    rng = np.random.default_rng(0)
    from narrowpass.world.scenarios import narrow_passage_scenario, sample_problem

    for w in range(3):
        sim.reset(*sample_problem(MODEL, narrow_passage_scenario("swap"), rng), env_index=w)
    images, goal = sim.observe()
    ctrl = MaskedPolicyController(policy, deterministic=True)
    got = ctrl.logits(images.reshape(6, 4, pixels, pixels), goal.reshape(6, 3))
    with torch.no_grad():
        want, _ = policy(torch.from_numpy(images.reshape(6, 4, pixels, pixels)), torch.from_numpy(goal.reshape(6, 3)))
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5, rtol=0)
    mask = valid_action_mask(MODEL, sim.positions, sim.active, ACTIONS, 0.1)
    best = ctrl(images, goal, mask)
    np.testing.assert_array_equal(best, masked_log_probs(want, torch.from_numpy(mask.reshape(6, 25))).argmax(1)
                                  .numpy().reshape(3, 2))


def test_masked_policy_config_and_checkpoints_refuse_bad_input(tmp_path):
    with pytest.raises(ConfigError, match="view_pixels"):
        MaskedPolicyConfig(view_pixels=25, encoder="nature")
    with pytest.raises(ConfigError, match="encoder"):
        MaskedPolicyConfig(encoder="resnet")
    policy = MaskedPolicy(MaskedPolicyConfig())
    path = tmp_path / "p.pt"
    save_masked_policy(path, policy, {"note": "x"})
    loaded, meta = load_masked_policy(path)
    assert meta == {"note": "x"} and loaded.config == policy.config
    for k, v in policy.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(PolicyCheckpointError, match="cut.pt"):
        load_masked_policy(tmp_path / "cut.pt")
    torch.save({"format": "narrowpass-policy", "version": 1, "model": {}, "meta": "{}"}, tmp_path / "gauss.pt")
    with pytest.raises(PolicyCheckpointError, match="gauss.pt: a squashed-Gaussian policy of the Stable-Baselines3"):
        load_masked_policy(tmp_path / "gauss.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(PolicyCheckpointError, match="not a narrowpass masked-policy"):
        load_masked_policy(tmp_path / "other.pt")


def _reference_geodesic(geo, positions, goals):
    """The per-position lookup the vectorized GeodesicDistance replaced."""
    lat = geo.lattice
    ny, nx = lat.shape
    out = np.empty(len(positions))
    for k, (p, g) in enumerate(zip(positions, goals)):
        dist = lat.distances_to(np.asarray(g, dtype=np.float64))
        i = min(max(int(round((p[1] - lat.y0) / lat.step)), 0), ny - 1)
        j = min(max(int(round((p[0] - lat.x0) / lat.step)), 0), nx - 1)
        node = i * nx + j
        if lat.free[node] and np.isfinite(dist[node]):
            out[k] = dist[node] + float(np.linalg.norm(lat.positions[node] - p))
        else:
            ids, d = lat.attach(p)
            out[k] = float(np.min(dist[ids] + d)) if len(ids) else np.inf
        if np.linalg.norm(p - g) <= 1.5 * lat.step:
            out[k] = min(out[k], float(np.linalg.norm(p - g)))
    return out


def test_vectorized_geodesic_distance_equals_the_per_position_lookup():
    from narrowpass.rl.reward import GeodesicDistance

    geo = GeodesicDistance(MODEL)
    rng = np.random.default_rng(5)
    pos = _near_walls(rng, 40).reshape(-1, 2)
    goals = np.repeat(_near_walls(rng, 4).reshape(-1, 2), 10, axis=0)
    goals[::7] = pos[::7] + 0.05  # some next to their goal
    want = _reference_geodesic(geo, pos, goals)
    np.testing.assert_allclose(geo(pos, goals), want)
    np.testing.assert_allclose(geo(pos[::-1], goals[::-1]), want[::-1])  # the slots' rows refreshed
    geo.CAPACITY = 3  # the cache overflows on the way: still right
    np.testing.assert_allclose(geo(pos, goals), want)


def test_a_scenario_mixture_draws_both_and_reports_which():
    from narrowpass.rl.vec_env import RobotSlotVecEnv

    env = RobotSlotVecEnv(scenario=("swap", "follow"), num_worlds=4, seed=1, config=SimConfig(max_steps=3))
    env.reset()
    seen = set()
    for _ in range(12):
        _, _, _, infos = env.step(np.zeros((8, 2), np.float32))
        for info in infos:
            if "episode" in info:
                seen.add(info["episode"]["scenario"])
                assert info["episode"]["refused"] == 0
    assert seen == {"swap", "follow"}
    assert env.action_masks(ACTIONS).shape == (8, 25) and env.live.shape == (8,)


def _tiny(**kw):
    from narrowpass.rl.config import FastPPOConfig

    return FastPPOConfig(**{"num_worlds": 2, "n_steps": 16, "minibatch_size": 32, "n_epochs": 2, "max_steps": 30,
                            "checkpoint_every": 64, "total_timesteps": 64, **kw})


def test_fast_ppo_resumes_exactly(tmp_path):
    from dataclasses import replace

    from narrowpass.rl.fast_ppo import train_fast_ppo

    train_fast_ppo(_tiny(total_timesteps=128), tmp_path / "once", progress=False)
    train_fast_ppo(_tiny(), tmp_path / "twice", progress=False)
    train_fast_ppo(replace(_tiny(), total_timesteps=128), tmp_path / "twice", progress=False)
    a, _ = load_masked_policy(tmp_path / "once" / "policy.pt")
    b, meta = load_masked_policy(tmp_path / "twice" / "policy.pt")
    assert meta["num_timesteps"] == 128
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    def episodes(run):  # the update rows hold timings, which differ
        return [c for c in json.loads((tmp_path / run / "curve.json").read_text()) if "success" in c]

    assert episodes("twice") == episodes("once")
    with pytest.raises(ConfigError, match="lr"):
        train_fast_ppo(replace(_tiny(), lr=1e-3), tmp_path / "twice", progress=False)
    # a state saved before a config field existed resumes when the field keeps its default
    state_path = tmp_path / "twice" / "state.pt"
    st = torch.load(state_path, weights_only=True)
    saved = json.loads(st["config"])
    del saved["time_penalty"]
    st["config"] = json.dumps(saved)
    torch.save(st, state_path)
    train_fast_ppo(replace(_tiny(), total_timesteps=128), tmp_path / "twice", progress=False)
    # a state saved before the policy's, the map mix's and the discriminator's configs nested in the
    # learner's (flat fields; gail_reward before disc_reward) resumes as the same settings
    old = {k: v for k, v in saved.items() if k not in ("policy", "map_mix", "discriminator")}
    old.update(view_pixels=25, encoder="small", action_levels=5, mask_rule="any", guidance=False, map_seed_first=0,
               map_seed_end=400, reference_fraction=0.25, episodes_per_map=4, disc_hidden=32, disc_lr=3e-4,
               disc_epochs=1, gail_reward="log_d")
    st["config"] = json.dumps(old)
    torch.save(st, state_path)
    train_fast_ppo(replace(_tiny(), total_timesteps=128), tmp_path / "twice", progress=False)
    st["config"] = json.dumps({**old, "view_pixels": 50})
    torch.save(st, state_path)
    with pytest.raises(ConfigError, match="trained with policy.view_pixels=50, not 25"):
        train_fast_ppo(replace(_tiny(), total_timesteps=128), tmp_path / "twice", progress=False)


def test_gae_on_numbers_worked_by_hand():
    """Two rollouts of four steps (gamma 0.9, lambda 0.8): the first ends at step 1 (a terminal: the
    next value is cut), the second is cut by its time limit at step 2 (its reward carries the
    bootstrap gamma V(o_terminal) = 0.9 * 10, and the next episode's value is cut)."""
    from narrowpass.rl.fast_ppo import gae

    rewards = np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0 + 0.9 * 10.0, 4.0]])
    values = np.array([[0.5, 1.0, 1.5, 2.0]] * 2)
    dones = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    last = np.array([3.0, 3.0])
    # A_3 = 4 + 0.9 * 3 - 2 = 4.7 in both; the first: A_2 = (3 + 0.9 * 2 - 1.5) + 0.72 * 4.7, A_1 = 2 - 1,
    # A_0 = (1 + 0.9 * 1 - 0.5) + 0.72 * 1; the second: A_2 = 12 - 1.5, A_1 = (2 + 0.9 * 1.5 - 1) + 0.72 * 10.5,
    # A_0 = 1.4 + 0.72 * A_1
    expected = np.array([[2.12, 1.0, 6.684, 4.7], [1.4 + 0.72 * 9.91, 9.91, 10.5, 4.7]])
    np.testing.assert_allclose(gae(rewards, values, dones, last, 0.9, 0.8), expected, rtol=1e-12)
    as_tensors = gae(*(torch.tensor(x, dtype=torch.float32) for x in (rewards, values, dones, last)), 0.9, 0.8)
    assert isinstance(as_tensors, torch.Tensor)
    np.testing.assert_allclose(as_tensors.numpy(), expected, rtol=1e-6)
    # lambda = 1, no end: the discounted return minus the value
    flat = gae(rewards[:1], values[:1], np.zeros((1, 4)), last[:1], 0.9, 1.0)
    ret = [sum(0.9**k * r for k, r in enumerate([*rewards[0, t:], 3.0])) for t in range(4)]
    np.testing.assert_allclose(flat[0], np.array(ret) - values[0], rtol=1e-12)


def test_the_ppo_loss_on_numbers_worked_by_hand():
    """Four samples: the ratio 2 with A = 1 is clipped to 1.2, the ratio 1 with A = -2 is not, the
    ratio 0.5 with A = -1 is clipped to 0.8, and a parked robot's sample counts only in the value loss
    (the live samples' weights are float32, as in training: 1/3 to 1e-7)."""
    import math

    from narrowpass.rl.fast_ppo import normalized_advantages, ppo_loss

    pi = torch.tensor([[0.5, 0.5], [0.8, 0.2], [0.5, 0.5], [1.0, 0.0]], dtype=torch.float64)
    log_probs = pi.log().requires_grad_(True)  # the parked robot's mask leaves one action: log 0 = -inf
    actions = torch.tensor([0, 0, 1, 0])
    old = torch.tensor([0.25, 0.8, 1.0, 1.0], dtype=torch.float64).log()
    adv = torch.tensor([1.0, -2.0, -1.0, 5.0], dtype=torch.float64)
    live = torch.tensor([True, True, True, False])
    values = torch.tensor([1.0, 0.0, 0.5, 0.0], dtype=torch.float64)
    returns = torch.tensor([0.0, 2.0, 0.5, 1.0], dtype=torch.float64)
    terms = ppo_loss(log_probs, actions, old, adv, live, values, returns, 0.2, 0.5, 0.01)
    h = 2 * math.log(2) - (0.8 * math.log(0.8) + 0.2 * math.log(0.2))  # the live samples' entropies
    assert float(terms.policy.detach()) == pytest.approx(-(1.2 - 2.0 - 0.8) / 3, rel=1e-6)
    assert float(terms.entropy.detach()) == pytest.approx(h / 3, rel=1e-6)
    assert float(terms.value.detach()) == pytest.approx(0.5 * (1 + 4 + 0 + 1) / 4, rel=1e-6)
    assert float(terms.approx_kl) == pytest.approx(((1 - math.log(2)) + 0 + (-0.5 + math.log(2))) / 3, rel=1e-6)
    assert float(terms.total.detach()) == pytest.approx(1.6 / 3 + 0.5 * 0.75 - 0.01 * h / 3, rel=1e-6)
    # only the unclipped sample moves the policy: d policy / d log pi(a_1) = -A_1 rho_1 / 3
    (grad,) = torch.autograd.grad(terms.policy, log_probs)
    np.testing.assert_allclose(grad.numpy(), [[0, 0], [2 / 3, 0], [0, 0], [0, 0]], atol=1e-7)
    # without clipping (a wide range) the first sample's term is the ratio times A itself
    wide = ppo_loss(log_probs, actions, old, adv, live, values, returns, 10.0, 0.5, 0.01)
    assert float(wide.policy.detach()) == pytest.approx(-(2.0 - 2.0 - 0.5) / 3, rel=1e-6)
    # advantages normalized over the live samples, as each minibatch is
    norm = normalized_advantages(adv, live)
    live_adv = np.array([1.0, -2.0, -1.0])
    np.testing.assert_allclose(norm.numpy(), (adv.numpy() - live_adv.mean()) / (live_adv.std(ddof=1) + 1e-8), rtol=1e-12)
    one = torch.tensor([True, False, False, False])
    assert torch.equal(normalized_advantages(adv, one), adv)  # one live sample: left as it is


@pytest.fixture
def sigint_as_in_a_terminal():
    """Ctrl-C's Python default (KeyboardInterrupt) during the test, whatever the runner inherited: a
    runner started in the background of a non-interactive shell has SIGINT ignored, and a second
    Ctrl-C would then be ignored too."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _raise_sigint_on_call(monkeypatch, cls, method, calls, times=1):
    """``cls.method`` raises SIGINT (``times`` over) on its ``calls``-th call, as Ctrl-C would there."""
    import signal

    original = getattr(cls, method)
    count = [0]

    def wrapped(self, *args, **kwargs):
        count[0] += 1
        if count[0] == calls:
            for _ in range(times):
                signal.raise_signal(signal.SIGINT)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cls, method, wrapped)


@pytest.mark.parametrize("when, calls, steps", [("in the second update's rollout", 20, 128),
                                                ("before the first update", 1, 0)])
def test_ctrl_c_writes_a_checkpoint_that_resumes_exactly(tmp_path, monkeypatch, when, calls, steps):
    """SIGINT while training: the update under way finishes, the state is written (also before any
    checkpoint was due), Interrupted says where; the rerun goes on as if never stopped."""
    import signal

    from narrowpass.core.errors import Interrupted
    from narrowpass.rl.fast_ppo import train_fast_ppo
    from narrowpass.rl.vec_env import RobotSlotVecEnv

    cfg = _tiny(total_timesteps=192, checkpoint_every=10**6)  # no checkpoint is due before the end
    train_fast_ppo(cfg, tmp_path / "once", progress=False)
    handler = signal.getsignal(signal.SIGINT)
    with monkeypatch.context() as m:
        # step_async is called once per step: call 20 is in the second update's rollout (16 steps of 4
        # slots, 64 agent steps, each); reset once, before the first
        _raise_sigint_on_call(m, RobotSlotVecEnv, "step_async" if calls > 1 else "reset", calls)
        with pytest.raises(Interrupted, match=f"stopped at {steps} of 192 agent steps, checkpoint .*state.pt"):
            train_fast_ppo(cfg, tmp_path / "twice", progress=False)
    assert signal.getsignal(signal.SIGINT) is handler  # given back
    st = torch.load(tmp_path / "twice" / "state.pt", weights_only=True)
    assert st["steps"] == steps
    assert load_masked_policy(tmp_path / "twice" / "policy.pt")[1]["num_timesteps"] == st["steps"]
    train_fast_ppo(cfg, tmp_path / "twice", progress=False)
    a, _ = load_masked_policy(tmp_path / "once" / "policy.pt")
    b, _ = load_masked_policy(tmp_path / "twice" / "policy.pt")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_a_second_ctrl_c_stops_training_at_once(tmp_path, monkeypatch, sigint_as_in_a_terminal):
    from narrowpass.core.errors import Interrupted
    from narrowpass.rl.fast_ppo import train_fast_ppo
    from narrowpass.rl.vec_env import RobotSlotVecEnv

    _raise_sigint_on_call(monkeypatch, RobotSlotVecEnv, "step_async", 3, times=2)
    with pytest.raises(KeyboardInterrupt) as info:
        train_fast_ppo(_tiny(checkpoint_every=10**6), tmp_path / "run", progress=False)
    assert not isinstance(info.value, Interrupted) and not (tmp_path / "run" / "state.pt").exists()


def test_the_train_command_on_ctrl_c_says_where_the_checkpoint_is_and_resumes(tmp_path, monkeypatch, capsys):
    from narrowpass.cli import main
    from narrowpass.rl.vec_env import RobotSlotVecEnv

    out = tmp_path / "run"
    args = ["train", "--reward", "hand", "--timesteps", "384", "--worlds", "1", "--out", str(out)]
    with monkeypatch.context() as m:
        _raise_sigint_on_call(m, RobotSlotVecEnv, "step_async", 70)  # in the second update (64 steps of 2 slots)
        assert main(args) == 130
    last = capsys.readouterr().err.strip().split("\n")[-1]  # after the progress bar
    assert last == (f"narrowpass train: interrupted: stopped at 256 of 384 agent steps, checkpoint {out / 'state.pt'}; "
                    f"run the same command again to resume from the last checkpoint in --out: narrowpass {' '.join(args)}")
    assert main(args) == 0
    assert load_masked_policy(out / "policy.pt")[1]["num_timesteps"] == 384


def test_a_damaged_training_state_is_refused_in_one_line_naming_it(tmp_path, capsys):
    """A truncated, a garbage, a foreign and a damaged state.pt: one line naming the file, from the
    library and from the command line (the error handler once raised itself on the first two)."""
    from narrowpass.cli import main
    from narrowpass.rl.config import FastPPOConfig
    from narrowpass.rl.fast_ppo import TrainingStateError, train_fast_ppo

    run = tmp_path / "run"
    args = ["train", "--reward", "hand", "--timesteps", "128", "--worlds", "1", "--out", str(run)]
    assert main(args) == 0  # one update
    config = FastPPOConfig(total_timesteps=256, num_worlds=1)  # the same run, to train further
    path = run / "state.pt"
    data = path.read_bytes()
    st = torch.load(path, weights_only=True)
    foreign, damaged = tmp_path / "foreign.pt", tmp_path / "damaged.pt"
    torch.save({"format": "narrowpass-fast-ppo-state", "version": 1}, foreign)  # no settings, no tensors
    torch.save({**st, "policy": {"conv.0.weight": torch.zeros(1)}}, damaged)  # weights of another network
    cases = {"truncated": (data[: len(data) // 2], "not a readable fast-PPO training state: not a torch archive"),
             "garbage": (bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
                         "not a readable fast-PPO training state"),
             "foreign": (foreign.read_bytes(), "unreadable settings"),
             "damaged": (damaged.read_bytes(), "a damaged fast-PPO training state")}
    for name, (content, message) in cases.items():
        path.write_bytes(content)
        with pytest.raises(TrainingStateError, match=message) as info:
            train_fast_ppo(config, run, progress=False)
        assert str(info.value).startswith(f"out: {path}") and "\n" not in str(info.value), name
        capsys.readouterr()
        assert main(args[:4] + ["256"] + args[5:]) == 1, name
        err = capsys.readouterr().err
        assert err.startswith(f"narrowpass train: error: --out: {path}") and message in err, (name, err)
        assert err.count("\n") == 1 and "Traceback" not in err, (name, err)
    path.write_bytes(data)  # the good state again: the run goes on
    assert main(args[:4] + ["256"] + args[5:]) == 0


def test_fast_ppo_with_the_mask_has_no_refused_move_against_the_map(tmp_path):
    """Valid actions only: the only moves the simulator can still refuse are the robots' simultaneous
    ones (rare); without the mask, a fresh policy walks into walls."""
    from narrowpass.rl.fast_ppo import train_fast_ppo

    out = train_fast_ppo(_tiny(total_timesteps=320, max_steps=20, scenario="swap"), tmp_path / "m", progress=False)
    episodes = [c for c in json.loads((out.parent / "curve.json").read_text()) if "success" in c]
    assert episodes
    assert sum(c["refused"] for c in episodes) <= len(episodes)
    out = train_fast_ppo(_tiny(total_timesteps=320, max_steps=20, scenario="swap", valid_actions_only=False),
                         tmp_path / "u", progress=False)
    free = [c for c in json.loads((out.parent / "curve.json").read_text()) if "success" in c]
    assert sum(c["refused"] for c in free) > 5 * max(1, sum(c["refused"] for c in episodes))


def test_fast_ppo_config_refuses_bad_values():
    from narrowpass.rl.config import DiscriminatorConfig, FastPPOConfig

    for kw, field in [({"reward": "airl"}, "demos"), ({"reward": "bc"}, "reward"), ({"reward": "learned"}, "reward_checkpoint"),
                      ({"scenario": "zigzag"}, "scenario"), ({"gamma": 1.5}, "gamma"), ({"num_worlds": 0}, "num_worlds"),
                      ({"goal_bonus": 5.0}, "goal_bonus"), ({"lr": -1.0}, "lr"), ({"policy": "small"}, "policy"),
                      ({"map_mix": (0, 400)}, "map_mix"), ({"discriminator": {}}, "discriminator")]:
        with pytest.raises(ConfigError, match=field):
            FastPPOConfig(**kw)
    for make, field in [(lambda: MaskedPolicyConfig(view_pixels=30), "view_pixels"),
                        (lambda: MaskedPolicyConfig(encoder="nature"), "view_pixels"),
                        (lambda: DiscriminatorConfig(epochs=0), "discriminator.epochs"),
                        (lambda: DiscriminatorConfig(reward_form="sqrt"), "discriminator.reward_form")]:
        with pytest.raises(ConfigError, match=field):
            make()


def test_behaviour_cloning_fits_the_demonstrations(tiny_demos, tmp_path):
    from narrowpass.rl.bc import masked_demonstration_steps, train_bc
    from narrowpass.rl.config import BCConfig

    ds, path = tiny_demos
    images, goal, mask, targets = masked_demonstration_steps(ds, list(range(len(ds))), ACTIONS, 25)
    assert images.shape[1:] == (4, 25, 25) and mask[np.arange(len(targets)), targets].all()
    ep = ds.episodes[0]
    first = ACTIONS.velocities[targets[0]] * ds.sim_config.vmax
    assert np.linalg.norm(first - ep.actions[0, 0]) <= 0.5 * 0.5 * np.sqrt(2) + 1e-9  # the nearest speed pair
    out = train_bc(BCConfig(demos=str(path), epochs=8, validation=0.0, batch_size=64, lr=3e-3), tmp_path / "bc",
                   progress=False)
    policy, meta = load_masked_policy(out)
    with torch.no_grad():
        logits, _ = policy(torch.from_numpy(images), torch.from_numpy(goal))
        lp = masked_log_probs(logits, torch.from_numpy(mask))
    accuracy = float((lp.argmax(1).numpy() == targets).mean())
    assert meta["algo"] == "bc" and accuracy > 0.5, accuracy


def test_behaviour_cloning_on_several_datasets_clones_all_their_demonstrations(tiny_demos, tmp_path, capsys):
    """Swap and follow demonstrations cloned together (--more-demos); datasets of another simulator
    are refused, naming the file."""
    from dataclasses import replace

    from narrowpass.cli import main
    from narrowpass.demos import GenerationSpec, generate, load_dataset, load_datasets
    from narrowpass.demos.dataset import sim_config_to_dict
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.rl.bc import masked_demonstration_steps
    from narrowpass.world.sim import SimConfig

    ds, swap = tiny_demos
    follow = tmp_path / "follow.h5"
    generate(GenerationSpec(scenario="follow", n=2, seed=1, chunk_size=2, sim_config=sim_config_to_dict(SimConfig()),
                            expert=ExpertConfig(candidates=2, time_budget=1.0).to_dict()), follow, progress=False)
    both = load_datasets([swap, follow], load_observations=False)
    other = load_dataset(follow, load_observations=False)
    assert len(both) == len(ds) + len(other) and both.scenario == "swap+follow"
    for e, ep in enumerate(ds.episodes + other.episodes):
        np.testing.assert_array_equal(both.episodes[e].positions, ep.positions)
    n = [len(masked_demonstration_steps(d, list(range(len(d))), ACTIONS, 25)[3]) for d in (ds, other, both)]
    assert n[2] == n[0] + n[1]
    out = tmp_path / "bc"
    assert main(["train", "--algo", "bc", "--demos", str(swap), "--more-demos", str(follow), "--bc-epochs", "1",
                 "--out", str(out)]) == 0
    assert load_masked_policy(out / "policy.pt")[1]["config"]["demos"] == [str(swap), str(follow)]
    if importlib.util.find_spec("tensorboard"):  # the epoch's losses, live
        from narrowpass.core.scalars import read_scalars

        assert [s for s, _ in read_scalars(out / "tensorboard")["bc/train_nll"]] == [1]
    faster = tmp_path / "vmax2.h5"
    replace(other, sim_config=replace(other.sim_config, vmax=2.0)).save(faster)
    with pytest.raises(ConfigError, match="vmax2.h5 has another simulator configuration"):
        load_datasets([swap, faster])
    capsys.readouterr()
    assert main(["train", "--reward", "true", "--demos", str(swap), "--more-demos", str(follow), "--out",
                 str(tmp_path / "p")]) == 1
    assert "--more-demos" in capsys.readouterr().err


def test_the_masked_policy_plans_as_the_policy_method(tmp_path):
    from narrowpass.planning import PlanningProblem, make_planner

    path = tmp_path / "p.pt"
    save_masked_policy(path, MaskedPolicy(MaskedPolicyConfig()), {})
    problem = PlanningProblem(GRID, np.array([[1.0, 3.5], [9.0, 3.5]]), np.array([[9.0, 3.5], [1.0, 3.5]]))
    with_mask = make_planner("policy", checkpoint=path, max_steps=60)
    res = with_mask.solve(problem, 30.0, seed=3)
    assert with_mask.name == "policy" and res.stats["steps"] == 60
    refused_map = sum(res.stats[f"robot{i}_blocked_{k}"] for i in range(2) for k in ("obstacle", "wall"))
    assert refused_map == 0
    again = make_planner("policy", checkpoint=path, max_steps=60).solve(problem, 30.0, seed=3)
    np.testing.assert_array_equal(res.path, again.path)
    no_mask = make_planner("policy", checkpoint=path, max_steps=60, mask=False)
    assert no_mask.name == "policy + no mask"


def test_the_train_command_runs_the_fast_learner_and_resumes(tiny_demos, tmp_path, capsys):
    from narrowpass.cli import main

    _, demos = tiny_demos
    out = tmp_path / "ppo"
    args = ["train", "--reward", "true", "--demos", str(demos), "--goal-bonus", "auto", "--normalize-reward",
            "--timesteps", "128", "--worlds", "1", "--out", str(out)]  # one update: 64 steps of 2 robots
    assert main(args) == 0
    assert "calibrated on" in capsys.readouterr().out
    policy, meta = load_masked_policy(out / "policy.pt")
    assert meta["config"]["scenario"] == "both" and meta["config"]["goal_bonus"] > 0 and meta["num_timesteps"] == 128
    assert main(args[:-5] + ["256", "--worlds", "1", "--out", str(out)]) == 0  # resumed and trained further
    assert load_masked_policy(out / "policy.pt")[1]["num_timesteps"] == 256
    assert main(["train", "--algo", "bc", "--demos", str(demos), "--bc-epochs", "1", "--out", str(tmp_path / "bc")]) == 0
    assert load_masked_policy(tmp_path / "bc" / "policy.pt")[1]["algo"] == "bc"
    capsys.readouterr()
    for extra, option in ((["--demo-resets", "0.5"], "--demo-resets"),
                          (["--reward", "airl"], "reward='airl' needs the demonstrations")):
        assert main(["train", "--reward", "hand", *extra, "--out", str(tmp_path / "x")]) == 1
        assert option in capsys.readouterr().err
    for gone in (["--learner", "sb3"], ["--proprioception"]):  # the Stable-Baselines3 learner's options left with it
        with pytest.raises(SystemExit):
            main(["train", "--reward", "hand", *gone, "--out", str(tmp_path / "y")])
        assert "unrecognized arguments" in capsys.readouterr().err
    assert main(["train", "--reward", "hand", "--view-pixels", "25", "--encoder", "nature", "--out", str(tmp_path / "z")]) == 1
    assert "encoder does not fit 25 x 25 views" in capsys.readouterr().err


def test_fast_ppo_starts_from_a_checkpoint_and_warms_up_the_critic_alone(tmp_path):
    from narrowpass.rl.fast_ppo import train_fast_ppo

    start = tmp_path / "start.pt"
    torch.manual_seed(5)
    first = MaskedPolicy(MaskedPolicyConfig())
    save_masked_policy(start, first, {})
    out = train_fast_ppo(_tiny(init_policy=str(start), critic_warmup=64), tmp_path / "warm", progress=False)
    after, _ = load_masked_policy(out)
    for key, value in first.state_dict().items():  # one update, inside the warm-up: only the value head moved
        assert torch.equal(value, after.state_dict()[key]) != key.startswith("critic."), key
    other = tmp_path / "other.pt"
    save_masked_policy(other, MaskedPolicy(MaskedPolicyConfig(hidden=32)), {})
    with pytest.raises(ConfigError, match="init_policy"):
        train_fast_ppo(_tiny(init_policy=str(other)), tmp_path / "bad", progress=False)
    # the mask rule is the run's, not the network's: a policy trained under another one starts it as it is
    ruled = tmp_path / "ruled.pt"
    save_masked_policy(ruled, MaskedPolicy(MaskedPolicyConfig(mask_rule="standing")), {})
    out = train_fast_ppo(_tiny(init_policy=str(ruled), policy=MaskedPolicyConfig(mask_rule="convention")),
                         tmp_path / "ruled", progress=False)
    assert load_masked_policy(out)[0].config.mask_rule == "convention"


def test_fast_learner_resets_to_demonstration_states(tmp_path):
    """``demo_resets=1``: every world's episode starts from a state along the demonstrations
    (flagged as such), drawn from the seeded per-world stream; the option needs demonstrations and
    the reference map."""
    from narrowpass.demos import GenerationSpec, generate
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.rl.config import FastPPOConfig
    from narrowpass.rl.fast_ppo import make_training_env
    from narrowpass.rl.vec_env import demonstration_states

    expert = ExpertConfig(candidates=1, iterations=5_000, smoothing_rounds=5).to_dict()
    ds = generate(GenerationSpec(n=2, chunk_size=2, seed=3, expert=expert), tmp_path / "d.h5", progress=False)
    states = {tuple(np.round(q.ravel(), 9)) for q, _ in demonstration_states(ds.episodes, 0.1)}
    starts = []
    for _ in range(2):
        _, base, _ = make_training_env(FastPPOConfig(demo_resets=1.0, demos=str(tmp_path / "d.h5"), num_worlds=4))
        base.reset()
        assert base._demo_start.all()
        starts.append(base.sim.positions.copy())
        assert all(tuple(np.round(base.sim.positions[w].ravel(), 9)) in states for w in range(4))
    np.testing.assert_array_equal(starts[0], starts[1])
    _, fresh, _ = make_training_env(FastPPOConfig(num_worlds=4))
    fresh.reset()
    assert not fresh._demo_start.any()
    with pytest.raises(ConfigError, match="demo_resets"):
        FastPPOConfig(demo_resets=0.5)
    with pytest.raises(ConfigError, match="demo_resets"):
        FastPPOConfig(demo_resets=0.5, demos="d.h5", maps="mix")


@pytest.mark.parametrize("encoder, pixels, guidance", [("small", 25, True), ("small", 25, False), ("nature", 50, False)])
def test_the_update_forward_pass_gives_the_forward_pass_and_its_gradients(encoder, pixels, guidance):
    """``MaskedPolicy.update_forward`` (channels-last, fused heads, the fast input gradient) computes
    ``forward``'s logits and values (to 1e-5) and the same gradients of every parameter (to float
    rounding) on random views, goals and a random loss; with ``detach_critic`` a value loss leaves
    the actor and the trunk without a gradient, as the plain warm-up does."""
    from narrowpass.rl.masked_policy import ChannelsLastImages

    torch.manual_seed(4)
    plain = MaskedPolicy(MaskedPolicyConfig(view_pixels=pixels, encoder=encoder, guidance=guidance))
    with torch.no_grad():  # non-trivial last layer (it starts near zero)
        plain.actor[-1].weight.normal_()
    fast = MaskedPolicy(plain.config)
    fast.load_state_dict(plain.state_dict())
    n = 16
    images = torch.randint(0, 256, (n, 4, pixels, pixels), dtype=torch.uint8)
    goal = torch.randn(n, plain.config.goal_size) * 3
    batch = ChannelsLastImages(images).take(torch.arange(n))
    assert torch.equal(batch, images) and batch.is_contiguous(memory_format=torch.channels_last)
    w_logits, w_value = torch.randn(n, plain.config.actions.size), torch.randn(n)
    want = plain(images, goal)
    got = fast.update_forward(batch, goal)
    for a, b in zip(want, got):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=0)
    ((want[0] * w_logits).sum() + (want[1] * w_value).sum()).backward()
    ((got[0] * w_logits).sum() + (got[1] * w_value).sum()).backward()
    for (name, a), b in zip(plain.named_parameters(), fast.parameters()):
        torch.testing.assert_close(b.grad, a.grad, atol=1e-5 * float(a.grad.abs().max()), rtol=1e-4, msg=name)
    fast.zero_grad()
    _, value = fast.update_forward(images, goal, detach_critic=True)  # NCHW views work too
    (value * w_value).sum().backward()
    assert all((p.grad is None) == (not name.startswith("critic")) for name, p in fast.named_parameters())


@settings(max_examples=25, deadline=None)
@given(batch=st.integers(1, 3), channels=st.integers(1, 5), out=st.integers(1, 6), kernel=st.integers(1, 4),
       stride=st.integers(1, 3), extra=st.integers(0, 6), seed=st.integers(0, 2**31 - 1))
def test_the_fast_input_gradient_of_a_convolution_is_torchs(batch, channels, out, kernel, stride, extra, seed):
    """``conv2d_channels_last``: the output and the gradients of input, weight and bias equal plain
    ``F.conv2d``'s (float64, to 1e-12) for any kernel, stride and size without padding, windows that
    overlap (stride < kernel), tile (=) or skip pixels (>)."""
    from narrowpass.rl.masked_policy import conv2d_channels_last

    g = torch.Generator().manual_seed(seed)
    size = kernel + extra
    x = torch.randn(batch, channels, size, size, generator=g, dtype=torch.float64)
    w = torch.randn(out, channels, kernel, kernel, generator=g, dtype=torch.float64)
    b = torch.randn(out, generator=g, dtype=torch.float64)
    results = []
    for conv, layout in ((torch.nn.functional.conv2d, torch.contiguous_format), (conv2d_channels_last, torch.channels_last)):
        xs, ws, bs = (t.clone().requires_grad_() for t in (x, w, b))
        y = conv(xs.contiguous(memory_format=layout), ws, bs, stride)
        (y * torch.linspace(-1, 1, y.numel(), dtype=torch.float64).view_as(y)).sum().backward()
        results.append((y, xs.grad, ws.grad, bs.grad))
    for a, b in zip(*results):
        torch.testing.assert_close(b, a, atol=1e-12, rtol=1e-12)
