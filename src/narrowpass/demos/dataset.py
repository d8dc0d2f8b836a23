"""The demonstration dataset: a versioned, validated HDF5 file.

Format ``narrowpass-demos``, version 2. Root attributes:

=====================  ===================================================================
``format``, ``version``  ``"narrowpass-demos"``, ``2``
``map_name``            the map's name; ``map_fingerprint``: SHA-256 of cells, resolution, origin
``sim_config``          JSON of the :class:`~narrowpass.world.sim.SimConfig` the demos were recorded with
``expert``              JSON of the :class:`~narrowpass.experts.expert.ExpertConfig` (planner, mode,
                        beta, candidates, cost weights)
``scenario``, ``seed``  how the problems were drawn
``skipped``             JSON list of ``[problem_index, reason]`` for problems without a demo
``attrs_sha256``        SHA-256 of the other root attributes and the map's (canonical JSON)
=====================  ===================================================================

Groups and datasets (``E`` episodes, ``S`` states in all, ``S - E`` steps in all):

* ``map/occupied`` ``uint8 (H, W)``, attributes ``resolution``, ``origin``: the map itself;
* ``episodes/state_offsets`` ``int64 (E + 1,)``: episode e has states ``[o[e], o[e+1])`` and
  steps ``[o[e] - e, o[e+1] - e - 1)``;
* ``episodes/positions`` ``float64 (S, 2, 2)``, ``episodes/actions`` ``float64 (S - E, 2, 2)``;
* ``episodes/starts``, ``episodes/goals`` ``float64 (E, 2, 2)``; ``episodes/cost`` ``(E,)`` the
  expert's ``c*``; ``episodes/problem_index``, ``episodes/seed`` ``int64 (E,)``;
  ``episodes/planning_time`` ``(E,)``; ``episodes/candidate_costs`` ``float64 (E, K)`` (``c*`` of
  every candidate, ``inf`` for a failed one, NaN padding);
  ``episodes/chosen`` ``int64 (E,)``;
* optionally ``episodes/observations`` ``uint8 (S, 2, 4, P, P)`` (gzip). Otherwise observations
  are re-rendered from positions when asked for (:meth:`DemoDataset.observations`).

Every dataset is chunked with HDF5's Fletcher-32 checksum filter and the attributes carry their
own SHA-256, so a flipped byte anywhere in the data is refused rather than read.
:func:`load_dataset` checks the format, version, checksums, every shape and the offsets, and
raises :class:`DatasetError` naming the file for anything truncated, corrupted or inconsistent.
Version 1 files (no checksums) are still read, with a :class:`DatasetWarning` that corruption
cannot be detected in them and how to rewrite them. Writes go to memory first and then to disk
atomically. Nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from narrowpass.core.errors import ConfigError, NarrowpassError
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.sim import SimConfig, TwoRobotSim, sim_config_from_dict, sim_config_to_dict

if TYPE_CHECKING:
    from collections.abc import Sequence

    import h5py

FORMAT = "narrowpass-demos"
VERSION = 2
_UNCHECKED_VERSION = 1  # the same layout without checksums: read with a DatasetWarning


class DatasetError(NarrowpassError, ValueError):
    """A dataset file is missing, truncated, corrupted or inconsistent; the message names it."""

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class DatasetWarning(UserWarning):
    """A dataset was read, but something about it deserves attention (e.g. it has no checksums)."""


def _attrs_digest(root: h5py.Group, map_group: h5py.Group) -> str:
    """SHA-256 of the root attributes (but ``attrs_sha256``) and the map's, as canonical JSON."""
    def plain(v: Any) -> Any:
        v = v.tolist() if isinstance(v, (np.ndarray, np.generic)) else v
        return v.decode() if isinstance(v, bytes) else v

    attrs = {k: plain(v) for k, v in root.attrs.items() if k != "attrs_sha256"}
    attrs.update({f"map/{k}": plain(v) for k, v in map_group.attrs.items()})
    return hashlib.sha256(json.dumps(attrs, sort_keys=True).encode()).hexdigest()


@dataclass
class Episode:
    """One demonstration (both robots)."""

    problem_index: int
    seed: int
    starts: np.ndarray  # (2, 2)
    goals: np.ndarray  # (2, 2)
    positions: np.ndarray  # (T + 1, 2, 2)
    actions: np.ndarray  # (T, 2, 2)
    cost: float
    candidate_costs: np.ndarray  # (K,)
    chosen: int
    planning_time: float
    observations: np.ndarray | None = None  # (T + 1, 2, 4, P, P) uint8


@dataclass
class DemoDataset:
    """Demonstrations of one map, simulator configuration and expert."""

    grid: OccupancyGrid
    sim_config: SimConfig
    expert: dict
    scenario: str
    seed: int
    episodes: list[Episode] = field(default_factory=list)
    skipped: list[tuple[int, str]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.episodes)

    def observations(self, e: int, view_pixels: int | None = None) -> np.ndarray:
        """Observations ``uint8 (T + 1, 2, 4, P, P)`` of episode ``e`` (stored, or re-rendered).

        ``view_pixels`` (100, 50 or 25; default the recorded ``sim_config``'s) re-renders them at
        that resolution when it is not the stored one."""
        ep = self.episodes[e]
        if ep.observations is not None and view_pixels in (None, self.sim_config.view_pixels):
            return ep.observations
        return self.robot_observations(e, view_pixels)[0]

    def robot_observations(self, e: int, view_pixels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Both parts of each robot's observation along episode ``e``, re-rendered from its
        positions: ``(images uint8 (T + 1, 2, 4, P, P), goal float32 (T + 1, 2, 3))``, with
        ``P = view_pixels`` (100, 50 or 25; default the recorded ``sim_config``'s; the view's
        extent and everything else are the recorded configuration's)."""
        ep = self.episodes[e]
        cfg = self.sim_config if view_pixels is None else replace(self.sim_config, view_pixels=view_pixels)
        sim = TwoRobotSim(self.grid, cfg, num_envs=len(ep.positions))
        sim.positions[:] = ep.positions
        sim.goals[:] = ep.goals
        return sim.observe()

    def save(self, path: str | Path, store_observations: bool = False) -> Path:
        """Write the dataset to ``path`` atomically (HDF5)."""
        path = Path(path)
        buf = io.BytesIO()
        eps = self.episodes
        with h5py.File(buf, "w", libver="v110") as f:  # metadata with checksums too
            f.attrs.update({
                "format": FORMAT, "version": VERSION, "map_name": self.grid.name,
                "map_fingerprint": self.grid.fingerprint(), "sim_config": json.dumps(sim_config_to_dict(self.sim_config)),
                "expert": json.dumps(self.expert), "scenario": self.scenario, "seed": int(self.seed),
                "skipped": json.dumps([[int(i), str(r)] for i, r in self.skipped]),
            })
            g = f.create_group("map")
            g.create_dataset("occupied", data=self.grid.occupied.astype(np.uint8), compression="gzip", fletcher32=True)
            g.attrs["resolution"] = self.grid.resolution
            g.attrs["origin"] = np.asarray(self.grid.origin, dtype=np.float64)
            f.attrs["attrs_sha256"] = _attrs_digest(f, g)
            e = f.create_group("episodes")
            lengths = [len(ep.positions) for ep in eps]
            e.create_dataset("state_offsets", data=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                             fletcher32=True)
            for key in ("positions", "actions"):  # every episode's, one after the other
                rows = np.concatenate([getattr(ep, key) for ep in eps]) if eps else np.zeros((0, 2, 2))
                e.create_dataset(key, data=rows, fletcher32=True)
            for key in ("starts", "goals"):
                e.create_dataset(key, data=np.asarray([getattr(ep, key) for ep in eps], dtype=np.float64).reshape(-1, 2, 2),
                                 fletcher32=True)
            for key, dtype in (("cost", np.float64), ("planning_time", np.float64), ("problem_index", np.int64),
                               ("seed", np.int64), ("chosen", np.int64)):
                e.create_dataset(key, data=np.asarray([getattr(ep, key) for ep in eps], dtype=dtype), fletcher32=True)
            k = max((len(ep.candidate_costs) for ep in eps), default=0)
            cc = np.full((len(eps), k), np.nan)  # NaN pads ragged rows; inf marks a failed candidate
            for i, ep in enumerate(eps):
                cc[i, : len(ep.candidate_costs)] = ep.candidate_costs
            e.create_dataset("candidate_costs", data=cc, fletcher32=True)
            if store_observations and eps:
                obs = np.concatenate([self.observations(i) for i in range(len(eps))])
                e.create_dataset("observations", data=obs, compression="gzip", chunks=(1, *obs.shape[1:]),
                                 fletcher32=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, buf.getvalue())
        return path


def _need(path: Path, group: h5py.Group, key: str, shape_tail: tuple[int, ...] | None = None, rows: int | None = None,
          dtype_kind: str | None = None, checksummed: bool = True) -> np.ndarray:
    where = f"'{group.name.strip('/')}/{key}'"
    if key not in group:
        raise DatasetError(path, f"missing dataset {where}")
    dset = group[key]
    if checksummed and not dset.fletcher32:
        raise DatasetError(path, f"{where} has no checksum (not written by narrowpass?)")
    try:
        arr = dset[()]
    except Exception as exc:  # h5py raises OSError/KeyError subclasses for damaged data
        reason = "checksum mismatch" if "filter returned failure" in str(exc) else str(exc).partition("\n")[0]
        raise DatasetError(path, f"{where} is corrupted ({reason}); regenerate the file") from exc
    if shape_tail is not None and tuple(arr.shape[1:]) != shape_tail:
        raise DatasetError(path, f"{where} has shape {arr.shape}, expected (N, {', '.join(map(str, shape_tail))})")
    if rows is not None and arr.shape[0] != rows:
        raise DatasetError(path, f"{where} has {arr.shape[0]} rows, expected {rows}")
    if dtype_kind is not None and arr.dtype.kind not in dtype_kind:
        raise DatasetError(path, f"{where} has dtype {arr.dtype}, expected kind {dtype_kind!r}")
    return arr


def load_dataset(path: str | Path, load_observations: bool = True) -> DemoDataset:
    """Read and validate a dataset written by :meth:`DemoDataset.save`."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "file does not exist")
    if not path.is_file():
        raise DatasetError(path, "is a folder, not a dataset file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(path, f"not a readable HDF5 file (truncated or corrupted?): {exc}") from exc
    try:
        with f:
            return _read(path, f, load_observations)
    except DatasetError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError, TypeError) as exc:
        # damaged metadata (object headers, links, attributes) surfaces as any of these, anywhere
        first = (str(exc).strip().strip("'\"").splitlines() or [type(exc).__name__])[0][:200]
        raise DatasetError(path, f"not a readable dataset (truncated or corrupted?): {first}") from exc


def load_datasets(paths: list[str | Path], load_observations: bool = True) -> DemoDataset:
    """Several datasets of one map, simulator configuration and expert as one, their episodes in the
    order given (for example swap and follow demonstrations); one path is :func:`load_dataset`.
    A dataset of another map, configuration or expert than the first is a
    :class:`~narrowpass.core.errors.ConfigError` naming its file."""
    if not paths:
        raise ConfigError("demos", "no dataset given")
    first = load_dataset(paths[0], load_observations)
    if len(paths) == 1:
        return first
    collection = [(Path(paths[0]), first)] + [(Path(p), load_dataset(p, load_observations)) for p in paths[1:]]
    check_one_expert(collection, same_map=True, why="datasets are combined only when they share map, simulator and expert")
    episodes = [e for _, ds in collection for e in ds.episodes]
    skipped = [s for _, ds in collection for s in ds.skipped]
    scenarios = [ds.scenario for _, ds in collection]
    return replace(first, scenario="+".join(dict.fromkeys(scenarios)), episodes=episodes, skipped=skipped)


def collection_files(paths: Sequence[str | Path]) -> list[Path]:
    """The dataset files of ``paths``, in order: a file is itself, a folder (a *collection*, e.g. one
    dataset per map from ``narrowpass demos --map-seeds``) every ``.h5`` file under it, sorted by path.
    A missing path, a folder without datasets, a folder with a dataset still being generated (a
    ``.h5.parts`` folder without its ``.h5``), or a file given twice is a
    :class:`~narrowpass.core.errors.ConfigError` naming ``demos``."""
    if not paths:
        raise ConfigError("demos", "no dataset given")
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            unfinished = sorted(d for d in path.rglob("*.h5.parts") if d.is_dir() and not d.with_suffix("").exists())
            if unfinished:
                raise ConfigError("demos", f"{path} is an unfinished collection: {unfinished[0]} holds the finished "
                                           "chunks of a dataset not yet merged; rerun the same `narrowpass demos` "
                                           "command to finish it")
            found = sorted(p for p in path.rglob("*.h5") if p.is_file() and p.parent.suffix != ".parts")
            if not found:
                raise ConfigError("demos", f"{path} holds no dataset (.h5 file)")
            files += found
        elif path.exists():
            files.append(path)
        else:
            raise ConfigError("demos", f"{path}: no such dataset file or folder")
    seen: set[Path] = set()
    for f in files:
        if f.resolve() in seen:
            raise ConfigError("demos", f"{f} is given twice")
        seen.add(f.resolve())
    return files


def check_one_expert(collection: Sequence[tuple[Path, DemoDataset]], same_map: bool = False,
                     why: str = "one reward is fitted to demonstrations of one expert in one simulator",
                     field: str = "demos") -> None:
    """Refuse (:class:`~narrowpass.core.errors.ConfigError` naming ``field`` and the file) datasets
    ``(file, dataset)`` whose simulator configuration or expert (with ``same_map``, map) differ from the
    first's; ``why`` is said with it."""
    first_path, first = collection[0]
    for path, ds in collection[1:]:
        for what, mine, theirs in ((("map", ds.grid.fingerprint(), first.grid.fingerprint()),) if same_map else ()) + (
                ("simulator configuration", ds.sim_config, first.sim_config), ("expert", ds.expert, first.expert)):
            if mine != theirs:
                raise ConfigError(field, f"{path} has another {what} than {first_path}; {why}")


def dataset_identity(ds: DemoDataset) -> list:
    """``[map fingerprint, scenario, seed, problems]``: what a reward checkpoint records of each dataset it
    was fitted on (a resumed fit must see the same; ``irl-eval --all-problems`` refuses its problems)."""
    return [ds.grid.fingerprint(), ds.scenario, int(ds.seed), len(ds.episodes) + len(ds.skipped)]


def stores_observations(path: str | Path) -> bool:
    """Whether the dataset file ``path`` holds rendered observations (``save(store_observations=True)``)."""
    with h5py.File(path, "r") as f:
        return "episodes" in f and "observations" in f["episodes"]


def load_collection(paths: Sequence[str | Path], load_observations: bool = False) -> list[tuple[Path, DemoDataset]]:
    """``(file, dataset)`` of every dataset of ``paths`` (:func:`collection_files`), each on its own map."""
    return [(f, load_dataset(f, load_observations)) for f in collection_files(paths)]


def _read(path: Path, f: h5py.File, load_observations: bool) -> DemoDataset:
    """The dataset in the open file ``f`` (see :func:`load_dataset`)."""
    fmt, version = f.attrs.get("format"), f.attrs.get("version")
    fmt = fmt.item() if isinstance(fmt, np.generic) else fmt
    version = version.item() if isinstance(version, np.generic) else version
    if fmt != FORMAT:
        raise DatasetError(path, f"not a narrowpass demonstration dataset (format {fmt!r})")
    if version not in (VERSION, _UNCHECKED_VERSION):
        raise DatasetError(path, f"dataset version {version!r} is not supported (this narrowpass reads versions "
                                 f"{_UNCHECKED_VERSION} and {VERSION})")
    checksummed = version != _UNCHECKED_VERSION
    if not checksummed:
        warnings.warn(f"{path}: dataset version {version} has no checksums, so corruption in it cannot be detected; "
                      f"rewrite it with them: python -c \"from narrowpass.demos import load_dataset; "
                      f"load_dataset('{path}').save('{path}')\"", DatasetWarning, stacklevel=3)
    if "map" not in f or "episodes" not in f:
        raise DatasetError(path, "missing group 'map' or 'episodes'")
    if checksummed and f.attrs.get("attrs_sha256") != _attrs_digest(f, f["map"]):
        raise DatasetError(path, "its attributes do not match their checksum (corrupted); regenerate the file")
    try:
        sim_config = sim_config_from_dict(json.loads(f.attrs["sim_config"]))
        expert = json.loads(f.attrs["expert"])
        skipped = [(int(i), str(r)) for i, r in json.loads(f.attrs["skipped"])]
        scenario, seed = str(f.attrs["scenario"]), int(f.attrs["seed"])
        fingerprint, map_name = str(f.attrs["map_fingerprint"]), str(f.attrs["map_name"])
    except (KeyError, ValueError, TypeError) as exc:
        raise DatasetError(path, f"bad or missing root attribute: {exc}") from exc
    need = partial(_need, path, checksummed=checksummed)
    occ = need(f["map"], "occupied", dtype_kind="ub")
    try:
        grid = OccupancyGrid(occ, float(f["map"].attrs["resolution"]), tuple(f["map"].attrs["origin"]), name=map_name)
    except (KeyError, ValueError) as exc:
        raise DatasetError(path, f"bad map: {exc}") from exc
    if grid.fingerprint() != fingerprint:
        raise DatasetError(path, "the stored map does not match its fingerprint (corrupted?)")
    e = f["episodes"]
    offsets = need(e, "state_offsets", (), dtype_kind="i")
    n = len(offsets) - 1
    if n < 0 or offsets[0] != 0 or np.any(np.diff(offsets) < 1):
        raise DatasetError(path, "'episodes/state_offsets' must start at 0 and increase")
    total = int(offsets[-1])
    positions = need(e, "positions", (2, 2), rows=total, dtype_kind="f")
    actions = need(e, "actions", (2, 2), rows=total - n, dtype_kind="f")
    starts = need(e, "starts", (2, 2), rows=n, dtype_kind="f")
    goals = need(e, "goals", (2, 2), rows=n, dtype_kind="f")
    cols = {key: need(e, key, (), rows=n, dtype_kind=kind) for key, kind in
            (("cost", "f"), ("planning_time", "f"), ("problem_index", "i"), ("seed", "i"), ("chosen", "i"))}
    cand = need(e, "candidate_costs", rows=n, dtype_kind="f")
    obs = None
    if load_observations and "observations" in e:
        p = sim_config.view_pixels
        obs = need(e, "observations", (2, 4, p, p), rows=total, dtype_kind="u")
    for arr, name in ((positions, "positions"), (actions, "actions"), (starts, "starts"), (goals, "goals")):
        if not np.isfinite(arr).all():
            raise DatasetError(path, f"'episodes/{name}' contains NaN or infinite values")
    episodes = []
    for i in range(n):
        a, b = int(offsets[i]), int(offsets[i + 1])
        if not np.array_equal(positions[a], starts[i]):
            raise DatasetError(path, f"episode {i} does not start at its stored start")
        episodes.append(Episode(
            problem_index=int(cols["problem_index"][i]), seed=int(cols["seed"][i]), starts=starts[i], goals=goals[i],
            positions=positions[a:b], actions=actions[a - i: b - i - 1], cost=float(cols["cost"][i]),
            candidate_costs=cand[i][~np.isnan(cand[i])],
            chosen=int(cols["chosen"][i]), planning_time=float(cols["planning_time"][i]),
            observations=None if obs is None else obs[a:b],
        ))
    return DemoDataset(grid, sim_config, expert, scenario, seed, episodes, skipped)
