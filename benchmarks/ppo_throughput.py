"""Agent steps per second of whole PPO training (rollout and update): the shipped recipe, on 1 and 2
workers, against the code of an earlier commit in the same run, with the profile and the physical floor.

The shipped recipe is the command recorded in the shipped policy's checkpoint
(``src/narrowpass/data/policy.pt``, ``meta["command"]``): ``narrowpass train --reward hand --progress 0
--init-policy src/narrowpass/data/policy.pt --maps mix --guidance ...`` (generated maps and the
reference map, guidance input, hand reward with the geodesic shaping, 32 worlds, n_steps 64, 4 epochs of
minibatches of 512), from the shipped policy with ``--critic-warmup 0`` (the warm-up fits the value
head alone, a cheaper backward). Every process starts with cold caches in memory. The generated maps
on disk (:mod:`narrowpass.world.map_cache`, since issue 30's last change) are ``--maps-on-disk``:
``cold``, none (``NARROWPASS_CACHE_DIR=off``: a map is drawn the first time a process draws it, 10 ms
to 1 s, as before the cache existed), or ``warm``, every map of the recipe's mix drawn into a folder of
the benchmark first (``narrowpass train ... --prepare-maps --workers 2``, not timed), as a user's runs
find them after their first; ``both`` (default) runs this tree's cases both ways. The baseline's code
has no such cache: it draws every map.

Cases, each in a fresh process (``--case``), one torch thread per process:

* ``baseline``: the recipe on the source tree of ``--baseline-commit`` (extracted with ``git archive``
  into a temporary folder and put first on ``PYTHONPATH``), with each worker count of ``--workers``;
* ``1 worker``: the recipe on this tree, one process (maps on disk cold or warm);
* ``2 workers``: the recipe on this tree with ``--workers 2`` (local processes; cold or warm);
* ``reference map``: this tree's recipe on the reference map alone without guidance (the fast learner's
  benchmark until issue 30, for continuity).

Two figures per case: agent steps over the wall-clock of the ``narrowpass train`` call, start-up
included (workers started, worlds built), and the steady state, agent steps over the time of the
updates of the second half of the run (by then episodes end and worlds change maps at their
steady rate) (``curve.json``'s update rows, ``steps_per_s``). The
profile (``cProfile``, a separate run of each one-process case: profiling slows Python down, so its
fractions, not its time, are reported) splits a run into the environment's step (and its parts), the
valid-action masks, the policy's forward pass during the rollout, backward passes, Adam, gradient
clipping and the rest (the update's forward passes and losses, buffers, advantages, bookkeeping).
The physical floor: the multiply-adds of one agent step (one forward for the rollout, ``n_epochs``
forward and backward passes in the update, a backward counted as two forwards less the first layer's
input gradient, which is never computed) at the one-thread GEMM rate measured here (a 512 x 512
product): a ceiling no implementation on one core can pass.

The baseline's recipe is today's command: a commit older than the options it uses (e.g. the
``convention`` mask rule and the map families, December 25) cannot run it. The default, ``dad4b63``,
is the tree before the workers summed their gradients in shared memory (gloo over loopback).
Issue 30's first comparison, against ``c37107c`` on the recipe of that day (1.77-2.00 x in one
process), is in docs/results/ppo-throughput.md.

Usage: ``.venv/bin/python benchmarks/ppo_throughput.py [--steps 131072] [--rounds 2] [--baseline-commit dad4b63]
[--workers 1 2] [--maps-on-disk both|cold|warm] [--no-profile] [--check]``. ``--check`` exits 1 unless this
tree's one-process recipe reaches 3,000 agent steps/s steady and 2 workers reach 1.8 x one, both with the
warmest maps of the run (medians of the ratios within each
round: the machine's speed drifts by up to 1.6 x between rounds, the ratios within a round less).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import cProfile
import json
import platform
import pstats
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "src" / "narrowpass" / "data" / "policy.pt"
TARGET_RATE = 3000.0
TARGET_WORKERS = 1.8

PROFILE_PARTS = (  # (label, file suffix, function names): cumulative time of those functions
    ("env step", "rl/vec_env.py", ("step",)),
    ("  geodesic distances (shaping)", "world/geodesic.py", ("__call__", "distance")),
    ("  guidance directions", "world/geodesic.py", ("guide",)),
    ("  simulator", "world/sim.py", ("step",)),
    ("  render", "world/sim.py", ("observe",)),
    ("  resets (new problems)", "rl/vec_env.py", ("_reset_world",)),
    ("  resets (new problems)", "rl/map_mix.py", ("_reset_world",)),
    ("  map changes (maps, usable, fields)", "rl/map_mix.py", ("_put_on_map", "usable")),
    ("masks", "rl/vec_env.py", ("action_masks",)),
    ("masks", "rl/map_mix.py", ("action_masks",)),
    ("rollout forward", "rl/masked_policy.py", ("forward",)),
    ("backward", "torch/autograd/graph.py", ("_engine_run_backward",)),
    ("Adam", "torch/optim/optimizer.py", ("wrapper",)),
    ("gradient clipping", "torch/nn/utils/clip_grad.py", ("clip_grad_norm_", "_clip_grads_with_norm_")),
)


def shipped_command(steps: int, out: Path, workers: int, reference: bool) -> list[str]:
    """The shipped policy's training command at ``steps`` agent steps, in steady state (module docstring)."""
    import torch

    meta = json.loads(torch.load(SHIPPED, weights_only=True)["meta"])
    words = meta["command"].split()[1:]  # drop "narrowpass"
    drop = {"--timesteps", "--out", "--critic-warmup", "--init-policy"}
    argv = []
    i = 0
    while i < len(words):
        if words[i] in drop:
            i += 2
            continue
        argv.append(words[i])
        i += 1
    argv += ["--timesteps", str(steps), "--out", str(out), "--critic-warmup", "0", "--init-policy", str(SHIPPED)]
    if reference:
        argv = [a for a in argv if a != "--guidance"]
        k = argv.index("--maps")
        argv[k + 1] = "reference"
        # the shipped policy takes the guidance input: start the reference-map run from scratch
        k = argv.index("--init-policy")
        del argv[k:k + 2]
    if workers > 1:
        argv += ["--workers", str(workers)]
    return argv


def profile_parts(stats: pstats.Stats, total: float) -> list[tuple[str, float]]:
    cum: dict[str, float] = {}
    for (filename, _, name), (_, _, _, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        for label, suffix, names in PROFILE_PARTS:
            if filename.replace("\\", "/").endswith(suffix) and name in names:
                cum[label] = cum.get(label, 0.0) + ct
    top = [label for label, _, _ in PROFILE_PARTS if not label.startswith(" ")]
    rest = total - sum(cum.get(label, 0.0) for label in dict.fromkeys(top))
    rows = [(label, cum.get(label, 0.0) / total) for label in dict.fromkeys(lbl for lbl, _, _ in PROFILE_PARTS)]
    env = cum.get("env step", 0.0)
    inner = sum(cum.get(lbl, 0.0) for lbl in dict.fromkeys(lbl for lbl, _, _ in PROFILE_PARTS) if lbl.startswith("  "))
    k = [r[0] for r in rows].index("masks")
    rows.insert(k, ("  the rest of the step (Python, infos)", max(0.0, env - inner) / total))
    rows.append(("update forward, losses, buffers and the rest", rest / total))
    return rows


def case_name(tree: str, workers: int, maps: str = "") -> str:
    """The name of the shipped recipe's case on ``tree`` (``"this tree"`` or ``"commit X"``) with ``workers``
    (``maps``: this tree's maps on disk, ``"cold"`` or ``"warm"``)."""
    return f"shipped recipe, {tree}, {workers} worker{'s' * (workers > 1)}" + (f", maps {maps}" if maps else "")


def prepare_maps_on_disk(folder: Path) -> None:
    """Every map of the recipe's mix drawn into ``folder`` (``narrowpass train ... --prepare-maps``, 2 workers)."""
    env = dict(os.environ, NARROWPASS_CACHE_DIR=str(folder))
    argv = shipped_command(4096, folder / "run", 2, False) + ["--prepare-maps"]
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", "import sys; from narrowpass.cli import main; sys.exit(main(sys.argv[1:]))",
                           *argv], env=env, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"preparing the maps failed:\n{done.stderr[-3000:]}")
    print(f"  maps of the recipe's mix drawn into {folder} in {time.perf_counter() - t0:.0f} s (not timed)", flush=True)


def run_case(spec: dict) -> dict:
    """In this process: warm the caches, then time (or profile) one ``narrowpass train`` call."""
    import torch

    from narrowpass.cli import main

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        main(shipped_command(4096, Path(tmp) / "warm", 1, spec["reference"]))  # imports, compiled kernels' caches
        argv = shipped_command(spec["steps"], Path(tmp) / "run", spec["workers"], spec["reference"])
        profiler = cProfile.Profile() if spec["profile"] else None
        t0 = time.perf_counter()
        if profiler:
            profiler.enable()
        code = main(argv)
        if profiler:
            profiler.disable()
        seconds = time.perf_counter() - t0
        if code != 0:
            raise SystemExit(f"narrowpass train exited {code}: {' '.join(argv)}")
        curve = json.loads((Path(tmp) / "run" / "curve.json").read_text())
    updates = [r for r in curve if "update_steps" in r]
    steps = updates[-1]["update_steps"]
    later = updates[len(updates) // 2:]  # steady state: the second half (episodes end and maps change at their rate)
    batch = steps / len(updates)
    steady = batch * len(later) / sum(batch / r["steps_per_s"] for r in later)
    out = {"steps": steps, "seconds": seconds, "steady": steady, "command": "narrowpass " + " ".join(argv),
           "allreduce_fraction": float(np.mean([r.get("allreduce_fraction", 0.0) for r in later])),
           "rollout_spread_s": float(np.mean([r.get("rollout_spread_s", 0.0) for r in later]))}
    if profiler:
        out["profile"] = profile_parts(pstats.Stats(profiler), seconds)
    return out


def physical_floor() -> dict:
    """One-thread GEMM rate and the small encoder's multiply-adds per agent step (module docstring)."""
    import torch

    from narrowpass.rl.config import FastPPOConfig, MaskedPolicyConfig
    from narrowpass.rl.masked_policy import MaskedPolicy

    torch.set_num_threads(1)
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    for _ in range(3):
        a @ b
    reps, t0 = 50, time.perf_counter()
    for _ in range(reps):
        a @ b
    gflops = 2 * 512**3 * reps / (time.perf_counter() - t0) / 1e9
    policy = MaskedPolicy(MaskedPolicyConfig(guidance=True))
    conv_macs = []
    size, c = policy.config.view_pixels, 4
    for m in policy.conv:
        if isinstance(m, torch.nn.Conv2d):
            size = (size - m.kernel_size[0]) // m.stride[0] + 1
            conv_macs.append(size * size * m.out_channels * c * m.kernel_size[0] * m.kernel_size[1])
            c = m.out_channels
    macs = sum(conv_macs) + sum(m.weight.numel() for m in policy.modules() if isinstance(m, torch.nn.Linear))
    epochs = FastPPOConfig().n_epochs
    # rollout forward, then per epoch a forward and a backward: two forwards' worth (input and weight
    # gradients), except the first layer's input gradient, which is never computed (the images are data)
    flop = 2 * (macs * (1 + 3 * epochs) - epochs * conv_macs[0])
    return {"gflops": gflops, "params": sum(p.numel() for p in policy.parameters()), "macs": macs,
            "mflop_per_step": flop / 1e6, "ceiling": gflops * 1e9 / flop}


def spawn(spec: dict, pythonpath: str | None, maps_folder: Path | None = None) -> dict:
    env = dict(os.environ, NARROWPASS_CACHE_DIR=str(maps_folder) if maps_folder else "off")
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, __file__, "--case", json.dumps(spec)], env=env, cwd=ROOT,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"case {spec} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def baseline_tree(commit: str, into: Path) -> Path:
    """``src/`` of ``commit``, extracted without touching the checkout (``git archive``)."""
    archive = into / "src.tar"
    with archive.open("wb") as f:
        subprocess.run(["git", "archive", commit, "src"], cwd=ROOT, stdout=f, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=131_072, help="agent steps of each timed run")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of the cases, alternated (medians reported)")
    ap.add_argument("--baseline-commit", default="dad4b63", help="the code to compare against ('' for none)")
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2], help="worker counts of this tree's runs")
    ap.add_argument("--maps-on-disk", choices=("both", "cold", "warm"), default="both",
                    help="this tree's cases without the map cache, with it prepared, or both (module docstring)")
    ap.add_argument("--no-profile", action="store_true", help="skip the profiled runs")
    ap.add_argument("--check", action="store_true", help="exit 1 unless the targets are met")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return 0
    import torch

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          "one torch thread per process; " + time.strftime("%Y-%m-%d %H:%M"))
    results: dict[str, list[dict]] = {}
    profiles = {}
    with tempfile.TemporaryDirectory() as tmp:
        base_src = str(baseline_tree(args.baseline_commit, Path(tmp))) if args.baseline_commit else None
        baseline = f"commit {args.baseline_commit}"
        modes = ("cold", "warm") if args.maps_on_disk == "both" else (args.maps_on_disk,)
        folder = Path(tmp) / "maps"
        if "warm" in modes:
            prepare_maps_on_disk(folder)
        cases = [(case_name(baseline, w), base_src, w, False, None) for w in (args.workers if base_src else [])]
        cases += [(case_name("this tree", w, m), None, w, False, folder if m == "warm" else None)
                  for m in modes for w in args.workers]
        cases += [("reference map, no guidance, this tree, 1 worker", None, 1, True, None)]
        for round_ in range(args.rounds):  # the cases alternate: the machine's speed drifts over minutes
            for name, path, workers, reference, maps in cases:
                spec = {"steps": args.steps, "workers": workers, "reference": reference, "profile": False}
                r = spawn(spec, path, maps)
                results.setdefault(name, []).append(r)
                print(f"  round {round_ + 1}, {name}: {r['steady']:,.0f} agent steps/s steady, "
                      f"{r['steps'] / r['seconds']:,.0f} over the whole call ({r['steps']:,} in {r['seconds']:.1f} s)"
                      + (f"; sums {r['allreduce_fraction']:.1%} of each iteration (rollout and update), "
                         f"rollout spread {r['rollout_spread_s']:.3f} s" if workers > 1 else ""), flush=True)
        if not args.no_profile:
            for name, path, workers, reference, maps in cases:
                if workers == 1 and not reference:
                    spec = {"steps": args.steps, "workers": 1, "reference": False, "profile": True}
                    profiles[name] = spawn(spec, path, maps)["profile"]
    median = {name: float(np.median([r["steady"] for r in rs])) for name, rs in results.items()}
    whole = {name: float(np.median([r["steps"] / r["seconds"] for r in rs])) for name, rs in results.items()}
    rows = list(median)
    floor = physical_floor()
    base = median[rows[0]]
    print(f"\nmedians of {args.rounds} rounds\n{'case':56s} {'steady':>8s} {'x first':>8s} {'whole':>8s}")
    for name in rows:
        print(f"{name:56s} {median[name]:8,.0f} {median[name] / base:7.2f}x {whole[name]:8,.0f}")
    print(f"{'physical floor (one core, ' + format(floor['gflops'], '.0f') + ' GFLOP/s GEMM)':56s} "
          f"{floor['ceiling']:8,.0f} {floor['ceiling'] / base:7.2f}x")
    print(f"  small encoder: {floor['params']:,} parameters, {floor['macs']:,} multiply-adds per forward, "
          f"{floor['mflop_per_step']:.2f} MFLOP per agent step")
    if profiles:
        names = list(profiles)
        short = {n: n.removeprefix("shipped recipe, ").replace(", 1 worker", "").replace(", maps ", ", ") for n in names}
        print(f"\nprofile (fraction of the run; cProfile)\n{'part':48s} " + " ".join(f"{short[n][:22]:>22s}" for n in names))
        labels = [label for label, _ in profiles[names[0]]]
        for label in labels:
            vals = [dict(profiles[n]).get(label, 0.0) for n in names]
            print(f"{label:48s} " + " ".join(f"{v:22.1%}" for v in vals))
    # targets on ratios within a round (the cases of one round ran minutes apart, the rounds further)
    def runs_of(tree: str, maps: str = "") -> dict[int, list[dict]]:
        return {w: results[case_name(tree, w, maps)] for w in args.workers if case_name(tree, w, maps) in results}

    by_mode = {m: runs_of("this tree", m) for m in modes}
    runs = by_mode[modes[-1]]  # the targets: the warmest maps this run has
    ok = True
    if 1 in runs:
        rates = [r["steady"] for r in runs[1]]
        met = float(np.median(rates)) >= TARGET_RATE
        ok &= met
        print(f"\ntarget: one process >= {TARGET_RATE:,.0f} agent steps/s steady: per round "
              f"{', '.join(f'{x:,.0f}' for x in rates)}, {'met' if met else 'NOT met'}")
    for label, by in (("baseline", runs_of(baseline)), *((f"this tree, maps {m}", by_mode[m]) for m in modes)):
        if 1 in by and 2 in by:
            ratios = [a["steady"] / b["steady"] for a, b in zip(by[2], by[1], strict=True)]
            line = f"{label}: 2 workers / 1 worker per round {', '.join(f'{x:.2f}' for x in ratios)} x"
            if label == f"this tree, maps {modes[-1]}":  # the target is this tree's, with its warmest maps
                met = float(np.median(ratios)) >= TARGET_WORKERS
                ok &= met
                line += f" (target >= {TARGET_WORKERS} x: {'met' if met else 'NOT met'})"
            print(line)
    return 0 if ok or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())
