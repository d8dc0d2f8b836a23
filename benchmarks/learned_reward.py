"""What pricing a world step with the IRL reward costs on many maps at once (issue 32, item 2).

The across-maps learner (``narrowpass train --maps mix --reward learned|true``) prices every world's
step with the IRL features of :mod:`narrowpass.irl.features` (their one map-dependent part is each
robot's clearance) and the reward network, or with the expert's true cost. Printed, on one core, in
milliseconds per world-step for ``--worlds W`` worlds each on its own map (the five generated
families and the reference map, taken in turn):

* **one call** over the simulator's stacked maps (:class:`~narrowpass.world.atlas.MapAtlas`, its
  ``clearance`` one compiled call; what ``MapMixVecEnv`` does since issue 32),
* **per world**: one call per world on its own collision model (how ``MapMixVecEnv`` priced its worlds
  before issue 32),

for the learned reward (an additive reward network with 32 hidden units, the IRL default, random
weights: its time does not depend on them) and the true cost, and the features alone; then the whole
``MapMixVecEnv`` step of ``--worlds`` worlds across the five families (25 px views, geodesic shaping 1,
the valid-action masks, random actions) with the hand reward and with the true cost.

Usage: ``.venv/bin/python benchmarks/learned_reward.py [--worlds 32] [--seconds 1] [--check]``
``--check`` exits non-zero unless the learned reward in one call takes at most 0.1 ms per world-step
(issue 32's target).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import platform
import sys
import time

import numpy as np

TARGET_MS = 0.1


def best_of_three(fn, seconds: float) -> float:
    """Seconds per call: the fastest of three blocks of about ``seconds / 3`` each."""
    fn()
    calls = 1
    start = time.perf_counter()
    while time.perf_counter() - start < seconds / 30:
        fn()
        calls += 1
    block = max(calls * 10, 1)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(block):
            fn()
        best = min(best, (time.perf_counter() - t) / block)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.irl.features import NUM_FEATURES, robot_features
    from narrowpass.irl.networks import reward_network
    from narrowpass.maps import narrow_passage
    from narrowpass.rl.reward import LearnedReward, TrueCostReward
    from narrowpass.world.atlas import MapAtlas
    from narrowpass.world.map_families import MAP_FAMILIES, generate_family_map
    from narrowpass.world.scenarios import CrossingScenario, sample_problem
    from narrowpass.world.sim import SimConfig

    cfg = SimConfig()
    atlas = MapAtlas(cfg.robot_size, cfg.margin)
    rng = np.random.default_rng(0)
    slots, prev, goals = [], [], []
    for w in range(args.worlds):
        family = (*MAP_FAMILIES, "reference")[w % (len(MAP_FAMILIES) + 1)]
        grid = narrow_passage() if family == "reference" else generate_family_map(family, 1000 + w).grid
        m = atlas.acquire(grid)
        start, goal = sample_problem(atlas.models[m], CrossingScenario("swap"), rng, cfg.goal_tolerance)
        slots.append(m)
        prev.append(start)
        goals.append(goal)
    slots, prev, goals = np.array(slots), np.stack(prev), np.stack(goals)
    pos = prev + rng.uniform(-cfg.step_length, cfg.step_length, prev.shape)
    torch.manual_seed(0)
    net = reward_network(NUM_FEATURES, 32, "additive")
    models = [atlas.models[m] for m in slots]
    learned_one = LearnedReward(net, atlas, cfg, 0.6)
    learned_each = [LearnedReward(net, model, cfg, 0.6) for model in models]
    true_one = TrueCostReward(ExpertCost(), atlas)
    true_each = [TrueCostReward(ExpertCost(), model) for model in models]
    traj = np.stack([prev, pos], axis=1)
    atlas.clearance(pos.reshape(-1, 2), np.repeat(slots, 2))  # each slot's nearest-cell table, once
    for model in models:
        model.clearance(pos[0])
    w = args.worlds

    def each(fns):
        return lambda: [fn(prev[k:k + 1], pos[k:k + 1], goals[k:k + 1]) for k, fn in enumerate(fns)]

    rows = [
        ("learned reward", lambda: learned_one(prev, pos, goals, slots), each(learned_each)),
        ("true cost", lambda: true_one(prev, pos, goals, slots), each(true_each)),
        ("features alone", lambda: robot_features(atlas, traj, goals, cfg.step_length, cfg.goal_tolerance, map_of=slots),
         lambda: [robot_features(model, traj[k:k + 1], goals[k:k + 1], cfg.step_length, cfg.goal_tolerance)
                  for k, model in enumerate(models)]),
    ]
    print(f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, torch "
          f"{torch.__version__}, one thread; {w} worlds on {len(np.unique(slots))} maps")
    print(f"{'ms per world-step':<20}{'one call':>12}{'per world':>12}{'speed-up':>10}")
    one_call = {}
    for name, batched, looped in rows:
        a, b = best_of_three(batched, args.seconds) * 1e3 / w, best_of_three(looped, args.seconds) * 1e3 / w
        one_call[name] = a
        print(f"{name:<20}{a:>12.4f}{b:>12.4f}{b / a:>9.1f}x")
    from narrowpass.rl.config import MapMix
    from narrowpass.rl.map_mix import MapMixVecEnv, WorldRewards
    from narrowpass.world.actions import ActionSet

    acts = ActionSet()
    for reward in ("hand", "true"):
        env = MapMixVecEnv(MapMix(families=tuple(MAP_FAMILIES)), SimConfig(view_pixels=25), w, seed=0,
                           rewards=WorldRewards(reward=reward, shaping=1.0))
        env.reset()
        draw = np.random.default_rng(0)

        def env_step(env: MapMixVecEnv = env, draw: np.random.Generator = draw) -> None:
            env.action_masks(acts)
            env.step(acts.velocities[draw.integers(acts.size, size=2 * w)])

        print(f"MapMixVecEnv step of {w} worlds, {reward} reward: {best_of_three(env_step, args.seconds) * 1e3:.2f} ms")
    if args.check and one_call["learned reward"] > TARGET_MS:
        print(f"FAIL: the learned reward takes {one_call['learned reward']:.4f} ms per world-step, target {TARGET_MS}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
