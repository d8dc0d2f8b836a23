"""Run independent jobs, or a group of long-lived workers, on local processes or a Ray cluster, behind one interface.

Jobs: ``backend.imap_unordered(fn, args)`` yields ``fn(arg)`` for every ``arg`` as the jobs finish.
``fn`` must be a module-level function and ``arg`` picklable (plain data).

Workers (actors): ``group = backend.actors(cls, init_args)`` builds one ``cls(*args)`` per entry of
``init_args``, each in a worker of its own, where it keeps its state between calls;
``group.call_all(method, args)`` calls ``method`` on every one of them at once (``args``: one tuple
of arguments per worker, or none) and returns their results in worker order; ``group.close()`` ends
them. An exception raised by a worker's method reaches the caller as itself, after the group is
stopped (the others may be waiting for it, e.g. in a collective). ``cls`` must be importable by
module and name, its arguments picklable.

* :class:`LocalBackend` (default): ``workers`` processes (``spawn`` start method, which is safe
  with threads and Numba); ``workers=1`` runs the jobs, and builds the actors, in this process.
* :class:`RayBackend`: Ray tasks and actors of one CPU each (Ray core only; install the ``ray``
  extra). With no ``address`` it starts a local Ray with ``num_cpus`` CPUs; with an address
  (``"auto"``, ``"HOST:PORT"`` of a cluster's head, or ``"ray://host:port"``) the same code runs on a
  cluster.

A worker that dies before returning its result (killed, out of memory, its node lost) raises
:class:`~narrowpass.core.errors.WorkerError` in the caller, after the other workers are stopped; the
results already yielded are the caller's to keep. Nothing waits for a dead worker: local processes
are watched through their exit sentinels, Ray actors through Ray's own failure detection.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import pickle
import signal
import socket
import sys
import threading
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from tqdm import tqdm

from narrowpass.core.errors import ConfigError, WorkerError, check_number, require
from narrowpass.core.options import option, positive_int

WORKER_DIED = "a worker process died before returning its result (killed, or out of memory)"
STOP_GRACE_S = 10.0
"""Seconds a closing worker has to end on its own before it is terminated."""
DEATH_GRACE_S = 5.0
"""After a worker's error, how long the others are watched for one that died: a peer's death makes the
survivors' collectives fail too (e.g. gloo's "connection reset by peer"), and the death, not its echo,
is what the caller must hear (a :class:`WorkerError`, which a caller may retry)."""


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C in a terminal signals the whole process group, and only the parent
    should react (it stops the workers), so that the user sees one message instead of a traceback each."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def node_address() -> str:
    """This worker's address as the other workers of its group reach it: its Ray node's IP inside a
    Ray worker (a cluster's machines), else ``127.0.0.1`` (local processes share this machine)."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        import ray.util

        return str(ray.util.get_node_ip_address())
    return "127.0.0.1"


def node_id() -> str:
    """Which node this worker runs on, equal for exactly the workers that share one machine's memory:
    its Ray node's id inside a Ray worker (two Ray nodes started on one machine count as two, as on a
    cluster), else this machine's host name and boot id (local processes)."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return "ray:" + str(ray.get_runtime_context().get_node_id())
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:  # not Linux: the host name alone
        boot = ""
    return f"host:{socket.gethostname()}:{boot}"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (the system's choice), e.g. for a group's rendezvous."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class ActorGroup(Protocol):
    """Workers built by ``backend.actors(cls, init_args)`` (module docstring)."""

    size: int

    def call_all(self, method: str, args: Sequence[tuple] | None = None) -> list[Any]:
        """``[getattr(worker, method)(*args[r]) for each worker r]``, run at once; ``args=None``: no arguments."""

    def close(self) -> None:
        """End the workers (their ``close()`` first, where they have one)."""


def _per_worker(size: int, args: Sequence[tuple] | None) -> list[tuple]:
    if args is None:
        return [()] * size
    if len(args) != size:
        raise ValueError(f"call_all needs one argument tuple per worker ({size}), got {len(args)}")
    return [tuple(a) for a in args]


def _portable(exc: BaseException) -> BaseException:
    """``exc`` with the worker's traceback as a note, or, where it does not pickle, a RuntimeError that names it."""
    note = "in a worker process:\n" + "".join(traceback.format_exception(exc)).rstrip()
    try:
        exc.add_note(note)
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        error = RuntimeError(f"{type(exc).__name__}: {exc}")
        error.add_note(note)
        return error


STARTED = "__started__"
"""The method name that asks an :class:`ActorHost` whether its worker was built."""


class ActorHost:
    """What runs in a worker: ``cls(*args)``, built where it lives; :meth:`call` runs one of its
    methods and returns ``(True, result)`` or ``(False, exception)``, so that an error of the worker
    reaches the caller as itself and only a dead host is a :class:`WorkerError`."""

    def __init__(self, cls: type, args: tuple) -> None:
        _ignore_sigint()
        self.actor: Any = None
        self.error: BaseException | None = None
        try:
            self.actor = cls(*args)
        except Exception as exc:
            self.error = _portable(exc)

    def call(self, method: str, args: tuple = ()) -> tuple[bool, Any]:
        if self.error is not None:
            return False, self.error
        if method == STARTED:
            return True, None
        try:
            return True, getattr(self.actor, method)(*args)
        except Exception as exc:
            return False, _portable(exc)

    def close(self) -> None:
        if self.actor is not None and hasattr(self.actor, "close"):
            self.actor.close()


def _actor_process(conn: mpc.Connection, payload: bytes) -> None:
    """A local worker process: an :class:`ActorHost` answering requests on ``conn`` until told to stop.
    Messages are pickled by hand (``send_bytes``): a tensor then travels as a copy, not as shared memory
    that a process which dies would take with it."""
    _ignore_sigint()
    cls, args = pickle.loads(payload)
    host = ActorHost(cls, args)
    while True:
        try:
            request = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):  # the parent went away
            return
        if request is None:
            host.close()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)  # done: tearing down the interpreter (torch, Numba) would take seconds, and keeps nothing
        reply = host.call(*request)
        try:
            data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # a result that does not pickle
            data = pickle.dumps((False, _portable(exc)))
        conn.send_bytes(data)


class InProcessActors:
    """The workers of ``LocalBackend(1).actors``: built in this process, called one after the other."""

    def __init__(self, cls: type, init_args: Sequence[tuple]) -> None:
        self._actors = [cls(*args) for args in init_args]
        self.size = len(self._actors)

    def call_all(self, method: str, args: Sequence[tuple] | None = None) -> list[Any]:
        return [getattr(actor, method)(*a) for actor, a in zip(self._actors, _per_worker(self.size, args), strict=True)]

    def close(self) -> None:
        for actor in self._actors:
            if hasattr(actor, "close"):
                actor.close()
        self._actors = []


class LocalActors:
    """One ``spawn`` process per worker (see the module docstring)."""

    def __init__(self, cls: type, init_args: Sequence[tuple]) -> None:
        context = mp.get_context("spawn")
        self.size = len(init_args)
        self._conns: list[mpc.Connection] = []
        self._processes: list[Any] = []
        try:
            for args in init_args:
                parent, child = context.Pipe()
                process = context.Process(target=_actor_process, args=(child, pickle.dumps((cls, tuple(args)))),
                                          daemon=True)  # never outlives this process
                process.start()
                child.close()
                self._conns.append(parent)
                self._processes.append(process)
            self.call_all(STARTED)
        except BaseException:
            self._stop()
            raise

    def call_all(self, method: str, args: Sequence[tuple] | None = None) -> list[Any]:
        if len(self._processes) != self.size:
            raise WorkerError(f"the workers were stopped; call_all({method!r}) needs a new group")
        try:
            for conn, a in zip(self._conns, _per_worker(self.size, args), strict=True):
                conn.send_bytes(pickle.dumps((method, a), protocol=pickle.HIGHEST_PROTOCOL))
            return self._gather(method)
        except BaseException:  # a dead worker, a worker's error, Ctrl-C: the others may wait for it, stop them
            self._stop()
            raise

    def _gather(self, method: str) -> list[Any]:
        replies: dict[int, Any] = {}
        while len(replies) < self.size:
            waiting = [i for i in range(self.size) if i not in replies]
            ready = set(mpc.wait([self._conns[i] for i in waiting] + [self._processes[i].sentinel for i in waiting]))
            for i in waiting:
                conn, process = self._conns[i], self._processes[i]
                if conn in ready or conn.poll():
                    try:
                        ok, value = pickle.loads(conn.recv_bytes())
                    except (EOFError, OSError):
                        raise self._died(i, method) from None
                    if not ok:
                        others = [self._processes[j].sentinel for j in waiting if j != i]
                        dead = set(mpc.wait(others, timeout=DEATH_GRACE_S)) if others else set()
                        for j in waiting:
                            if self._processes[j].sentinel in dead:
                                raise self._died(j, method) from value
                        raise value
                    replies[i] = value
                elif process.sentinel in ready:
                    raise self._died(i, method)
        return [replies[i] for i in range(self.size)]

    def _died(self, i: int, method: str) -> WorkerError:
        self._processes[i].join(1.0)
        code = self._processes[i].exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return WorkerError(f"{WORKER_DIED}: worker {i + 1} of {self.size} ({how}), in {method}")

    def _stop(self) -> None:
        """End every worker now."""
        for process in self._processes:
            if process.is_alive():
                process.terminate()
        for process in self._processes:
            process.join(STOP_GRACE_S)
            if process.is_alive():
                process.kill()
                process.join()
        for conn in self._conns:
            conn.close()
        self._processes, self._conns = [], []

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send_bytes(pickle.dumps(None))
            except OSError:
                pass
        for process in self._processes:
            process.join(STOP_GRACE_S)
        self._stop()


class RayActors:
    """One Ray actor of one CPU per worker (see the module docstring)."""

    def __init__(self, ray: Any, cls: type, init_args: Sequence[tuple]) -> None:
        self._ray = ray
        self.size = len(init_args)
        host = ray.remote(num_cpus=1, max_restarts=0)(ActorHost)
        self._actors = [host.remote(cls, tuple(args)) for args in init_args]
        self.call_all(STARTED)

    def call_all(self, method: str, args: Sequence[tuple] | None = None) -> list[Any]:
        ray = self._ray
        if len(self._actors) != self.size:
            raise WorkerError(f"the workers were stopped; call_all({method!r}) needs a new group")
        refs = [actor.call.remote(method, a) for actor, a in zip(self._actors, _per_worker(self.size, args), strict=True)]
        index = {ref: i for i, ref in enumerate(refs)}
        replies: dict[int, Any] = {}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    ok, value = self._reply(ref, index[ref], method)
                    if not ok:
                        finished, _ = ray.wait(pending, num_returns=len(pending), timeout=DEATH_GRACE_S) if pending else ([], [])
                        for other in finished:  # a dead peer, reported after this worker's echo of its death
                            self._reply(other, index[other], method, cause=value)
                        raise value
                    replies[index[ref]] = value
        except BaseException:
            self._stop()
            raise
        return [replies[i] for i in range(self.size)]

    def _reply(self, ref: Any, i: int, method: str, cause: BaseException | None = None) -> tuple[bool, Any]:
        """``(ok, value)`` of worker ``i``'s call, or the WorkerError of a worker that is gone."""
        try:
            return self._ray.get(ref)
        except self._ray.exceptions.RayError as exc:  # the actor, its process or its node is gone
            raise WorkerError(f"{WORKER_DIED}: worker {i + 1} of {self.size} ({type(exc).__name__}), in {method}") \
                from (cause or exc)

    def _stop(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor, no_restart=True)
        self._actors = []

    def close(self) -> None:
        if self._actors:
            try:
                self._ray.get([actor.close.remote() for actor in self._actors], timeout=STOP_GRACE_S)
            except self._ray.exceptions.RayError:
                pass
        self._stop()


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

    def actors(self, cls: type, init_args: Sequence[tuple]) -> InProcessActors | LocalActors:
        """One ``cls(*args)`` per entry of ``init_args``: in this process for ``workers=1``, else each in a process of its own."""
        return InProcessActors(cls, init_args) if self.workers == 1 else LocalActors(cls, init_args)

    def close(self) -> None:
        pass


class RayBackend:
    """Ray tasks and actors; see the module docstring."""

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

    def actors(self, cls: type, init_args: Sequence[tuple]) -> RayActors:
        """One ``cls(*args)`` per entry of ``init_args``, each a Ray actor of one CPU (on a cluster: wherever Ray places it)."""
        return RayActors(self._ray, cls, init_args)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False


@dataclass(frozen=True)
class ParallelConfig:
    """Where a command's independent jobs, or its workers, run: ``workers`` local processes, or Ray
    tasks and actors (:func:`make_backend`)."""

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


def stream_jobs(fn: Callable[[Any], Any], jobs: Sequence[Any], parallel: ParallelConfig, progress: bool, desc: str,
                unit: str = "query") -> Iterator[Any]:
    """``fn(job)`` for every job as it finishes, from ``parallel``'s workers (started for this call and
    stopped when the stream ends or its consumer stops listening); the bar counts finished jobs."""
    backend = make_backend(parallel.backend, parallel.workers, parallel.address)
    try:
        with tqdm(total=len(jobs), desc=desc, unit=unit, disable=not progress) as bar:
            for answer in backend.imap_unordered(fn, jobs):
                yield answer
                bar.update()
    finally:
        backend.close()
