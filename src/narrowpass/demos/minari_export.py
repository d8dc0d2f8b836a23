"""Export a demonstration dataset to Minari (Farama's offline-RL format) through the Gymnasium env.

Each demonstration becomes one Minari episode of the joint env ``narrowpass/NarrowPass-v0``
(:class:`~narrowpass.envs.gymnasium.NarrowPassEnv`, one agent for both robots), recorded by
replaying the demonstration's actions through the very env the dataset's ``env_spec`` names, so
what the dataset holds is what that env returns:

* observations: ``image`` uint8 ``(8, P, P)`` and ``goal`` float32 ``(10,)`` (with guidance, the
  default; ``(6,)`` without), robot 0's then robot 1's (``image.reshape(2, 4, P, P)[i]`` and
  ``goal.reshape(2, -1)[i]`` are robot ``i``'s own input, the shared policy's);
* actions: float32 ``(4,)``, ``(vx0, vy0, vx1, vy1)`` in m/s;
* rewards: the env's hand-written reward (both robots' summed);
* terminations on the last step (both robots at their goals), never truncation;
* infos (``T + 1`` rows, the first after reset): the env's ``positions``, ``goals``, ``at_goal``,
  ``rewards`` (per robot), ``collisions``, ``step``, ``action_mask`` (each robot's valid moves among
  the 25 velocities of :data:`narrowpass.envs.world.MASK_ACTIONS`), and ``expert_step_cost``
  ``(2,)``, each robot's share of the expert's known cost ``c*`` for the step (0 after reset; the
  episode's rows sum to its ``c*``);
* each episode's reset ``seed`` and ``options`` (its ``starts`` and ``goals``).

Why joint episodes and not one per robot: a single-robot episode is reproducible only in an env
that also drives the other robot along its recorded moves; Minari stores per-episode options as
HDF5 attributes, which refuse more than 64 kB (a long demonstration's moves), and an env whose
other robot needs a script cannot serve as the evaluation env. The joint env reproduces every
episode from its starts and goals alone.

``env_spec`` is the recording env: the demonstrations' map (the built-in ``narrow_passage`` by
name, any other grid embedded, :func:`narrowpass.envs.world.embedded_map`), scenario and simulator
settings as executed (:func:`narrowpass.experts.convert.demo_sim_config`: no parking at the goal,
no step limit) at ``view_pixels``; ``eval_env`` the same env with :class:`~narrowpass.world.sim.SimConfig`'s
defaults for those (robots parked at their goals, 400 steps), the task a policy trained on the data is
evaluated on.

Written with the ``hdf5`` backend and ``jpeg_encoding=False`` (JPEG is lossy and would change the
views); ``MINARI_DATASETS_PATH`` chooses the folder, as in Minari. A dataset id that exists is
refused before any work; an export that fails leaves no dataset folder behind.
"""

from __future__ import annotations

import importlib.metadata
import shutil
import subprocess
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from narrowpass.core.errors import ConfigError, check_choice, check_number, require
from narrowpass.demos.dataset import DemoDataset, Episode
from narrowpass.envs.registration import ENV_ID
from narrowpass.envs.world import embedded_map
from narrowpass.experts.convert import DemonstrationError, demo_sim_config
from narrowpass.experts.expert import ExpertConfig
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.problems import resolve_map
from narrowpass.world.sim import VIEW_PIXELS, SimConfig, sim_config_to_dict

SCENARIOS = ("swap", "follow", "random")
INFO_KEYS = ("positions", "goals", "at_goal", "rewards", "collisions", "step", "action_mask")
"""The env's info entries kept per step (``expert_step_cost`` is added beside them)."""
TASK_SETTINGS = ("absorbing_goal", "collision", "max_steps")
"""The settings demonstrations are executed without (:func:`~narrowpass.experts.convert.demo_sim_config`):
the evaluation env has :class:`~narrowpass.world.sim.SimConfig`'s defaults for them."""
REPLAY_TOLERANCE = 1e-6
"""Metres a replayed position may differ from the demonstration's (its actions are stored as float32)."""


@dataclass(frozen=True)
class MinariExport:
    """How demonstrations become a Minari dataset (module docstring)."""

    view_pixels: int = 25  # the views' resolution (100, 50 or 25; 25 is the shipped policy's, 5 kB a step)
    guidance: bool = True  # each robot's guidance direction in its goal input (what the shipped policy takes)
    author: str = "narrowpass"
    author_email: str = "not given"  # Minari asks for a contact; pass yours
    code_permalink: str | None = None  # None: the installed narrowpass version and its git commit, when known
    episodes_per_write: int = 16  # demonstrations held in memory between writes

    def __post_init__(self) -> None:
        check_choice("view_pixels", self.view_pixels, VIEW_PIXELS)
        if not isinstance(self.guidance, bool):
            raise ConfigError("guidance", f"must be True or False, got {self.guidance!r}")
        for name in ("author", "author_email"):
            if not (isinstance(getattr(self, name), str) and getattr(self, name).strip()):
                raise ConfigError(name, f"must be a non-empty string, got {getattr(self, name)!r}")
        if self.code_permalink is not None and not (isinstance(self.code_permalink, str) and self.code_permalink.strip()):
            raise ConfigError("code_permalink", f"must be a non-empty string or None, got {self.code_permalink!r}")
        check_number("episodes_per_write", self.episodes_per_write, positive=True, integer=True)


def code_version() -> str:
    """``narrowpass <version>``, with ``git <describe>`` when the package is run from its own checkout
    (``src/narrowpass`` beside ``pyproject.toml`` and ``.git``; never the commit of a repository an
    installed copy happens to sit in)."""
    text = f"narrowpass {importlib.metadata.version('narrowpass')}"
    checkout = Path(__file__).resolve().parents[3]
    if not ((checkout / "pyproject.toml").is_file() and (checkout / ".git").exists()):
        return text
    try:
        described = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=checkout,
                                   capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return text
    commit = described.stdout.strip()
    return f"{text}, git {commit}" if described.returncode == 0 and commit else text


def env_kwargs(ds: DemoDataset, settings: MinariExport, recording: bool) -> dict[str, Any]:
    """``gymnasium.make(ENV_ID, **kwargs)`` arguments of ``ds``'s env, as JSON values: the recording env
    (the demonstrations' execution settings) or the evaluation env (:data:`TASK_SETTINGS` at their defaults)."""
    if ds.scenario not in SCENARIOS:
        raise ConfigError("scenario", f"the dataset's scenario {ds.scenario!r} is not one env scenario "
                                      f"({', '.join(SCENARIOS)}); export datasets of one scenario each")
    reference, _ = resolve_map("narrow_passage")
    config = demo_sim_config(ds.sim_config)  # what the dataset records, whatever the run's settings were
    if not recording:
        config = replace(config, **{name: getattr(SimConfig(), name) for name in TASK_SETTINGS})
    return {"map": "narrow_passage" if ds.grid == reference else embedded_map(ds.grid), "scenario": ds.scenario,
            "config": sim_config_to_dict(replace(config, view_pixels=settings.view_pixels)),
            "guidance": settings.guidance}


def check_minari_id(dataset_id: str) -> None:
    """Refuse a malformed Minari id, or one whose dataset exists (a :class:`ConfigError` naming ``dataset_id``),
    or a missing ``minari`` extra: to call before the demonstrations are generated."""
    require("the Minari export", "minari", "minari")
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage.datasets_root_dir import get_dataset_path

    try:
        parse_dataset_id(dataset_id)
    except (TypeError, ValueError):
        raise ConfigError("dataset_id", f"{dataset_id!r} is not a Minari id (namespace/)name-vN, e.g. "
                                        "narrowpass/swap-v0") from None
    where = get_dataset_path(dataset_id)
    if where.exists():
        raise ConfigError("dataset_id", f"the Minari dataset {dataset_id!r} already exists at {where}; choose another "
                                        "id or version, or delete it")


def _stack(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([np.asarray(r[key]) for r in rows]) for key in rows[0]}


def episode_buffer(env: gymnasium.Env, ds: DemoDataset, e: int, model: CollisionModel) -> Any:
    """Demonstration ``e`` of ``ds`` replayed through ``env`` (the recording env) as a Minari
    ``EpisodeBuffer`` with id ``e``; a demonstration the env does not reproduce is a
    :class:`~narrowpass.experts.convert.DemonstrationError` naming it."""
    from minari.data_collector import EpisodeBuffer

    ep: Episode = ds.episodes[e]
    what = f"demonstration {e} (problem {ep.problem_index})"
    options = {"starts": np.asarray(ep.starts, dtype=np.float64), "goals": np.asarray(ep.goals, dtype=np.float64)}
    obs, info = env.reset(seed=int(ep.seed), options=options)
    observations, infos = [obs], [{k: info[k] for k in INFO_KEYS}]
    actions = np.asarray(ep.actions, dtype=np.float64).reshape(-1, 4).astype(np.float32)
    rewards, terminations, truncations = [], [], []
    for t, action in enumerate(actions):
        obs, reward, terminated, truncated, info = env.step(action)
        if (terminated or truncated) and t < len(actions) - 1:
            raise DemonstrationError(f"{what} ends after {t + 1} of its {len(actions)} steps in {ENV_ID}")
        observations.append(obs)
        infos.append({k: info[k] for k in INFO_KEYS})
        rewards.append(float(reward))
        terminations.append(bool(terminated))
        truncations.append(bool(truncated))
    info_arrays = _stack(infos)
    gap = float(np.abs(info_arrays["positions"] - ep.positions).max())
    if gap > REPLAY_TOLERANCE:
        raise DemonstrationError(f"{what} does not replay in {ENV_ID}: its positions are off by up to {gap:.3g} m")
    if not terminations[-1]:
        raise DemonstrationError(f"{what} does not replay in {ENV_ID}: the robots end short of their goals")
    step_cost = ExpertConfig.from_dict(ds.expert).cost.per_robot_step_costs(model, ep.positions.reshape(-1, 4))
    info_arrays["expert_step_cost"] = np.concatenate([np.zeros((1, 2)), step_cost])
    return EpisodeBuffer(id=e, seed=int(ep.seed), options=options, observations=_stack(observations), actions=actions,
                         rewards=rewards, terminations=terminations, truncations=truncations, infos=info_arrays)


def _description(ds: DemoDataset, settings: MinariExport) -> str:
    g = 5 if settings.guidance else 3
    return (f"narrowpass expert demonstrations: two square {ds.sim_config.robot_size:g} m robots on map {ds.grid.name!r} "
            f"({ds.scenario}), one episode per demonstration of the joint env {ENV_ID} (both robots, one agent). "
            f"Robot i's own observation is image.reshape(2, 4, P, P)[i] and goal.reshape(2, {g})[i], its velocity "
            "actions.reshape(-1, 2, 2)[:, i]; infos hold both robots' positions and goals (metres), at_goal, "
            "per-robot rewards, collision codes, step, each robot's valid-action mask over the 25 velocities "
            "narrowpass.envs.world.MASK_ACTIONS (rule 'any') and expert_step_cost (the expert's known cost c*, "
            "per robot). Replay: env = dataset.recover_environment(); env.reset(options={'starts': "
            "ep.infos['positions'][0], 'goals': ep.infos['goals'][0]}), then step ep.actions. "
            "recover_environment(eval_env=True) is the task: goals park the robots, episodes have a step limit.")


def export_minari(ds: DemoDataset, dataset_id: str, settings: MinariExport = MinariExport()) -> str:
    """Write ``ds`` as the Minari dataset ``dataset_id`` (module docstring); returns the id."""
    check_minari_id(dataset_id)
    import minari
    from minari.storage.datasets_root_dir import get_dataset_path

    if not ds.episodes:
        raise ConfigError("demos", "the dataset has no demonstrations to export")
    env = gymnasium.make(ENV_ID, **env_kwargs(ds, settings, recording=True))
    eval_spec = replace(gymnasium.spec(ENV_ID), kwargs=env_kwargs(ds, settings, recording=False))
    model = env.unwrapped.world.sim.collision_model
    version = importlib.metadata.version("narrowpass")
    chunk = settings.episodes_per_write
    dataset, writing = None, False
    try:
        for first in range(0, len(ds.episodes), chunk):
            buffers = [episode_buffer(env, ds, e, model) for e in range(first, min(first + chunk, len(ds.episodes)))]
            writing = True
            if dataset is None:
                dataset = minari.create_dataset_from_buffers(
                    dataset_id, buffers, env=env, eval_env=eval_spec,
                    algorithm_name=f"narrowpass expert ({ds.expert['mode']}, {ds.expert['planner']})",
                    author=settings.author, author_email=settings.author_email,
                    code_permalink=settings.code_permalink or code_version(), description=_description(ds, settings),
                    requirements=[f"narrowpass=={version}"], data_format="hdf5", jpeg_encoding=False)
            else:
                dataset.update_dataset_from_buffer(buffers)
    except BaseException:
        if writing:  # Minari writes in place: take the partial dataset away
            shutil.rmtree(get_dataset_path(dataset_id), ignore_errors=True)
        raise
    finally:
        env.close()
    return dataset_id
