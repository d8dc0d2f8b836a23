"""Does learning beat planning? Planners and trained policies on the same held-out queries
(issue: PPO / learning vs planning).

For each scenario (``swap``, ``follow``) of the reference map, ``--instances`` seeded queries
(seeds 10,000 + i, disjoint from the demonstrations' problems) are answered by RRT-Connect,
RRT*, prioritized A*, joint A* and every ``--policy NAME=CHECKPOINT``; the table gives success
rate, collisions (blocked moves of a policy), median path length relative to the expert's,
makespan and planning time per query; for RRT* also the median time to reach 1.2 x the expert's
length. Writes ``<out>/learning_vs_planning.{md,json}`` and ``<out>/success_vs_time.png``, and
``<out>/learning_curves.png`` from the policies' ``curve.json`` files when present.

Usage::

    .venv/bin/python benchmarks/learning_vs_planning.py --policy learned=src/narrowpass/data/policy.pt \\
        [--instances 20] [--budget 5] [--scenarios swap,follow] [--no-mask] [--out results/rl]

``--first-seed S`` draws the queries from seeds ``S, S + 1, ...`` instead (a range never used
while developing, for a claim); ``--no-mask`` adds each policy run without its valid-action mask;
``--expert-cache DIR`` keeps the expert's reference lengths per scenario and seed range (they
take ~1 s a query). Policies named ``GROUP/SEED`` (several
training seeds of one method) are also summarized per group: mean and standard deviation over
the seeds of success, refused moves and median length ratio.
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

PLANNERS = ["rrtconnect", "rrtstar", "prioritized", "astar"]


def plot_learning_curves(curves: dict[str, Path], path: Path, window: int = 50) -> None:
    """Success of training episodes on fresh problems (trailing mean of ``window`` episodes; episodes
    started from demonstration states are left out) against agent steps."""
    if not curves:
        return
    import matplotlib.pyplot as plt

    from narrowpass.envs.render import save_figure

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, file in curves.items():
        # episodes of fresh problems (the fast learner's curve also has one row per update, without "success")
        c = [e for e in json.loads(file.read_text()) if "success" in e and not e.get("demo_start")]
        if len(c) >= window:
            steps = np.array([e["steps"] for e in c])[window - 1:]
            succ = np.convolve([float(e["success"]) for e in c], np.ones(window) / window, mode="valid")
            ax.plot(steps, 100 * succ, label=label)
    ax.set_xlabel("agent steps")
    ax.set_ylabel(f"success of training episodes (%, mean of last {window})")
    ax.legend()
    save_figure(fig, path)


def plot_success_vs_time(report: dict, path: Path) -> None:
    """Success against median planning time, one colour per method and one marker per scenario
    (``report``: the benchmark's JSON, ``{scenario: {"summaries": [...]}}``)."""
    import matplotlib.pyplot as plt

    from narrowpass.envs.render import save_figure

    methods = list(dict.fromkeys(s["method"] for r in report.values() for s in r["summaries"]))
    colours = plt.get_cmap("tab20")
    fig, ax = plt.subplots(figsize=(10, 5))
    for scenario, r in report.items():
        for s in r["summaries"]:
            k = methods.index(s["method"])
            ax.scatter(max(s["seconds"], 1e-4), 100 * s["success_rate"], color=colours(k % 20),
                       marker="o" if scenario == "swap" else "s", s=40, edgecolors="black", linewidths=0.4)
    for k, m in enumerate(methods):
        ax.scatter([], [], color=colours(k % 20), marker="o", label=m, edgecolors="black", linewidths=0.4)
    for scenario, marker in (("swap", "o"), ("follow", "s")):
        if scenario in report:
            ax.scatter([], [], color="white", edgecolors="black", marker=marker, label=f"marker: {scenario}")
    ax.set_xscale("log")
    ax.set_xlabel("median planning time per query (s)")
    ax.set_ylabel("success (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path)


def training_used(checkpoint: str) -> dict:
    """Environment steps and training wall-clock seconds of the run that wrote ``checkpoint``, from
    the files beside it: the fast learner's ``curve.json`` (its update rows), DAgger's ``dagger.json``,
    behaviour cloning's recorded fit time (0 environment steps); ``nan`` where the run kept none."""
    folder = Path(checkpoint).parent
    if (folder / "dagger.json").exists():
        rows = json.loads((folder / "dagger.json").read_text())
        seconds = sum(r.get("rollout_s", 0.0) + r.get("expert_s", 0.0) + r.get("fit_s", 0.0) for r in rows)
        return {"env_steps": float(rows[-1].get("env_steps_total", 0)), "train_seconds": seconds}
    if (folder / "curve.json").exists():
        updates = [r for r in json.loads((folder / "curve.json").read_text()) if "steps_per_s" in r]
        if updates:
            steps = np.array([0] + [r["update_steps"] for r in updates], dtype=float)
            rates = np.array([r["steps_per_s"] for r in updates], dtype=float)
            return {"env_steps": float(steps[-1]), "train_seconds": float((np.diff(steps) / rates).sum())}
    from narrowpass.rl.masked_policy import load_masked_policy

    meta = load_masked_policy(checkpoint)[1]
    if meta.get("algo") == "bc":
        return {"env_steps": 0.0, "train_seconds": float(meta.get("fit_s", math.nan))}
    return {"env_steps": math.nan, "train_seconds": math.nan}


def _count(x: float) -> str:
    return f"{x:,.0f}" if math.isfinite(x) else "–"


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f}" if math.isfinite(seconds) else "–"


def seed_groups(summaries: list[dict], training: dict[str, dict] | None = None) -> list[dict]:
    """Mean and standard deviation over training seeds of the policies named ``policy: GROUP/SEED[ + variant]``
    (``training``: per policy name, :func:`training_used`; means of its environment steps and seconds)."""
    groups: dict[str, list[dict]] = {}
    for s in summaries:
        name = s["method"]
        if name.startswith("policy: ") and "/" in name:
            label, _, rest = name.removeprefix("policy: ").partition("/")
            variant = rest.partition(" + ")[2]
            groups.setdefault(f"policy: {label}" + (f" + {variant}" if variant else ""), []).append(s)
    out = []
    for name, members in groups.items():
        def stat(key: str, scale: float = 1.0, members: list[dict] = members) -> tuple[float, float]:
            xs = np.array([scale * m.get(key, math.nan) for m in members], dtype=float)
            return float(xs.mean()), float(xs.std(ddof=1)) if len(xs) > 1 else 0.0
        used = [(training or {}).get(m["method"].partition(" + ")[0], {}) for m in members]
        out.append({"method": name, "seeds": len(members), "success": stat("success_rate", 100.0),
                    "success_min": float(min(100.0 * m["success_rate"] for m in members)),
                    "collisions": stat("collisions"), "relative_length": stat("relative_length"),
                    "relative_cost": stat("relative_cost"),
                    "env_steps": float(np.mean([u.get("env_steps", math.nan) for u in used])),
                    "train_seconds": float(np.mean([u.get("train_seconds", math.nan) for u in used]))})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", action="append", default=[], help="NAME=CHECKPOINT (repeatable)")
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=10_000, help="seed of the first query (default 10000)")
    ap.add_argument("--no-mask", action="store_true", help="also run every masked policy without its mask")
    ap.add_argument("--expert-cache", default=None, help="folder for the expert's reference lengths")
    ap.add_argument("--budget", type=float, default=5.0)
    ap.add_argument("--scenarios", default="swap,follow")
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument("--out", default="results/rl")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import torch

    torch.set_num_threads(1)
    from narrowpass.core.fileio import atomic_write_bytes
    from narrowpass.pipelines.evaluate import (
        cached_expert_reference,
        evaluate_method,
        format_summary,
        held_out_problems,
        summarize,
        time_to_reach,
    )

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policies = dict(p.split("=", 1) for p in args.policy)
    report, md = {}, []
    for scenario in args.scenarios.split(","):
        problems = held_out_problems(scenario, args.instances, args.first_seed)
        expert, expert_cost = cached_expert_reference(problems, scenario, args.first_seed, args.expert_cache)
        summaries, raw, rrtstar_rows = [], {}, None
        for name in [n for n in args.planners.split(",") if n]:
            rows = evaluate_method(name, problems, expert, args.budget, expert_costs=expert_cost)
            s = summarize(rows)
            if name == "rrtstar":
                s["rrtstar_time_to_1.2x_expert"] = time_to_reach(rows, expert, 1.2)
                rrtstar_rows = rows
            summaries.append(s)
            raw[name] = [asdict(r) for r in rows]
        runs = [(label, ck, {}) for label, ck in policies.items()]
        if args.no_mask:
            runs += [(label, ck, {"mask": False}) for label, ck in policies.items()]
        for label, ck, params in runs:
            rows = evaluate_method("policy", problems, expert, 60.0, checkpoint=ck, expert_costs=expert_cost, **params)
            for r in rows:  # the planner's name says which variant: "policy + no mask"
                r.method = f"policy: {label}{r.method.removeprefix('policy')}"
            summaries.append(summarize(rows))
            if rrtstar_rows is not None and math.isfinite(summaries[-1]["relative_length"]):
                # the issue's time target: RRT*'s time to a cost comparable to the policy's own
                summaries[-1]["rrtstar_time_to_match"] = time_to_reach(rrtstar_rows, expert,
                                                                       summaries[-1]["relative_length"])
            raw[summaries[-1]["method"]] = [asdict(r) for r in rows]
        groups = seed_groups(summaries, {f"policy: {label}": training_used(ck) for label, ck in policies.items()})
        report[scenario] = {"summaries": summaries, "groups": groups, "expert_lengths": expert.tolist(), "raw": raw,
                            "seeds": [args.first_seed, args.first_seed + args.instances - 1]}
        md.append(f"### {scenario}: {args.instances} held-out queries (seeds {args.first_seed}..."
                  f"{args.first_seed + args.instances - 1}), planners' budget {args.budget:g} s\n")
        md.append(format_summary(summaries))
        if groups:
            md.append("\n| method | training seeds | success % (mean ± sd) | min over seeds | refused moves (mean ± sd) | "
                      "length / expert, median (mean ± sd) | c* / expert, median (mean ± sd) | "
                      "environment steps (mean) | training wall-clock min (mean) |")
            md.append("|---|---|---|---|---|---|---|---|---|")
            for g in groups:
                md.append(f"| {g['method']} | {g['seeds']} | {g['success'][0]:.1f} ± {g['success'][1]:.1f} | "
                          f"{g['success_min']:.1f} | {g['collisions'][0]:.0f} ± {g['collisions'][1]:.0f} | "
                          f"{g['relative_length'][0]:.3f} ± {g['relative_length'][1]:.3f} | "
                          f"{g['relative_cost'][0]:.3f} ± {g['relative_cost'][1]:.3f} | "
                          f"{_count(g['env_steps'])} | {_minutes(g['train_seconds'])} |")
            md.append("")
        rs = next((s for s in summaries if s["method"] == "rrtstar"), None)
        if rs is not None:
            md.append(f"\nRRT* median time to reach 1.2 x the expert's length: {rs['rrtstar_time_to_1.2x_expert']:.3f} s\n")
            md.append("| policy | median length / expert | RRT* median time to that ratio (s) | "
                      "policy median query, solved (s) | policy / RRT* |")
            md.append("|---|---|---|---|---|")
            for s in summaries:
                if "rrtstar_time_to_match" in s:
                    t = s["rrtstar_time_to_match"]
                    md.append(f"| {s['method']} | {s['relative_length']:.3f} | {t:.4f} | {s['time_to_first']:.4f} | "
                              f"{s['time_to_first'] / t:.1f} x |")
            md.append("")
    plot_success_vs_time(report, out / "success_vs_time.png")
    curves = {label: Path(ck).with_name("curve.json") for label, ck in policies.items()}
    plot_learning_curves({k: v for k, v in curves.items() if v.exists()}, out / "learning_curves.png")
    text = "\n".join(md) + "\n"
    print(text)
    atomic_write_bytes(out / "learning_vs_planning.md", text.encode())
    atomic_write_bytes(out / "learning_vs_planning.json", json.dumps(report, indent=1, default=float).encode())


if __name__ == "__main__":
    main()
