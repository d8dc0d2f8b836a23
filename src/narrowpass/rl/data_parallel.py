"""Gradient averaging across the workers of one PPO run: synchronous data-parallel PPO (DD-PPO, Wijmans et al. 2020).

Each of ``N`` workers holds a replica of the policy and of Adam and computes the gradient ``g_r``
of its own share of a minibatch. :class:`GradientAverage` replaces every replica's gradient by

    ``g = (1 / N) sum_r g_r``

with one sum of all parameters' gradients flattened into one vector, so that the grad-norm clipping
and Adam's step that follow are the same computation on the same numbers on every replica: the
replicas stay bit-identical, update after update. Two transports compute that sum:

* **Shared memory**, when every worker runs on one node (:func:`~narrowpass.core.parallel.node_id`:
  local processes, or Ray actors of one Ray node) of an x86-64 machine. Each worker writes its
  gradient into its own slot of one shared buffer and then raises its own counter; once every
  counter has reached this call's number, each worker adds the slots up itself, in rank order
  (``((g_0 + g_1) + g_2) + ...``: the same numbers on every worker). Two buffers alternate between
  consecutive calls, so a slot is written again only after every worker has posted the next call,
  that is, has finished reading it. x86-64's memory order (stores become visible in program order)
  is what makes a counter imply its slot; other machines take the second transport. Measured on the
  project's 2-core machine, 2 workers: 0.075 ms per sum of the policy's 71,858 floats, against 2.04 ms
  for gloo over loopback (``benchmarks/gradient_sum.py``; docs/scale.md).
* **gloo** (``torch.distributed``, on CPU) otherwise: one all-reduce over TCP, for workers spread
  over nodes of a cluster.

Rendezvous: rank 0 listens on ``host:port`` (its node's address and a free port,
:func:`narrowpass.core.parallel.node_address` and :func:`~narrowpass.core.parallel.free_port`); each rank
binds its gloo device to its own node's address, so that it works across machines without
``GLOO_SOCKET_IFNAME``. Timeouts bound every wait: :data:`RENDEZVOUS_TIMEOUT` for the ranks to meet,
:data:`COLLECTIVE_TIMEOUT` for one sum (a rank that waits for a dead peer raises instead of
hanging; the driver stops the group sooner, when it sees the peer die). The shared buffer is a file
in ``/dev/shm`` (else the temporary folder), its space reserved, named by rank 0's process id and
unlinked as soon as every rank has mapped it; one left by a rank 0 killed before that (while it
waited for the others) is removed by the next setup in that folder.
"""

from __future__ import annotations

import mmap
import os
import platform
import tempfile
import time
from collections.abc import Iterable
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from narrowpass.core.parallel import node_id

RENDEZVOUS_TIMEOUT = timedelta(seconds=120)
COLLECTIVE_TIMEOUT = timedelta(seconds=600)
"""One sum waits for the slowest rank's rollout at most this long (a rollout of a large share
of worlds on a busy machine takes seconds to minutes, never ten)."""
TSO_MACHINES = frozenset({"x86_64", "amd64", "i386", "i686"})
"""Machines whose stores become visible to other cores in program order (the shared-memory transport's premise)."""
_SPIN_S = 0.01
"""A waiting rank yields its core between looks for this long, then sleeps 0.1 ms between them."""
_LINE = 64  # bytes: each rank's counter on a cache line of its own
_yield = getattr(os, "sched_yield", lambda: time.sleep(0))


class GradientAverage:
    """Rank ``rank`` of ``size`` workers meeting at ``host:port`` (rank 0's); ``address``: this rank's own
    node address. ``average(parameters)`` averages the parameters' ``.grad`` over the ranks, in place.
    ``transport``: ``"auto"`` (shared memory where the module docstring says, else gloo), or ``"gloo"``
    (the same on every rank); the one in use is :attr:`transport`."""

    def __init__(self, host: str, port: int, rank: int, size: int, address: str, transport: str = "auto") -> None:
        if transport not in ("auto", "gloo"):
            raise ValueError(f"transport={transport!r}: 'auto' or 'gloo'")
        self.rank, self.size = rank, size
        self._store = dist.TCPStore(host, port, size, is_master=rank == 0, timeout=RENDEZVOUS_TIMEOUT)
        self._store.set(f"node/{rank}", node_id())
        if rank == 0:  # rank 0 decides, every rank follows: one transport for all
            nodes = {self._store.get(f"node/{r}") for r in range(size)}  # each waits until rank r has said
            shared = transport == "auto" and len(nodes) == 1 and platform.machine().lower() in TSO_MACHINES
            self._store.set("transport", "shared memory" if shared else "gloo")
        self.transport = self._store.get("transport").decode()
        # the shared buffer is set up at the first sum, after each rank's first rollout: wait as long as for a sum
        self._store.set_timeout(COLLECTIVE_TIMEOUT)
        self._group = self._shared = None
        if self.transport == "gloo":
            options = dist.ProcessGroupGloo._Options()
            options._devices = [dist.ProcessGroupGloo.create_device(hostname=address)]
            options._timeout = COLLECTIVE_TIMEOUT
            self._group = dist.ProcessGroupGloo(self._store, rank, size, options)
        self.waited = 0.0  # seconds spent in sums so far (waiting for the other ranks included)

    def average(self, parameters: Iterable[torch.nn.Parameter]) -> None:
        """Average the ``.grad`` of ``parameters`` (the same list on every rank) over the ranks; a parameter
        without a gradient (e.g. the trunk during the learner's critic warm-up) is left out, on every rank alike."""
        parameters = list(parameters)
        grads = [p.grad for p in parameters if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        t0 = time.perf_counter()
        if self._group is not None:
            self._group.allreduce([flat]).wait()
        else:
            if self._shared is None:  # room for every parameter's gradient: later sums may hold more than this one
                self._shared = SharedSum(self._store, self.rank, self.size, sum(p.numel() for p in parameters),
                                         flat.dtype)
            self._shared.sum_(flat)
        self.waited += time.perf_counter() - t0
        flat /= self.size
        offset = 0
        for g in grads:
            g.copy_(flat[offset:offset + g.numel()].view_as(g))
            offset += g.numel()

    def close(self) -> None:
        if self._shared is not None:
            self._shared.close()
        self._group = self._store = self._shared = None


_PREFIX = "narrowpass-gradients-"


def _sweep_orphans(folder: str) -> None:
    """Remove the shared buffers in ``folder`` whose rank 0 (the process id in the name) is gone: one killed
    while it waited for the others to map its buffer, before it could unlink it."""
    for path in Path(folder).glob(f"{_PREFIX}*-*"):
        owner = path.name[len(_PREFIX):].split("-", 1)[0]
        if not owner.isdigit():
            continue
        try:
            os.kill(int(owner), 0)
        except ProcessLookupError:
            path.unlink(missing_ok=True)
        except PermissionError:  # another user's live process
            pass


def _reserved_file(nbytes: int) -> tuple[int, str]:
    """A new file of ``nbytes`` zero bytes (every counter starts at 0) with its space reserved, in
    ``/dev/shm`` or else the temporary folder: ``(descriptor, path)``. Reserving it up front turns a
    full ``/dev/shm`` (64 MB in a default Docker container) into this error, or the next folder, instead
    of a SIGBUS when a worker first writes its slot."""
    tried = []
    for folder in ("/dev/shm", tempfile.gettempdir()):
        if not os.access(folder, os.W_OK):
            continue
        _sweep_orphans(folder)
        fd, path = tempfile.mkstemp(prefix=f"{_PREFIX}{os.getpid()}-", dir=folder)
        try:
            if hasattr(os, "posix_fallocate"):
                os.posix_fallocate(fd, 0, nbytes)
            else:  # macOS: sparse, as the kernel allows
                os.ftruncate(fd, nbytes)
            return fd, path
        except OSError as exc:
            os.close(fd)
            os.unlink(path)
            tried.append(f"{folder} ({exc.strerror})")
    raise RuntimeError(f"gradient average: no room for the workers' shared buffer of {nbytes / 1e6:.1f} MB in "
                       f"{' or '.join(tried) or '/dev/shm or the temporary folder (not writable)'}")


class SharedSum:
    """The shared-memory transport of :class:`GradientAverage` (module docstring) for vectors of up to
    ``numel`` elements of ``dtype`` (each call's length the same on every rank), set up through ``store``
    (a ``torch.distributed`` store every rank reaches)."""

    def __init__(self, store: dist.Store, rank: int, size: int, numel: int, dtype: torch.dtype) -> None:
        self.rank, self.size, self.numel, self.dtype = rank, size, numel, dtype
        np_dtype = torch.empty((), dtype=dtype).numpy().dtype
        header = size * _LINE
        nbytes = header + 2 * size * numel * np_dtype.itemsize
        what = f"{numel}:{dtype}"
        if rank == 0:
            fd, path = _reserved_file(nbytes)
            try:
                self._map = mmap.mmap(fd, nbytes)
            finally:
                os.close(fd)
            store.set("shared/what", what)
            store.set("shared/path", path)
            try:
                store.wait([f"shared/mapped/{r}" for r in range(1, size)])
            finally:
                os.unlink(path)
        else:
            told_what, path = store.get("shared/what").decode(), store.get("shared/path").decode()
            if told_what != what:
                raise RuntimeError(f"gradient average: rank {rank} sums {what}, rank 0 {told_what} (one network on every rank)")
            fd = os.open(path, os.O_RDWR)
            try:
                self._map = mmap.mmap(fd, nbytes)
            finally:
                os.close(fd)
            store.set(f"shared/mapped/{rank}", "1")
        self._counters = np.ndarray((size,), dtype=np.int64, buffer=self._map, strides=(_LINE,))
        self._slots = np.ndarray((2, size, numel), dtype=np_dtype, buffer=self._map, offset=header)
        self._calls = 0

    def sum_(self, flat: torch.Tensor) -> None:
        """``flat`` (this rank's vector) replaced, in place, by the sum over the ranks."""
        if flat.numel() > self.numel or flat.dtype != self.dtype:
            raise RuntimeError(f"gradient average: {flat.numel()} elements of {flat.dtype}, more than the "
                               f"{self.numel} of {self.dtype} the shared buffer holds")
        self._calls += 1
        slots = self._slots[self._calls % 2, :, :flat.numel()]
        out = flat.numpy()
        slots[self.rank] = out
        self._counters[self.rank] = self._calls  # after the slot: x86-64 shows the two in this order
        t0 = time.perf_counter()
        while self._counters.min() < self._calls:
            waited = time.perf_counter() - t0
            if waited > COLLECTIVE_TIMEOUT.total_seconds():
                late = [r for r in range(self.size) if self._counters[r] < self._calls]
                raise RuntimeError(f"gradient average: waited {waited:.0f} s for rank(s) {late} in sum {self._calls}")
            if waited < _SPIN_S:
                _yield()
            else:
                time.sleep(1e-4)
        np.copyto(out, slots[0])
        for r in range(1, self.size):
            out += slots[r]

    def close(self) -> None:
        self._counters = self._slots = None  # the views first: a mapping with views cannot close
        self._map.close()
