"""Gradient averaging across the workers of one PPO run: synchronous data-parallel PPO (DD-PPO, Wijmans et al. 2020).

Each of ``N`` workers holds a replica of the policy and of Adam and computes the gradient ``g_r``
of its own share of a minibatch. :class:`GradientAverage` replaces every replica's gradient by

    ``g = (1 / N) sum_r g_r``

with one all-reduce of all parameters' gradients flattened into one vector (``torch.distributed``'s
gloo backend, on CPU), so that the grad-norm clipping and Adam's step that follow are the same
computation on the same numbers on every replica: the replicas stay bit-identical, update after
update. (An all-reduce computes each element's sum once, on one rank, and copies it to the others.)

Rendezvous: rank 0 listens on ``host:port`` (its node's address and a free port,
:func:`narrowpass.core.parallel.node_address` and :func:`~narrowpass.core.parallel.free_port`); each rank
binds its gloo device to its own node's address, so that it works across machines without
``GLOO_SOCKET_IFNAME``. Timeouts bound every wait: :data:`RENDEZVOUS_TIMEOUT` for the ranks to meet,
:data:`COLLECTIVE_TIMEOUT` for one all-reduce (a rank that waits for a dead peer raises instead of
hanging; the driver stops the group sooner, when it sees the peer die).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from datetime import timedelta

import torch
import torch.distributed as dist

RENDEZVOUS_TIMEOUT = timedelta(seconds=120)
COLLECTIVE_TIMEOUT = timedelta(seconds=600)
"""One all-reduce waits for the slowest rank's rollout at most this long (a rollout of a large share
of worlds on a busy machine takes seconds to minutes, never ten)."""


class GradientAverage:
    """Rank ``rank`` of ``size`` workers meeting at ``host:port`` (rank 0's); ``address``: this rank's own
    node address. ``average(parameters)`` averages the parameters' ``.grad`` over the ranks, in place."""

    def __init__(self, host: str, port: int, rank: int, size: int, address: str) -> None:
        self.rank, self.size = rank, size
        self._store = dist.TCPStore(host, port, size, is_master=rank == 0, timeout=RENDEZVOUS_TIMEOUT)
        options = dist.ProcessGroupGloo._Options()
        options._devices = [dist.ProcessGroupGloo.create_device(hostname=address)]
        options._timeout = COLLECTIVE_TIMEOUT
        self._group = dist.ProcessGroupGloo(self._store, rank, size, options)
        self.waited = 0.0  # seconds spent in all-reduces so far (waiting for the other ranks included)

    def average(self, parameters: Iterable[torch.nn.Parameter]) -> None:
        grads = [p.grad for p in parameters if p.grad is not None]  # the same parameters on every rank
        flat = torch.cat([g.reshape(-1) for g in grads])
        t0 = time.perf_counter()
        self._group.allreduce([flat]).wait()
        self.waited += time.perf_counter() - t0
        flat /= self.size
        offset = 0
        for g in grads:
            g.copy_(flat[offset:offset + g.numel()].view_as(g))
            offset += g.numel()

    def close(self) -> None:
        self._group = self._store = None
