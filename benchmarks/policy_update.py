"""Time of one PPO training step of the masked policy on one thread (issue 30): forward, loss,
backward, gradient clipping and Adam on a minibatch, current learner against the fast path.

Each case draws a minibatch from a synthetic rollout of ``--rollout`` samples (random uint8 views,
goals, masks, actions and advantages; the time does not depend on the values), gathers its
buffers, runs the policy, :func:`~narrowpass.rl.masked_policy.masked_log_probs` and
:func:`~narrowpass.rl.fast_ppo.ppo_loss` with normalized advantages, then ``zero_grad``,
``backward``, ``clip_grad_norm_`` and ``Adam.step``, as ``fast_ppo`` does:

* ``current``: ``trunk`` + ``actor`` + ``critic`` (NCHW convolutions on ``images / 255``),
  ``images[idx]`` gathering, ``torch.optim.Adam`` as the learner builds it (for-loop);
* ``+ fused Adam``: the same with ``Adam(fused=True)``;
* ``update_forward, NCHW views``: :meth:`~narrowpass.rl.masked_policy.MaskedPolicy.update_forward`
  on views gathered with ``index_select`` in NCHW (converted to channels-last inside), fused Adam;
* ``update_forward, oneDNN backward-data``: the fast path with the later convolutions' input
  gradient left to oneDNN (``conv2d_channels_last`` swapped for a plain ``conv2d``), channels-last views;
* ``new``: ``update_forward`` on :class:`~narrowpass.rl.masked_policy.ChannelsLastImages`
  minibatches, fused Adam.

Figures are microseconds per sample of one step (best of ``--rounds`` timed blocks, cases
interleaved so that a busy machine slows them alike), the time of one update (``n_epochs``
passes of minibatches over the rollout) and the agent steps/s the update alone allows. The
physical floor: the one-thread GEMM rate and the multiply-adds of one agent step
(``benchmarks/ppo_throughput.py``'s ``physical_floor``, best of three calls).

Usage: ``.venv/bin/python benchmarks/policy_update.py [--minibatch 512] [--rollout 4096]
[--rounds 7] [--calls 4] [--cpu-time] [--encoder small] [--no-guidance]``. On the two shared cores
of the development machine the figures move by 30 % from run to run (other processes, memory
traffic); ``--cpu-time`` leaves out the time the core is held by others, not their cache traffic.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ppo_throughput import physical_floor  # noqa: E402


def training_steps(args: argparse.Namespace) -> dict[str, Callable[[], None]]:
    """One training step per case (module docstring), each with its own copy of one policy and its own Adam."""
    import copy

    import torch
    import torch.nn.functional as F

    from narrowpass.rl import masked_policy
    from narrowpass.rl.config import FastPPOConfig, MaskedPolicyConfig
    from narrowpass.rl.fast_ppo import normalized_advantages, ppo_loss
    from narrowpass.rl.masked_policy import ChannelsLastImages, MaskedPolicy, masked_log_probs

    cfg = FastPPOConfig()
    policy_config = MaskedPolicyConfig(encoder=args.encoder, view_pixels=args.view_pixels, guidance=args.guidance)
    torch.manual_seed(0)
    policy = MaskedPolicy(policy_config)
    n, p, k = args.rollout, policy_config.view_pixels, policy_config.actions.size
    images = torch.randint(0, 256, (n, 4, p, p), dtype=torch.uint8)
    channels_last = ChannelsLastImages(images)
    goal = torch.randn(n, policy_config.goal_size)
    mask = torch.rand(n, k) < 0.7
    mask[:, policy_config.actions.stop] = True
    actions = torch.multinomial(mask.float(), 1).squeeze(1)
    old_log_prob, advantages, returns = -3 * torch.rand(n), torch.randn(n), torch.randn(n)
    live = torch.rand(n) < 0.9
    order = torch.randperm(n)

    def case(forward: Callable, fused: bool, gather: Callable, onednn_backward_data: bool = False) -> Callable[[], None]:
        net = copy.deepcopy(policy)
        optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5, **({"fused": True} if fused else {}))
        start = [0]

        def step() -> None:
            idx = order[start[0]:start[0] + args.minibatch]
            start[0] = (start[0] + args.minibatch) % (n - args.minibatch + 1)
            if onednn_backward_data:
                fast, masked_policy.conv2d_channels_last = masked_policy.conv2d_channels_last, F.conv2d
            try:
                logits, value = forward(net, gather(idx), goal[idx])
            finally:
                if onednn_backward_data:
                    masked_policy.conv2d_channels_last = fast
            log_probs = masked_log_probs(logits, mask[idx])
            terms = ppo_loss(log_probs, actions[idx], old_log_prob[idx], normalized_advantages(advantages[idx], live[idx]),
                             live[idx], value, returns[idx], cfg.clip_range, cfg.vf_coef, cfg.ent_coef)
            optimizer.zero_grad()
            terms.total.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            optimizer.step()

        return step

    def plain(net: MaskedPolicy, img: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = net.trunk(img, g)
        return net.actor(h), net.critic(h).squeeze(-1)

    def fast(net: MaskedPolicy, img: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return net.update_forward(img, g)

    return {"current": case(plain, False, lambda idx: images[idx]),
            "+ fused Adam": case(plain, True, lambda idx: images[idx]),
            "update_forward, NCHW views": case(fast, True, lambda idx: images.index_select(0, idx)),
            "update_forward, oneDNN backward-data": case(fast, True, channels_last.take, onednn_backward_data=True),
            "new": case(fast, True, channels_last.take)}


def interleaved_best(steps: dict[str, Callable[[], None]], rounds: int, calls: int,
                     clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Seconds per call of each step: the best of ``rounds`` blocks of ``calls`` calls, the cases taking
    turns block by block, after a warm-up; ``clock`` ``time.thread_time`` counts only this thread's
    CPU time (on a shared machine, not the time other processes hold the core)."""
    for step in steps.values():
        for _ in range(3):
            step()
    best = dict.fromkeys(steps, float("inf"))
    for _ in range(rounds):
        for name, step in steps.items():
            t0 = clock()
            for _ in range(calls):
                step()
            best[name] = min(best[name], (clock() - t0) / calls)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minibatch", type=int, default=512)
    ap.add_argument("--rollout", type=int, default=4096, help="samples of the synthetic rollout (default 4096)")
    ap.add_argument("--rounds", type=int, default=7, help="timed blocks per case (default 7)")
    ap.add_argument("--calls", type=int, default=4, help="steps per timed block (default 4)")
    ap.add_argument("--encoder", default="small")
    ap.add_argument("--view-pixels", type=int, default=25)
    ap.add_argument("--no-guidance", dest="guidance", action="store_false", help="the policy without the guidance input")
    ap.add_argument("--cpu-time", action="store_true", help="time this thread's CPU time, not the wall clock "
                                                            "(a machine shared with other work)")
    args = ap.parse_args()

    import torch

    from narrowpass.rl.config import FastPPOConfig

    torch.set_num_threads(1)
    floor = max((physical_floor() for _ in range(3)), key=lambda f: f["gflops"])
    epochs = FastPPOConfig().n_epochs
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, one thread; minibatch "
          f"{args.minibatch}, rollout {args.rollout}, {args.encoder} encoder at {args.view_pixels} px, "
          f"guidance {args.guidance}")
    print(f"GEMM 512^3, one thread: {floor['gflops']:.0f} GFLOP/s; small encoder {floor['mflop_per_step']:.2f} MFLOP "
          f"per agent step -> floor {floor['ceiling']:,.0f} agent steps/s")
    seconds = interleaved_best(training_steps(args), args.rounds, args.calls,
                               time.thread_time if args.cpu_time else time.perf_counter)
    base = seconds["current"]
    title = f"one training step ({'CPU time' if args.cpu_time else 'wall clock'})"
    print(f"{title:40s} {'us/sample':>10s} {'update ms':>10s} {'steps/s':>9s} {'speed-up':>9s}")
    for name, s in seconds.items():
        update = s * epochs * args.rollout / args.minibatch
        print(f"{name:40s} {s / args.minibatch * 1e6:10.2f} {update * 1e3:10.1f} {args.rollout / update:9,.0f} "
              f"{base / s:8.2f}x")


if __name__ == "__main__":
    main()
