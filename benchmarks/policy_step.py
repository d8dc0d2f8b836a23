"""Where a policy query's time goes (issue: PPO / learning vs planning).

One step of the policy planner (:mod:`narrowpass.pipelines.policy_planner`) with a masked policy (the
fast learner's, the shipped one): render both 25 x 25 views, both robots' own valid-action masks,
the NumPy forward pass (and torch's, and ONNX Runtime's on the exported file, ``narrowpass.rl.export``,
when the ``onnx`` extra is installed, for comparison), drawing the actions, the simulator step, and
the whole step as the planner runs it, in microseconds per step (one torch thread, best of three
timed blocks, as ``benchmarks/env_step.py``) on a state of the reference swap problem, and the
time of ``--steps`` whole steps (default 150, about a solved swap query's).

The whole step is the planner's own (its :class:`~narrowpass.pipelines.policy_planner.PolicyDecision`, then
the simulator's step), timed with each runtime of the network (``numpy``, and ``onnx`` with the extra,
:func:`narrowpass.rl.export.policy_forward`), the NumPy one also with the decision's calls made one by one
(``PolicyPlanner.FUSED = False``: what the default runs in one compiled call); ``--check`` exits non-zero
unless the fastest whole step is at most 100 us (issue 31's target for one decision of both robots).

Usage: ``.venv/bin/python benchmarks/policy_step.py [--policy CHECKPOINT] [--steps 150] [--seconds 2] [--check]``
(the squashed-Gaussian policy's parts, its safety filter and compute floors, measured with the
Stable-Baselines3 learner removed in issue 29, are in docs/results/)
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
    ap.add_argument("--policy", default=None, help="masked-policy checkpoint (default: the shipped one)")
    ap.add_argument("--steps", type=int, default=150, help="rollout length for the sum (default 150)")
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement (default 2)")
    ap.add_argument("--check", action="store_true", help="fail unless the fastest whole step is <= 100 us")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from narrowpass.pipelines.evaluate import held_out_problems
    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY

    best = masked_step(held_out_problems("swap", 1)[0], args.policy or DEFAULT_POLICY, args.seconds, args.steps)
    if args.check and not best <= TARGET_MICROS:
        sys.exit(f"policy_step: the fastest whole step took {best:.1f} us, above the {TARGET_MICROS:g} us target")


TARGET_MICROS = 100.0
"""Issue 31's target for one decision of both robots (render, guidance, mask, network, sampling, step)."""


def masked_step(problem: object, checkpoint: str, seconds: float, steps: int) -> float:
    """The parts of one step of a masked policy (module docstring), in µs, and the whole step with
    each runtime; returns the fastest whole step in µs."""
    import torch

    from narrowpass.pipelines.policy_planner import PolicyDecision
    from narrowpass.rl.export import policy_forward
    from narrowpass.rl.masked_policy import MaskedPolicyController, load_masked_policy
    from narrowpass.world.actions import valid_action_mask
    from narrowpass.world.sim import SimConfig, TwoRobotSim

    policy, _ = load_masked_policy(checkpoint)
    if policy.config.frames != 1:  # its parts are timed on one view a robot; the planner times whole steps itself
        sys.exit(f"policy_step: {checkpoint} stacks {policy.config.frames} views; this benchmark times one-view "
                 "policies (a policy with memory: the policy planner's result.stats['seconds_per_step'])")
    controller = MaskedPolicyController(policy)
    cfg = SimConfig(robot_size=problem.robot_size, view_pixels=policy.config.view_pixels)
    sim = TwoRobotSim(problem.grid, cfg, num_envs=1)
    sim.reset(problem.starts[None], problem.goals[None])
    p = cfg.view_pixels
    g = policy.config.goal_size
    images, goal3, goal = np.empty((1, 2, 4, p, p), np.uint8), np.empty((1, 2, 3), np.float32), np.zeros((1, 2, g), np.float32)
    geodesic = None
    if policy.config.guidance:  # each robot's own guidance direction (the map's lattice is built here, outside the step)
        from narrowpass.world.geodesic import guidance_geodesic

        geodesic = guidance_geodesic(sim.collision_model, policy.config.guidance_field)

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

    runner = onnx_runner(checkpoint)
    onnx_inputs = (images.reshape(2, 4, p, p), goal3.reshape(2, 3), mask.reshape(2, -1),
                   goal[0, :, 3:] if policy.config.guidance else None)

    def draw() -> None:  # the controller's sampling alone, on logits already computed
        controller.choose(logits, mask.reshape(2, -1), rng)

    step_sim = moving_steps(sim, problem)
    speeds = controller.velocities * cfg.vmax

    def whole_with(acting: MaskedPolicyController, fused: bool) -> callable:
        decide = PolicyDecision(acting, sim, geodesic, fused=fused)  # the policy planner's own decision

        def whole() -> None:  # what PolicyPlanner does per step
            sim.step(speeds[decide(rng)])
            if sim.done[0]:
                sim.reset(problem.starts[None], problem.goals[None])
        return whole

    wholes = {"numpy": whole_with(controller, True), "numpy, its calls one by one": whole_with(controller, False)}
    if runner is not None:
        onnx_controller = MaskedPolicyController(policy, forward=policy_forward(policy, "onnx"))
        wholes["onnx"] = whole_with(onnx_controller, False)

    parts = {f"render both views ({p} x {p})": lambda: sim.observe(images, goal3),
             **({"both robots' guidance directions (GeodesicDistance.guide)":
                 lambda: geodesic.guide(sim.positions[0], sim.goals[0])} if geodesic is not None else {}),
             "both robots' own valid-action masks": lambda: valid_action_mask(
                 sim.collision_model, sim.positions, sim.active, actions, cfg.step_length, policy.config.mask_rule),
             "network, NumPy forward pass (batch of 2)": lambda: controller.logits(images.reshape(2, 4, p, p),
                                                                                   goal.reshape(2, g)),
             "network, torch forward pass (for comparison)": torch_forward,
             **({"network, ONNX Runtime (OnnxPolicy.run, batch of 2)": lambda: runner.run(*onnx_inputs)}
                if runner is not None else {}),
             "draw both actions from the masked categorical": draw,
             "simulator step (TwoRobotSim.step)": step_sim,
             **({"network, ONNX Runtime (OnnxForward, runtime='onnx')": lambda: onnx_controller.logits(
                 images.reshape(2, 4, p, p), goal.reshape(2, g))} if runner is not None else {})}
    print(f"{'part of one step (masked policy)':52s} {'us / step':>10s}")
    for name, fn in parts.items():
        micros = 1e6 / rate(fn, seconds)
        print(f"{name:52s} {micros:10.1f}")
    whole_micros = {}
    for _ in range(2):  # the runtimes alternated, twice: the machine is noisy
        for runtime, fn in wholes.items():
            whole_micros[runtime] = min(whole_micros.get(runtime, np.inf), 1e6 / rate(fn, seconds))
    for runtime, micros in whole_micros.items():
        print(f"{'one whole step, runtime=' + repr(runtime):52s} {micros:10.1f}"
              f"   ({steps} steps: {micros * steps / 1e3:.1f} ms)")
    return min(whole_micros.values())


def onnx_runner(checkpoint: str) -> object | None:
    """``checkpoint`` exported to ONNX (in a temporary folder) and loaded in ONNX Runtime
    (:class:`narrowpass.rl.export.OnnxPolicy`), or None, said, without the ``onnx`` extra."""
    import importlib.util
    import tempfile

    if importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnx") is None:
        print("(no ONNX Runtime line: pip install 'narrowpass[onnx]')")
        return None
    from narrowpass.rl.export import OnnxPolicy, export_onnx

    with tempfile.TemporaryDirectory() as folder:
        return OnnxPolicy(export_onnx(checkpoint, Path(folder) / "policy.onnx"))


if __name__ == "__main__":
    main()
