"""The sample sets of MaxEnt IRL, problem by problem (:class:`ProblemSet`): each demonstration with
the proposal's samples for its problem, their exact log densities and their features.

:func:`build_problems` draws them, one job per problem on the parallel backend of
:mod:`narrowpass.core.parallel` (seeded per problem, so the result depends on neither the backend nor
the number of workers), from noisy path trackers (:class:`~narrowpass.irl.proposals.PathTrackerMixture`)
or as fresh draws of the expert's planner (:func:`planner_samples`), optionally tilted
(:func:`tilt_planner_samples`), and caches each problem's samples on disk
(:func:`sample_cache_folder`). :func:`with_samples` adds the samples of another proposal as their
own stratum. What the densities mean is in :mod:`narrowpass.irl.maxent`.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from narrowpass.core.errors import ConfigError, NarrowpassError
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.core.parallel import make_backend
from narrowpass.demos.dataset import sim_config_to_dict
from narrowpass.experts.convert import DemonstrationError, path_to_steps
from narrowpass.experts.expert import ExpertConfig, candidate_paths
from narrowpass.irl.config import IRLConfig
from narrowpass.irl.features import NUM_FEATURES, pad_absorbing, robot_features
from narrowpass.irl.proposals import PathTrackerMixture
from narrowpass.planning import PlanningProblem, time_parameterize
from narrowpass.world.geometry import CollisionModel

if TYPE_CHECKING:
    from collections.abc import Sequence

    from narrowpass.demos.dataset import DemoDataset, Episode
    from narrowpass.irl.proposals import TrajectorySamples
    from narrowpass.maps.grid import OccupancyGrid
    from narrowpass.world.sim import SimConfig


@dataclass
class ProblemSet:
    """Features of the demonstrations and of the proposal samples, problem by problem."""

    demo_feats: np.ndarray  # (P, T + 1, 2, F) float32
    sample_feats: np.ndarray  # (P, J, T + 1, 2, F) float32
    log_q: np.ndarray  # (P, J) float64
    demo_log_q: np.ndarray  # (P,) log density of each demonstration's actions under its problem's proposal
    sample_positions: np.ndarray  # (P, J, T + 1, 2, 2)
    demo_positions: np.ndarray  # (P, T + 1, 2, 2)
    goals: np.ndarray  # (P, 2, 2)
    # Noisy executions of the demonstrated paths (``IRLConfig.demo_rollouts``; M = 0 when off).
    rollout_feats: np.ndarray  # (P, M, T + 1, 2, F) float32
    rollout_log_q: np.ndarray  # (P, M)

    def positives(self) -> tuple[np.ndarray, np.ndarray]:
        """The loss's demonstrations and their log densities under the proposal: the noisy
        executions when there are any, ``(P, M, T + 1, 2, F), (P, M)``, else the recorded ones."""
        if self.rollout_feats.shape[1]:
            return self.rollout_feats, self.rollout_log_q
        return self.demo_feats, self.demo_log_q

    def __len__(self) -> int:
        return len(self.goals)

    def subset(self, index: Sequence[int] | np.ndarray) -> ProblemSet:
        """The problems ``index`` (a sequence of problem positions), in that order."""
        index = np.asarray(index, dtype=np.int64)
        return ProblemSet(*(getattr(self, f.name)[index] for f in fields(self)))


class HorizonError(ConfigError):
    """Problem ``episode`` does not fit the horizon: its demonstration, or the planner's draws for it, take
    more steps (``field`` ``horizon``, ``reason`` what does not fit; :func:`build_problem_sets` may leave
    such problems out instead)."""

    def __init__(self, episode: int, reason: str) -> None:
        self.episode, self.reason = int(episode), reason
        super().__init__("horizon", f"episode {episode}: {reason}")


class SampleCacheError(NarrowpassError, ValueError):
    """A cached problem's samples are unreadable or do not belong to the dataset; the message names the file."""


# The settings that determine a problem's sample positions (the features are recomputed on load).
_SAMPLE_SETTINGS = ("horizon", "samples_per_problem", "paths_per_problem", "sigma", "proposal", "seed", "demo_rollouts")
_SIM_FIELDS_AFTER_THE_KEY = (("reward", "team_time_penalty", 0.0),)
"""Simulator settings added after :func:`sample_cache_folder`'s key was defined, as ``(section, field, default)``:
left out of the key at their default, so that a cache drawn before they existed is still found (a field that
changes nothing must not send a user's hours of samples to be drawn again); at any other value they are in it.
A cache drawn while such a field was in the key at its default is found too."""
_SAMPLE_ARRAYS = ("demo", "samples", "log_q", "demo_log_q", "rollouts", "rollout_log_q")


def sample_cache_folder(cache: str | Path, dataset: DemoDataset, config: IRLConfig) -> Path:
    """The folder of ``cache`` that holds the samples of ``dataset``'s problems under ``config``:
    named by a hash of the map, the simulator, the expert, how the problems were drawn (scenario
    and seed: datasets that share them share their problems, e.g. 100 and 400 demonstrations of
    the same seed) and the sampling settings, so that other settings never read these samples."""
    full = sim_config_to_dict(dataset.sim_config)
    later = [(section, name) for section, name, default in _SIM_FIELDS_AFTER_THE_KEY if full[section].get(name) == default]
    sim = {section: {k: v for k, v in values.items() if (section, k) not in later} if isinstance(values, dict) else values
           for section, values in full.items()}

    def folder(sim: dict) -> Path:
        key = {"map": dataset.grid.fingerprint(), "sim": sim, "expert": dataset.expert,
               "problems": {"scenario": dataset.scenario, "seed": int(dataset.seed)},
               "samples": {k: getattr(config, k) for k in _SAMPLE_SETTINGS}}
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        return Path(cache) / f"{config.proposal}-{digest}"

    found = folder(sim)
    if later and not found.exists() and folder(full).exists():  # drawn while such a field was in the key
        return folder(full)
    return found


def _save_problem_samples(path: Path, result: tuple) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in zip(_SAMPLE_ARRAYS, result)})
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def _load_problem_samples(path: Path, demo: np.ndarray) -> tuple:
    """One cached problem's samples; refuses a file whose demonstration is not ``demo``."""
    try:
        with np.load(path, allow_pickle=False) as f:
            result = tuple(f[k] for k in _SAMPLE_ARRAYS)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise SampleCacheError(f"{path}: not a readable sample cache file (truncated?): {exc}; remove it") from exc
    if result[0].shape != demo.shape or not np.array_equal(result[0], demo):
        raise SampleCacheError(f"{path}: these samples belong to another demonstration; remove the file")
    return result


def build_problems(dataset: DemoDataset, config: IRLConfig, episodes: list[int] | None = None, progress: bool = True,
                   backend: str = "local", workers: int = 1, cache: str | Path | None = None) -> ProblemSet:
    """Proposal paths, samples and features for the demonstrations ``episodes`` of ``dataset``.

    Problems are independent jobs on the parallel backend of :mod:`narrowpass.core.parallel` (local
    processes or Ray); each is seeded by ``[config.seed, problem_index]``, so the result does not
    depend on the backend or the number of workers.

    With ``cache`` (a folder), each problem's samples are written there (atomically) as soon as
    they are drawn and read back instead of drawn again, so an interrupted build resumes and
    later runs with the same sampling settings (any subset of the problems) start at once; see
    :func:`sample_cache_folder`.
    """
    return build_problem_sets([(dataset, episodes)], config, progress, backend, workers, cache)[0]


def build_problem_sets(parts: Sequence[tuple[DemoDataset, list[int] | None]], config: IRLConfig, progress: bool = True,
                       backend: str = "local", workers: int = 1, cache: str | Path | None = None,
                       dropped: list[tuple[int, int, str]] | None = None) -> list[ProblemSet]:
    """:func:`build_problems` of several datasets (``(dataset, episodes)``, e.g. one per map of a
    collection), every problem of all of them a job of one pool; one :class:`ProblemSet` per dataset,
    each with its own map's features (:func:`concat_problems` joins them for training).

    With ``dropped`` (a list), a problem that does not fit the horizon (:class:`HorizonError`) is left
    out and recorded there as ``(part, episode, reason)``, instead of stopping the build; a part left
    with no problem is an empty :class:`ProblemSet`. The sample cache records such a problem too, so
    that no later run draws it again."""
    plans = []
    done: dict[tuple[int, int], tuple] = {}
    for dataset, episodes in parts:
        episodes = list(range(len(dataset))) if episodes is None else list(episodes)
        folder = sample_cache_folder(cache, dataset, config) if cache is not None else None
        plans.append((dataset, episodes, folder))
    drop = dropped is not None
    unfit: dict[tuple[int, int], str] = {}
    for k, (dataset, episodes, folder) in enumerate(plans):
        for e in episodes if folder is not None else ():
            path, marker = folder / f"episode_{e:06d}.npz", _unfit_marker(folder, e)
            if path.exists():
                done[k, e] = _load_problem_samples(path, pad_absorbing(dataset.episodes[e].positions, config.horizon))
            elif marker.exists():  # found not to fit by an earlier run: not drawn again
                unfit[k, e] = marker.read_text(encoding="utf-8")
                if not drop:
                    raise HorizonError(e, unfit[k, e])
    jobs = [((k, e), (ds.grid, ds.sim_config, ds.expert, ds.episodes[e], config, e), drop)
            for k, (ds, episodes, _) in enumerate(plans) for e in episodes if (k, e) not in done and (k, e) not in unfit]
    if jobs:
        pool = make_backend(backend, workers)
        try:
            for key, (e, res) in tqdm(pool.imap_unordered(_keyed_problem_samples, jobs),
                                      total=sum(len(p[1]) for p in plans), initial=len(done) + len(unfit), desc="IRL samples",
                                      unit="problem", disable=not progress):
                folder = plans[key[0]][2]
                if isinstance(res, str):
                    unfit[key] = res
                    if folder is not None:
                        folder.mkdir(parents=True, exist_ok=True)
                        atomic_write_bytes(_unfit_marker(folder, e), res.encode())
                    continue
                done[key] = res
                if folder is not None:
                    _save_problem_samples(folder / f"episode_{e:06d}.npz", res)
        finally:
            pool.close()
    if dropped is not None:
        dropped += [(k, e, why) for (k, e), why in sorted(unfit.items())]
    return [_problem_set(dataset, kept, {e: done[k, e] for e in kept}, config)
            for k, (dataset, episodes, _) in enumerate(plans) for kept in [[e for e in episodes if (k, e) not in unfit]]]


def _unfit_marker(folder: Path, e: int) -> Path:
    """The sample cache's record that problem ``e`` does not fit the horizon (its text: the reason)."""
    return folder / f"episode_{e:06d}.unfit.txt"


def _keyed_problem_samples(job: tuple[tuple[int, int], tuple, bool]) -> tuple[tuple[int, int], tuple[int, tuple | str]]:
    """Job body of :func:`build_problem_sets`: :func:`_problem_samples`, its key passed back; with ``drop``,
    a problem that does not fit the horizon answers the reason instead."""
    key, args, drop = job
    try:
        return key, _problem_samples(args)
    except HorizonError as exc:
        if not drop:
            raise
        return key, (args[-1], exc.reason)


def _problem_set(dataset: DemoDataset, episodes: list[int], done: dict[int, tuple], config: IRLConfig) -> ProblemSet:
    """The :class:`ProblemSet` of ``episodes`` of ``dataset`` from their drawn samples ``done``."""
    if not episodes:
        return empty_problems(config)
    cfg = dataset.sim_config
    model = CollisionModel(dataset.grid, cfg.robot_size, cfg.margin)
    if config.proposal_tilt:  # after the cache: the pool of draws does not depend on the tilt
        for e in episodes:
            rng = np.random.default_rng([config.seed, dataset.episodes[e].problem_index, 11])
            positions, lq, demo_lq = tilt_planner_samples(done[e][1], done[e][0], config.proposal_tilt, rng)
            done[e] = (done[e][0], positions, lq, demo_lq, *done[e][4:])
    demo_pos_a, samp_pos_a, log_q, demo_lq, roll_pos, roll_lq = (np.stack([np.asarray(done[e][k]) for e in episodes])
                                                                 for k in range(6))
    goals_a = np.stack([dataset.episodes[e].goals for e in episodes])
    demo_f = robot_features(model, demo_pos_a, goals_a, cfg.step_length, cfg.goal_tolerance, config.safety_radius)

    def batch(pos: np.ndarray) -> np.ndarray:
        return problem_features(model, cfg, pos, goals_a, config.safety_radius)

    return ProblemSet(demo_f, batch(samp_pos_a), log_q, demo_lq, samp_pos_a, demo_pos_a, goals_a, batch(roll_pos), roll_lq)


def dataset_parts(datasets: Sequence[DemoDataset], ids: Sequence[int]) -> list[tuple[DemoDataset, list[int]]]:
    """Problems ``ids`` of the datasets' pooled numbering (dataset 0's episodes first, then dataset 1's, ...)
    as ``(dataset, its own episode indices)``, for the datasets that hold any of them, in order."""
    out, first = [], 0
    ids = sorted(int(i) for i in ids)
    for ds in datasets:
        mine = [i - first for i in ids if first <= i < first + len(ds)]
        if mine:
            out.append((ds, mine))
        first += len(ds)
    return out


def empty_problems(config: IRLConfig) -> ProblemSet:
    """A :class:`ProblemSet` of no problem, of ``config``'s horizon and sample count."""
    t1, j, f = config.horizon + 1, config.samples_per_problem, NUM_FEATURES
    return ProblemSet(np.zeros((0, t1, 2, f), np.float32), np.zeros((0, j, t1, 2, f), np.float32), np.zeros((0, j)),
                      np.zeros(0), np.zeros((0, j, t1, 2, 2)), np.zeros((0, t1, 2, 2)), np.zeros((0, 2, 2)),
                      np.zeros((0, config.demo_rollouts, t1, 2, f), np.float32), np.zeros((0, config.demo_rollouts)))


def concat_problems(sets: Sequence[ProblemSet]) -> ProblemSet:
    """The problems of ``sets`` (of one horizon and sample count, e.g. of several maps) as one set, in order."""
    return ProblemSet(*(np.concatenate([getattr(ps, f.name) for ps in sets]) for f in fields(ProblemSet)))


def tilt_planner_samples(positions: np.ndarray, demo: np.ndarray, tilt: float,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Resample one problem's planner draws ``positions (J, T + 1, 2, 2)`` with replacement, with
    probabilities ``p_j ∝ exp(-tilt L_j)`` (``L_j`` the path length of both robots, m). Returns
    the resampled positions, their ``log q`` with ``q = exp(-tilt L) / mean_pool exp(-tilt L)`` the
    density relative to the drawn pool (``= J p_j``), and the same ``log q`` of the demonstration
    ``demo (T + 1, 2, 2)``, which joins the sample set of the importance estimator."""
    def length(pos: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.diff(pos, axis=-3), axis=-1).sum(axis=(-1, -2))

    positions = np.asarray(positions, dtype=np.float64)
    logits = -tilt * length(positions)
    log_mean = logits.max() + np.log(np.mean(np.exp(logits - logits.max())))
    log_q = logits - log_mean
    idx = rng.choice(len(positions), size=len(positions), replace=True, p=np.exp(log_q) / len(positions))
    return positions[idx], log_q[idx], float(-tilt * length(np.asarray(demo, dtype=np.float64)) - log_mean)


def _problem_samples(job: tuple[OccupancyGrid, SimConfig, dict, Episode, IRLConfig, int]) -> tuple[int, tuple]:
    """One problem's ``(demo positions, sample positions, log q, demo log q, rollout positions, rollout log q)``."""
    grid, cfg, expert_dict, ep, config, e = job
    rng = np.random.default_rng([config.seed, ep.problem_index])
    problem = PlanningProblem(grid, ep.starts, ep.goals, robot_size=cfg.robot_size, margin=cfg.margin)
    if len(ep.positions) > config.horizon + 1:
        raise HorizonError(e, f"its demonstration has {len(ep.positions) - 1} steps, more than the horizon of "
                              f"{config.horizon}; a longer horizon fits it")
    demo = pad_absorbing(ep.positions, config.horizon)
    no_rollouts = (np.zeros((0, config.horizon + 1, 2, 2)), np.zeros(0))
    if config.proposal == "planner":
        samples = planner_samples(problem, grid, cfg, expert_dict, config, rng, e)
        return e, (demo, samples, np.zeros(config.samples_per_problem), 0.0, *no_rollouts)
    # Planner paths improved for the expert's cost keep clear of corners, which a noisy tracker
    # with blocked-move dynamics would otherwise get stuck on.
    expert = replace(ExpertConfig.from_dict(expert_dict), candidates=config.paths_per_problem)
    step = 0.9 * cfg.step_length  # leave the tracker room to catch up
    found, _, _, _ = candidate_paths(problem, expert, step, rng)
    paths = [time_parameterize(p, step) for p in found if p is not None]
    if not paths:
        raise ConfigError("dataset", f"episode {e}: the planner found no proposal path for its problem")
    # The demonstration's own path is one more component (it "stands for the demos"), so that the
    # demonstration itself can join the sample set with an exact density.
    mixture = PathTrackerMixture([*paths, demo.reshape(-1, 4)], cfg, sigma=config.sigma)
    s = mixture.sample(grid, ep.starts, ep.goals, config.samples_per_problem, config.horizon, rng)
    d_goal = np.linalg.norm(demo[:-1] - ep.goals, axis=-1)
    demo_active = np.cumsum(d_goal <= cfg.goal_tolerance, axis=0) == 0  # parked after the first arrival
    demo_u = np.zeros((config.horizon, 2, 2))
    demo_u[: len(ep.actions)] = np.arctanh(np.clip(ep.actions / cfg.vmax, -1 + 1e-12, 1 - 1e-12))
    demo_active[len(ep.actions):] = False
    demo_lq = float(mixture.log_density(demo[None], demo_u[None], demo_active[None])[0])
    rollouts = no_rollouts
    log_q = s.log_q
    if config.demo_rollouts:
        r = mixture.sample(grid, ep.starts, ep.goals, config.demo_rollouts, config.horizon, rng,
                           component=mixture.num_components - 1)
        # J mixture draws and M draws of the demonstration's component form one sample of the
        # mixture q = (J q_mix + M q_demo) / (J + M); every sample gets that density.
        j, m = config.samples_per_problem, config.demo_rollouts

        def pooled(x: TrajectorySamples) -> np.ndarray:
            comp = mixture.component_log_density(x.positions, x.u, x.active)
            return np.logaddexp(np.log(j / (j + m)) + x.log_q, np.log(m / (j + m)) + comp[:, -1])

        log_q = pooled(s)
        rollouts = (r.positions, pooled(r))
    return e, (demo, s.positions, log_q, demo_lq, *rollouts)


def planner_samples(problem: PlanningProblem, grid: OccupancyGrid, cfg: SimConfig, expert_dict: dict, config: IRLConfig,
                    rng: np.random.Generator, episode: int) -> np.ndarray:
    """``(J, T + 1, 2, 2)``: fresh draws of the expert's candidate paths for ``problem`` (the same
    planner, cost-aware smoothing, speed and execution as the demonstrations), padded to the horizon.
    Draws that do not fit the horizon or that the simulator rejects are replaced by new ones."""
    expert = ExpertConfig.from_dict(expert_dict)
    step = expert.speed_fraction * cfg.step_length
    out: list[np.ndarray] = []
    for _ in range(3):
        need = config.samples_per_problem - len(out)
        found, _, _, _ = candidate_paths(problem, replace(expert, candidates=need), step, rng)
        for path in found:
            if path is None:
                continue
            try:
                positions, _ = path_to_steps(time_parameterize(path, step), problem.goals, grid, cfg)
            except DemonstrationError:
                continue
            if len(positions) <= config.horizon + 1:
                out.append(pad_absorbing(positions, config.horizon))
        if len(out) == config.samples_per_problem:
            return np.stack(out)
    raise HorizonError(episode, f"{len(out)} of {config.samples_per_problem} planner samples fit the horizon of "
                                f"{config.horizon} steps (a longer horizon fits more)")


def problem_features(model: CollisionModel, sim_config: SimConfig, positions: np.ndarray, goals: np.ndarray,
                     safety_radius: float) -> np.ndarray:
    """Features ``(P, J, T + 1, 2, F)`` of ``J`` trajectories per problem: ``positions (P, J, T + 1, 2, 2)``,
    goals ``(P, 2, 2)``."""
    p, m = positions.shape[:2]
    if m == 0:
        return np.zeros((p, 0, positions.shape[2], 2, NUM_FEATURES), dtype=np.float32)
    f = robot_features(model, positions.reshape(p * m, *positions.shape[2:]), np.repeat(goals, m, axis=0),
                       sim_config.step_length, sim_config.goal_tolerance, safety_radius)
    return f.reshape(p, m, *f.shape[1:])


def with_samples(problems: ProblemSet, features: np.ndarray, log_q: np.ndarray, positions: np.ndarray) -> ProblemSet:
    """``problems`` with ``J'`` more samples per problem from another proposal (features ``(P, J', T + 1, 2, F)``,
    ``log_q (P, J')`` under *that* proposal, positions ``(P, J', T + 1, 2, 2)``).

    Each sample keeps the density of the proposal it came from: the loss's
    ``log mean_j exp(R(tau_j) - log q_{k(j)}(tau_j))`` is then the stratified importance-sampling
    estimate ``sum_k (J_k / J) Z_k`` of ``Z``, unbiased because each stratum's estimate is, so no
    proposal's density is needed at another proposal's samples.
    """
    return replace(problems, sample_feats=np.concatenate([problems.sample_feats, features], axis=1),
                   log_q=np.concatenate([problems.log_q, log_q], axis=1),
                   sample_positions=np.concatenate([problems.sample_positions, positions], axis=1))
