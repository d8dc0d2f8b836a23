"""Where the policy, or the policy with its local fallback, fails on generated maps (issue 31).

The reference map's counterpart is ``benchmarks/policy_failures.py``. Here: the crossings of
``narrowpass evaluate --map generated:FAMILY --map-seeds A:B --queries-per-map K --first-seed S``
(the same maps, queries and per-query seeds), each run by ``--method`` (``policy`` or
``policy+fallback``), and for every crossing it does not solve, how it ended:

* ``in sight`` / ``apart``: whether the robots see each other at the end (each footprint in the
  other's 6 m view, :func:`narrowpass.pipelines.policy_fallback.sees_each_other`);
* ``one parked``: one robot is at its goal (parked there by the absorbing goal);
* ``guidance through a gap``: for a robot not at its goal, the guidance field's distance to its goal
  is more than 1 m shorter than the real robot's (:func:`~narrowpass.world.geodesic.real_robot_distance`):
  its guidance leads through a gap it cannot pass.

With ``--method policy+fallback`` each failure also prints the fallback's counters (attempts,
failures, solo drives, the planner that solved). The last line per family is the total.

Usage::

    .venv/bin/python benchmarks/family_failures.py --family corridors --map-seeds 1000100:1000200 \\
        [--queries-per-map 2] [--first-seed 100000] [--method policy] [--policy CKPT] [--time 2]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
from collections import Counter

import numpy as np

from narrowpass.pipelines.map_suite import SuiteMap, draw_map_queries, parse_seed_range
from narrowpass.pipelines.policy_fallback import sees_each_other
from narrowpass.planning import make_planner
from narrowpass.world.geodesic import guidance_distance, real_robot_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_families import MAP_FAMILIES, family_map_source


def ending(path: np.ndarray, problem, view_size: float, tolerance: float) -> str:
    """How a failed rollout ended (module docstring), from its last state."""
    last = path[-1].reshape(2, 2)
    model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
    at_goal = np.linalg.norm(last - problem.goals, axis=1) <= tolerance
    gap = (real_robot_distance(model)(last, problem.goals) > guidance_distance(model)(last, problem.goals) + 1.0) & ~at_goal
    kind = "in sight" if sees_each_other(last[None], view_size, problem.robot_size)[0] else "apart"
    return kind + (", guidance through a gap" if gap.any() else "") + (", one parked" if at_goal.any() else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", required=True, choices=sorted(MAP_FAMILIES))
    ap.add_argument("--map-seeds", required=True, type=parse_seed_range, metavar="A:B")
    ap.add_argument("--queries-per-map", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=100_000)
    ap.add_argument("--method", default="policy", choices=("policy", "policy+fallback"))
    ap.add_argument("--policy", default=None, help="policy checkpoint (default: the shipped one)")
    ap.add_argument("--time", type=float, default=2.0, help="seconds per query")
    args = ap.parse_args()
    planner = make_planner(args.method, scaled_limit=True, **({"checkpoint": args.policy} if args.policy else {}))
    kinds: Counter[str] = Counter()
    solved = total = 0
    for k, seed in enumerate(args.map_seeds):
        suite_map = SuiteMap(f"{args.family}:{seed}", family_map_source(args.family, seed), None,
                             args.first_seed + args.queries_per_map * k)
        _, queries = draw_map_queries((k, suite_map, args.queries_per_map))
        for i, problem in enumerate(queries.problems):
            result = planner.solve(problem, args.time, seed=suite_map.first_seed + i)
            total += 1
            if result.solved:
                solved += 1
                continue
            kind = ending(result.path, problem, planner.config.view_size, planner.config.goal_tolerance)
            kinds[kind] += 1
            counters = {key: int(v) for key, v in result.stats.items() if key.startswith("fallback")}
            print(f"{suite_map.label} query {i}: {kind}; {result.message}" + (f"; {counters}" if counters else ""),
                  flush=True)
    print(f"{args.family}: {solved}/{total} solved by {planner.name}; failures: {dict(kinds)}")


if __name__ == "__main__":
    main()
