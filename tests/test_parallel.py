"""The parallel layer's workers (``backend.actors``): each keeps its state between calls and answers
in worker order; a worker's error reaches the caller as itself, a killed worker is a WorkerError, and
in neither case does the caller wait for the others, which are stopped."""

from __future__ import annotations

import os
import signal
import socket
import time

import pytest

from narrowpass.core.errors import ConfigError, WorkerError
from narrowpass.core.parallel import LocalBackend, free_port, node_address


class Counter:
    """A worker for these tests (importable by the spawned processes: pytest puts tests/ on their path)."""

    def __init__(self, rank: int) -> None:
        self.rank, self.calls = rank, 0

    def add(self, x: int) -> int:
        self.calls += 1
        return 100 * self.rank + x + self.calls

    def pid(self) -> int:
        return os.getpid()

    def fail_or_sleep(self, rank: int) -> None:
        if self.rank == rank:
            raise ConfigError("x", "refused by worker")
        time.sleep(60)

    def die_or_sleep(self, rank: int) -> None:
        if self.rank == rank:
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(60)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("workers", [1, 2])
def test_workers_keep_their_state_and_answer_in_worker_order(workers):
    group = LocalBackend(workers).actors(Counter, [(0,), (1,)])
    try:
        assert group.size == 2
        assert group.call_all("add", [(1,), (2,)]) == [2, 103]
        assert group.call_all("add", [(1,), (1,)]) == [3, 103]
        pids = group.call_all("pid")
        with pytest.raises(ValueError, match="one argument tuple per worker"):
            group.call_all("add", [(1,)])
    finally:
        group.close()
    if workers == 1:  # in this process, as LocalBackend(1) runs its jobs
        assert pids == [os.getpid()] * 2
    else:
        assert len(set(pids)) == 2 and os.getpid() not in pids and not any(map(_alive, pids))


@pytest.mark.parametrize("method, raised, message", [
    ("fail_or_sleep", ConfigError, "x: refused by worker"),
    ("die_or_sleep", WorkerError, r"died before returning its result .*: worker 2 of 2 \(killed by signal 9\), in die_or_sleep"),
])
def test_a_failed_or_killed_worker_stops_the_group_without_waiting_for_the_others(method, raised, message):
    group = LocalBackend(2).actors(Counter, [(0,), (1,)])
    pids = group.call_all("pid")
    start = time.monotonic()
    with pytest.raises(raised, match=message) as info:
        group.call_all(method, [(1,), (1,)])
    assert time.monotonic() - start < 30, "waited for the worker that sleeps 60 s"
    assert not any(map(_alive, pids))
    if raised is ConfigError:  # the worker's traceback comes with it
        assert "in a worker process" in "\n".join(info.value.__notes__)
    with pytest.raises(WorkerError, match="the workers were stopped"):
        group.call_all("pid")
    group.close()


def test_a_worker_that_cannot_be_built_raises_its_error():
    with pytest.raises(TypeError, match="positional argument"):
        LocalBackend(2).actors(Counter, [(0,), (1, 2)])


def test_the_rendezvous_helpers():
    assert node_address() == "127.0.0.1"  # no Ray here: local processes share this machine
    port = free_port()
    with socket.socket() as s:  # free: it can be bound
        s.bind(("127.0.0.1", port))
