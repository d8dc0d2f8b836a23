"""Every bad input of issue 29 and its neighbours: one line on stderr, a non-zero exit, no traceback,
refused before the work and with nothing left behind; and the memory estimates of the map's
lattices and fields, against what building them actually allocates."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import narrowpass.core.errors
from narrowpass.cli import main
from narrowpass.core.errors import (
    ConfigError,
    InsufficientMemoryError,
    InvalidStateError,
    WorkerError,
    check_memory,
    check_seed,
    format_bytes,
)
from narrowpass.core.parallel import LocalBackend
from narrowpass.maps.builtin import narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geodesic import GeodesicDistance, geodesic_bytes, guidance_bytes, guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.lattice import SearchLattice
from narrowpass.world.lattice import lattice_bytes as search_lattice_bytes
from narrowpass.world.problems import check_map, draw_problem
from narrowpass.world.reachability import PositionLattice, free_placement_fraction
from narrowpass.world.reachability import lattice_bytes as position_lattice_bytes
from narrowpass.world.scenarios import check_robot_fits

GIB = 1 << 30
INPUTS = {  # the files a user hands in; each case runs in a folder holding only these
    "tiny.map": "type octile\nheight 2\nwidth 2\nmap\n..\n..\n",  # 0.2 m x 0.2 m at 0.1 m: no 0.4 m robot fits
    "room.map": "type octile\nheight 40\nwidth 40\nmap\n" + ("." * 40 + "\n") * 40,
    "walled.map": "type octile\nheight 40\nwidth 40\nmap\n" + ("@." * 20 + "\n") * 40,  # no robot-wide gap
    "large.map": "type octile\nheight 400\nwidth 400\nmap\n" + ("." * 400 + "\n") * 400,  # 400 m at 1 m cells
    "empty.map": "",
    "prose.map": "hello\nworld\n",
    "short.map": "type octile\nheight 3\nwidth 2\nmap\n..\n..\n",
    "hex.map": "type hexagonal\nheight 2\nwidth 2\nmap\n..\n..\n",
}
PNG_AS_MAP = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"
BIG_SEED = str(2**64)

CASES = [
    # --cell-size far too large or small, negative, not a number
    (["plan", "--map", "room.map", "--cell-size", "1e9"], "reachability lattice of map 'room' (4e+10 m x 4e+10 m"),
    (["episode", "--map", "room.map", "--cell-size", "1e9", "--out", "out"], "of memory needed, 1.0 GiB available"),
    (["map", "room.map", "--cell-size", "1e9"], "the reachability lattices of map 'room'"),
    (["plan", "--map", "room.map", "--cell-size", "1e-9"], "the 0.4 m robots fit nowhere on map 'room' (4e-08 m"),
    (["plan", "--map", "room.map", "--cell-size", "-1"], "--cell-size: must be a positive finite number, got -1.0"),
    (["plan", "--map", "room.map", "--cell-size", "nan"], "--cell-size: must be a positive finite number, got nan"),
    (["plan", "--map", "room.map", "--cell-size", "inf"], "--cell-size: must be a positive finite number, got inf"),
    (["plan", "--map", "room.map"], "--cell-size: required for MovingAI map room.map"),
    (["map", "narrow_passage", "--resolution", "1e-5"], "the narrow_passage map at 1e-05 m/cell"),
    # a map the robots cannot fit: refused by name before any work, in every command
    (["plan", "--map", "tiny.map", "--cell-size", "0.1"], "fit nowhere on map 'tiny' (0.2 m x 0.2 m at 0.1 m/cell)"),
    (["episode", "--map", "tiny.map", "--cell-size", "0.1", "--out", "out"], "fit nowhere on map 'tiny'"),
    (["evaluate", "--map", "tiny.map", "--cell-size", "0.1", "--methods", "rrtconnect"], "fit nowhere on map 'tiny'"),
    (["demos", "--map", "tiny.map", "--cell-size", "0.1", "--out", "out/d.h5"], "fit nowhere on map 'tiny'"),
    (["map", "tiny.map", "--cell-size", "0.1"], "the map is smaller than the robot"),
    (["plan", "--map", "walled.map", "--cell-size", "0.1"], "every place the size of the robot holds an occupied cell"),
    # a map too large for the memory (here 1 GiB): refused with the figure, before allocating
    (["plan", "--map", "large.map", "--cell-size", "1"],
     "the reachability lattice of map 'large' (400 m x 400 m at 1 m/cell) that 'random' problems are drawn with: 1.4 GiB"),
    (["plan", "--map", "large.map", "--cell-size", "0.25", "--scenario", "swap"],
     "the guidance fields and the reachability lattice of map 'large' (100 m x 100 m at 0.25 m/cell) that 'swap'"),
    (["map", "large.map", "--cell-size", "1"], "of memory needed, 1.0 GiB available"),
    # files that are not maps, unknown map names
    (["map", "empty.map", "--cell-size", "0.1"], "empty.map: file is empty"),
    (["map", "prose.map", "--cell-size", "0.1"], "prose.map: line 1: expected 'type <name>', got 'hello'"),
    (["map", "short.map", "--cell-size", "0.1"], "short.map: line 7: file ends after 2 map rows, header says height 3"),
    (["map", "hex.map", "--cell-size", "0.1"], "map type 'hexagonal' is not supported"),
    (["map", "png.map", "--cell-size", "0.1"], "png.map: not an ASCII text file"),
    (["map", "nosuch"], "nosuch: file does not exist (built-in maps: narrow_passage)"),
    (["plan", "--map", "nosuch.yaml"], "nosuch.yaml: file does not exist"),
    (["plan", "--map", "generated:x"], "--map: 'generated:x': a generated map is 'generated:SEED'"),
    (["plan", "--map", "generated:-1"], "SEED an integer in [0, 2**63)"),
    (["plan", "--map", "tiled:0x0"], "columns: a tiling takes 1 to 20 copies"),
    # starts and goals in collision, outside the map, overlapping, not numbers
    (["plan", "--starts", "3", "1", "1", "5"], "--starts: robot 0's start (3, 1) is in collision with an obstacle"),
    (["plan", "--goals", "-5", "-5", "9", "5"], "--goals: robot 0's goal (-5, -5) puts its footprint outside the map"),
    (["plan", "--starts", "1", "1", "1.1", "1"], "--starts: the two robots' starts (1, 1) and (1.1, 1) overlap"),
    (["plan", "--starts", "1", "1", "nan", "1"], "--starts: must be four finite numbers x0 y0 x1 y1"),
    # numeric options that are not numbers
    (["plan", "--time", "nan"], "--time: must be a positive number of seconds, got nan"),
    (["evaluate", "--time", "inf", "--methods", "rrtconnect"], "--time: must be a positive number of seconds"),
    (["demos", "--beta", "nan", "--out", "out/d.h5"], "--beta: must be a non-negative number, got nan"),
    (["demos", "--minari", "bad id", "--out", "out/d.h5"], "--minari: 'bad id' is not a Minari id"),
    (["demos", "--w-proximity", "nan", "--out", "out/d.h5"], "--w-proximity: must be a non-negative number"),
    (["episode", "--steps", "0", "--out", "out"], "--steps: must be a positive integer, got 0"),
    # output paths that cannot be written: refused before planning
    (["plan", "--plot", "/proc/narrowpass/p.png"], "--plot: /proc/narrowpass/p.png: folder /proc is not writable"),
    (["plan", "--gif", "/proc/p.gif"], "--gif: /proc/p.gif: folder /proc is not writable"),
    (["episode", "--out", "/proc/narrowpass"], "--out: /proc/narrowpass: folder /proc is not writable"),
    (["demos", "--out", "/proc/d.h5"], "--out: /proc/d.h5: folder /proc is not writable"),
    (["map", "narrow_passage", "--plot", "/proc/m.png"], "--plot: /proc/m.png: folder /proc is not writable"),
]

SEEDS = [["plan", "--seed"], ["episode", "--seed"], ["demos", "--seed"], ["irl", "--demos", "d.h5", "--seed"],
         ["irl-eval", "--demos", "d.h5", "--rewards", "r.pt", "--seed"],
         ["rl-irl", "--demos", "d", "--reward-checkpoint", "r", "--seed"], ["rl-irl", "--demos", "d",
         "--reward-checkpoint", "r", "--eval-first-seed"], ["evaluate", "--first-seed"], ["train", "--seed"],
         ["train", "--algo", "dagger", "--seed"]]


@pytest.fixture
def user_folder(tmp_path, monkeypatch):
    """A working folder holding only the user's input files, 1 GiB of memory available, and the
    work itself (planning, an episode, a chunk of demonstrations) refusing to start."""
    import importlib

    import narrowpass.envs.rollout
    from narrowpass.planning import Planner

    for name, text in INPUTS.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "png.map").write_bytes(PNG_AS_MAP)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(narrowpass.core.errors, "available_memory", lambda: GIB)

    def work(*args, **kwargs):
        raise AssertionError("the work started before the bad input was refused")

    monkeypatch.setattr(Planner, "solve", work)
    monkeypatch.setattr(narrowpass.envs.rollout, "run_episode", work)
    monkeypatch.setattr(importlib.import_module("narrowpass.demos.generate"), "generate_chunk", work)
    return tmp_path


def _one_error_line(err: str, command: str, *words: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"narrowpass {command}: error: "), lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


@pytest.mark.parametrize(("argv", "words"), CASES, ids=[" ".join(argv)[:60] for argv, _ in CASES])
def test_a_bad_input_is_one_line_before_any_work_and_leaves_nothing(argv, words, user_folder, capsys):
    if argv[-1].startswith("/proc") and not Path("/proc/self").exists():
        pytest.skip("needs Linux's /proc, where no file can be made")
    assert main(argv) == 1
    captured = capsys.readouterr()
    _one_error_line(captured.err, argv[0], words)
    assert captured.out == ""  # refused before the command reports anything
    assert sorted(p.name for p in user_folder.iterdir()) == sorted([*INPUTS, "png.map"])  # nothing left behind


@pytest.mark.parametrize("argv", SEEDS, ids=lambda argv: f"{argv[0]} {argv[-1]}")
def test_a_seed_beyond_what_numpy_and_the_checkpoints_take_is_refused(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([*argv, BIG_SEED])
    assert info.value.code == 2
    _one_error_line(capsys.readouterr().err, argv[0], f"argument {argv[-1]}: must be an integer in [0, 2**63), got "
                                                      f"'{BIG_SEED}'")


def test_the_seed_rule_is_one_function():
    check_seed("seed", 2**63 - 1)
    check_seed("seed", np.int64(5))
    for bad, message in ((2**63, r"must be below 2\*\*63"), (-1, "non-negative integer"), (1.0, "integer"),
                         (True, "integer")):
        with pytest.raises(ConfigError, match=message):
            check_seed("seed", bad)
    with pytest.raises(ConfigError, match="^seed: must be below 2"):
        draw_problem("narrow_passage", "swap", 2**64)


def test_plan_help_says_swap_and_follow_work_on_any_map(capsys):
    for command in ("plan", "episode"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "need the narrow_passage map" not in text
        assert "on maps other than narrow_passage: robots crossing a single-lane place" in text


def test_a_map_that_is_used_prints_its_memory_needs(capsys):
    assert main(["map", "narrow_passage"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("memory"))
    assert "reachability lattices" in line and "guidance fields" in line and "MiB" in line


# --- the library: the same rules where the Python API gets them ---------------------------------------------------
def test_robots_that_fit_nowhere_are_refused_by_name():
    with pytest.raises(InvalidStateError, match=r"^the 0.4 m robots fit nowhere on map 'grid' \(0.3 m x 0.3 m"):
        check_robot_fits(CollisionModel(OccupancyGrid(np.zeros((3, 3)), 0.1), 0.4))
    # a single 4 x 4 cell pocket holds a 0.4 m robot exactly (touching is not colliding); 3 x 4 does not
    occ = np.ones((10, 10), dtype=bool)
    occ[2:6, 3:7] = False
    model = CollisionModel(OccupancyGrid(occ.copy(), 0.1), 0.4)
    check_robot_fits(model)
    assert not model.footprint_collides(np.array([[0.5, 0.4]]))[0]
    occ[2, 3:7] = True
    with pytest.raises(InvalidStateError, match="holds an occupied cell"):
        check_robot_fits(CollisionModel(OccupancyGrid(occ, 0.1), 0.4))
    with pytest.raises(InvalidStateError, match="fit nowhere"):
        draw_problem(OccupancyGrid(occ, 0.1), "random", 0)


def test_free_placements_are_the_share_of_free_lattice_nodes_on_an_open_map():
    assert free_placement_fraction(CollisionModel(OccupancyGrid(np.zeros((10, 10)), 0.1), 0.4)) == 1.0
    ref = CollisionModel(narrow_passage(), 0.4)
    share = free_placement_fraction(ref)
    nodes = SearchLattice(ref, 0.1)
    assert 0.4 < share < 0.6
    assert abs(share - nodes.free.mean()) < 0.05  # what the estimates take it for


def _warm_up() -> None:
    """Compile and cache the kernels once, so that a measurement sees only what the structure allocates."""
    model = CollisionModel(OccupancyGrid(np.zeros((30, 30)), 0.1), 0.4)
    for outer in (False, True):
        PositionLattice(model, outer=outer)
    GeodesicDistance(model, 0.1, capacity=2).guide(np.array([[1.0, 1.0]]), np.array([[2.0, 2.0]]))


def _peak_bytes(build) -> int:
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        build()
        return tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()


OPEN = OccupancyGrid(np.zeros((300, 300), dtype=bool), 0.05, name="open")  # 15 m x 15 m
CLUTTER = OccupancyGrid(np.random.default_rng(0).random((200, 200)) < 0.02, 0.1, name="clutter")


@pytest.mark.parametrize("grid", [OPEN, narrow_passage(), CLUTTER], ids=lambda g: g.name)
def test_memory_estimates_bound_what_is_allocated_within_a_factor_of_two(grid):
    """The estimates count each structure's largest moment: every candidate edge of the free nodes,
    the largest batch of footprint tests, every goal's field. Measured here (tracemalloc sees every
    NumPy array) they are never below the peak, and at most twice it: the slack is the edges that
    walls remove and the fields, counted in full although they are allocated after the lattice's
    temporaries are gone. Twice is close enough to refuse a map only when it would not fit."""
    _warm_up()
    model = CollisionModel(grid, 0.4)

    def guided() -> None:
        geo = GeodesicDistance(model, 0.1, capacity=32)
        geo.guide(np.array([[3.0, 3.0]]), np.array([[1.0, 1.0]]))

    measured = {"inner": (_peak_bytes(lambda: PositionLattice(model)), position_lattice_bytes(model)),
                "outer": (_peak_bytes(lambda: PositionLattice(model, outer=True)), position_lattice_bytes(model, True)),
                "search": (_peak_bytes(lambda: SearchLattice(model, 0.1)), search_lattice_bytes(model, 0.1)),
                "geodesic": (_peak_bytes(guided), geodesic_bytes(model, 0.1, 32))}
    for name, (peak, estimate) in measured.items():
        assert peak <= estimate <= 2 * peak, (name, peak, estimate)


def test_a_lattice_too_large_for_the_memory_is_refused_before_it_is_allocated(monkeypatch):
    model = CollisionModel(OccupancyGrid(np.zeros((100, 100)), 1.0, name="hall"), 0.4)  # 100 m: 4000^2 nodes
    monkeypatch.setattr(narrowpass.core.errors, "available_memory", lambda: 50 << 20)
    for build, words in ((lambda: PositionLattice(model), "the reachability lattice of map 'hall'"),
                         (lambda: SearchLattice(model, 0.02), "the search lattice of map 'hall'"),
                         (lambda: guidance_distance(model), "the geodesic distance (32 goals' fields")):
        with pytest.raises(InsufficientMemoryError, match="of memory needed, 50.0 MiB available") as info:
            assert _peak_bytes(build) < 1 << 20  # nothing was allocated before the refusal
        assert str(info.value).startswith(words) and isinstance(info.value, MemoryError)
    with pytest.raises(InsufficientMemoryError, match="the reachability lattices of map 'hall'"):
        check_map(model.grid)
    assert guidance_bytes(model) > 50 << 20


def test_check_memory_and_its_figures():
    check_memory("a lattice", 10, available=10)
    with pytest.raises(InsufficientMemoryError, match=r"^a lattice: 47.7 GiB of memory needed, 1.5 GiB available$"):
        check_memory("a lattice", 47.7 * GIB, available=int(1.5 * GIB))
    assert [format_bytes(n) for n in (512, 2048, 11.6 * 2**40, 1.5e25)] == ["512 B", "2.0 KiB", "11.6 TiB", "1.5e+25 B"]
    free = narrowpass.core.errors.available_memory()
    assert free is None or free > 0


# --- workers that die, runs that fail: one line, the resume hint, no folder in the way -----------------------------
def test_a_worker_killed_by_sigkill_is_a_worker_error():
    with pytest.raises(WorkerError, match="a worker process died before returning its result"):
        list(LocalBackend(2).imap_unordered(signal.raise_signal, [signal.SIGKILL] * 3))


def _worker_pids(parent: int) -> list[int]:
    """The pool's worker processes among ``parent``'s children (not multiprocessing's resource tracker)."""
    children = subprocess.run(["pgrep", "-P", str(parent)], capture_output=True, text=True).stdout.split()
    workers = []
    for child in children:
        try:
            command = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in command:
            workers.append(int(child))
    return workers


@pytest.mark.slow
def test_demos_with_a_killed_worker_says_so_in_one_line_with_the_resume_hint(tmp_path):
    if not Path("/proc/self").exists():
        pytest.skip("finds the workers through Linux's /proc")
    out = tmp_path / "d.h5"
    parts = tmp_path / "d.h5.parts"
    argv = ["demos", "--n", "8", "--chunk", "1", "--workers", "2", "--candidates", "2", "--time", "1", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from narrowpass.cli import main; "
                             "sys.exit(main(sys.argv[1:]))", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not list(parts.glob("chunk_*.h5")):
        time.sleep(0.1)
    workers = _worker_pids(proc.pid)
    assert workers, "no worker processes found"
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before its worker could be killed")
    assert proc.returncode == 1
    last = err.decode().strip().splitlines()[-1]  # after the progress bar
    assert "Traceback" not in err.decode(), err.decode()[-2000:]
    assert last.startswith("narrowpass demos: error: a worker process died before returning its result"), last
    assert "problems are saved" in last and last.endswith(
        "; run the same command again to resume: narrowpass demos " + " ".join(argv[1:]))
    assert list(parts.glob("chunk_*.h5")) and not out.exists()


def test_a_failed_demos_run_that_finished_nothing_leaves_no_parts_folder(tmp_path, capsys, monkeypatch):
    import importlib

    generate = importlib.import_module("narrowpass.demos.generate")

    def demonstrate(spec, i, world=None):
        raise InvalidStateError("the planner found the problem impossible (raised by the test)")

    monkeypatch.setattr(generate, "demonstrate", demonstrate)
    out = tmp_path / "d.h5"
    assert main(["demos", "--n", "4", "--chunk", "2", "--out", str(out)]) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "narrowpass demos: error: the planner found the problem impossible (raised by the test)")
    assert list(tmp_path.iterdir()) == []  # the corrected command is not refused as "an interrupted run used ..."


def test_a_parts_folder_of_another_spec_with_finished_chunks_is_still_refused(tmp_path, capsys):
    parts = tmp_path / "d.h5.parts"
    parts.mkdir()
    (parts / "manifest.json").write_text(json.dumps({"n": 5}))
    (parts / "chunk_000000.h5").write_bytes(b"finished work of another run")
    assert main(["demos", "--n", "4", "--out", str(tmp_path / "d.h5")]) == 1
    _one_error_line(capsys.readouterr().err, "demos", f"an interrupted run in {parts} used",
                    "rerun with the same arguments to resume, or remove the folder to start over")
