"""Run independent jobs on local processes or a Ray cluster, behind one interface.

``backend.imap_unordered(fn, args)`` yields ``fn(arg)`` for every ``arg`` as the jobs finish.
``fn`` must be a module-level function and ``arg`` picklable (plain data).

* :class:`LocalBackend` (default): ``workers`` processes (``spawn`` start method, which is safe
  with threads and Numba); ``workers=1`` runs the jobs in this process, one after the other.
* :class:`RayBackend`: Ray tasks (Ray core only; install the ``ray`` extra). With no
  ``address`` it starts a local Ray with ``num_cpus`` CPUs; with ``address="auto"`` or
  ``"ray://host:port"`` the same code runs on a cluster.

A worker that dies before returning its result (killed, out of memory, its node lost) raises
:class:`~narrowpass.core.errors.WorkerError` in the caller, after the other workers are stopped; the
results already yielded are the caller's to keep.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Literal

from narrowpass.core.errors import ConfigError, WorkerError, check_number, require
from narrowpass.core.options import option, positive_int

WORKER_DIED = "a worker process died before returning its result (killed, or out of memory)"


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C in a terminal signals the whole process group, and only the parent
    should react (it stops the workers), so that the user sees one message instead of a traceback each."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LocalBackend:
    """Local worker processes."""

    def __init__(self, workers: int = 1) -> None:
        if not (isinstance(workers, int) and workers >= 1):
            raise ConfigError("workers", f"must be a positive integer, got {workers!r}")
        self.workers = workers

    def imap_unordered(self, fn: Callable[[Any], Any], args: Iterable[Any]) -> Iterator[Any]:
        args = list(args)
        if self.workers == 1:
            for a in args:
                yield fn(a)
            return
        with ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"), initializer=_ignore_sigint) as pool:
            pending = {pool.submit(fn, a) for a in args[: 2 * self.workers]}
            queue = args[2 * self.workers:]
            try:
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        if queue:
                            pending.add(pool.submit(fn, queue.pop(0)))
                        yield f.result()
            except BaseException as exc:  # Ctrl-C, or the caller stopped listening, or a job failed: stop the workers now
                for process in list((getattr(pool, "_processes", None) or {}).values()):
                    process.terminate()
                pool.shutdown(wait=True, cancel_futures=True)
                if isinstance(exc, BrokenProcessPool):
                    raise WorkerError(WORKER_DIED) from exc
                raise

    def close(self) -> None:
        pass


class RayBackend:
    """Ray tasks; see the module docstring."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        require("the Ray backend", "ray", "ray")  # MissingDependencyError naming the extra
        import ray

        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address is None:
                kwargs["num_cpus"] = num_cpus
            ray.init(address=address, **kwargs)
            self._started = True

    def imap_unordered(self, fn: Callable[[Any], Any], args: Iterable[Any]) -> Iterator[Any]:
        ray = self._ray
        remote = ray.remote(fn)
        pending = [remote.remote(a) for a in args]
        died = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    result = ray.get(ref)
                except died as exc:
                    for other in pending:
                        ray.cancel(other)
                    raise WorkerError(f"{WORKER_DIED}: {type(exc).__name__}") from exc
                yield result

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False


@dataclass(frozen=True)
class ParallelConfig:
    """Where a command's independent jobs run: ``workers`` local processes, or Ray tasks
    (:func:`make_backend`)."""

    workers: int = option(1, "parallel worker processes (with --backend ray: the local Ray's CPUs)", parse=positive_int)
    backend: Literal["local", "ray"] = option("local", "local processes or Ray tasks (needs the ray extra)")
    address: str | None = option(None, "Ray cluster address (none: start a local Ray)")

    def __post_init__(self) -> None:
        check_number("workers", self.workers, positive=True, integer=True)
        if self.backend not in ("local", "ray"):
            raise ConfigError("backend", f"must be 'local' or 'ray', got {self.backend!r}")
        if self.address is not None and self.backend != "ray":
            raise ConfigError("address", "is a Ray cluster's: it needs backend='ray'")


def make_backend(name: str = "local", workers: int = 1, address: str | None = None) -> LocalBackend | RayBackend:
    """``"local"`` (processes) or ``"ray"``."""
    if name == "local":
        return LocalBackend(workers)
    if name == "ray":
        return RayBackend(address=address, num_cpus=workers if address is None else None)
    raise ConfigError("backend", f"must be 'local' or 'ray', got {name!r}")
