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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from narrowpass.core.errors import ConfigError, Interrupted, InvalidStateError, WorkerError, check_seed
from narrowpass.core.fileio import atomic_write_bytes, safe_file_stem
from narrowpass.core.options import option, parse_seed
from narrowpass.core.parallel import make_backend
from narrowpass.demos.dataset import (
    DatasetError,
    DemoDataset,
    Episode,
    load_dataset,
    sim_config_from_dict,
    sim_config_to_dict,
    stores_observations,
)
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
    try:
        starts, goals = sample_problem(world.sim.collision_model, world.scenario, rng, cfg.goal_tolerance)
    except InvalidStateError as exc:  # e.g. no single-lane stretch for a crossing on this map
        return i, f"no {spec.scenario} problem could be drawn: {exc}"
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
    return generate_many([(spec, Path(out))], backend, workers, address, overwrite, progress)[0]


def generate_many(items: list[tuple[GenerationSpec, Path]], backend: str = "local", workers: int = 1,
                  address: str | None = None, overwrite: bool = False, progress: bool = True) -> list[DemoDataset]:
    """Generate (or resume generating) several datasets at once, ``items`` of ``(spec, out)`` (e.g. one per
    map, :func:`generate_collection`): the chunks of all of them are jobs of one pool, and each dataset is
    merged into its ``out`` as soon as its last chunk is in. Returns the datasets in the order given."""
    for _, out in items:
        if out.exists() and not overwrite:
            raise ConfigError("out", f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    worlds = [_world(spec) for spec, _ in items]  # a bad map or scenario is refused before anything is written
    runner = make_backend(backend, workers, address)  # a bad backend too
    parts: list[Path] = []
    done: list[dict[int, DemoDataset]] = []
    try:
        for spec, out in items:
            folder, finished = _finished_chunks(spec, out)
            parts.append(folder)
            done.append(finished)
    except BaseException:
        runner.close()
        raise
    total = sum(spec.n for spec, _ in items)
    bar = tqdm(total=total, desc="demonstrations", unit="problem", disable=not progress,
               initial=sum(len(d.episodes) + len(d.skipped) for chunks in done for d in chunks.values()))
    resumed = sum(len(chunks) for chunks in done)
    if resumed and progress:
        where = parts[0] if len(items) == 1 else f"{len(parts)} parts folders"
        bar.write(f"resuming: {resumed} of {sum(s.num_chunks for s, _ in items)} chunks already done in {where}")
    local = backend == "local"  # local jobs write their own chunk files; Ray jobs may run elsewhere
    jobs = [((k, spec.to_json()), c, str(_chunk_path(parts[k], c)) if local else None)
            for k, (spec, _) in enumerate(items) for c in range(spec.num_chunks) if c not in done[k]]
    results: list[DemoDataset | None] = [None] * len(items)

    def merge(k: int) -> None:
        spec, out = items[k]
        merged = _empty_dataset(spec, worlds[k])
        for c in range(spec.num_chunks):
            merged.episodes.extend(done[k][c].episodes)
            merged.skipped.extend(done[k][c].skipped)
        merged.save(out, store_observations=spec.store_observations)
        shutil.rmtree(parts[k])
        results[k] = merged

    try:
        for k in range(len(items)):
            if len(done[k]) == items[k][0].num_chunks:  # every chunk was in before this run
                merge(k)
        for (k, _), c, ds in runner.imap_unordered(_generate_item_chunk, jobs):
            if ds is None:
                ds = load_dataset(_chunk_path(parts[k], c))
            else:
                ds.save(_chunk_path(parts[k], c))
            done[k][c] = ds
            bar.update(len(ds.episodes) + len(ds.skipped))
            if len(done[k]) == items[k][0].num_chunks:
                merge(k)
    except (KeyboardInterrupt, WorkerError) as exc:  # the workers are gone; every chunk file on disk is complete
        saved = _saved_summary([(spec, folder) for (spec, _), folder, res in zip(items, parts, results) if res is None])
        if isinstance(exc, WorkerError):
            raise WorkerError(f"{exc}; {saved}") from exc
        raise Interrupted(saved) from exc
    except BaseException:
        for (spec, _), folder, res in zip(items, parts, results):
            if res is None and not _saved_chunks(folder, spec):  # a failed run that finished nothing leaves nothing
                shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        runner.close()
        bar.close()
    return [r for r in results if r is not None]


def collection_file(folder: Path, label: str) -> Path:
    """The dataset of the map labelled ``label`` in a collection ``folder`` (``walls:12`` -> ``walls_12.h5``)."""
    return folder / (safe_file_stem(label) + ".h5")


def _same_dataset(ds: DemoDataset, spec: GenerationSpec, world: World) -> str | None:
    """``None`` when the finished dataset ``ds`` is what ``spec`` generates, else the first field that differs."""
    ours = _empty_dataset(spec, world)
    for name, mine, theirs in (("map", ds.grid.fingerprint(), ours.grid.fingerprint()), ("scenario", ds.scenario, ours.scenario),
                               ("seed", ds.seed, ours.seed), ("expert", ds.expert, ours.expert),
                               ("sim_config", sim_config_to_dict(ds.sim_config), sim_config_to_dict(ours.sim_config)),
                               ("n", len(ds.episodes) + len(ds.skipped), spec.n)):
        if mine != theirs:
            return name
    return None


def generate_collection(spec: GenerationSpec, maps: list[tuple[str, str, dict, int]], folder: str | Path,
                        backend: str = "local", workers: int = 1, address: str | None = None, overwrite: bool = False,
                        progress: bool = True) -> list[tuple[Path, DemoDataset, bool]]:
    """A *collection*: ``spec.n`` demonstrations on each of ``maps`` (``(label, map source, map kwargs,
    seed)``: map ``k``'s problems drawn with that seed in place of ``spec.seed``), one dataset per map in
    ``folder`` (:func:`collection_file`), all maps' chunks on one pool (:func:`generate_many`).

    Resumable as one dataset is: a restarted run keeps every finished dataset that is what it would
    generate (another is refused, naming its file and the field, unless ``overwrite``) and every finished
    chunk of the others. A map on which ``spec.scenario`` cannot be drawn records its problems as
    skipped. Returns ``(file, dataset, made by this call)`` per map, in the order of ``maps``."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ConfigError("out", f"{folder} is a file; many maps write a folder of datasets, one per map")
    if not maps:
        raise ConfigError("map", "no map to demonstrate on")
    paths: dict[Path, str] = {}
    for label, *_ in maps:
        path = collection_file(folder, label)
        if path in paths:
            raise ConfigError("map", f"maps {paths[path]!r} and {label!r} would both write {path}; "
                                     "rename one of the map files")
        paths[path] = label
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[int, tuple[Path, DemoDataset, bool]] = {}
    todo: list[tuple[int, GenerationSpec, Path]] = []
    for k, (label, source, kwargs, seed) in enumerate(maps):
        item = replace(spec, map=source, map_kwargs=dict(kwargs), seed=int(seed))
        path = collection_file(folder, label)
        if path.exists() and not overwrite:
            ds = load_dataset(path, load_observations=False)
            differs = _same_dataset(ds, item, _world(item))
            if differs is None and item.store_observations and ds.episodes and not stores_observations(path):
                differs = "store_observations"
            if differs is not None:
                raise ConfigError(differs, f"{path} was generated with another {differs}; rerun with the same "
                                           "arguments, remove the file, or pass --overwrite")
            out[k] = (path, ds, False)
            shutil.rmtree(_parts_dir(path), ignore_errors=True)  # left by a run stopped between merge and clean-up
        else:
            todo.append((k, item, path))
    if progress and out:
        print(f"resuming: {len(out)} of {len(maps)} maps' datasets already done in {folder}")
    made = generate_many([(item, path) for _, item, path in todo], backend, workers, address, overwrite,
                         progress) if todo else []
    for (k, _, path), ds in zip(todo, made):
        out[k] = (path, ds, True)
    return [out[k] for k in range(len(maps))]


def _generate_item_chunk(job: tuple[tuple[int, str], int, str | None]) -> tuple[tuple[int, str], int, DemoDataset | None]:
    """Job body of :func:`generate_many`: :func:`generate_chunk` of item ``k``, its ``(k, spec)`` passed back."""
    item, c, write_to = job
    return (item, *generate_chunk((item[1], c, write_to)))


def _saved_summary(unfinished: list[tuple[GenerationSpec, Path]]) -> str:
    """What an interrupted run keeps of the datasets it had not finished (their parts folders with no
    finished chunk are removed: nothing to resume from)."""
    problems = n = chunks = num_chunks = 0
    kept: list[Path] = []
    for spec, folder in unfinished:
        saved = _saved_chunks(folder, spec)
        n, num_chunks, chunks = n + spec.n, num_chunks + spec.num_chunks, chunks + len(saved)
        problems += sum(min(spec.n, (c + 1) * spec.chunk_size) - c * spec.chunk_size for c in saved)
        if saved:
            kept.append(folder)
        else:
            shutil.rmtree(folder, ignore_errors=True)
    if not kept:
        return "no chunk was finished, nothing is kept"
    where = kept[0] if len(kept) == 1 else f"{len(kept)} parts folders beside the datasets"
    return f"{problems} of {n} problems are saved ({chunks} of {num_chunks} chunks, in {where})"
