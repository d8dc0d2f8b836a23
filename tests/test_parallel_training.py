"""PPO on several workers (rl/fast_ppo.py, "Workers"; docs/scale.md): the averaged gradient is the mean
of the workers' (exactly), the replicas stay equal, a run is reproducible with its worker count,
a killed worker costs its update and nothing else, Ctrl-C writes a checkpoint that resumes
exactly (and only with the same worker count), and the same command on a two-node Ray cluster
gives the same parameters as on local processes."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from narrowpass.cli import main  # noqa: E402
from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.core.parallel import LocalActors, LocalBackend, free_port, node_address  # noqa: E402
from narrowpass.rl.config import FastPPOConfig  # noqa: E402
from narrowpass.rl.data_parallel import GradientAverage  # noqa: E402
from narrowpass.rl.fast_ppo import KILL_WORKER_ONCE, PPOWorker, check_workers  # noqa: E402
from narrowpass.rl.masked_policy import load_masked_policy  # noqa: E402

TRAIN = ["train", "--reward", "hand", "--timesteps", "768", "--worlds", "2", "--workers", "2"]
"""Three updates of 64 steps of 4 robot slots, two per worker."""


def _parameters(folder: Path) -> dict:
    return load_masked_policy(folder / "policy.pt")[0].state_dict()


def _assert_same_parameters(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k, v in a.items():
        assert torch.equal(v, b[k]), k


def _curve(folder: Path) -> list[dict]:
    return json.loads((folder / "curve.json").read_text())


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """``TRAIN`` on two local worker processes, uninterrupted."""
    out = tmp_path_factory.mktemp("two_workers") / "run"
    assert main([*TRAIN, "--out", str(out)]) == 0
    return out


class GradientWorker:
    """A worker with a small network, for the gradient average (importable by the spawned processes)."""

    def __init__(self, rank: int, size: int) -> None:
        self.rank, self.size = rank, size

    def rendezvous(self) -> tuple[str, int]:
        return node_address(), free_port()

    def connect(self, host: str, port: int, transport: str = "auto") -> str:
        self.gradients = GradientAverage(host, port, self.rank, self.size, node_address(), transport)
        return self.gradients.transport

    def gradient(self, average: bool, calls: int = 1) -> list:
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
        x = torch.randn(5, 3, generator=torch.Generator().manual_seed(self.rank + 1))  # each worker's own data
        out = []
        for call in range(calls):  # call k's loss scaled by k + 1: each call its own numbers
            net.zero_grad()
            net(x).pow(2).sum().mul(call + 1).backward()
            if average:
                self.gradients.average(net.parameters())
            out.append([p.grad.clone() for p in net.parameters()])
        return out

    def warmup_then_all(self) -> list:
        """The learner's critic warm-up: a sum of the last layer's gradient alone, then of every layer's."""
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
        x = torch.randn(5, 3, generator=torch.Generator().manual_seed(self.rank + 1))
        out = []
        for warmup in (True, False):
            net.zero_grad(set_to_none=True)
            y = net[2](net[1](net[0](x)).detach()) if warmup else net(x)
            y.pow(2).sum().backward()
            own = [None if p.grad is None else p.grad.clone() for p in net.parameters()]
            self.gradients.average(net.parameters())
            out.append((own, [None if p.grad is None else p.grad.clone() for p in net.parameters()]))
        return out

    def close(self) -> None:
        self.gradients.close()


def _shared_buffers() -> set[str]:
    folder = Path("/dev/shm") if os.access("/dev/shm", os.W_OK) else Path(tempfile.gettempdir())
    return {p.name for p in folder.glob("narrowpass-gradients-*")}


@pytest.mark.parametrize(("size", "transport"), [(3, "auto"), (2, "gloo")])
def test_the_averaged_gradient_is_exactly_the_mean_of_the_workers_gradients(size, transport):
    """Local processes on one machine sum in shared memory (x86-64), in rank order, over calls that reuse
    the two alternating buffers; gloo gives the same answer; no shared buffer outlives the setup."""
    before = _shared_buffers()
    group = LocalBackend(size).actors(GradientWorker, [(r, size) for r in range(size)])
    try:
        host, port = group.call_all("rendezvous")[0]
        used = group.call_all("connect", [(host, port, transport)] * size)
        own = group.call_all("gradient", [(False, 3)] * size)
        averaged = group.call_all("gradient", [(True, 3)] * size)
        assert _shared_buffers() == before  # unlinked as soon as every rank mapped it
        group.call_all("close")
    finally:
        group.close()
    shared = transport == "auto" and platform.machine().lower() in ("x86_64", "amd64")
    assert used == ["shared memory" if shared else "gloo"] * size
    assert not torch.equal(own[0][0][0], own[1][0][0])
    for call in range(3):
        for k in range(len(own[0][call])):
            total = own[0][call][k]
            for r in range(1, size):
                total = total + own[r][call][k]
            for r in range(size):
                assert torch.equal(averaged[r][call][k], total / size), (call, k, r)


def test_the_replicas_of_two_workers_stay_equal_and_each_holds_its_share_of_the_worlds():
    config = FastPPOConfig(num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=2, max_steps=30)
    group = LocalBackend(2).actors(PPOWorker, [(config, r, 2, None, 1) for r in range(2)])
    try:
        host, port = group.call_all("rendezvous")[0]
        group.call_all("connect", [(host, port)] * 2)
        for steps in (0, 64):
            results = group.call_all("update", [(steps,)] * 2)
        states = group.call_all("state")
    finally:
        group.close()
    assert len(results[0]["stats"]) == 2 * 2  # two epochs of two minibatches of 16 samples per worker
    _assert_same_parameters(states[0]["policy"], states[1]["policy"])
    adam = [s["optimizer"]["state"] for s in states]
    for k in adam[0]:
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(adam[0][k][name], adam[1][k][name])
    assert not torch.equal(states[0]["generator"], states[1]["generator"])  # each its own random stream
    assert [int(s["env"]["first_world"]) for s in states] == [0, 1]
    with pytest.raises(ConfigError, match="workers: 2 workers share num_worlds=3 evenly only if they divide it"):
        check_workers(FastPPOConfig(num_worlds=3), 2)
    with pytest.raises(ConfigError, match="minibatch_size=511"):
        check_workers(FastPPOConfig(minibatch_size=511), 2)
    with pytest.raises(ConfigError, match="reward='gail' learns its discriminator .* with one worker"):
        check_workers(FastPPOConfig(reward="gail", demos="demos.h5"), 2)


@pytest.mark.slow
def test_a_killed_worker_costs_its_update_and_nothing_else(reference_run, tmp_path, monkeypatch, capsys):
    """Worker 2 of 2 kills itself (SIGKILL) in the second update: the driver restarts both from the
    state after the first, and the run ends with the parameters and curve of the uninterrupted one."""
    marker = tmp_path / "killed"
    monkeypatch.setenv(KILL_WORKER_ONCE, f"1:256:{marker}")
    out = tmp_path / "run"
    assert main([*TRAIN, "--out", str(out)]) == 0
    assert marker.exists()
    assert "killed by signal 9), in update; restarting the 2 workers from the state at 256 agent steps" in \
        capsys.readouterr().err
    _assert_same_parameters(_parameters(reference_run), _parameters(out))
    rows = [r for r in _curve(out) if "update_steps" in r]
    assert [r.get("worker_restarts", 0) for r in rows] == [0, 1, 0] and {r["workers"] for r in rows} == {2}
    assert [r for r in _curve(out) if "success" in r] == [r for r in _curve(reference_run) if "success" in r]
    assert load_masked_policy(out / "policy.pt")[1]["workers"] == 2


@pytest.mark.slow
def test_ctrl_c_with_two_workers_writes_a_checkpoint_that_resumes_exactly_with_two(reference_run, tmp_path,
                                                                                   monkeypatch, capsys):
    out = tmp_path / "run"
    args = [*TRAIN, "--out", str(out)]
    original, updates = LocalActors.call_all, []

    def call_all(self, method, args=None):
        if method == "update":
            updates.append(1)
            if len(updates) == 2:
                signal.raise_signal(signal.SIGINT)  # in the driver, while the workers run the second update
        return original(self, method, args)

    with monkeypatch.context() as m:
        m.setattr(LocalActors, "call_all", call_all)
        assert main(args) == 130
    assert "interrupted: stopped at 512 of 768 agent steps" in capsys.readouterr().err
    assert mp.active_children() == []  # the workers were stopped
    state = torch.load(out / "state.pt", weights_only=True)
    assert state["workers"] == 2 and [int(s["env"]["first_world"]) for s in state["shares"]] == [0, 1]
    one = [a if a != "2" or args[i - 1] != "--workers" else "1" for i, a in enumerate(args)]
    assert main(one) == 1
    err = capsys.readouterr().err
    assert err.startswith("narrowpass train: error: --workers: ") and "was trained with 2 worker(s), not 1" in err
    assert main(args) == 0
    _assert_same_parameters(_parameters(reference_run), _parameters(out))


def test_the_train_command_refuses_workers_where_they_do_not_apply(tmp_path, capsys):
    for extra, message in ((["--algo", "bc", "--demos", "d.h5", "--workers", "2"], "--workers is an option of --algo ppo"),
                           (["--reward", "hand", "--address", "10.0.0.1:6379"], "--address: is a Ray cluster's"),
                           (["--reward", "hand", "--workers", "3"], "--workers: 3 workers share num_worlds=32")):
        assert main(["train", *extra, "--out", str(tmp_path / "x")]) == 1
        assert message in capsys.readouterr().err


def _ray_processes(temp_dir: str) -> list[int]:
    """The processes whose command line names ``temp_dir`` (this test's Ray nodes and their workers)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if temp_dir.encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


@pytest.mark.slow
def test_the_same_command_on_a_two_node_ray_cluster_gives_the_same_parameters(reference_run, tmp_path):
    """Two Ray nodes of one CPU each on this machine (``ray start --head``, ``ray start --address``), a
    run through ``--backend ray --address`` in which a worker is killed once, and the parameters of
    the local run. The nodes are this test's: stopped by their process ids (``ray stop`` would stop
    every Ray on the machine)."""
    pytest.importorskip("ray")
    ray_cli = str(Path(sys.executable).with_name("ray"))
    temp_dir = tempfile.mkdtemp(prefix="np-ray-")  # short: Ray's socket paths must fit 107 bytes
    port = free_port()
    env = {**os.environ, KILL_WORKER_ONCE: f"1:256:{tmp_path / 'killed'}"}  # the nodes' workers inherit it
    common = ["--num-cpus=1", "--object-store-memory=100000000", f"--temp-dir={temp_dir}", "--block"]
    nodes: list[subprocess.Popen] = []
    try:
        for role, first in (("head", ["--head", f"--port={port}", "--include-dashboard=false"]),
                            ("node", [f"--address=127.0.0.1:{port}"])):
            log = tmp_path / f"{role}.log"
            with log.open("w") as f:
                nodes.append(subprocess.Popen([ray_cli, "start", *first, *common], stdout=f, stderr=subprocess.STDOUT,
                                              env=env))
            deadline = time.monotonic() + 60
            while "Ray runtime started" not in log.read_text():
                assert nodes[-1].poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.2)
        out = tmp_path / "run"
        assert main([*TRAIN, "--backend", "ray", "--address", f"127.0.0.1:{port}", "--out", str(out)]) == 0
        assert (tmp_path / "killed").exists()
        rows = [r for r in _curve(out) if "update_steps" in r]
        assert [r.get("worker_restarts", 0) for r in rows] == [0, 1, 0]
        _assert_same_parameters(_parameters(reference_run), _parameters(out))
    finally:
        for node in reversed(nodes):  # the joining node first, then the head
            node.terminate()
            try:
                node.wait(60)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait()
        stray = _ray_processes(temp_dir)
        for pid in stray:
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp_dir, ignore_errors=True)
    assert stray == [], "processes of the test's Ray nodes outlived them"


@pytest.mark.parametrize("transport", ["auto", "gloo"])
def test_a_sum_of_fewer_gradients_then_of_all_as_in_the_critic_warm_up(transport):
    """During the learner's critic warm-up only the critic has gradients; afterwards every layer: the sums
    before and after are each the mean of the workers' gradients, on either transport."""
    group = LocalBackend(2).actors(GradientWorker, [(r, 2) for r in range(2)])
    try:
        host, port = group.call_all("rendezvous")[0]
        group.call_all("connect", [(host, port, transport)] * 2)
        results = group.call_all("warmup_then_all")
        group.call_all("close")
    finally:
        group.close()
    for phase in range(2):
        (own0, avg0), (own1, avg1) = results[0][phase], results[1][phase]
        assert [g is None for g in own0] == [g is None for g in avg0] == [phase == 0] * 2 + [False] * 2
        for g0, g1, a0, a1 in zip(own0, own1, avg0, avg1, strict=True):
            if g0 is not None:
                assert torch.equal(a0, a1) and torch.equal(a0, (g0 + g1) / 2)


@pytest.mark.skipif(not sys.platform.startswith("linux") or not os.access("/dev/shm", os.W_OK),
                    reason="reads the descriptor's path in /proc and needs /dev/shm")
def test_a_full_dev_shm_falls_back_to_the_temporary_folder_and_then_says_so(monkeypatch, tmp_path):
    """The shared buffer's space is reserved up front: a full ``/dev/shm`` (a small Docker container's) moves
    it to the temporary folder, and no room anywhere is one readable error, not a SIGBUS in a worker."""
    import errno

    from narrowpass.rl import data_parallel

    real = os.posix_fallocate
    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))

    def full_shm(fd: int, offset: int, length: int) -> None:
        if os.readlink(f"/proc/self/fd/{fd}").startswith("/dev/shm/"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd, offset, length)

    monkeypatch.setattr(os, "posix_fallocate", full_shm)
    fd, path = data_parallel._reserved_file(4096)
    os.close(fd)
    assert Path(path).parent == tmp_path and Path(path).stat().st_size == 4096
    os.unlink(path)

    def full(fd: int, offset: int, length: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(RuntimeError, match=r"no room for the workers' shared buffer of 0\.0 MB in .*No space left"):
        data_parallel._reserved_file(4096)
    assert not list(tmp_path.glob("narrowpass-gradients-*"))


@pytest.mark.slow
def test_two_workers_train_through_the_end_of_the_critic_warm_up(tmp_path):
    """The shipped recipe warms the critic up first (``--critic-warmup``): the workers' sums go from the
    critic's gradient alone to every layer's, mid-run, and the run ends with equal replicas' policy."""
    out = tmp_path / "run"
    assert main([*TRAIN, "--critic-warmup", "256", "--out", str(out)]) == 0
    rows = [r for r in _curve(out) if "update_steps" in r]
    assert [r["update_steps"] for r in rows] == [256, 512, 768] and {r["workers"] for r in rows} == {2}
    assert load_masked_policy(out / "policy.pt")[1]["workers"] == 2


def test_a_buffer_left_by_a_killed_rank_0_is_removed_by_the_next_setup(tmp_path):
    """Rank 0 unlinks its buffer once every rank mapped it; one killed before that leaves a file named by its
    process id, which the next setup in that folder removes (a live owner's file stays)."""
    from narrowpass.rl import data_parallel

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    orphan = tmp_path / f"narrowpass-gradients-{gone.pid}-abc"
    alive = tmp_path / f"narrowpass-gradients-{os.getpid()}-def"
    orphan.write_bytes(b"x")
    alive.write_bytes(b"x")
    data_parallel._sweep_orphans(str(tmp_path))
    assert not orphan.exists() and alive.exists()
