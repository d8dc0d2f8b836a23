"""Planner benchmark on seeded ``swap`` instances of the reference map (issue: planners).

Every planner - ours and OMPL's, all with our exact validity checker - solves the same instances
with the same time budget. Printed per planner: success rate, median and 90th-percentile time to
first solution, the median whole ``solve()`` (smoothing included), the map preparation of the
planner's first query (the per-map caches are emptied before it), median cost (sum of both
robots' path lengths) at 1 s and at the end of the budget, and the number of returned paths
that fail an independent dense re-check (footprints and robot overlap every 1/20 cell along
every segment).

Costs of the feasibility planners (RRT, RRT-Connect, prioritized) are after our shortcut
smoothing, which is applied identically to OMPL's RRT-Connect; the optimizing planners (RRT*,
OMPL's RRT*/BIT*) report their own costs, unsmoothed. A failed query counts as infinite cost, so
a median is infinite when fewer than half succeed.

Usage::

    .venv/bin/python benchmarks/planners.py [--instances 50] [--budget 5] [--planners a,b,...]
        [--out results/planners.json] [--resume]
    .venv/bin/python benchmarks/planners.py --astar-scaling [--instances 3]
    .venv/bin/python benchmarks/planners.py --refusals [--planners a,b,...]
    .venv/bin/python benchmarks/planners.py --large [--instances 10] [--budget 5]
        [--maps a,b,...] [--out results/planners_large.json] [--resume]

Raw results are written to ``--out`` after every query (atomically), so an interrupted run
continues with ``--resume``. ``--astar-scaling`` instead reports how joint A*'s time, expansions,
stored states and peak memory grow with the lattice resolution (each run in a fresh process).
``--large`` runs the planners of :data:`LARGE_PLANNERS` on :data:`LARGE_MAPS`: tiled copies of
the reference map (20 x 14 and 30 x 21 m) and the real maps of ``../shared/maps`` (the MovingAI
maze at 0.25 m and rooms at 0.5 m per cell, crossings found on the map; the TurtleBot3 world,
random queries), and prints per map and planner the three timings every planner reports
(``PlanResult``): the median time to the first solution, the median whole ``solve()`` (smoothing
included) and the per-map preparation of the planner's first query on the map (the caches are
emptied before each planner's first query there, so each pays its own), with success and the
median cost at the end of the budget. Below each map it checks, query by query, RRT*'s cost
against smoothed RRT-Connect's (same seed) and OMPL RRT*'s, and M*'s against joint A*'s where
both finish.

Before the benchmark (or alone, with ``--refusals``) every planner's refusal of an invalid start,
an invalid goal and a closed corridor is timed and must take under 0.5 s (an assertion: the
tests check only that no search starts, not the wall-clock time).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.pipelines.evaluate import held_out_problems
from narrowpass.planning import PlanningProblem, make_planner
from narrowpass.world.geometry import CollisionModel

DEFAULT_PLANNERS = ["rrtconnect", "rrt", "rrtstar", "prioritized", "astar", "mstar",
                    "ompl-rrtconnect", "ompl-rrtstar", "ompl-bitstar"]


SHARED = Path(__file__).resolve().parents[2] / "shared" / "maps"
# name -> (map source, loader options, scenario)
LARGE_MAPS = {
    "tiled-20x14": ("tiled:2x2", {}, "swap"),
    "tiled-30x21": ("tiled:3x3", {}, "swap"),
    "maze-32-32-2": (SHARED / "movingai" / "maze-32-32-2.map", {"cell_size": 0.25}, "swap"),
    "room-32-32-4": (SHARED / "movingai" / "room-32-32-4.map", {"cell_size": 0.5}, "swap"),
    "turtlebot3": (SHARED / "ros_turtlebot3" / "map.yaml", {}, "random"),
}
LARGE_PLANNERS = ["rrtconnect", "rrtstar", "mstar", "astar", "prioritized", "ompl-rrtconnect", "ompl-rrtstar"]


def instances(n: int, scenario: str = "swap") -> list[PlanningProblem]:
    return held_out_problems(scenario, n)


def densely_valid(model: CollisionModel, path: np.ndarray, spacing: float) -> bool:
    for a, b in zip(path[:-1], path[1:]):
        n = max(2, int(np.ceil(np.abs(b - a).max() / spacing)) + 1)
        q = a + np.linspace(0, 1, n)[:, None] * (b - a)
        if (model.footprint_collides(q[:, :2]).any() or model.footprint_collides(q[:, 2:]).any()
                or model.h2h_collision(q[:, :2], q[:, 2:]).any()):
            return False
    return True


def run_one(name: str, problem: PlanningProblem, budget: float, seed: int) -> dict:
    planner = make_planner(name)
    r = planner.solve(problem, budget, seed)
    model = CollisionModel(problem.grid, problem.robot_size)
    invalid = r.path is not None and not (model.path_valid(r.path) and densely_valid(model, r.path, problem.grid.resolution / 20))
    return {
        "planner": name, "instance": seed, "status": r.status.value, "solved": r.solved,
        "first": r.time_to_first_solution if r.solved else None,
        "cost_1s": r.cost_at(1.0) if r.solved else None, "cost_end": r.cost if r.solved else None,
        "time": r.planning_time, "prep": r.preparation_time, "iterations": r.iterations, "invalid": bool(invalid),
        "message": r.message,
    }


def _finite(v):
    return math.inf if v is None else v


def summarize(rows: list[dict], planners: list[str], budget: float) -> str:
    lines = [
        f"| planner | success | first solution median [s] | p90 [s] | whole solve() median [s] "
        f"| map preparation [s] | median cost at 1 s [m] | median cost at {budget:g} s [m] | invalid paths |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in planners:
        rs = [r for r in rows if r["planner"] == name]
        if not rs:
            continue
        first = np.array([_finite(r["first"]) for r in rs])
        c1 = np.array([_finite(r["cost_1s"]) for r in rs])
        c5 = np.array([_finite(r["cost_end"]) for r in rs])

        def fmt(x, d=2):
            return "inf" if not np.isfinite(x) else f"{x:.{d}f}"

        lines.append(
            f"| {name} | {sum(r['solved'] for r in rs)}/{len(rs)} | {fmt(np.median(first), 3)} | "
            f"{fmt(np.percentile(first, 90), 3)} | {fmt(np.median([r['time'] for r in rs]), 3)} | "
            f"{fmt(min(rs, key=lambda r: r['instance']).get('prep', math.nan), 3)} | {fmt(np.median(c1))} | "
            f"{fmt(np.median(c5))} | {sum(r['invalid'] for r in rs)} |"
        )
    return "\n".join(lines)


def refusal_times(planners: list[str], limit: float = 0.5, budget: float = 5.0) -> None:
    """Wall-clock time of the queries every planner must refuse before searching (an invalid start,
    an invalid goal, a corridor closed by a wall), printed; each must take under ``limit`` seconds
    of a ``budget`` second budget. The tests check the same refusals deterministically (no search)."""
    from narrowpass.maps import OccupancyGrid, narrow_passage

    ok = instances(1)[0]
    grid = ok.grid
    occ = narrow_passage().occupied.copy()
    occ[:, 45] = True  # close the left corridor
    closed = OccupancyGrid(occ, grid.resolution, grid.origin, name="closed")
    queries = {
        "invalid start": PlanningProblem(grid, np.array([[3.0, 1.0], ok.starts[1]]), ok.goals),
        "invalid goal": PlanningProblem(grid, ok.starts, np.array([ok.goals[0], [5.0, 1.0]])),
        "closed corridor": PlanningProblem(closed, ok.starts, ok.goals),
    }
    # map preprocessing (the reachability lattice, built once per map and cached) is not planning
    make_planner("rrt").solve(queries["closed corridor"], budget, 0)
    print(f"refusals (budget {budget:g} s; each whole solve() call must take < {limit:g} s)")
    print("| planner | " + " | ".join(f"{q} [s]" for q in queries) + " |")
    print("|---|" + "---|" * len(queries))
    slow = []
    for name in planners:
        planner = make_planner(name)
        planner.solve(ok, 0.2, 0)  # compile / load every kernel first
        times = []
        for what, problem in queries.items():
            t0 = time.perf_counter()
            r = planner.solve(problem, budget, 0)
            times.append(time.perf_counter() - t0)
            assert not r.solved and r.iterations == 0, (name, what, r.status, r.message)
            if times[-1] >= limit:
                slow.append(f"{name} on the {what}: {times[-1]:.3f} s")
        print(f"| {name} | " + " | ".join(f"{t:.4f}" for t in times) + " |", flush=True)
    assert not slow, "refusals slower than the limit: " + "; ".join(slow)


def astar_scaling(n_instances: int, budget: float) -> None:
    resolutions = [0.5, 0.35, 0.25, 0.2, 0.15, 0.1, 0.075, 0.05]
    print(f"joint A* scaling on {n_instances} swap instances, budget {budget:g} s per query, one process per run "
          "(peak RSS includes about 195 MB of imports)")
    print("| lattice step [m] | lattice nodes | joint states | solved | median time [s] | median expansions | "
          "median stored states | peak RSS [MB] | median cost [m] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for h in resolutions:
        outs = []
        for i in range(n_instances):
            code = (
                "import json, resource, sys; sys.path.insert(0, 'benchmarks'); from planners import instances; "
                "from narrowpass.planning.astar import JointAStar; "
                f"p = instances({i + 1})[{i}]; r = JointAStar({h}).solve(p, {budget}, 0); "
                "print(json.dumps(dict(solved=r.solved, time=r.planning_time, cost=r.cost if r.solved else None, "
                "rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **r.stats)))"
            )
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            outs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        nodes = outs[0]["lattice_nodes"]
        costs = [o["cost"] for o in outs if o["cost"] is not None]
        print(f"| {h:g} | {nodes:,} | {(nodes + 2) ** 2:,} | {sum(o['solved'] for o in outs)}/{len(outs)} | "
              f"{np.median([o['time'] for o in outs]):.2f} | {np.median([o['expanded'] for o in outs]):,.0f} | "
              f"{np.median([o['generated'] for o in outs]):,.0f} | {max(o['rss'] for o in outs):,.0f} | "
              f"{np.median(costs) if costs else float('inf'):.2f} |", flush=True)


def _clear_map_caches() -> None:
    """Empty the per-map caches (reachability, search and guidance lattices), so that the next
    query pays its map's whole preparation."""
    from narrowpass.world import geodesic, lattice, reachability

    reachability._CACHE.clear()
    lattice._LATTICES.clear()
    geodesic._GUIDES.clear()


def large_maps(args: argparse.Namespace) -> int:
    """The planners on large and real maps, with the three timings (see the module docstring)."""
    from tqdm import tqdm

    planners = [p for p in args.planners.split(",") if p]
    maps = [m for m in args.maps.split(",") if m]
    out = Path(args.out)
    rows = json.loads(out.read_text())["rows"] if args.resume and out.exists() else []
    done = {(r["map"], r["planner"], r["instance"]) for r in rows}
    n = args.instances
    warm = instances(1)[0]
    for name in planners:  # compile / load every kernel on the reference map first
        make_planner(name).solve(warm, 0.2, 0)
    meta = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
            "budget": args.budget, "instances": n, "date": time.strftime("%Y-%m-%d")}
    out.parent.mkdir(parents=True, exist_ok=True)
    for map_name in maps:
        source, kwargs, scenario = LARGE_MAPS[map_name]
        if isinstance(source, Path) and not source.exists():
            print(f"skipped {map_name}: {source} is not here")
            continue
        probs = held_out_problems(scenario, n, map_=source, map_kwargs=kwargs)
        for name in planners:
            todo = [i for i in range(n) if (map_name, name, i) not in done]
            if todo and todo[0] == 0:
                _clear_map_caches()
            for i in tqdm(todo, desc=f"{map_name} {name}", unit="query", leave=False):
                row = run_one(name, probs[i], args.budget, i)
                row["map"] = map_name
                rows.append(row)
                atomic_write_bytes(out, json.dumps({"meta": meta, "rows": rows}, indent=1).encode())
    print(f"{n} queries per map (seeds 10,000 on), budget {args.budget:g} s, {meta['machine']}, Python "
          f"{meta['python']}, one query at a time")
    print(summarize_large(rows, maps, planners))
    return 0


def _compare(by: dict[str, dict[int, dict]], a: str, b: str, how: str) -> str:
    """Query by query, planner ``a``'s final cost against ``b``'s where both solved: ``le`` counts
    ``a <= b``, ``eq`` counts equal costs."""
    if a not in by or b not in by:
        return ""
    both = [i for i in by[a] if i in by[b] and by[a][i]["solved"] and by[b][i]["solved"]]
    if how == "le":
        k = sum(by[a][i]["cost_end"] <= by[b][i]["cost_end"] + 1e-9 for i in both)
        return f"{a} cost <= {b}'s in {k}/{len(both)} queries both solved"
    k = sum(abs(by[a][i]["cost_end"] - by[b][i]["cost_end"]) <= 1e-6 for i in both)
    return f"{a} cost = {b}'s in {k}/{len(both)} queries both solved"


def summarize_large(rows: list[dict], maps: list[str], planners: list[str]) -> str:
    def med(values):
        values = [_finite(v) for v in values]
        return float(np.median(values)) if values else math.nan

    def fmt(x, d=3):
        return "–" if not np.isfinite(x) else f"{x:.{d}f}"

    lines = []
    for map_name in maps:
        rs = [r for r in rows if r["map"] == map_name]
        if not rs:
            continue
        lines += [f"**{map_name}**", "",
                  "| planner | success | first solution [s] | whole solve() [s] | map preparation [s] | cost [m] | invalid |",
                  "|---|---|---|---|---|---|---|"]
        by = {}
        for name in planners:
            pr = sorted((r for r in rs if r["planner"] == name), key=lambda r: r["instance"])
            if not pr:
                continue
            by[name] = {r["instance"]: r for r in pr}
            lines.append(f"| {name} | {sum(r['solved'] for r in pr)}/{len(pr)} | {fmt(med([r['first'] for r in pr]))} | "
                         f"{fmt(med([r['time'] for r in pr]))} | {fmt(pr[0].get('prep', math.nan))} | "
                         f"{fmt(med([r['cost_end'] for r in pr]), 2)} | {sum(r['invalid'] for r in pr)} |")

        notes = [_compare(by, "rrtstar", "rrtconnect", "le"), _compare(by, "rrtstar", "ompl-rrtstar", "le"),
                 _compare(by, "mstar", "astar", "eq")]
        lines += ["", "; ".join(n for n in notes if n) + ".", ""]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", type=int, default=None,
                    help="queries (default 50; --large: per map, 10; --astar-scaling: 3)")
    ap.add_argument("--budget", type=float, default=None, help="seconds per query (default 5; --astar-scaling: 60)")
    ap.add_argument("--planners", default=None, help="comma-separated (default: all of ours and OMPL's; --large: "
                                                     "LARGE_PLANNERS)")
    ap.add_argument("--out", default=None,
                    help="raw results (default results/planners.json; --large: results/planners_large.json)")
    ap.add_argument("--resume", action="store_true", help="keep the results already in --out and run the rest")
    ap.add_argument("--astar-scaling", action="store_true", help="report joint A*'s growth with resolution instead")
    ap.add_argument("--large", action="store_true", help="the planners on tiled and real maps, with three timings")
    ap.add_argument("--maps", default=",".join(LARGE_MAPS), help="--large: which maps (default all)")
    ap.add_argument("--refusals", action="store_true",
                    help="only time the refusals of invalid and unreachable queries (also run before the benchmark)")
    args = ap.parse_args()
    # each mode's defaults (see the module docstring)
    mode = "large" if args.large else "scaling" if args.astar_scaling else "reference"
    args.instances = args.instances or {"large": 10, "scaling": 3, "reference": 50}[mode]
    args.budget = args.budget or (60.0 if mode == "scaling" else 5.0)
    args.planners = args.planners or ",".join(LARGE_PLANNERS if mode == "large" else DEFAULT_PLANNERS)
    args.out = args.out or ("results/planners_large.json" if mode == "large" else "results/planners.json")
    if args.large:
        return large_maps(args)
    if args.astar_scaling:
        astar_scaling(args.instances, args.budget)
        return 0
    from tqdm import tqdm

    planners = [p for p in args.planners.split(",") if p]
    refusal_times(planners, budget=args.budget)
    if args.refusals:
        return 0
    out = Path(args.out)
    rows: list[dict] = []
    if args.resume and out.exists():
        rows = json.loads(out.read_text())["rows"]
    done = {(r["planner"], r["instance"]) for r in rows}
    probs = instances(args.instances)
    # Compile / load every kernel before timing anything.
    for name in planners:
        make_planner(name).solve(probs[0], 0.2, 0)
    todo = [(name, i) for name in planners for i in range(len(probs)) if (name, i) not in done]
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
            "budget": args.budget, "instances": args.instances, "date": time.strftime("%Y-%m-%d")}
    for name, i in tqdm(todo, desc="planning queries", unit="query"):
        if i == 0:  # each planner's first query pays the map's preparation (the first query's "map preparation")
            _clear_map_caches()
        rows.append(run_one(name, probs[i], args.budget, i))
        atomic_write_bytes(out, json.dumps({"meta": meta, "rows": rows}, indent=1).encode())
    print(f"{args.instances} seeded swap instances of the reference map, budget {args.budget:g} s, "
          f"{meta['machine']}, Python {meta['python']}, one query at a time")
    print(summarize(rows, planners, args.budget))
    return 0


if __name__ == "__main__":
    sys.exit(main())
