"""Parallel, resumable generation of demonstration datasets.

Problem ``i`` of a run is drawn, planned and converted by a job that depends only on the run's
:class:`GenerationSpec` and ``i`` (its generator is seeded with ``(seed, i)``), so the dataset is
the same whatever the number of workers, the backend, or how often the run was interrupted.

Jobs cover chunks of ``chunk_size`` problems (short, so that the workers finish close together;
what a run pays for its workers is their start, about a second of imports and compiled kernels
each). Each finished chunk is written atomically to
``<out>.parts/chunk_NNNNNN.h5`` next to a ``manifest.json`` holding the spec; a restarted run with
the same spec loads the finished chunks and runs only the others (a different spec is refused,
naming the field that differs). When every chunk is done they are merged, in problem order, into
``out`` (atomically) and the parts folder is removed.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from narrowpass.core.errors import ConfigError, Interrupted, WorkerError, check_seed
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.core.options import option, parse_seed
from narrowpass.core.parallel import make_backend
from narrowpass.demos.dataset import DatasetError, DemoDataset, Episode, load_dataset, sim_config_from_dict, sim_config_to_dict
from narrowpass.envs.world import World
from narrowpass.experts.convert import DemonstrationError, demo_sim_config, path_to_steps
from narrowpass.experts.expert import ExpertChoice, ExpertConfig, expert_path
from narrowpass.planning import PlanningProblem, time_parameterize
from narrowpass.world.problems import MAP_HELP
from narrowpass.world.scenarios import sample_problem
from narrowpass.world.sim import SimConfig

if TYPE_CHECKING:
    from narrowpass.envs.world import World


@dataclass(frozen=True)
class GenerationSpec:
    """Everything that determines a dataset (recorded in the manifest and the file)."""

    map: str = option("narrow_passage", MAP_HELP)
    map_kwargs: dict = field(default_factory=dict)  # the map file's scale (resolve_map's cell_size or resolution)
    scenario: str = option("swap", "start/goal scenario", choices=("swap", "follow", "random"))
    n: int = option(200, "number of problems")
    seed: int = option(0, "seed of the whole dataset", parse=parse_seed)
    # 5 problems (about 3 s of planning): two workers end within a short job of each other (issue 30)
    chunk_size: int = option(5, "problems per job and per checkpoint", flag="--chunk")
    expert: dict = field(default_factory=lambda: ExpertConfig().to_dict())
    sim_config: dict = field(default_factory=lambda: sim_config_to_dict(SimConfig()))
    store_observations: bool = option(False, "store rendered observations (large) in the file")

    def __post_init__(self) -> None:
        for name in ("n", "chunk_size"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        check_seed("seed", self.seed)
        ExpertConfig.from_dict(self.expert)  # validates
        sim_config_from_dict(self.sim_config)

    @property
    def num_chunks(self) -> int:
        return -(-self.n // self.chunk_size)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def _world(spec: GenerationSpec) -> World:
    return World(spec.map, spec.scenario, sim_config_from_dict(spec.sim_config), spec.map_kwargs)


def demonstrate(spec: GenerationSpec, i: int, world: World | None = None) -> Episode | tuple[int, str]:
    """Problem ``i`` of ``spec`` as an :class:`Episode`, or ``(i, reason)`` if it has none."""
    world = world or _world(spec)
    cfg = world.config
    expert = ExpertConfig.from_dict(spec.expert)
    rng = np.random.default_rng([spec.seed, i])
    starts, goals = sample_problem(world.sim.collision_model, world.scenario, rng, cfg.goal_tolerance)
    problem = PlanningProblem(world.grid, starts, goals, robot_size=cfg.robot_size, margin=cfg.margin)
    step = expert.speed_fraction * cfg.step_length
    choice = expert_path(problem, expert, step, rng)
    if not isinstance(choice, ExpertChoice):
        return i, choice
    try:
        positions, actions = path_to_steps(time_parameterize(choice.path, step), goals, world.grid, cfg)
    except DemonstrationError as exc:
        return i, f"rejected: {exc}"
    cost = expert.cost.trajectory_cost(world.sim.collision_model, positions.reshape(-1, 4))
    return Episode(problem_index=i, seed=spec.seed, starts=starts, goals=goals, positions=positions, actions=actions,
                   cost=cost, candidate_costs=choice.candidate_costs, chosen=choice.chosen,
                   planning_time=choice.planning_time)


def _empty_dataset(spec: GenerationSpec, world: World) -> DemoDataset:
    return DemoDataset(world.grid, demo_sim_config(world.config), spec.expert, spec.scenario, spec.seed)


def generate_chunk(job: tuple[str, int, str | None]) -> tuple[int, DemoDataset | None]:
    """Job body: chunk ``c`` of the spec (given as JSON so that any backend can ship it).

    With a ``write_to`` path the job writes the chunk there itself (atomically) and returns only
    ``(c, None)``: local worker processes then send back a few bytes, which a pipe transfers
    atomically, so a worker killed mid-run can never leave a half-sent result that blocks the pool.
    """
    spec_json, c, write_to = job
    spec = GenerationSpec(**json.loads(spec_json))
    world = _world(spec)
    ds = _empty_dataset(spec, world)
    for i in range(c * spec.chunk_size, min(spec.n, (c + 1) * spec.chunk_size)):
        out = demonstrate(spec, i, world)
        if isinstance(out, Episode):
            ds.episodes.append(out)
        else:
            ds.skipped.append(out)
    if write_to is not None:
        ds.save(write_to)
        return c, None
    return c, ds


def _parts_dir(out: Path) -> Path:
    return out.with_name(out.name + ".parts")


def _chunk_path(parts: Path, c: int) -> Path:
    return parts / f"chunk_{c:06d}.h5"


def _check_manifest(parts: Path, spec: GenerationSpec) -> None:
    manifest = parts / "manifest.json"
    if not manifest.exists():
        raise DatasetError(manifest, "the parts folder of an earlier run has no manifest; remove the folder to start over")
    old = json.loads(manifest.read_text())
    new = json.loads(spec.to_json())
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            raise ConfigError(key, f"an interrupted run in {parts} used {old.get(key)!r}, now {new.get(key)!r}; "
                                   "rerun with the same arguments to resume, or remove the folder to start over")


def _saved_chunks(parts: Path, spec: GenerationSpec) -> list[int]:
    return [c for c in range(spec.num_chunks) if _chunk_path(parts, c).exists()]


def _finished_chunks(spec: GenerationSpec, out: Path) -> tuple[Path, dict[int, DemoDataset]]:
    """The parts folder of ``out`` (made, with its manifest, if new) and the chunks an interrupted
    run of the same spec finished there (an unreadable one is removed, to be redone). A folder in
    which an earlier run finished no chunk holds nothing to lose: it is taken over by this spec."""
    parts = _parts_dir(out)
    done: dict[int, DemoDataset] = {}
    if parts.is_dir() and not any(parts.glob("chunk_*.h5")):
        atomic_write_bytes(parts / "manifest.json", spec.to_json().encode())
    elif parts.exists():
        _check_manifest(parts, spec)
        for c in range(spec.num_chunks):
            p = _chunk_path(parts, c)
            if p.exists():
                try:
                    done[c] = load_dataset(p)
                except DatasetError:
                    p.unlink()  # unreadable: redo it
    else:
        parts.mkdir(parents=True)
        atomic_write_bytes(parts / "manifest.json", spec.to_json().encode())
    return parts, done


def generate(spec: GenerationSpec, out: str | Path, backend: str = "local", workers: int = 1,
             address: str | None = None, overwrite: bool = False, progress: bool = True) -> DemoDataset:
    """Generate (or resume generating) the dataset of ``spec`` into ``out``; returns it."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise ConfigError("out", f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    world = _world(spec)  # a bad map or scenario, and a bad backend, are refused before anything is written
    runner = make_backend(backend, workers, address)
    try:
        parts, done = _finished_chunks(spec, out)
    except BaseException:
        runner.close()
        raise
    todo = [c for c in range(spec.num_chunks) if c not in done]
    bar = tqdm(total=spec.n, desc="demonstrations", unit="problem", disable=not progress,
               initial=sum(len(d.episodes) + len(d.skipped) for d in done.values()))
    if done and progress:
        bar.write(f"resuming: {len(done)} of {spec.num_chunks} chunks already done in {parts}")
    local = backend == "local"  # local jobs write their own chunk files; Ray jobs may run elsewhere
    jobs = [(spec.to_json(), c, str(_chunk_path(parts, c)) if local else None) for c in todo]
    try:
        for c, ds in runner.imap_unordered(generate_chunk, jobs):
            if ds is None:
                ds = load_dataset(_chunk_path(parts, c))
            else:
                ds.save(_chunk_path(parts, c))
            done[c] = ds
            bar.update(len(ds.episodes) + len(ds.skipped))
    except (KeyboardInterrupt, WorkerError) as exc:  # the workers are gone; every chunk file on disk is complete
        chunks = _saved_chunks(parts, spec)
        problems = sum(min(spec.n, (c + 1) * spec.chunk_size) - c * spec.chunk_size for c in chunks)
        saved = f"{problems} of {spec.n} problems are saved ({len(chunks)} of {spec.num_chunks} chunks, in {parts})"
        if not chunks:  # nothing to resume from: nothing is left behind
            shutil.rmtree(parts, ignore_errors=True)
            saved = "no chunk was finished, nothing is kept"
        if isinstance(exc, WorkerError):
            raise WorkerError(f"{exc}; {saved}") from exc
        raise Interrupted(saved) from exc
    except BaseException:
        if not _saved_chunks(parts, spec):  # a failed run that finished nothing leaves nothing behind
            shutil.rmtree(parts, ignore_errors=True)
        raise
    finally:
        runner.close()
        bar.close()
    merged = _empty_dataset(spec, world)
    for c in range(spec.num_chunks):
        merged.episodes.extend(done[c].episodes)
        merged.skipped.extend(done[c].skipped)
    merged.save(out, store_observations=spec.store_observations)
    shutil.rmtree(parts)
    return merged
