"""Demonstrations: known-cost expert, conversion and replay, dataset format, resumable generation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.demos import DatasetError, GenerationSpec, generate, load_dataset
from narrowpass.experts.convert import DemonstrationError, path_to_steps, replay
from narrowpass.experts.cost import ExpertCost
from narrowpass.experts.expert import ExpertConfig, boltzmann_probabilities
from narrowpass.maps import narrow_passage
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig

FAST_EXPERT = ExpertConfig(candidates=2, time_budget=1.0, smoothing_rounds=5).to_dict()
GRID = narrow_passage()
MODEL = CollisionModel(GRID, 0.4)


def small_spec(n: int = 4, chunk: int = 2, **kw) -> GenerationSpec:
    return GenerationSpec(n=n, chunk_size=chunk, seed=7, expert=FAST_EXPERT, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    generate(small_spec(), out, progress=False)
    return out


def assert_same_dataset(a, b):
    assert len(a) == len(b) and a.skipped == b.skipped
    for x, y in zip(a.episodes, b.episodes):
        assert x.problem_index == y.problem_index
        np.testing.assert_array_equal(x.positions, y.positions)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.candidate_costs, y.candidate_costs)
        assert x.cost == y.cost and x.chosen == y.chosen


def test_replay_reproduces_positions_exactly(reference):
    ds = load_dataset(reference)
    assert len(ds) == 4
    for ep in ds.episodes:
        np.testing.assert_array_equal(replay(ds.grid, ds.sim_config, ep.starts, ep.goals, ep.actions), ep.positions)
        assert np.abs(ep.actions).max() <= 0.95 * ds.sim_config.vmax + 1e-9  # strictly inside the limit
        assert np.linalg.norm(ep.positions[-1] - ep.goals, axis=1).max() <= ds.sim_config.goal_tolerance
        assert MODEL.path_valid(ep.positions.reshape(-1, 4))
        assert ep.cost == pytest.approx(ExpertCost().trajectory_cost(MODEL, ep.positions.reshape(-1, 4)))


def test_dataset_round_trip_and_metadata(reference, tmp_path):
    ds = load_dataset(reference)
    assert ds.grid == GRID and ds.grid.fingerprint() == GRID.fingerprint()
    assert ds.expert == FAST_EXPERT and ds.scenario == "swap" and ds.seed == 7
    assert not ds.sim_config.absorbing_goal
    again = tmp_path / "again.h5"
    ds.save(again)
    assert_same_dataset(ds, load_dataset(again))


def test_stored_observations_equal_re_rendered(reference, tmp_path):
    ds = load_dataset(reference)
    ds.episodes = ds.episodes[:1]
    p = tmp_path / "obs.h5"
    ds.save(p, store_observations=True)
    stored = load_dataset(p)
    assert stored.episodes[0].observations is not None
    np.testing.assert_array_equal(stored.observations(0), ds.observations(0))
    assert stored.observations(0).shape == (len(ds.episodes[0].positions), 2, 4, 100, 100)
    assert p.stat().st_size > reference.stat().st_size / 4  # observations take room; positions do not


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """``src`` edited by ``edit`` into ``dst``, with the attributes' checksum restamped (a consistently
    written but wrong file, not a corrupted one)."""
    import h5py

    from narrowpass.demos.dataset import _attrs_digest

    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "r+") as f:
        edit(f)
        f.attrs["attrs_sha256"] = _attrs_digest(f, f["map"])
    return dst


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda f: f.attrs.__setitem__("format", "other"), "not a narrowpass demonstration dataset"),
        (lambda f: f.attrs.__setitem__("version", 99), "version 99"),
        (lambda f: f.attrs.__delitem__("sim_config"), "root attribute"),
        (lambda f: f["episodes"].__delitem__("actions"), "missing dataset 'episodes/actions'"),
        (lambda f: (f["episodes"].__delitem__("goals"), f["episodes"].create_dataset("goals", data=np.zeros((1, 2, 2)),
                                                                                  fletcher32=True)),
         "'episodes/goals' has 1 rows"),
        (lambda f: f["episodes/positions"].__setitem__((0, 0, 0), np.nan), "NaN"),
        (lambda f: f["map/occupied"].__setitem__((0, 0), 1), "fingerprint"),
        (lambda f: f["episodes/state_offsets"].__setitem__(1, 0), "increase"),
    ],
)
def test_inconsistent_files_are_named_errors(reference, tmp_path, edit, words):
    bad = _rewrite(reference, tmp_path / "bad.h5", edit)
    with pytest.raises(DatasetError, match=words) as info:
        load_dataset(bad)
    assert "bad.h5" in str(info.value)


def test_truncated_and_garbage_files(reference, tmp_path):
    data = reference.read_bytes()
    for name, content in (("cut.h5", data[: len(data) // 2]), ("junk.h5", b"\x00garbage" * 100), ("empty.h5", b"")):
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(DatasetError, match=name):
            load_dataset(p)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope.h5")


def test_colliding_or_short_paths_are_rejected_with_the_reason():
    cfg = SimConfig()
    through_wall = np.array([[1.0, 1.0, 1.0, 5.0], [9.0, 1.0, 1.0, 5.0]])
    from narrowpass.planning import time_parameterize

    with pytest.raises(DemonstrationError, match="blocked by a collision \\(obstacle for robot 0"):
        path_to_steps(time_parameterize(through_wall, cfg.step_length), np.array([[9.0, 1.0], [1.0, 5.0]]), GRID, cfg)
    short = np.array([[1.0, 1.0, 1.0, 5.0], [1.5, 1.0, 1.0, 5.0]])
    with pytest.raises(DemonstrationError, match="from the goals"):
        path_to_steps(time_parameterize(short, cfg.step_length), np.array([[2.0, 1.0], [1.0, 5.0]]), GRID, cfg)


def test_expert_cost_terms():
    cost = ExpertCost(w_clearance=10.0, clearance_margin=0.2, w_proximity=4.0, proximity_radius=1.0)
    traj = np.array([[1.0, 1.0, 1.0, 5.0], [1.1, 1.0, 1.0, 5.0]])  # far from everything: length only
    assert cost.trajectory_cost(MODEL, traj) == pytest.approx(0.1)
    near = np.array([[2.2, 1.0, 1.0, 5.0], [2.25, 1.0, 1.0, 5.0]])  # edge 0.07 m from the wall (x = 2.52)
    clear = MODEL.clearance(np.array([[2.25, 1.0]]))[0] - 0.2
    assert clear == pytest.approx(0.07, abs=0.031)  # clearance is within a fraction of a cell
    assert cost.trajectory_cost(MODEL, near) == pytest.approx(0.05 + 10.0 * (0.2 - clear) ** 2)
    close = np.array([[1.0, 1.0, 1.6, 1.0], [1.0, 1.0, 1.6, 1.0]])  # robots 0.6 apart
    per_robot = cost.per_robot_step_costs(MODEL, close)
    np.testing.assert_allclose(per_robot, [[0.5 * 4.0 * 0.4**2, 0.5 * 4.0 * 0.4**2]])


def test_boltzmann_probabilities_and_sampling():
    p = boltzmann_probabilities(np.array([1.0, 2.0, np.inf, 3.0]), beta=1.0)
    expected = np.exp([-1.0, -2.0, -3.0]) / np.exp([-1.0, -2.0, -3.0]).sum()
    np.testing.assert_allclose(p[[0, 1, 3]], expected)
    assert p[2] == 0.0
    draws = np.random.default_rng(0).choice(4, size=40_000, p=p)
    freq = np.bincount(draws, minlength=4) / len(draws)
    np.testing.assert_allclose(freq, p, atol=0.01)
    np.testing.assert_allclose(boltzmann_probabilities(np.array([1000.0, 1001.0]), 50.0), [1.0, np.exp(-50.0)], rtol=1e-9,
                               atol=1e-20)


def test_best_mode_takes_the_cheapest_candidate(tmp_path):
    spec = small_spec(n=1, chunk=1)
    spec = replace(spec, expert={**FAST_EXPERT, "mode": "best", "candidates": 3})
    ds = generate(spec, tmp_path / "best.h5", progress=False)
    ep = ds.episodes[0]
    assert ep.chosen == int(np.argmin(ep.candidate_costs)) and len(ep.candidate_costs) == 3


def test_existing_output_and_changed_arguments_are_refused(reference, tmp_path):
    with pytest.raises(ConfigError, match="exists"):
        generate(small_spec(), reference, progress=False)
    out = tmp_path / "d.h5"
    parts = out.with_name(out.name + ".parts")
    parts.mkdir()
    (parts / "manifest.json").write_text(small_spec(n=5).to_json())
    (parts / "chunk_000000.h5").write_bytes(b"a chunk of that run")
    with pytest.raises(ConfigError, match="^n:"):
        generate(small_spec(), out, progress=False)


def test_a_parts_folder_in_which_no_chunk_was_finished_is_taken_over(tmp_path):
    out = tmp_path / "d.h5"
    parts = out.with_name(out.name + ".parts")
    parts.mkdir()
    (parts / "manifest.json").write_text(small_spec(n=5).to_json())  # another spec, but nothing of it to lose
    spec = replace(small_spec(n=2, chunk=1), expert={**FAST_EXPERT, "candidates": 1, "time_budget": 0.2})
    ds = generate(spec, out, progress=False)
    assert len(ds.episodes) + len(ds.skipped) == 2 and out.exists() and not parts.exists()


def test_spec_validation():
    with pytest.raises(ConfigError, match="chunk_size"):
        GenerationSpec(chunk_size=0)
    with pytest.raises(ConfigError, match="planner"):
        GenerationSpec(expert={**FAST_EXPERT, "planner": "teleport"})
    with pytest.raises(ConfigError, match="beta"):
        ExpertConfig(beta=-1.0)


_RUN = textwrap.dedent("""
    import sys
    from narrowpass.demos import GenerationSpec, generate
    spec = GenerationSpec(**__import__("json").loads(sys.argv[1]))
    generate(spec, sys.argv[2], workers=int(sys.argv[3]), progress=False)
""")


@pytest.mark.slow
def test_resume_after_a_worker_is_killed(reference, tmp_path):
    spec = small_spec(n=8, chunk=1)
    out = tmp_path / "resumed.h5"
    parts = out.with_name(out.name + ".parts")
    proc = subprocess.Popen([sys.executable, "-c", _RUN, json.dumps(json.loads(spec.to_json())), str(out), "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not list(parts.glob("chunk_*.h5")):
        time.sleep(0.1)
    assert list(parts.glob("chunk_*.h5")), "no chunk was written"
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    workers = [int(c) for c in children]
    assert workers, "no worker processes found"
    for w in workers:  # kill the workers mid-run: the pool breaks and the run fails
        try:
            os.kill(w, signal.SIGKILL)
        except ProcessLookupError:
            pass
    _, err = proc.communicate(timeout=120)  # the broken pool must end the run, not hang it
    if proc.returncode == 0:
        pytest.skip("the run finished before its workers could be killed")
    assert not out.exists(), err.decode()[-2000:]
    kept = len(list(parts.glob("chunk_*.h5")))
    assert 1 <= kept < 8, (kept, err.decode()[-2000:])
    resumed = generate(spec, out, progress=False)  # continues where it stopped
    assert not parts.exists()
    assert [e.problem_index for e in resumed.episodes] == list(range(8))
    ref = load_dataset(reference)  # problems 0-3 of the same seed, in chunks of 2, never interrupted
    resumed.episodes = resumed.episodes[:4]
    assert_same_dataset(resumed, ref)  # chunking and interruption do not change the data
    on_disk = load_dataset(out)
    on_disk.episodes = on_disk.episodes[:4]
    assert_same_dataset(on_disk, ref)


@pytest.mark.slow
def test_ray_backend_gives_the_same_dataset(reference, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray.h5"
    ds = generate(small_spec(), out, backend="ray", workers=2, progress=False)
    assert_same_dataset(ds, load_dataset(reference))


def test_cli_demos(tmp_path, capsys):
    from narrowpass.cli import main

    out = tmp_path / "cli.h5"
    assert main(["demos", "--n", "2", "--chunk", "1", "--candidates", "2", "--time", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 demonstrations" in text and "KiB per demonstration" in text
    assert len(load_dataset(out)) == 2


def _flipped(src: Path, dst: Path, offset: int, count: int = 1) -> Path:
    data = bytearray(src.read_bytes())
    for k in range(offset, offset + count):
        data[k] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def test_one_flipped_byte_in_the_positions_is_refused_with_the_file_name(reference, tmp_path):
    import h5py

    with h5py.File(reference) as f:
        positions = f["episodes/positions"]
        assert positions.fletcher32  # every dataset carries HDF5's checksum
        assert all(d.fletcher32 for d in (f["map/occupied"], *f["episodes"].values()))
        chunk = positions.id.get_chunk_info(0)
    bad = _flipped(reference, tmp_path / "flipped.h5", chunk.byte_offset + chunk.size // 2)
    with pytest.raises(DatasetError, match=r"flipped\.h5: 'episodes/positions' is corrupted \(checksum mismatch\)"):
        load_dataset(bad)


def test_fifty_flipped_bytes_anywhere_are_a_dataset_error_or_harmless(reference, tmp_path):
    size = reference.stat().st_size
    ref = load_dataset(reference)
    refused = 0
    for offset in range(0, size - 50, max(1, size // 40)):
        bad = _flipped(reference, tmp_path / f"flip{offset}.h5", offset, 50)
        try:
            got = load_dataset(bad)
        except DatasetError as exc:  # never OSError, KeyError, RuntimeError...
            assert f"flip{offset}.h5" in str(exc)
            refused += 1
        else:  # the bytes were unused space: the data read is exactly the data written
            assert_same_dataset(got, ref)
            assert got.expert == ref.expert and got.sim_config == ref.sim_config
    assert refused >= 20


def test_corrupted_attributes_and_folders_are_refused(reference, tmp_path):
    import h5py

    bad = tmp_path / "attrs.h5"
    bad.write_bytes(reference.read_bytes())
    with h5py.File(bad, "r+") as f:  # a changed expert, the checksum left as written
        f.attrs["expert"] = f.attrs["expert"].replace('"beta": 2.0', '"beta": 7.0')
    with pytest.raises(DatasetError, match="attrs.h5: its attributes do not match their checksum"):
        load_dataset(bad)
    with pytest.raises(DatasetError, match="is a folder"):
        load_dataset(tmp_path)


def test_version_1_files_without_checksums_load_with_a_warning(reference, tmp_path):
    from narrowpass.demos.dataset import DatasetWarning

    old = _rewrite(reference, tmp_path / "v1.h5", lambda f: f.attrs.__setitem__("version", 1))
    with pytest.warns(DatasetWarning, match=r"v1\.h5: dataset version 1 has no checksums.*\.save\("):
        ds = load_dataset(old)
    assert_same_dataset(ds, load_dataset(reference))


def test_a_bad_map_or_backend_is_refused_before_the_parts_folder_is_written(tmp_path):
    from narrowpass.core.errors import MapFormatError

    out = tmp_path / "d.h5"
    with pytest.raises(MapFormatError, match="is a folder, not a map file"):
        generate(replace(small_spec(), map=str(tmp_path)), out, progress=False)
    with pytest.raises(ConfigError, match="workers"):
        generate(small_spec(), out, workers=0, progress=False)
    assert list(tmp_path.iterdir()) == []  # a corrected rerun is not refused as "an interrupted run used ..."


_SLEEPERS = textwrap.dedent("""
    import sys, time
    from narrowpass.core.parallel import LocalBackend
    try:
        for _ in LocalBackend(2).imap_unordered(time.sleep, [60] * 4):
            pass
    except KeyboardInterrupt:
        print("stopped", flush=True)
        sys.exit(130)
""")


def test_ctrl_c_stops_local_workers_at_once_and_quietly():
    """A terminal's Ctrl-C signals the whole process group: the workers ignore it, the parent stops them."""
    # The child starts with SIGINT's default disposition whatever the test runner's is: a Python started
    # with SIGINT ignored (inherited across exec) keeps ignoring it and would never stop.
    proc = subprocess.Popen([sys.executable, "-c", _SLEEPERS], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # noqa: PLW1509
    def ignoring_sigint() -> int:
        """Children of the parent that ignore SIGINT (the SigIgn mask in /proc): the 2 workers once their
        initializer has run, and multiprocessing's resource tracker."""
        count = 0
        for pid in subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split():
            try:
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                continue
            mask = next((int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigIgn:")), 0)
            count += bool(mask & (1 << (signal.SIGINT - 1)))
        return count

    # A fixed wait was not enough on a cold clone, where the workers' start-up took longer: wait for
    # the workers' initializer itself.
    deadline = time.time() + 60
    while time.time() < deadline and ignoring_sigint() < 3:
        time.sleep(0.1)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)
    t0 = time.time()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and out == "stopped\n", err
    assert time.time() - t0 < 10  # not after the 60 s jobs
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err


def test_an_error_in_a_worker_process_reaches_the_parent_as_itself(tmp_path):
    from narrowpass.core.parallel import LocalBackend

    with pytest.raises(DatasetError, match="nope.h5: file does not exist") as info:
        list(LocalBackend(2).imap_unordered(load_dataset, [tmp_path / "nope.h5"]))
    assert info.value.path == tmp_path / "nope.h5"
