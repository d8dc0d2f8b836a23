"""Where a policy query's time goes (issue: PPO / learning vs planning).

One step of the policy planner (:mod:`narrowpass.rl.policy_planner`) renders both robots'
views, runs the CNN once on the batch of two, and steps the simulator; behind the safety filter
it also draws ``M`` actions per robot and checks the candidate pairs. This prints the cost of each
part in microseconds per step (one torch thread, best of three timed blocks, as
``benchmarks/env_step.py``), on a state of the reference swap problem, and the floor it sets
for a rollout of a given length (``--steps``, default 150, about a solved swap query's): a query
can be no faster than its forward passes.

It also prints:
- the *compute floors*: the network's floating-point operations per step (counted exactly by
  ``torch.utils.flop_counter``; convolutions and matrix products only, so a lower bound) over the
  core's measured peak, the rate of a large matrix product (``--peak-size``) on one thread, in
  float32 and in bfloat16 (which runs on the matrix units, AMX, of cores that have them). A rollout
  of this network in that precision takes no less on this core, unless the arithmetic itself is
  cut (a Winograd or FFT convolution, sparsity);
- the policy's action under bfloat16 autocast, to compare with its float32 cost;
- the floor *without the network*: this implementation's render, simulator step and the filter's
  cheapest check;
- the policy's cost per world when ``--batch`` worlds share one forward pass: the throughput of
  queries answered together, rather than one query's latency.

For a masked policy (the fast learner's, the shipped one since 2026-12-17) it prints instead the
parts of its step: render both 25 x 25 views, both robots' own valid-action masks, the NumPy
forward pass (and torch's, for comparison), drawing the actions, the simulator step, and their sum.

Usage: ``.venv/bin/python benchmarks/policy_step.py [--policy CHECKPOINT] [--samples 24] [--batch 32] [--seconds 2]``
(the squashed-Gaussian policy: ``--policy src/narrowpass/data/policy_sb3.pt``)
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_step import rate  # noqa: E402


def moving_steps(sim: object, problem: object) -> callable:
    """A call that makes one moving step of ``sim`` (swept checks included), back and forth near the
    problem's starts, resetting before the step limit."""
    calls = [0]
    jiggle = np.array([[[0.5, 0.5], [-0.5, 0.5]]])

    def step() -> None:
        calls[0] += 1
        if calls[0] % 300 == 0:
            sim.reset(problem.starts[None], problem.goals[None])
        sim.step(jiggle if calls[0] % 2 else -jiggle)

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default=None, help="policy checkpoint (default: the shipped one)")
    ap.add_argument("--samples", type=int, default=24, help="the safety filter's samples per robot (default 24)")
    ap.add_argument("--steps", type=int, default=150, help="rollout length for the floor (default 150)")
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement (default 2)")
    ap.add_argument("--batch", type=int, default=32,
                    help="worlds in one forward pass for the batched cost per world (default 32)")
    ap.add_argument("--peak-size", type=int, default=1024,
                    help="size of the square matrix product that measures the core's peak (default 1024)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from narrowpass.evaluate import held_out_problems
    from narrowpass.geometry import CollisionModel
    from narrowpass.planning import ValidityChecker
    from narrowpass.rl.policy import PolicyController, load_policy
    from narrowpass.rl.policy_planner import DEFAULT_POLICY, shielded_choice
    from narrowpass.sim import SimConfig, TwoRobotSim

    problem = held_out_problems("swap", 1)[0]
    from narrowpass.rl.masked_policy import is_masked_policy_checkpoint

    if is_masked_policy_checkpoint(args.policy or DEFAULT_POLICY):
        masked_step(problem, args.policy or DEFAULT_POLICY, args.seconds, args.steps)
        return
    cfg = SimConfig(robot_size=problem.robot_size)
    policy, _ = load_policy(args.policy or DEFAULT_POLICY)
    controller = PolicyController(policy, deterministic=False)
    checker = ValidityChecker(CollisionModel(problem.grid, problem.robot_size))
    sim = TwoRobotSim(problem.grid, cfg, num_envs=1)
    sim.reset(problem.starts[None], problem.goals[None])
    images = np.empty((1, 2, 4, cfg.view_pixels, cfg.view_pixels), np.uint8)
    goal = np.empty((1, 2, 3), np.float32)
    sim.observe(images, goal)
    motion = sim.motion
    samples, log_density = controller.candidates(images, goal, cfg.vmax, motion, args.samples)
    running = np.ones(2, dtype=bool)
    escape = np.zeros((2, 2))
    # every sample refused: the filter's worst case, all pairs checked (a robot pushed into the wall)
    blocked = np.repeat([[[-cfg.vmax, 0.0], [cfg.vmax, 0.0]]], args.samples, axis=0)
    wall = np.array([[problem.grid.extent[0] + 0.5 * cfg.robot_size + 1e-3, 1.0], [5.0, 3.5]])

    step_sim = moving_steps(sim, problem)
    parts = {
        "render both views (TwoRobotSim.observe)": lambda: sim.observe(images, goal),
        "policy action, both robots (PolicyController)": lambda: controller(images, goal, cfg.vmax, motion),
        f"policy, {args.samples} candidates per robot": lambda: controller.candidates(images, goal, cfg.vmax, motion,
                                                                                      args.samples),
        "filter: the policy's own pair valid (1 check)": lambda: shielded_choice(
            checker, sim.positions[0], running, running & False, escape, samples[:, 0], log_density[:, 0], cfg.dt),
        f"filter: every pair checked ({(args.samples + 1) ** 2} pairs)": lambda: shielded_choice(
            checker, wall, running, running & False, escape, blocked, log_density[:, 0], cfg.dt),
        "simulator step (TwoRobotSim.step)": step_sim,
    }
    micros = {}
    print(f"{'part of one step':52s} {'us / step':>10s}")
    for name, fn in parts.items():
        micros[name] = 1e6 / rate(fn, args.seconds)
        print(f"{name:52s} {micros[name]:10.1f}")
    names = list(parts)
    plain = micros[names[0]] + micros[names[1]] + micros[names[5]]
    print(f"\nplain policy step (render + action + step): {plain:.0f} us; {args.steps} steps: {plain * args.steps / 1e3:.1f} ms")
    print(f"forward passes alone, {args.steps} steps: {micros[names[1]] * args.steps / 1e3:.1f} ms (a query's floor)")

    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        controller(images, goal, cfg.vmax, motion)
    flops = counter.get_total_flops()
    achieved = flops * 1e6 / micros[names[1]]
    print(f"\nnetwork, one step (both robots): {flops / 1e6:.2f} MFLOP, run at {achieved / 1e9:.1f} GFLOP/s")
    peaks = {}
    for dtype in (torch.float32, torch.bfloat16):  # bfloat16: the matrix units (AMX) where the core has them
        a = torch.rand(args.peak_size, args.peak_size).to(dtype)
        peaks[dtype] = 2 * args.peak_size ** 3 * rate(lambda a=a: torch.mm(a, a), args.seconds)
        print(f"the core's peak in {str(dtype).removeprefix('torch.')} ({args.peak_size}^2 matrix product, one thread): "
              f"{peaks[dtype] / 1e9:.1f} GFLOP/s")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        autocast = 1e6 / rate(lambda: controller(images, goal, cfg.vmax, motion), args.seconds)
    print(f"policy action under bfloat16 autocast: {autocast:.0f} us (float32: {micros[names[1]]:.0f} us)")
    batch_images = np.repeat(images, args.batch, axis=0)
    batch_goal = np.repeat(goal, args.batch, axis=0)
    batch_motion = np.repeat(motion, args.batch, axis=0)
    batched = 1e6 / rate(lambda: controller(batch_images, batch_goal, cfg.vmax, batch_motion), args.seconds, args.batch)
    print(f"policy action per world, {args.batch} worlds in one forward pass: {batched:.0f} us; "
          f"{args.steps} steps: {batched * args.steps / 1e3:.1f} ms per query")
    for dtype, peak in peaks.items():
        print(f"compute floor, {args.steps} steps at the {str(dtype).removeprefix('torch.')} peak: "
              f"{flops * args.steps / peak * 1e3:.1f} ms")
    bare = micros[names[0]] + micros[names[3]] + micros[names[5]]
    print(f"floor without the network (render + filter's one check + step), {args.steps} steps: "
          f"{bare * args.steps / 1e3:.1f} ms")


def masked_step(problem: object, checkpoint: str, seconds: float, steps: int) -> None:
    """The parts of one step of a masked policy (module docstring), in µs, and their sum."""
    import torch

    from narrowpass.actions import valid_action_mask
    from narrowpass.rl.masked_policy import MaskedPolicyController, load_masked_policy
    from narrowpass.sim import SimConfig, TwoRobotSim

    policy, _ = load_masked_policy(checkpoint)
    controller = MaskedPolicyController(policy)
    cfg = SimConfig(robot_size=problem.robot_size, view_pixels=policy.config.view_pixels)
    sim = TwoRobotSim(problem.grid, cfg, num_envs=1)
    sim.reset(problem.starts[None], problem.goals[None])
    p = cfg.view_pixels
    g = policy.config.goal_size
    images, goal3, goal = np.empty((1, 2, 4, p, p), np.uint8), np.empty((1, 2, 3), np.float32), np.zeros((1, 2, g), np.float32)
    geodesic = None
    if policy.config.guidance:  # each robot's own guidance direction (the map's lattice is built here, outside the step)
        from narrowpass.geodesic import guidance_distance

        geodesic = guidance_distance(sim.collision_model)

    def observe() -> None:
        sim.observe(images, goal3)
        goal[..., :3] = goal3
        if geodesic is not None:
            goal[0, :, 3:] = geodesic.guide(sim.positions[0], sim.goals[0])

    observe()
    actions, rng = controller.actions, np.random.default_rng(0)
    mask = valid_action_mask(sim.collision_model, sim.positions, sim.active, actions, cfg.step_length,
                             policy.config.mask_rule)
    logits = controller.logits(images.reshape(2, 4, p, p), goal.reshape(2, g))
    image_t, goal_t = torch.from_numpy(images.reshape(2, 4, p, p)), torch.from_numpy(goal.reshape(2, g))

    def torch_forward() -> None:
        with torch.no_grad():
            policy(image_t, goal_t)

    def draw() -> None:  # the controller's sampling alone, on logits already computed
        z = np.where(mask.reshape(2, -1), logits.astype(np.float64), -np.inf)
        q = np.exp(z - z.max(axis=1, keepdims=True))
        c = np.cumsum(q, axis=1)
        np.minimum((c <= rng.random((2, 1)) * c[:, -1:]).sum(axis=1), q.shape[1] - 1)

    step_sim = moving_steps(sim, problem)
    def whole() -> None:  # what PolicyPlanner does per step
        observe()
        own = valid_action_mask(sim.collision_model, sim.positions, sim.active, actions, cfg.step_length,
                                policy.config.mask_rule)
        sim.step(controller.velocities[controller(images, goal, own, rng)] * cfg.vmax)
        if sim.done[0]:
            sim.reset(problem.starts[None], problem.goals[None])

    parts = {f"render both views ({p} x {p})": lambda: sim.observe(images, goal3),
             **({"both robots' guidance directions (GeodesicDistance.guide)":
                 lambda: geodesic.guide(sim.positions[0], sim.goals[0])} if geodesic is not None else {}),
             "both robots' own valid-action masks": lambda: valid_action_mask(
                 sim.collision_model, sim.positions, sim.active, actions, cfg.step_length, policy.config.mask_rule),
             "network, NumPy forward pass (batch of 2)": lambda: controller.logits(images.reshape(2, 4, p, p),
                                                                                   goal.reshape(2, g)),
             "network, torch forward pass (for comparison)": torch_forward,
             "draw both actions from the masked categorical": draw,
             "simulator step (TwoRobotSim.step)": step_sim,
             "one whole step (as PolicyPlanner runs it)": whole}
    print(f"{'part of one step (masked policy)':52s} {'us / step':>10s}")
    for name, fn in parts.items():
        micros = 1e6 / rate(fn, seconds)
        print(f"{name:52s} {micros:10.1f}")
    print(f"{steps} whole steps: {micros * steps / 1e3:.1f} ms")


if __name__ == "__main__":
    main()
