"""Many maps in one evaluation (design section 9: maps vary more than queries): the protocol of
``narrowpass evaluate --map generated[:FAMILY] --map-seeds A:B`` and ``--map real[:DIR]``
(docs/evaluation.md).

* **Maps.** ``generated[:FAMILY]``: the generated maps of seeds ``A, A+1, ..., B-1`` (``A:B`` is
  half-open, as Python's ``range``) of ``FAMILY`` (a family of
  :data:`~narrowpass.world.map_families.MAP_FAMILIES`, default ``walls``), each the map source
  ``generated:FAMILY:SEED`` (:func:`~narrowpass.world.map_families.family_map_source`).
  ``real[:DIR]``: every MovingAI ``.map`` and ROS map_server ``.yaml`` file under ``DIR``
  (sub-folders included; default :data:`REAL_MAPS`, ``../shared/maps`` beside the repository),
  in the order of their paths; a MovingAI map at
  :data:`DEFAULT_CELL_SIZE` metres per cell unless :data:`CELL_SIZES` gives its own (a map whose
  corridors are single-lane only at a finer scale), a ROS map at its own resolution.
* **Queries.** ``K`` per map (``queries_per_map``: 2 on generated maps, 40 on real maps unless
  given). Query ``i`` of the map at position ``k`` of the run is drawn with seed
  ``first_seed + k K + i`` (:attr:`SuiteMap.first_seed`), so no two queries of a run share a seed;
  it is a ``swap`` crossing for even ``i`` and a ``follow`` crossing for odd ``i``
  (:class:`~narrowpass.world.scenarios.CrossingScenario`). A map on which a crossing cannot be
  drawn (some of its ``K`` crossing draws fails: no single-lane stretch on a shortest path long
  enough) answers ``K`` ``random`` queries from the same seeds instead, and its rows say so
  (``queries: random``).
* **Methods.** Every method answers every query in ``time_budget`` seconds, planned with the
  query's own seed; the policy's step limit scales with the problem. The method ``expert``
  (:data:`~narrowpass.pipelines.evaluate.EXPERT_METHOD`) is the demonstrations' expert with its own
  budget (:class:`~narrowpass.experts.expert.ExpertConfig`), its best candidate's length and ``c*``
  in its rows: the reference ``benchmarks/protocol_table.py --cost`` relates the others' ``c*`` to. Lengths are relative to the
  sum of the robots' own shortest paths
  (:func:`~narrowpass.pipelines.evaluate.geodesic_reference`): the expert is too slow on large maps.
* **Table.** Per map and method: success, the median length ratio over the solved queries and the
  median planning time; then the total of each method over every query of the run (pooled: each
  map weighs its ``K`` queries) (:func:`format_suite`).
* **Resume.** With ``out``, each map's rows of one method are written (atomically, as JSON) the
  moment its ``K`` answers are in; the same run started again reads them and answers only the
  rest. Rows written under other settings (map source, seeds, queries, budget, method options)
  are refused, not mixed in.
* **Parallel.** Drawing a map's queries is one job, answering a query with a method another, both
  on the one parallel layer (:class:`~narrowpass.core.parallel.ParallelConfig`); the rows are the
  same whatever the workers, apart from the wall-clock fields.
"""

from __future__ import annotations

import argparse
import json
import math
import uuid
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from narrowpass.core.errors import ConfigError, Interrupted, InvalidStateError, WorkerError, check_number, check_seed
from narrowpass.core.fileio import atomic_write_bytes, safe_file_stem
from narrowpass.core.options import option, positive_int
from narrowpass.core.parallel import ParallelConfig, stream_jobs
from narrowpass.experts.expert import ExpertConfig
from narrowpass.pipelines.evaluate import (
    EXPERT,
    EXPERT_METHOD,
    EvaluationConfig,
    ExpertQuery,
    MethodQuery,
    QueryResult,
    answer_query,
    geodesic_reference,
    held_out_problems,
    in_caller,
    relative_to,
    summarize,
)
from narrowpass.planning import PlanningProblem, make_planner, runs_policy
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_families import family_map_source, map_family
from narrowpass.world.problems import resolve_map
from narrowpass.world.scenarios import check_robot_fits

DEFAULT_FAMILY = "walls"
"""The family of ``generated`` alone (today's generator, :func:`~narrowpass.world.generated_maps.generate_map`)."""
REAL_MAPS = Path(__file__).resolve().parents[3].parent / "shared" / "maps"
"""The default folder of ``real``: ``../shared/maps`` beside the repository (of a source checkout)."""
REAL_SUFFIXES = (".map", ".yaml")
"""The map files a real folder contributes: MovingAI grids and ROS map_server descriptions."""
DEFAULT_CELL_SIZE = 0.5
"""Metres per cell of a MovingAI map (one-cell corridors are 0.5 m: one 0.4 m robot, not two)."""
CELL_SIZES = {"maze-32-32-2": 0.25}
"""MovingAI maps (by file stem) at their own scale: maze-32-32-2's corridors are two cells wide,
single-lane (0.5 m) only at 0.25 m per cell."""
CROSSINGS = ("swap", "follow")
"""Query ``i`` of a map is ``CROSSINGS[i % 2]``."""
DEFAULT_QUERIES = {"generated": 2, "real": 40}
"""Queries per map unless given: design section 9's minimum on generated maps, its 40 crossings on real ones."""


def is_map_suite(map_: object) -> bool:
    """Whether a ``--map`` value names many maps (``generated``, ``generated:FAMILY``, ``real``,
    ``real:DIR``) rather than one (``generated:SEED``, a file, the reference map)."""
    if not isinstance(map_, str):
        return False
    if map_ in ("generated", "real") or map_.startswith("real:"):
        return True
    rest = map_.removeprefix("generated:")
    return rest != map_ and ":" not in rest and not rest.isdigit()


def parse_seed_range(text: str) -> range:
    """A ``parse`` for ``--map-seeds``: ``"A:B"`` as ``range(A, B)`` (the range's own rules are the config's)."""
    first, sep, end = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return range(int(first), int(end))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be A:B, two integer map seeds (the maps A..B-1), got {text!r}") from None


parse_seed_range.__name__ = "A:B"


@dataclass(frozen=True)
class SuiteMap:
    """One map of a run: its label in the table, its map source, the cell size of a MovingAI file
    (``None`` for other maps) and the seed of its first query."""

    label: str
    source: str
    cell_size: float | None
    first_seed: int

    @property
    def load_kwargs(self) -> dict[str, float]:
        """What :func:`~narrowpass.world.problems.resolve_map` takes beside the source."""
        return {} if self.cell_size is None else {"cell_size": self.cell_size}


@dataclass(frozen=True)
class MapSuiteConfig:
    """One run over many maps (module docstring): which maps, how many queries on each, and the
    methods, first query seed and time budget (``evaluation``; its ``scenario`` and ``instances``
    are those of one map and not read: queries alternate crossings, ``queries_per_map`` of them)."""

    maps: str = option("generated", "generated[:FAMILY] or real[:DIR]", cli=False)
    map_seeds: range | None = option(None, "with --map generated[:FAMILY]: the map seeds A:B, half-open (the maps of "
                                           "seeds A, A+1, ..., B-1)", parse=parse_seed_range, metavar="A:B")
    queries_per_map: int | None = option(None, "with --map generated[:FAMILY] or real[:DIR]: queries per map, swap for "
                                               "even and follow for odd ones (none: 2 on generated, 40 on real maps)",
                                         parse=positive_int)
    cell_size: float | None = option(None, "metres per cell of a real folder's MovingAI maps, those of CELL_SIZES "
                                           "apart (none: DEFAULT_CELL_SIZE)", cli=False)
    evaluation: EvaluationConfig = option(default_factory=EvaluationConfig, cli=False)

    def __post_init__(self) -> None:
        if not is_map_suite(self.maps):
            raise ConfigError("map", f"{self.maps!r} is one map; many maps are 'generated', 'generated:FAMILY', 'real' "
                                     "or 'real:DIR'")
        if not isinstance(self.evaluation, EvaluationConfig):
            raise ConfigError("evaluation", f"must be an EvaluationConfig, got {self.evaluation!r}")
        if self.cell_size is not None:
            check_number("cell_size", self.cell_size, positive=True, unit="metres")
        if self.queries_per_map is not None:
            check_number("queries_per_map", self.queries_per_map, positive=True, integer=True)
        if self.kind == "real":
            if self.map_seeds is not None:
                raise ConfigError("map_seeds", "is for generated maps; a real folder's maps are every map file in it")
            return
        if self.cell_size is not None:
            raise ConfigError("cell_size", "is for a real folder's MovingAI maps; generated maps have their own scale")
        map_family(self.family, field="map")  # an unknown family, refused in --map's words
        seeds = self.map_seeds
        if seeds is None:
            raise ConfigError("map_seeds", f"--map {self.maps} needs the seeds of its maps, A:B (the maps A..B-1)")
        if not isinstance(seeds, range) or seeds.step != 1:
            raise ConfigError("map_seeds", f"must be a range of consecutive seeds, A:B, got {seeds!r}")
        if not len(seeds):
            raise ConfigError("map_seeds", f"{seeds.start}:{seeds.stop} holds no map: the range is half-open (the maps "
                                           f"A..B-1), so B must exceed A")
        check_seed("map_seeds", seeds.start)
        check_seed("map_seeds", seeds.stop - 1)
        check_seed("first_seed", self.evaluation.first_seed + len(seeds) * self.queries - 1)

    @property
    def kind(self) -> Literal["generated", "real"]:
        """``"generated"`` or ``"real"``."""
        return "real" if self.maps == "real" or self.maps.startswith("real:") else "generated"

    @property
    def family(self) -> str:
        """The family of generated maps (``generated`` alone: :data:`DEFAULT_FAMILY`)."""
        return self.maps.partition(":")[2] or DEFAULT_FAMILY

    @property
    def folder(self) -> Path:
        """The folder of a real run (``real`` alone: :data:`REAL_MAPS`)."""
        return Path(self.maps.partition(":")[2]) if ":" in self.maps else REAL_MAPS

    @property
    def queries(self) -> int:
        """Queries per map: ``queries_per_map``, or :data:`DEFAULT_QUERIES` of the kind."""
        return self.queries_per_map if self.queries_per_map is not None else DEFAULT_QUERIES[self.kind]

    def suite_maps(self) -> list[SuiteMap]:
        """The run's maps, each with the seed of its first query (a real folder is listed here:
        refused when it is missing or holds no map file)."""
        first, k = self.evaluation.first_seed, self.queries
        if self.kind == "generated":
            assert self.map_seeds is not None
            return [SuiteMap(f"{self.family}:{seed}", family_map_source(self.family, seed), None, first + n * k)
                    for n, seed in enumerate(self.map_seeds)]
        folder = self.folder
        if not folder.is_dir():
            raise ConfigError("map", f"{folder}: no such folder (real:DIR names a folder of map files)")
        files = sorted(p for p in folder.rglob("*") if p.suffix in REAL_SUFFIXES and p.is_file())
        if not files:
            raise ConfigError("map", f"{folder} holds no MovingAI .map or ROS map_server .yaml file")
        check_seed("first_seed", first + len(files) * k - 1)
        return [SuiteMap(p.relative_to(folder).with_suffix("").as_posix(), str(p),
                         self._cell_size(p), first + n * k)
                for n, p in enumerate(files)]


    def _cell_size(self, path: Path) -> float | None:
        """Metres per cell of a MovingAI file (its own in :data:`CELL_SIZES`, else the run's); ``None`` for other maps."""
        if path.suffix != ".map":
            return None
        return CELL_SIZES.get(path.stem, DEFAULT_CELL_SIZE if self.cell_size is None else self.cell_size)


@dataclass(frozen=True)
class MapQueries:
    """A map's drawn queries: ``"crossing"`` or ``"random"``, the problems, and their reference lengths."""

    kind: Literal["crossing", "random"]
    problems: list[PlanningProblem]
    reference: np.ndarray


@dataclass
class MapRows:
    """One method's rows on one map, and the kind of the map's queries."""

    map: str
    kind: str
    method: str
    rows: list[QueryResult] = field(default_factory=list)


def draw_map_queries(job: tuple[int, SuiteMap, int]) -> tuple[int, MapQueries]:
    """Job body: ``(k, the queries of map k)``, ``K`` alternating crossings, or ``K`` random queries
    where a crossing cannot be drawn (module docstring); ``job`` is ``(k, map, K)``."""
    k, suite_map, n = job
    grid, _ = resolve_map(suite_map.source, **suite_map.load_kwargs)
    check_robot_fits(CollisionModel(grid, 0.4))  # the robots of held_out_problems; a map they fit nowhere is refused
    try:  # so that what fails here is a crossing's draw
        problems = [held_out_problems(CROSSINGS[i % 2], 1, suite_map.first_seed + i, grid)[0] for i in range(n)]
        kind: Literal["crossing", "random"] = "crossing"
    except InvalidStateError:
        problems, kind = held_out_problems("random", n, suite_map.first_seed, grid), "random"
    return k, MapQueries(kind, problems, geodesic_reference(problems))


def _file_name(label: str, method: str) -> str:
    return safe_file_stem(f"{label}.{method}") + ".json"


def _settings(suite_map: SuiteMap, queries: int, time_budget: float, method: str, params: dict) -> dict:
    """What a saved block must match to be resumed from (as JSON reads it back)."""
    return json.loads(json.dumps({"map": suite_map.label, "source": suite_map.source, "cell_size": suite_map.cell_size,
                                  "first_seed": suite_map.first_seed, "queries": queries, "time_budget": time_budget,
                                  "method": method, "params": params}, default=str))


def _plain(row: QueryResult) -> QueryResult:
    """``row`` as it reads back from JSON (its cost history as lists), so fresh and resumed rows compare equal."""
    return QueryResult(**json.loads(json.dumps(asdict(row))))


def _load_block(path: Path, settings: dict) -> MapRows | None:
    """The block saved at ``path`` (``None`` if there is none); refused when written under other settings."""
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    old = data.get("settings", {})
    for key in sorted(set(old) | set(settings)):
        if old.get(key) != settings.get(key):
            raise ConfigError("out", f"{path} holds rows of another run ({key}: {old.get(key)!r} there, "
                                     f"{settings.get(key)!r} now); rerun with the same options to resume, or use another "
                                     "--out")
    return MapRows(settings["map"], data["kind"], data["method"], [QueryResult(**r) for r in data["rows"]])


def evaluate_maps(config: MapSuiteConfig, params: Mapping[str, dict] | None = None,
                  parallel: ParallelConfig | None = None, out: str | Path | None = None,
                  progress: bool = True) -> list[MapRows]:
    """Every method of ``config.evaluation`` on every query of every map of ``config`` (module
    docstring); ``params``: a method's options for :func:`~narrowpass.planning.make_planner` (the
    policy's default: its step limit scaled with the problem). With ``out`` (a folder) each map's
    rows of each method are saved as they finish and a rerun resumes from them. Returns the rows in
    map order, the methods in their order within each map."""
    parallel = parallel or ParallelConfig()
    evaluation, n = config.evaluation, config.queries
    methods = [(name, dict((params or {}).get(name, {"scaled_limit": True} if runs_policy(name) else {})))
               for name in evaluation.names]
    expert_slot = next((slot for slot, (name, _) in enumerate(methods) if name == EXPERT_METHOD), None)
    if expert_slot is not None:  # its settings, for resuming: the expert's own budget, not the run's
        methods[expert_slot] = (EXPERT_METHOD, {"expert": asdict(ExpertConfig())})
    made = [None if slot == expert_slot else make_planner(name, **p)  # every option checked before any query
            for slot, (name, p) in enumerate(methods)]
    maps = config.suite_maps()
    folder = Path(out) if out is not None else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    settings = {(k, slot): _settings(m, n, evaluation.time_budget, *methods[slot])
                for k, m in enumerate(maps) for slot in range(len(methods))}
    blocks: dict[tuple[int, int], MapRows] = {}
    if folder is not None:
        for (k, slot), s in settings.items():
            block = _load_block(folder / _file_name(maps[k].label, methods[slot][0]), s)
            if block is not None:
                blocks[k, slot] = block
    todo = sorted({k for k, slot in settings if (k, slot) not in blocks})
    try:
        drawn = dict(stream_jobs(draw_map_queries, [(k, maps[k], n) for k in todo], parallel, progress, "maps", "map"))
        call = uuid.uuid4().hex
        jobs = [ExpertQuery(k * n + i, drawn[k].problems[i], maps[k].first_seed + i, True) if slot == expert_slot else
                MethodQuery(slot, k * n + i, drawn[k].problems[i], made[slot] if in_caller(parallel) else methods[slot],
                            call, evaluation.time_budget, maps[k].first_seed + i)
                for k in todo for slot in range(len(methods)) if (k, slot) not in blocks for i in range(n)]
        answers: dict[tuple[int, int], dict[int, QueryResult]] = {}
        for (slot, index), answer in stream_jobs(answer_query, jobs, parallel, progress, "queries"):
            k, i = divmod(index, n)
            if slot == EXPERT:
                slot, (length, cost, seconds, makespan) = expert_slot, answer
                solved = math.isfinite(length)
                row = QueryResult(EXPERT_METHOD, i, solved, 0, length, math.nan, makespan, seconds,
                                  seconds if solved else math.inf, [[seconds, length]] if solved else [])
            else:
                row, cost = answer
            got = answers.setdefault((k, slot), {})
            got[i] = _plain(relative_to(replace(row, instance=i), cost, drawn[k].reference, None))
            if len(got) == n:
                block = MapRows(maps[k].label, drawn[k].kind, methods[slot][0], [got[j] for j in range(n)])
                blocks[k, slot] = block
                if folder is not None:
                    data = {"settings": settings[k, slot], "kind": block.kind, "method": block.method,
                            "rows": [asdict(r) for r in block.rows]}
                    atomic_write_bytes(folder / _file_name(block.map, block.method), json.dumps(data).encode())
    except (KeyboardInterrupt, WorkerError) as exc:
        if folder is None:
            raise
        saved = f"{len(blocks)} of {len(settings)} map x method blocks are saved in {folder}"
        if isinstance(exc, WorkerError):
            raise WorkerError(f"{exc}; {saved}") from exc
        raise Interrupted(saved) from exc
    result = [blocks[k, slot] for k in range(len(maps)) for slot in range(len(methods))]
    if folder is not None:
        atomic_write_bytes(folder / "table.md", (format_suite(result) + "\n").encode())
    return result


def suite_totals(blocks: list[MapRows]) -> list[dict[str, Any]]:
    """Each method's :func:`~narrowpass.pipelines.evaluate.summarize` over every query of ``blocks``
    (pooled), with ``maps``, ``crossing_maps`` and ``random_maps`` counted, in the methods' order."""
    methods = list(dict.fromkeys(b.method for b in blocks))
    out = []
    for method in methods:
        mine = [b for b in blocks if b.method == method]
        total = summarize([r for b in mine for r in b.rows])
        total.update(method=method, maps=len(mine), crossing_maps=sum(b.kind == "crossing" for b in mine),
                     random_maps=sum(b.kind == "random" for b in mine))
        out.append(total)
    return out


def _cells(s: dict[str, Any]) -> str:
    solved = round(s["success_rate"] * s["queries"])
    ratio = f"{s['relative_length']:.3f}" if math.isfinite(s["relative_length"]) else "–"
    return f"{solved}/{s['queries']} ({100 * s['success_rate']:.1f} %) | {ratio} | {s['seconds']:.4f} |"


def format_suite(blocks: list[MapRows]) -> str:
    """A Markdown table: one row per map and method (its queries' kind, success, median length over
    the robots' own shortest paths among solved queries, median planning seconds), then one total
    row per method over every query (:func:`suite_totals`)."""
    lines = ["| map | queries (crossing or random) | method | success | length / own shortest (median) | "
             "planning s (median) |", "|---|---|---|---|---|---|"]
    for b in blocks:
        lines.append(f"| {b.map} | {b.kind} | {b.method} | {_cells(summarize(b.rows))}")
    for t in suite_totals(blocks):
        kinds = f"{t['crossing_maps']} crossing, {t['random_maps']} random"
        lines.append(f"| **total, {t['maps']} map{'s' * (t['maps'] != 1)}** | {kinds} | **{t['method']}** | {_cells(t)}")
    return "\n".join(lines)
