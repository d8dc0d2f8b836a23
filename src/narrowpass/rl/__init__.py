"""Reinforcement learning over the two-robot simulator (docs/learning.md): a vectorized env with one
slot per robot (:mod:`~narrowpass.rl.vec_env`; :mod:`~narrowpass.rl.sb3` hands it to
Stable-Baselines3), the shared masked policy (:mod:`~narrowpass.rl.masked_policy`), the rewards
(:mod:`~narrowpass.rl.reward`), one PPO (:mod:`~narrowpass.rl.fast_ppo`), behaviour cloning, DAgger,
and GAIL and AIRL on one discriminator base (:mod:`~narrowpass.rl.adversarial`).

The policy put to work for other layers (as a planner, as an IRL proposal) is in
:mod:`narrowpass.pipelines`, above this layer."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from narrowpass.core.errors import require

# Every module of this layer runs on torch: without it, importing any of them is one line naming the extra.
require("narrowpass.rl", "rl", "torch")


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch intra-op threads (``None``: leave the setting alone) and
    give the caller's setting back. The learners train on one: torch's default oversubscribes a
    busy machine's cores (docs/results/ppo-throughput.md)."""
    import torch

    saved = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(saved)
