"""DAgger for the masked policy, with the demonstrations' expert as the interactive expert
(Ross, Gordon & Bagnell 2011, "A reduction of imitation learning and structured prediction to
no-regret online learning", Alg. 3.1 with beta_1 = 1 and beta_n = 0 after).

The planner behind the demonstrations can label any state, so the policy need not stay on the
expert's states as behaviour cloning does. With ``D_0`` the robot steps of the demonstrations
(``bc.demos`` and ``bc.more_demos``; :func:`narrowpass.rl.bc.masked_demonstration_steps`):

0. ``pi_0`` = behaviour cloning on ``D_0`` (a fresh network, seeded).
1. For ``n = 1 .. iterations``:

   a. roll ``pi_{n-1}`` out alone (each robot samples from its own masked distribution, as at
      execution) for ``rollout_steps`` agent steps in ``num_worlds`` worlds of the reference map,
      swap and follow problems mixed, drawn from training seeds;
   b. at every ``label_every``-th world step, the expert plans from where both robots stand to
      their goals (:func:`narrowpass.experts.expert.expert_path`, ``mode="best"`` of
      ``candidates`` RRT-Connect solutions, each shortcut ``expert_rounds`` times for ``c*``);
      each robot still on its way is labelled with the valid action (under its own mask) nearest
      to its first step's velocity on that path, the same rule that turns a demonstration into
      actions;
   c. ``D_n = D_{n-1}`` plus these labelled states; ``pi_n`` = ``epochs`` epochs of the masked
      cross-entropy on ``D_n``, continuing from ``pi_{n-1}``, keeping the epoch with the best
      log-likelihood on the demonstrations' held-out split.

The environment steps are counted (2 agent steps per world step, as the fast learner counts
them), so DAgger is compared with PPO at the same budget. A state the expert cannot plan from
(out of its time budget) gets no label and is counted.

The labels do not steer the rollout (the policy acts), so the states of an iteration are labelled
together after its rollout, each by its own generator (spawned from the iteration's expert
generator, in state order), as independent jobs on the one parallel layer
(:class:`~narrowpass.core.parallel.ParallelConfig`: local processes or Ray tasks): the labels are
the same whatever the number of workers and the backend.

Files in ``out``: ``labels_<n>.npz`` (the states labelled in iteration ``n``: uint8 views, goal
inputs, masks, targets), ``policy.pt`` (the last finished iteration's policy,
:func:`~narrowpass.rl.masked_policy.save_masked_policy`, with the records of the iterations it
has seen) and ``dagger.json`` (a readable copy of those records). Every file is written
atomically; rerunning the same config resumes after the last iteration recorded in
``policy.pt``, and a larger ``iterations`` goes on. The expert runs on an iteration budget
(``expert_iterations``), so its labels, and a resumed run, do not depend on the machine's load.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, is_dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from narrowpass.core.errors import ConfigError
from narrowpass.core.fileio import atomic_write_bytes, load_npz_arrays, save_npz_arrays
from narrowpass.core.parallel import ParallelConfig, make_backend
from narrowpass.core.scalars import ScalarLog, tensorboard_folder
from narrowpass.demos import load_datasets
from narrowpass.experts.expert import ExpertConfig, TeacherPlan, expert_path, teacher_plan
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.planning.simplify import time_parameterize
from narrowpass.planning.space import PlanningProblem
from narrowpass.rl import torch_threads
from narrowpass.rl.bc import fit_masked_steps, masked_demonstration_steps, split_demonstrations
from narrowpass.rl.config import SCENARIO_MIXES, BCConfig, DAggerConfig
from narrowpass.rl.frame_stack import stack_frames
from narrowpass.rl.map_mix import MapMixVecEnv
from narrowpass.rl.masked_policy import (
    MaskedPolicy,
    MaskedPolicyController,
    expand_frames,
    load_masked_policy,
    nested_policy_fields,
    save_masked_policy,
)
from narrowpass.rl.vec_env import RobotSlotVecEnv
from narrowpass.world.actions import nearest_valid_action
from narrowpass.world.sim import SimConfig

LABEL_JOBS_PER_WORKER = 16
"""Jobs of consecutive states per worker in one labelling (an iteration's ~1,000 states: jobs of
about a second): the transfer of a job is small beside its plans, and the workers finish together."""


def expert_action_labels(grid: OccupancyGrid | Sequence[OccupancyGrid], sim_config: SimConfig, positions: np.ndarray,
                         goals: np.ndarray, active: np.ndarray, masks: np.ndarray, velocities: np.ndarray,
                         candidates: int, expert_rounds: int, expert_iterations: int, rng: np.random.Generator,
                         parallel: ParallelConfig | None = None, progress: bool = False,
                         map_index: np.ndarray | None = None, teacher: str = "expert",
                         teacher_time: float = 5.0) -> tuple[np.ndarray, int, dict[str, int]]:
    """``(targets (N, 2) int, failures, solved_by)``: the teacher's action for each robot of ``N`` joint states.

    ``grid``: the states' map, or one map per entry of ``map_index (N,)`` (states on many maps).
    ``teacher``: ``"expert"``, the demonstrations' expert (the best of ``candidates`` RRT-Connect
    solutions under ``expert_iterations``, each shortcut ``expert_rounds`` times for ``c*``), or
    ``"joint"``, :func:`~narrowpass.experts.expert.teacher_plan` (M*, prioritized, RRT-Connect, the
    first that solves within ``teacher_time`` s each); ``solved_by`` counts the plans per planner.

    ``positions``/``goals`` ``(N, 2, 2)``, ``active (N, 2)`` (robots still on their way; the others
    are parked and get ``-1``), ``masks (N, 2, K)`` each robot's own valid actions, ``velocities
    (K, 2)`` the action set in units of ``vmax``. The label is the valid action nearest to the
    robot's first step on the expert's path, time-parameterized at the demonstrations' speed. The
    joint planner does not know that a parked robot cannot move (absorbing goal), so a path on
    which a parked robot leaves its goal tolerance (to make way) is not one the robots can follow;
    such states, and states the expert finds no path from, get ``-1`` for both robots and are
    counted in ``failures``.

    State ``n``'s expert draws from ``rng.spawn(N)[n]``, so the labels do not depend on how the
    states are shared among ``parallel``'s workers (default: one, in this process).
    """
    parallel = parallel or ParallelConfig()
    n = len(positions)
    grids = [grid] if isinstance(grid, OccupancyGrid) else list(grid)
    map_index = np.zeros(n, dtype=np.int64) if map_index is None else np.asarray(map_index, dtype=np.int64)
    generators = rng.spawn(n)
    in_caller = parallel.backend == "local" and parallel.workers == 1
    size = max(n, 1) if in_caller else max(1, -(-n // (LABEL_JOBS_PER_WORKER * parallel.workers)))
    jobs = []
    for m in np.unique(map_index):  # a job holds states of one map, consecutive in state order
        rows = np.flatnonzero(map_index == m)
        for part in range(0, len(rows), size):
            r = rows[part:part + size]
            jobs.append(LabelJob(r, grids[int(m)], sim_config, positions[r], goals[r], active[r], masks[r], velocities,
                                 candidates, expert_rounds, expert_iterations, [generators[i] for i in r], teacher,
                                 teacher_time))
    targets = np.full((n, 2), -1, dtype=np.int64)
    failures, solved_by = 0, {}
    backend = make_backend(parallel.backend, parallel.workers, parallel.address)
    try:
        with tqdm(total=n, desc="expert labels", unit="state", disable=not progress) as bar:
            for rows, chunk, failed, by in backend.imap_unordered(label_states, jobs):
                targets[rows] = chunk
                failures += failed
                for name, count in by.items():
                    solved_by[name] = solved_by.get(name, 0) + count
                bar.update(len(chunk))
    finally:
        backend.close()
    return targets, failures, dict(sorted(solved_by.items()))


@dataclass(frozen=True)
class LabelJob:
    """Job: :func:`expert_action_labels` of the states ``rows`` given here (of one map), each with its generator."""

    rows: np.ndarray
    grid: OccupancyGrid
    sim_config: SimConfig
    positions: np.ndarray
    goals: np.ndarray
    active: np.ndarray
    masks: np.ndarray
    velocities: np.ndarray
    candidates: int
    expert_rounds: int
    expert_iterations: int
    generators: list[np.random.Generator]
    teacher: str = "expert"
    teacher_time: float = 5.0


def label_states(job: LabelJob) -> tuple[np.ndarray, np.ndarray, int, dict[str, int]]:
    """Job body: ``(rows, targets (n, 2), failures, solved_by)`` of the job's states (see :func:`expert_action_labels`)."""
    expert = ExpertConfig(mode="best", candidates=job.candidates, smoothing_rounds=job.expert_rounds,
                          iterations=job.expert_iterations)
    cfg, step = job.sim_config, job.sim_config.step_length
    targets = np.full((len(job.positions), 2), -1, dtype=np.int64)
    failures, solved_by = 0, {}
    for n, rng in enumerate(job.generators):
        active, goals = job.active[n], job.goals[n]
        if not active.any():
            continue
        problem = PlanningProblem(job.grid, job.positions[n], goals, cfg.robot_size, cfg.margin)
        if job.teacher == "joint":
            choice = teacher_plan(problem, job.teacher_time, seed=int(rng.integers(2**31)))
        else:
            choice = expert_path(problem, expert, expert.speed_fraction * step, rng)
        if isinstance(choice, str):
            failures += 1
            continue
        name = choice.planner if isinstance(choice, TeacherPlan) else "expert"
        steps = time_parameterize(choice.path, expert.speed_fraction * step).reshape(-1, 2, 2)
        parked = ~active
        if parked.any() and (np.linalg.norm(steps[:, parked] - goals[parked], axis=-1) > cfg.goal_tolerance).any():
            failures += 1
            continue
        first = (steps[1] - steps[0]) / step if len(steps) > 1 else np.zeros((2, 2))
        targets[n, active] = nearest_valid_action(job.velocities, first[active], job.masks[n, active])
        solved_by[name] = solved_by.get(name, 0) + 1
    return job.rows, targets, failures, solved_by


class DAggerStateError(ConfigError):
    """A DAgger run's files in ``out`` are unreadable or belong to another config."""

    def __init__(self, message: str) -> None:
        super().__init__("out", message)


_LABELS = ("image", "goal", "mask", "target")


def _load_labels(path: Path) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """An iteration's labels and, per label, whether its episode failed (files written before
    ``failure_repeat`` existed have no ``failed``: none counts as failed)."""
    data = load_npz_arrays(path, _LABELS, "DAgger label file", DAggerStateError)
    with np.load(path, allow_pickle=False) as f:
        failed = f["failed"] if "failed" in f.files else np.zeros(len(data["target"]), dtype=bool)
    return tuple(data[k] for k in _LABELS), failed


def _rollout_and_label(policy: MaskedPolicy, config: DAggerConfig, iteration: int, progress: bool,
                       parallel: ParallelConfig) -> tuple[tuple[np.ndarray, ...], np.ndarray, dict]:
    """Step (a) and (b) of the module docstring for one iteration: the labelled states, whether each
    comes from an episode the policy failed, and a record."""
    pc, seed = policy.config, config.bc.seed
    sim_config = SimConfig(view_pixels=pc.view_pixels, max_steps=config.max_steps, absorbing_goal=pc.parked_at_goal)
    env_seed = seed * 1_000 + iteration
    if config.maps == "mix":
        env = MapMixVecEnv(config.map_mix, sim_config, num_worlds=config.num_worlds, seed=env_seed, guidance=pc.guidance,
                           guidance_field=pc.guidance_field)
    else:
        env = RobotSlotVecEnv(scenario=SCENARIO_MIXES[config.scenario], config=sim_config,
                              num_worlds=config.num_worlds, seed=env_seed)
    env = stack_frames(env, pc.frames)  # the policy's own last views (one: the env itself)
    controller = MaskedPolicyController(policy)
    rng = np.random.default_rng([seed, iteration, 0])
    expert_rng = np.random.default_rng([seed, iteration, 1])
    obs = env.reset()
    w = config.num_worlds
    world_steps = -(-config.rollout_steps // (2 * w))
    visited: list[tuple[np.ndarray, ...]] = []  # (image, goal, mask, positions, goals, active, map, episode) per labelled step
    grids: dict[object, OccupancyGrid] = {}
    episode_of = np.arange(w)  # each world's current episode, numbered over the rollout
    next_episode, failed_episodes = w, set()
    episodes = successes = 0
    t0 = time.perf_counter()
    for t in tqdm(range(world_steps), desc=f"DAgger {iteration} rollouts", unit="step", disable=not progress):
        mask = env.action_masks(pc.actions, pc.mask_rule)
        if t % config.label_every == 0:
            sim = env.sim
            keys = env.map_of.copy() if config.maps == "mix" else np.zeros(w, dtype=np.int64)
            for k in np.unique(keys):
                if int(k) not in grids:
                    grids[int(k)] = sim.grid_of(int(np.flatnonzero(keys == k)[0])) if config.maps == "mix" else sim.grid
            visited.append(tuple(np.array(a) for a in (obs["image"], obs["goal"], mask, sim.positions, sim.goals,
                                                         sim.active, keys, episode_of)))
        index = controller(obs["image"].reshape(w, 2, *obs["image"].shape[1:]), obs["goal"].reshape(w, 2, -1),
                           mask.reshape(w, 2, -1), rng)
        obs, _, dones, infos = env.step(pc.actions.velocities[index].reshape(-1, 2))
        for k in np.flatnonzero(dones)[::2]:
            episodes += 1
            success = bool(infos[k]["episode"]["success"])
            successes += success
            if not success:
                failed_episodes.add(int(episode_of[k // 2]))
            episode_of[k // 2] = next_episode
            next_episode += 1
    rollout_s = time.perf_counter() - t0
    image, goal, mask, positions, goals, active, keys, episode = (np.concatenate(parts) for parts in zip(*visited))
    order = sorted(grids)
    map_index = np.searchsorted(np.array(order), keys)
    t_e = time.perf_counter()
    targets, failures, solved_by = expert_action_labels(
        [grids[k] for k in order], env.sim.config, positions, goals, active, mask.reshape(len(positions), 2, -1),
        pc.actions.velocities, config.candidates, config.expert_rounds, config.expert_iterations, expert_rng, parallel,
        progress, map_index=map_index, teacher=config.teacher, teacher_time=config.teacher_time)
    rows = np.flatnonzero(targets.reshape(-1) >= 0)
    labels = (image[rows], goal[rows], mask[rows], targets.reshape(-1)[rows])
    failed = np.isin(np.repeat(episode, 2), np.array(sorted(failed_episodes), dtype=np.int64))[rows]
    record = {"iteration": iteration, "env_steps": 2 * w * world_steps, "labels": int(len(labels[3])),
              "labelled_states": int(len(positions)), "expert_failures": int(failures), "solved_by": solved_by,
              "labels_from_failed_episodes": int(failed.sum()), "rollout_episodes": episodes,
              "rollout_success": successes / episodes if episodes else None, "maps": len(order),
              "rollout_s": rollout_s, "expert_s": time.perf_counter() - t_e, "expert_workers": parallel.workers}
    return labels, failed, record


def train_dagger(config: DAggerConfig, out: str | Path, progress: bool = True, command: str = "",
                 threads: int | None = 1, parallel: ParallelConfig | None = None) -> Path:
    """Run (or resume) DAgger; returns ``<out>/policy.pt`` (see the module docstring). The expert's
    labels are planned on ``parallel``'s workers (default: one, in this process); they, and so the
    run, do not depend on them."""
    parallel = parallel or ParallelConfig()
    if config.init_policy:  # pi_0's network is the checkpoint's: the run's policy config is its config
        initial, _ = load_masked_policy(config.init_policy)
        if config.bc.policy.frames > 1 and initial.config.frames == 1:  # widened, its outputs unchanged
            initial = expand_frames(initial, config.bc.policy.frames)
        config = replace(config, bc=replace(config.bc, policy=initial.config))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # The finished iterations are those recorded *inside* policy.pt (written atomically with the
    # weights), so a stop between writing the policy and dagger.json loses nothing.
    policy, records = None, []
    if (out / "policy.pt").exists():
        policy, meta = load_masked_policy(out / "policy.pt")
        records = list(meta.get("history") or [])
        if (meta.get("algo") != "dagger" or not records or not isinstance(records[0].get("config"), dict)
                or _config_record(records[0]["config"]) != _config_record(config)):
            raise DAggerStateError(f"{out} holds another run (its policy.pt is not this DAgger config's); "
                                   "use a new --out")
        if policy.config != config.bc.policy:
            raise DAggerStateError(f"{out / 'policy.pt'} is not this config's policy")
    with torch_threads(threads), ScalarLog(tensorboard_folder(out)) as scalars:  # bc/* per epoch, dagger/* per iteration
        bc = config.bc
        pc = bc.policy
        if bc.demos:
            ds = load_datasets(bc.datasets, load_observations=False)
            train_ids, val_ids = split_demonstrations(len(ds), bc, np.random.default_rng(bc.seed))
            demo_train = masked_demonstration_steps(ds, train_ids, pc.actions, pc.view_pixels, pc.mask_rule, pc.guidance,
                                                    pc.guidance_field)
            demo_val = masked_demonstration_steps(ds, val_ids, pc.actions, pc.view_pixels, pc.mask_rule, pc.guidance,
                                                  pc.guidance_field) if val_ids else None
        else:  # from --init-policy alone: the labels of one world in VALIDATION_EVERY score the fits
            demo_train = demo_val = None
        if policy is None and config.init_policy:
            policy = initial
            records = [{"iteration": 0, "config": _config_record(config), "env_steps": 0, "labels": 0,
                        "init_policy": config.init_policy}]
            _finish_iteration(out, policy, records, config, command)
        elif policy is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(bc.seed)
                policy = MaskedPolicy(pc)
            t0 = time.perf_counter()
            history = fit_masked_steps(policy, demo_train, demo_val, bc, np.random.default_rng([bc.seed, 0, 2]),
                                       progress, scalars)
            records = [{"iteration": 0, "config": _config_record(config), "env_steps": 0, "labels": 0,
                        "demo_steps": int(len(demo_train[3])), "bc": _best_epoch(history), "fit_s": time.perf_counter() - t0}]
            _finish_iteration(out, policy, records, config, command)
        aggregate = [] if demo_train is None else [demo_train]
        held_out = []
        hold_out = not bc.demos
        for n in range(1, len(records)):
            train, val = _split_labels(*_load_labels(out / f"labels_{n:02d}.npz"), config, hold_out)
            aggregate.append(train)
            held_out += [val] if val is not None else []
        for n in range(len(records), config.iterations + 1):
            labels, failed, record = _rollout_and_label(policy, config, n, progress, parallel)
            save_npz_arrays(out / f"labels_{n:02d}.npz", compressed=True, failed=failed, **dict(zip(_LABELS, labels)))
            train, val = _split_labels(labels, failed, config, hold_out)
            aggregate.append(train)
            held_out += [val] if val is not None else []
            data = tuple(np.concatenate(parts) for parts in zip(*aggregate))
            val_data = tuple(np.concatenate(parts) for parts in zip(*held_out)) if hold_out else demo_val
            t0 = time.perf_counter()
            history = fit_masked_steps(policy, data, val_data, replace(bc, epochs=config.epochs),
                                       np.random.default_rng([bc.seed, n, 2]), progress, scalars,
                                       first_epoch=bc.epochs + (n - 1) * config.epochs)
            record.update({"aggregate": int(len(data[3])), "validation": int(len(val_data[3])) if val_data else 0,
                           "bc": _best_epoch(history), "fit_s": time.perf_counter() - t0,
                           "env_steps_total": records[-1].get("env_steps_total", 0) + record["env_steps"]})
            records.append(record)
            scalars.add("dagger", {k: v for k, v in record.items() if k not in ("iteration", "bc")}, n)
            _finish_iteration(out, policy, records, config, command)
    return out / "policy.pt"


VALIDATION_EVERY = 10
"""Without demonstrations, every tenth labelled state of an iteration (in state order) is held out to
score the fits (the kept epoch is the one with the best log-likelihood there)."""


def _split_labels(labels: tuple[np.ndarray, ...], failed: np.ndarray, config: DAggerConfig,
                  hold_out: bool) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...] | None]:
    """``(train, validation)`` of one iteration's labels: with ``hold_out`` every
    :data:`VALIDATION_EVERY`-th is held out; the training part holds each label of a failed episode
    ``config.failure_repeat`` times (the aggregate oversamples the policy's failures)."""
    keep = np.ones(len(labels[3]), dtype=bool)
    if hold_out:
        keep = np.arange(len(labels[3])) % VALIDATION_EVERY != VALIDATION_EVERY - 1
    repeat = np.where(failed[keep], config.failure_repeat, 1)
    train = tuple(np.repeat(x[keep], repeat, axis=0) for x in labels)
    return train, (tuple(x[~keep] for x in labels) if hold_out else None)


def _best_epoch(history: list[dict]) -> dict:
    """The epoch whose weights behaviour cloning kept (best held-out log-likelihood; else the last)."""
    scored = [h for h in history if "val_log_lik" in h]
    return max(scored, key=lambda h: h["val_log_lik"]) if scored else history[-1]


_FLAT_BC_FIELDS = {"demos": "demos", "bc_epochs": "epochs", "batch_size": "batch_size", "lr": "lr", "policy": "policy",
                   "seed": "seed"}
"""``{field of a flat DAgger config record: its field in the nested BCConfig}``."""


def _nested_bc_fields(saved: dict) -> dict:
    """``saved``, a DAgger config record (JSON), as this version writes it: one written before the
    behaviour cloning's config nested in DAgger's (issue 29: ``demos``, ``bc_epochs``,
    ``batch_size``, ``lr``, ``seed`` and the policy at its top level; the policy's own fields flat
    before that, :func:`~narrowpass.rl.masked_policy.nested_policy_fields`) gets them moved into its
    ``"bc"``, a complete config (the fields it lacks at their defaults)."""
    if isinstance(saved.get("bc"), dict):
        out = dict(saved)
    else:
        flat = nested_policy_fields(saved)
        out = {k: v for k, v in flat.items() if k not in _FLAT_BC_FIELDS}
        out["bc"] = {**json.loads(json.dumps(asdict(BCConfig()))),
                     **{new: flat[old] for old, new in _FLAT_BC_FIELDS.items() if old in flat}}
    return _with_defaults(out, DAggerConfig)


def _with_defaults(record: dict, config: type) -> dict:
    """``record`` (a config of class ``config`` as JSON) with the fields it lacks, nested configs'
    included, at their defaults: a record written before a field existed (``frames``, ``teacher``,
    ``families``, ...) reads as the run it was."""
    out = dict(record)
    for f in fields(config):
        nested_config = f.default_factory if is_dataclass(f.default_factory) else None  # core.options.nested
        if f.name not in out:
            default = f.default if nested_config is None else asdict(nested_config())
            out[f.name] = json.loads(json.dumps(default))
        elif nested_config is not None and isinstance(out[f.name], dict):
            out[f.name] = _with_defaults(out[f.name], nested_config)
    return out


def _config_record(config: DAggerConfig | dict) -> dict:
    """The settings that decide the run (``iterations`` may grow on resume), as JSON; a record of
    an earlier layout is read as this version writes it (:func:`_nested_bc_fields`)."""
    record = _nested_bc_fields(config) if isinstance(config, dict) else json.loads(json.dumps(asdict(config)))
    return {k: v for k, v in record.items() if k != "iterations"}


def _finish_iteration(out: Path, policy: MaskedPolicy, records: list[dict], config: DAggerConfig, command: str) -> None:
    save_masked_policy(out / "policy.pt", policy.eval(), {"command": command, "algo": "dagger",
                                                          "config": asdict(config), "history": records})
    atomic_write_bytes(out / "dagger.json", json.dumps(records, indent=1).encode())
