"""One policy for every narrow passage? The policy and the planners on maps nobody trained on
(issue: generalization).

Groups of queries (``--instances`` per map; on generated and MovingAI maps query ``i`` is a
``swap`` crossing for even ``i`` and a ``follow`` crossing for odd ``i``,
:class:`narrowpass.world.scenarios.CrossingScenario`):

* ``reference``: the reference map, its own ``swap``/``follow`` boxes, the fixed 400-step limit;
* ``generated``: ``--maps`` generated maps from seeds ``1,000,000 + k`` (training draws seeds
  below 400 000; these were never trained on, nor looked at while developing);
* ``maze-32-32-2`` at 0.25 m per cell (its two-cell corridors are 0.5 m: one 0.4 m robot fits,
  two side by side do not) and ``room-32-32-4`` at 0.5 m per cell (its one-cell doors are 0.5 m),
  the MovingAI maps of ``../shared/maps``;
* ``turtlebot3``: the ROS TurtleBot3 world map at its own 0.05 m cells; its gaps between the
  pillars are single-lane but too short for a crossing, so its queries are ``random``.

Every method answers every query with ``--budget`` seconds: each ``--policy NAME=CHECKPOINT``
(its own mask, nothing central; on maps other than the reference its step limit scales with the
problem) and the planners. The table gives success, the median of the summed path length over the
robots' own shortest paths (:func:`narrowpass.pipelines.evaluate.geodesic_reference`), and the median time
per query. Rows are saved per group as they finish (``<out>/generalization.json``), so a run that
is stopped resumes; ``--methods`` runs a subset (run them in separate processes with their own
``--out``, and ``--report --inputs A.json B.json`` merges them). ``--scaling`` runs the scaling
study instead (generated maps of fixed size from 10 x 7 to 30 x 21 m, ``--scaling-maps`` maps and
``--scaling-instances`` queries per size),
with a plot of time and success against map size. ``--sheet FILE`` draws a sample sheet of
generated maps with one problem each (with ``--families``, one row per map family,
:mod:`narrowpass.world.map_families`); ``--curves NAME=curve.json ...`` plots training success.

Usage::

    .venv/bin/python benchmarks/generalization.py --policy mix=src/narrowpass/data/policy.pt \\
        [--instances 25] [--maps 20] [--budget 2] [--methods policy:mix,rrtconnect,...] [--out results/gen]
    .venv/bin/python benchmarks/generalization.py --scaling --policy mix=... [--budget 5]
    .venv/bin/python benchmarks/generalization.py --sheet docs/generated_maps.png
    .venv/bin/python benchmarks/generalization.py --sheet docs/map_families.png --families
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

PLANNERS = ["rrtconnect", "rrtstar", "astar", "mstar", "prioritized"]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "maps"
REAL_MAPS = {  # name: (file, loader options, scenarios)
    "maze-32-32-2": (SHARED / "movingai" / "maze-32-32-2.map", {"cell_size": 0.25}, ("swap", "follow")),
    "room-32-32-4": (SHARED / "movingai" / "room-32-32-4.map", {"cell_size": 0.5}, ("swap", "follow")),
    "turtlebot3": (SHARED / "ros_turtlebot3" / "map.yaml", {}, ("random",)),
}
HELD_OUT_MAPS = 1_000_000
SCALING_SIZES = [(10.0, 7.0, 1), (15.0, 10.5, 1), (20.0, 14.0, 2), (25.0, 17.5, 2), (30.0, 21.0, 3)]


def alternating_problems(map_: object, scenarios: tuple[str, ...], n: int, first_seed: int, map_kwargs: dict | None = None):
    """``n`` queries, query ``i`` of scenario ``scenarios[i % len]`` drawn with seed ``first_seed + i``."""
    from narrowpass.pipelines.evaluate import held_out_problems

    return [held_out_problems(scenarios[i % len(scenarios)], 1, first_seed + i, map_, map_kwargs)[0] for i in range(n)]


def groups(args: argparse.Namespace) -> dict[str, list]:
    """Query groups: name -> list of (map label, problems, scaled step limit)."""
    out: dict[str, list] = {"reference": [("narrow_passage", alternating_problems("narrow_passage", ("swap", "follow"),
                                                                                    args.instances, 400_000), False)]}
    from narrowpass.world.generated_maps import generate_map

    grids = [generate_map(HELD_OUT_MAPS + k).grid for k in range(args.maps)]
    out["generated"] = [(g.name, alternating_problems(g, ("swap", "follow"), args.instances, 400_000), True)
                        for g in grids]
    for name, (file, kw, scenarios) in REAL_MAPS.items():
        if file.exists():
            out[name] = [(name, alternating_problems(file, scenarios, args.instances, 400_000, kw), True)]
    return out


def scaling_groups(args: argparse.Namespace) -> dict[str, list]:
    from narrowpass.world.generated_maps import MapGeneratorConfig, generate_map

    out = {}
    for n, (w, h, walls) in enumerate(SCALING_SIZES):
        cfg = MapGeneratorConfig(width=(w, w), height=(h, h), walls=(walls, walls), passages_per_wall=(2, 3),
                                 thickness=(1.0, 3.0))
        maps = []
        for k in range(args.scaling_maps):
            grid = generate_map(2_000_000 + 100 * n + k, cfg).grid
            maps.append((f"{grid.name} ({w:g} x {h:g} m)",
                         alternating_problems(grid, ("swap", "follow"), args.scaling_instances, 500_000), True))
        out[f"{w:g} x {h:g} m, {walls} wall{'s' * (walls > 1)}"] = maps
    return out


def make_method(name: str, policies: dict[str, str], scaled: bool):
    from narrowpass.planning import make_planner

    if name.startswith("policy:"):
        label = name.split(":", 1)[1]
        planner = make_planner("policy", checkpoint=policies[label], scaled_limit=scaled)
        planner.label = f"policy {label}"
        return planner
    planner = make_planner(name)
    planner.label = name
    return planner


def run(args: argparse.Namespace, query_groups: dict[str, list], out_file: Path) -> dict:
    import torch

    from narrowpass.pipelines.evaluate import evaluate_method, geodesic_reference

    torch.set_num_threads(1)
    policies = dict(p.split("=", 1) for p in args.policy)
    methods = args.methods.split(",") if args.methods else [f"policy:{k}" for k in policies] + PLANNERS
    results = json.loads(out_file.read_text()) if out_file.exists() else {}
    for group, maps in query_groups.items():
        for method in methods:
            key = f"{group}|{method}"
            if key in results:
                continue
            rows = []
            for label, problems, scaled in maps:
                planner = make_method(method, policies, scaled)
                reference = geodesic_reference(problems)
                for r in evaluate_method(planner, problems, reference, args.budget, progress=False):
                    rows.append({**asdict(r), "map": label, "method": planner.label})
            results[key] = rows
            ok = [r for r in rows if r["success"]]
            print(f"{group:24s} {method:18s} success {len(ok)}/{len(rows)}  median s "
                  f"{np.median([r['seconds'] for r in rows]):.4f}", flush=True)
            tmp = out_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(results))
            tmp.replace(out_file)
    return results


def table(results: dict) -> str:
    """One Markdown table: per group and method, success, median length / own shortest paths, median seconds."""
    groups_, methods = [], []
    for key in results:
        g, m = key.split("|")
        groups_ += [g] if g not in groups_ else []
        methods += [m] if m not in methods else []
    head = "| maps (queries) | " + " | ".join(methods) + " |"
    lines = [head, "|---|" + "---|" * len(methods)]
    for g in groups_:
        cells = []
        n = 0
        for m in methods:
            rows = results.get(f"{g}|{m}")
            if not rows:
                cells.append("–")
                continue
            n = len(rows)
            ok = [r for r in rows if r["success"]]
            ratio = np.median([r["relative_length"] for r in ok]) if ok else math.inf
            sec = float(np.median([r["seconds"] for r in rows]))
            cells.append(f"{100 * len(ok) / len(rows):.0f} % · {ratio:.2f} · {sec:.3f} s" if ok else
                         f"0 % · – · {sec:.3f} s")
        lines.append(f"| {g} ({n}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_scaling(results: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    from narrowpass.envs.render import save_figure

    sizes, methods = [], []
    for key in results:
        g, m = key.split("|")
        sizes += [g] if g not in sizes else []
        methods += [m] if m not in methods else []
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(sizes))
    for m in methods:
        succ, sec = [], []
        for g in sizes:
            rows = results.get(f"{g}|{m}", [])
            succ.append(100 * np.mean([r["success"] for r in rows]) if rows else np.nan)
            sec.append(np.median([r["seconds"] for r in rows]) if rows else np.nan)
        a1.plot(x, succ, "o-", label=m)
        a2.semilogy(x, sec, "o-", label=m)
    for a, label in ((a1, "success [%]"), (a2, "median seconds per query")):
        a.set_xticks(x, [s.split(",")[0] for s in sizes], rotation=20)
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    a1.legend(fontsize=8)
    a1.set_title("success on generated maps of growing size")
    a2.set_title("time per query (policy: the whole rollout)")
    save_figure(fig, path)


def plot_training(curves: list[str], path: Path, window: int = 200) -> None:
    """Training success across maps (trailing mean of ``window`` episodes), on the reference map and
    on generated maps apart, from the runs' ``curve.json`` (``NAME=FILE``)."""
    import matplotlib.pyplot as plt

    from narrowpass.envs.render import save_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    for spec in curves:
        name, file = spec.split("=", 1)
        episodes = [e for e in json.loads(Path(file).read_text()) if "success" in e]
        for label, keep, style in (("generated maps", lambda e: e.get("map") != "narrow_passage", "-"),
                                   ("reference map", lambda e: e.get("map") == "narrow_passage", ":")):
            rows = [e for e in episodes if keep(e)]
            if len(rows) < window:
                continue
            ok = np.convolve([float(e["success"]) for e in rows], np.ones(window) / window, mode="valid")
            ax.plot([e["steps"] for e in rows[window - 1:]], 100 * ok, style, label=f"{name}, {label}")
    ax.set_xlabel("agent steps")
    ax.set_ylabel(f"training success [%], last {window} episodes")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("PPO across maps (training maps: seeds 0-399 and the reference)")
    save_figure(fig, path)
    print(f"wrote {path}")


def sheet(path: Path, maps: list[tuple[object, str]], query_seed: int = 400_000, cols: int = 4) -> None:
    """A sample sheet: each ``(grid, title)`` of ``maps`` with one ``swap`` crossing drawn (query seed
    ``query_seed + k`` for the ``k``-th map), ``cols`` maps a row."""
    import matplotlib.pyplot as plt

    from narrowpass.envs.render import plot_scene, save_figure

    rows = math.ceil(len(maps) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    for k, (ax, (grid, title)) in enumerate(zip(axes.ravel(), maps, strict=False)):
        problem = alternating_problems(grid, ("swap",), 1, query_seed + k)[0]
        plot_scene(grid, problem.starts, problem.goals, ax=ax, title=title)
        ax.title.set_fontsize(8)
        ax.legend().remove()
    for ax in axes.ravel()[len(maps):]:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    print(f"wrote {path}")


def walls_sheet_maps(seeds: list[int]) -> list[tuple[object, str]]:
    """The walls generator's maps of ``seeds``, titled with their size, walls and passages."""
    from narrowpass.world.generated_maps import generate_map

    out = []
    for seed in seeds:
        gmap = generate_map(seed)
        w, h = gmap.grid.size_m
        out.append((gmap.grid, f"seed {seed}: {w:.1f} x {h:.1f} m, {len(gmap.walls)} wall(s), "
                               f"{len(gmap.passages)} passage(s)"))
    return out


def family_sheet_maps(seeds: list[int]) -> list[tuple[object, str]]:
    """One row per map family (:data:`narrowpass.world.map_families.MAP_FAMILIES`), the maps of ``seeds``
    (development seeds), titled with their size and, beyond walls, their layout, dead ends and loops."""
    from narrowpass.world.map_families import MAP_FAMILIES, generate_family_map

    out = []
    for family in MAP_FAMILIES:
        for seed in seeds:
            fmap = generate_family_map(family, seed)
            w, h = fmap.grid.size_m
            what = (f"{fmap.kind}, {fmap.dead_ends} dead end(s), {fmap.loops} loop(s)" if hasattr(fmap, "kind")
                    else f"{len(fmap.walls)} wall(s), {len(fmap.passages)} passage(s)")
            out.append((fmap.grid, f"{family} {seed}: {w:.1f} x {h:.1f} m, {what}"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", action="append", default=[], help="NAME=CHECKPOINT (repeatable)")
    ap.add_argument("--methods", default="", help="comma-separated subset: policy:NAME and planner names")
    ap.add_argument("--instances", type=int, default=25)
    ap.add_argument("--maps", type=int, default=20)
    ap.add_argument("--budget", type=float, default=2.0, help="seconds per query and method (default 2)")
    ap.add_argument("--scaling", action="store_true")
    ap.add_argument("--scaling-maps", type=int, default=2)
    ap.add_argument("--scaling-instances", type=int, default=5)
    ap.add_argument("--report", action="store_true", help="only print the table of what is saved")
    ap.add_argument("--inputs", nargs="*", default=[], help="with --report: merge these saved JSON files (runs of "
                                                            "other --methods in separate processes)")
    ap.add_argument("--sheet", default=None, help="draw a sample sheet of generated maps here and stop")
    ap.add_argument("--families", action="store_true", help="with --sheet: one row per map family, development "
                                                            "map seeds 9-12 and query seeds 1000-1019")
    ap.add_argument("--curves", nargs="*", default=[], metavar="NAME=CURVE_JSON",
                    help="plot these training runs' success across maps into <out>/training_across_maps.png and stop")
    ap.add_argument("--out", default="results/gen")
    args = ap.parse_args()
    if args.sheet:
        if args.families:
            sheet(Path(args.sheet), family_sheet_maps([9, 10, 11, 12]), query_seed=1000)
        else:
            sheet(Path(args.sheet), walls_sheet_maps([HELD_OUT_MAPS + k for k in range(8)]))
        return
    if args.curves:
        plot_training(args.curves, Path(args.out) / "training_across_maps.png")
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "scaling" if args.scaling else "generalization"
    out_file = out / f"{name}.json"
    if args.report:
        results = {}
        for file in [*map(Path, args.inputs), out_file]:
            if file.exists():
                results.update(json.loads(file.read_text()))
    else:
        results = run(args, scaling_groups(args) if args.scaling else groups(args), out_file)
    text = table(results)
    print(text)
    (out / f"{name}.md").write_text(text + "\n")
    if args.scaling:
        plot_scaling(results, out / "scaling.png")


if __name__ == "__main__":
    main()
