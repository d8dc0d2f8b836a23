"""Where and why a policy fails on the held-out queries (issue: PPO / learning vs planning).

Runs ``narrowpass evaluate``'s protocol for one policy (the same seeded queries and, per query,
the same seed as :func:`narrowpass.pipelines.evaluate.evaluate_method`) and, for every query it does not
solve, says where each robot that missed its goal ended - start room, left corridor, chamber,
right corridor, goal room - and which moves the simulator refused it (obstacle / wall / robot).
A robot in the chamber whose footprint ends within 0.1 m of a corridor's mouth, with its centre
outside the band of heights at which the footprint fits the corridor but no more than 0.2 m from
it, is counted as *pressed against the lip*.

Usage::

    .venv/bin/python benchmarks/policy_failures.py [--policy src/narrowpass/data/policy_reference.pt] \\
        [--scenario swap] [--instances 100] [--first-seed 10000] [--seed 0] [--no-mask] [--deterministic] \\
        [--out FILE.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np


def corridor_band(model, spec, step: float = 0.005) -> tuple[float, float]:
    """Lowest and highest centre height at which the footprint fits the first corridor."""
    x = 0.5 * (spec.wall_x0 + spec.chamber_x0)
    ys = np.arange(spec.passage_y - spec.corridor_width, spec.passage_y + spec.corridor_width, step)
    pts = np.stack([np.full_like(ys, x), ys], axis=1)
    free = ys[~(model.obs_collision(pts) | model.wall_collision(pts))]
    return float(free.min()), float(free.max())


def region(p: np.ndarray, spec, band: tuple[float, float], mouth: float = 0.1) -> str:
    x, y = p
    mouth += 0.5 * spec.robot_size  # from the centre
    if x < spec.wall_x0:
        return "left room"
    if x < spec.chamber_x0:
        return "left corridor"
    if x <= spec.chamber_x1:
        near_mouth = x - spec.chamber_x0 < mouth or spec.chamber_x1 - x < mouth
        off = max(band[0] - y, y - band[1])  # > 0 outside the band
        outside = 1e-9 < off <= 0.2
        return "chamber, pressed against the lip" if near_mouth and outside else "chamber"
    if x <= spec.wall_x1:
        return "right corridor"
    return "right room"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="policy checkpoint (default: the shipped one)")
    ap.add_argument("--scenario", default="swap", choices=["swap", "follow"])
    ap.add_argument("--instances", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=10_000, help="seed of the first query (default 10000, held out)")
    ap.add_argument("--seed", type=int, default=0, help="query i is solved with seed SEED + i (default 0, as evaluate)")
    ap.add_argument("--no-mask", action="store_true", help="the policy without its valid-action mask")
    ap.add_argument("--deterministic", action="store_true",
                    help="each robot's most probable valid action instead of a sample")
    ap.add_argument("--out", default=None, help="also write the per-query findings as JSON")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from tqdm import tqdm

    from narrowpass.maps.builtin import NarrowPassageSpec
    from narrowpass.pipelines.evaluate import held_out_problems
    from narrowpass.pipelines.policy_planner import PolicyPlanner
    from narrowpass.world.geometry import CollisionModel
    from narrowpass.world.sim import SimConfig

    spec = NarrowPassageSpec()
    problems = held_out_problems(args.scenario, args.instances, args.first_seed)
    model = CollisionModel(problems[0].grid, problems[0].robot_size, problems[0].margin)
    band = corridor_band(model, spec)
    params = {"mask": not args.no_mask, "deterministic": args.deterministic}
    planner = PolicyPlanner(**params, **({"checkpoint": args.policy} if args.policy else {}))
    tol = SimConfig().goal_tolerance
    findings, places, kinds = [], Counter(), Counter()
    refused_moves, solved_seconds = 0, []
    for i, problem in enumerate(tqdm(problems, desc="policy", unit="query")):
        r = planner.solve(problem, 60.0, seed=args.seed + i)  # evaluate_method's seed for query i
        refused_moves += int(r.stats["blocked_moves"])
        if r.solved:
            solved_seconds.append(r.planning_time)
            continue
        end = r.path[-1].reshape(2, 2)
        for k in np.flatnonzero(np.linalg.norm(end - problem.goals, axis=-1) > tol):
            refused = {kind: int(r.stats[f"robot{k}_blocked_{kind}"]) for kind in ("obstacle", "wall", "robot")}
            place = region(end[k], spec, band)
            places[place] += 1
            kinds[max(refused, key=refused.get) if any(refused.values()) else "none"] += 1
            findings.append({"query": i, "robot": int(k), "end": end[k].round(3).tolist(), "region": place,
                             "refused": refused})
    solved = args.instances - len({f["query"] for f in findings})
    mode = "most probable" if args.deterministic else "sampled"
    print(f"{args.scenario}: {solved} / {args.instances} solved ({planner.name}, {mode} actions); "
          f"the footprint fits the corridor for centre heights {band[0]:.3f}..{band[1]:.3f} m")
    if solved_seconds:
        print(f"refused moves in all: {refused_moves}; median planning time of the solved queries "
              f"{np.median(solved_seconds):.3f} s")
    print(f"robots that missed their goal: {len(findings)}")
    for place, n in places.most_common():
        print(f"  {n:3d}  ended in the {place}")
    for kind, n in kinds.most_common():
        print(f"  {n:3d}  most of their refused moves: {kind}")
    if args.out:
        from narrowpass.core.fileio import atomic_write_bytes

        report = {"scenario": args.scenario, "instances": args.instances, "solved": solved, "band": band,
                  "params": params, "policy": args.policy, "failures": findings}
        atomic_write_bytes(Path(args.out), json.dumps(report, indent=1).encode())


if __name__ == "__main__":
    main()
