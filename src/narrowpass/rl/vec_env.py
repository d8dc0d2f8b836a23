"""A vectorized environment with one slot per robot over :class:`~narrowpass.world.sim.TwoRobotSim`.

``num_worlds`` two-robot worlds are stepped together; slot ``2 w + i`` is robot ``i`` of world
``w``, so one shared policy acts for every robot on its own observation (parameter sharing,
decentralized execution). The interface is Stable-Baselines3's ``VecEnv`` one (:class:`VecEnv`:
``reset() -> obs``, ``step(actions) -> (obs, rewards, dones, infos)``, an auto-reset that puts the
last observation in ``info["terminal_observation"]`` and sets ``TimeLimit.truncated``), without
importing it: :func:`narrowpass.rl.sb3.sb3_vec_env` hands any of these environments to
Stable-Baselines3. SuperSuit's vectorization is not used: it cannot be seeded through SB3 and never
sets ``TimeLimit.truncated`` (``shared/PITFALLS.md``).

Spaces (per slot)
    observation ``Dict(image=Box(0, 255, (4, P, P), uint8), goal=Box((3,), float32))`` - the
    robot's own view (``P = config.view_pixels``: 100, 50 or 25, :mod:`narrowpass.world.sim`) and goal
    vector (:func:`narrowpass.envs.pettingzoo.robot_observation_space`; with ``guidance=True`` the
    goal is ``(5,)``, the robot's own guidance direction appended);
    action ``Box(-1, 1, (2,), float32)``, a velocity in units of ``vmax`` (values outside are
    clipped by the simulator).
Episodes
    A world's episode ends for both of its slots at once: when both robots are at their goals
    (with ``absorbing_goal``, the default, a robot that arrives first is parked, gets reward 0 and its
    actions have no effect - the fixed-horizon absorbing model of docs/irl.md; without it the robot
    stays controlled and may leave its goal to make way), on a collision in
    ``collision="terminate"`` mode, or after ``max_steps`` (then ``TimeLimit.truncated`` is set).
    The world is then reset to a new problem and ``info["terminal_observation"]`` holds the last
    observation.
Reward (per slot)
    The simulator's hand-written reward (:class:`~narrowpass.world.sim.RewardConfig`); wrappers in
    :mod:`narrowpass.rl.reward` swap in a learned or the true reward.
Info (per slot)
    ``robot``, ``positions`` and ``previous_positions`` ``(2, 2)`` of the world (before any
    reset), ``goals`` ``(2, 2)``, ``collision`` code, ``at_goal``, ``env_reward``, and at the end
    ``episode`` (``r``, ``l``, ``success``, ``reached`` = robots at their goals, ``refused`` = the
    slot's moves the simulator refused, ``scenario``).
Valid actions
    :meth:`action_masks` gives each slot's own valid-action mask over an
    :class:`~narrowpass.world.actions.ActionSet` (decentralized: the map around the robot and the other
    robot where it stands), :attr:`live` the slots whose robot is not parked.
Resets
    Problems are drawn from ``scenario`` (a name, a :class:`~narrowpass.world.scenarios.Scenario`, or a
    sequence of them: each episode then draws its scenario uniformly, from the same generator, and
    ``episode["scenario"]`` names it) with a generator seeded by ``seed(s)`` (world ``w`` uses
    ``default_rng([s, first_world + w, episode])``: an env of worlds ``first_world ...`` draws what
    those worlds of a larger env draw, so rollout workers can each hold a share), or taken in order from
    a fixed ``problems`` list. With ``reset_states`` and ``reset_state_prob = p > 0``, an episode
    instead starts, with probability ``p`` (drawn from the same generator), from one of the given joint
    states with its goals: states along expert demonstrations (:func:`demonstration_states`), so the
    hard middle of the task is practised from the start of training (resetting to demonstration states:
    Nair et al. 2018, Salimans & Chen 2018). Such episodes are flagged ``episode["demo_start"]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces

from narrowpass.core.errors import ConfigError, InvalidStateError, check_number
from narrowpass.demos import load_dataset
from narrowpass.envs.pettingzoo import robot_observation_space
from narrowpass.world.actions import ActionSet
from narrowpass.world.geodesic import guidance_distance, guidance_geodesic
from narrowpass.world.problems import resolve_map, resolve_scenario
from narrowpass.world.scenarios import CrossingScenario, Scenario, sample_problem, scaled_step_limit
from narrowpass.world.sim import SimConfig, TwoRobotSim, copy_state_into

if TYPE_CHECKING:
    from collections.abc import Iterable
    from pathlib import Path

    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.demos.dataset import Episode as DemoEpisode
    from narrowpass.envs.rollout import Episode as RolloutEpisode
    from narrowpass.world.problems import MapSource

StepReturn = tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[dict[str, Any]]]
"""``(observations, rewards (n,), dones (n,), infos)`` of one step of ``n`` slots."""


class VecEnv:
    """``num_envs`` slots stepped together, every slot in this process (module docstring).

    Subclasses set ``num_envs``, ``observation_space`` and ``action_space`` (one slot's) and
    implement :meth:`reset`, :meth:`step_async` and :meth:`step_wait`."""

    num_envs: int
    observation_space: spaces.Space
    action_space: spaces.Space

    def reset(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def step_async(self, actions: np.ndarray) -> None:
        raise NotImplementedError

    def step_wait(self) -> StepReturn:
        raise NotImplementedError

    def step(self, actions: np.ndarray) -> StepReturn:
        self.step_async(actions)
        return self.step_wait()

    def close(self) -> None:
        pass


class VecEnvWrapper(VecEnv):
    """A :class:`VecEnv` around ``venv`` that changes what :meth:`step_wait` returns; attributes it does
    not have are ``venv``'s (as ``sim``, ``action_masks`` or ``live`` of a :class:`RobotSlotVecEnv`)."""

    def __init__(self, venv: VecEnv) -> None:
        self.venv = venv
        self.num_envs = venv.num_envs
        self.observation_space = venv.observation_space
        self.action_space = venv.action_space

    def __getattr__(self, name: str) -> Any:
        if name == "venv":  # not set yet (during unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.venv, name)

    def reset(self) -> dict[str, np.ndarray]:
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(actions)

    def close(self) -> None:
        self.venv.close()


class RobotSlotVecEnv(VecEnv):
    """``2 * num_worlds`` robot slots over ``num_worlds`` two-robot worlds (see the module docstring)."""

    def __init__(self, map: MapSource = "narrow_passage", scenario: str | Scenario | Sequence[str | Scenario] = "swap",
                 config: SimConfig | None = None,
                 num_worlds: int = 4, seed: int = 0, problems: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                 map_kwargs: dict[str, Any] | None = None,
                 reset_states: Sequence[tuple[np.ndarray, np.ndarray]] | None = None, reset_state_prob: float = 0.0,
                 guidance: bool = False, scaled_limit: bool = False, first_world: int = 0,
                 guidance_field: str = "shrunk") -> None:
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ConfigError("num_worlds", f"must be a positive integer, got {num_worlds!r}")
        if not (isinstance(reset_state_prob, (int, float)) and not isinstance(reset_state_prob, bool)
                and 0.0 <= reset_state_prob <= 1.0):
            raise ConfigError("reset_state_prob", f"must be a probability in [0, 1], got {reset_state_prob!r}")
        if reset_state_prob > 0 and (reset_states is None or len(reset_states) == 0):
            raise ConfigError("reset_states", "reset_state_prob > 0 needs a non-empty list of (positions, goals) states")
        if reset_state_prob > 0 and problems is not None:
            raise ConfigError("reset_state_prob", "a fixed problems list and resets to given states exclude each other")
        config = config or SimConfig()  # absorbing_goal (the default) parks a robot at its goal
        grid, spec = resolve_map(map, **(map_kwargs or {}))
        self.sim = TwoRobotSim(grid, config, num_envs=num_worlds)
        mixture = [scenario] if isinstance(scenario, (str, Scenario)) else list(scenario)
        if problems is None and not mixture:
            raise ConfigError("scenario", "needs at least one scenario")
        self.scenarios = [resolve_scenario(s, self.sim.collision_model, spec) for s in mixture] if problems is None else []
        self.scenario_names = [s.name for s in self.scenarios]
        self.scenario = self.scenarios[0] if self.scenarios else None
        self._scenario_of = np.zeros(num_worlds, dtype=np.int64)
        self._refused = np.zeros(2 * num_worlds, dtype=np.int64)
        self.problems = [(np.asarray(s, float), np.asarray(g, float)) for s, g in problems] if problems else None
        self.num_worlds = num_worlds
        self.reset_states = [(np.asarray(q, float), np.asarray(g, float)) for q, g in
                             (reset_states if reset_states is not None else [])]
        if reset_state_prob > 0:  # every state once, up front: a bad one would otherwise stop training when drawn
            self._check_reset_states()
        self.reset_state_prob = float(reset_state_prob)
        self._demo_start = np.zeros(num_worlds, dtype=bool)
        self.guidance = bool(guidance)
        self.scaled_limit = bool(scaled_limit)
        needs_field = self.guidance or self.scaled_limit or any(isinstance(s, CrossingScenario) for s in self.scenarios)
        self.geodesic = guidance_distance(self.sim.collision_model) if needs_field else None
        # the field each robot's guidance follows (MaskedPolicyConfig.guidance_field); the other uses stay on the guidance's
        self.guide_field = guidance_geodesic(self.sim.collision_model, guidance_field) if self.guidance else None
        self._limit = np.full(num_worlds, config.max_steps, dtype=np.int64)
        obs_space = robot_observation_space(config, float(np.hypot(*grid.size_m)), self.guidance)
        self.num_envs = 2 * num_worlds
        self.observation_space = obs_space
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._seed = int(seed)
        check_number("first_world", first_world, nonnegative=True, integer=True)
        self.first_world = int(first_world)
        self._episode = np.zeros(num_worlds, dtype=np.int64)
        self._next_problem = 0
        self._actions = np.zeros((num_worlds, 2, 2))
        self._ep_return = np.zeros(2 * num_worlds)
        self._ep_len = np.zeros(num_worlds, dtype=np.int64)
        self._images = np.empty((num_worlds, 2, *obs_space["image"].shape), dtype=np.uint8)
        self._goal = np.empty((num_worlds, 2, 5 if self.guidance else 3), dtype=np.float32)
        self._goal3 = np.empty((num_worlds, 2, 3), dtype=np.float32)

    def _check_reset_states(self) -> None:
        cm = self.sim.collision_model
        try:
            both = np.stack([np.stack([q, g]) for q, g in self.reset_states])  # (K, 2 = state/goals, 2, 2)
        except ValueError as exc:
            raise ConfigError("reset_states", f"every state must be two (2, 2) arrays of positions and goals: {exc}") from exc
        if both.shape[1:] != (2, 2, 2) or not np.isfinite(both).all():
            raise ConfigError("reset_states", f"every state must be finite (2, 2) positions and goals, got {both.shape[1:]}")
        bad = ~cm.state_valid(both.reshape(-1, 4)).reshape(-1, 2).all(axis=1)  # the state or its goals collide
        if bad.any():
            k = int(np.argmax(bad))
            try:  # the simulator's own check names what collides
                self.sim.check_problem(*self.reset_states[k])
            except InvalidStateError as exc:
                raise ConfigError("reset_states", f"state {k} is not valid in this world: {exc}") from exc

    # --- problems -----------------------------------------------------------------------------
    def _draw_problem(self, w: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(starts, goals, from_reset_states)`` of world ``w``'s next episode."""
        if self.problems is not None:
            p = self.problems[self._next_problem % len(self.problems)]
            self._next_problem += 1
            return (*p, False)
        rng = np.random.default_rng([self._seed, self.first_world + w, int(self._episode[w])])
        if self.reset_state_prob > 0 and rng.random() < self.reset_state_prob:
            return (*self.reset_states[int(rng.integers(len(self.reset_states)))], True)
        k = int(rng.integers(len(self.scenarios))) if len(self.scenarios) > 1 else 0  # one scenario: the old stream
        self._scenario_of[w] = k
        return (*sample_problem(self.sim.collision_model, self.scenarios[k], rng, geodesic=self.geodesic), False)

    def _reset_world(self, w: int) -> None:
        starts, goals, self._demo_start[w] = self._draw_problem(w)
        self.sim.reset(starts, goals, env_index=w)
        if self.scaled_limit:
            self._limit[w] = scaled_step_limit(self.geodesic(starts, goals), self.sim.config.step_length)
        self._episode[w] += 1
        self._ep_return[2 * w: 2 * w + 2] = 0.0
        self._refused[2 * w: 2 * w + 2] = 0
        self._ep_len[w] = 0

    def _observe(self) -> dict[str, np.ndarray]:
        sim = self.sim
        guidance = (self.guide_field.guide(sim.positions.reshape(-1, 2), sim.goals.reshape(-1, 2)) if self.guidance
                    else None)
        return slot_observations(sim, self._images, self._goal, self._goal3, guidance)

    # --- VecEnv API ---------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        self._seed = 0 if seed is None else int(seed)
        self._episode[:] = 0
        self._next_problem = 0
        return [self._seed] * self.num_envs

    def reset(self) -> dict[str, np.ndarray]:
        for w in range(self.num_worlds):
            self._reset_world(w)
        return self._observe()

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_worlds, 2, 2)
        self._actions = a * self.sim.config.vmax

    def step_wait(self) -> StepReturn:
        sim = self.sim
        prev = sim.positions.copy()
        out = sim.step(self._actions)
        truncated_worlds = out.truncated.any(axis=1)
        if self.scaled_limit:  # the world's own limit (the simulator's max_steps is only an upper bound then)
            cut = sim.active.any(axis=1) & (self._ep_len + 1 >= self._limit)
            sim.active[cut] = False
            truncated_worlds |= cut
        rewards = out.rewards.reshape(-1).astype(np.float32)
        self._ep_return += rewards
        self._refused += out.collisions.reshape(-1) != 0
        self._ep_len += 1
        done_world = sim.done
        positions = sim.positions.copy()
        goals = sim.goals.copy()
        at_goal = np.linalg.norm(positions - goals, axis=-1) <= sim.config.goal_tolerance
        infos: list[dict[str, Any]] = []
        for k in range(self.num_envs):
            w, i = divmod(k, 2)
            infos.append({"robot": i, "positions": positions[w], "previous_positions": prev[w], "goals": goals[w],
                          "collision": int(out.collisions[w, i]), "at_goal": bool(at_goal[w, i]),
                          "env_reward": float(rewards[k])})
        dones = np.repeat(done_world, 2)
        if done_world.any():
            last = self._observe()
            for w in np.flatnonzero(done_world):
                success = bool(at_goal[w].all())
                truncated = bool(truncated_worlds[w])
                for i in range(2):
                    k = 2 * w + i
                    infos[k]["terminal_observation"] = {key: v[k] for key, v in last.items()}
                    infos[k]["TimeLimit.truncated"] = truncated
                    infos[k]["episode"] = {"r": float(self._ep_return[k]), "l": int(self._ep_len[w]), "success": success,
                                           "reached": int(at_goal[w].sum()), "refused": int(self._refused[k]),
                                           "scenario": self.scenario_names[self._scenario_of[w]] if self.scenarios else "",
                                           "demo_start": bool(self._demo_start[w])}
                self._reset_world(int(w))
        return self._observe(), rewards, dones, infos

    def action_masks(self, actions: ActionSet, other: str = "any") -> np.ndarray:
        """``bool (num_envs, K)``: each slot's own valid actions of ``actions`` (in units of ``vmax``) from
        where it stands (:func:`narrowpass.world.actions.valid_action_mask` with rule ``other``; a parked robot:
        standing still only)."""
        return self.sim.valid_action_mask(actions, other).reshape(self.num_envs, actions.size)

    @property
    def live(self) -> np.ndarray:
        """``bool (num_envs,)``: slots whose robot still acts (not parked at its goal)."""
        return self.sim.active.reshape(-1).copy()

    # --- exact resume ---------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray | int]:
        """Everything the next steps depend on: the worlds (:meth:`TwoRobotSim.state`), the episode
        counters that seed the next problems, and the running episode statistics."""
        return {**{f"sim.{k}": v for k, v in self.sim.state().items()}, "episode": self._episode.copy(),
                "ep_return": self._ep_return.copy(), "ep_len": self._ep_len.copy(), "demo_start": self._demo_start.copy(),
                "refused": self._refused.copy(), "scenario_of": self._scenario_of.copy(), "limit": self._limit.copy(),
                "next_problem": int(self._next_problem), "seed": int(self._seed), "first_world": self.first_world}

    def set_state(self, state: dict[str, Any]) -> dict[str, np.ndarray]:
        """Restore a :meth:`state` (same map, scenario and ``num_worlds``); returns the observation the
        last step (or reset) returned, so that training goes on as if never interrupted."""
        if int(state.get("first_world", 0)) != self.first_world:
            raise ValueError(f"environment state of worlds from {int(state['first_world'])}, this environment's "
                             f"start at {self.first_world}")
        self.sim.set_state({k[len("sim."):]: v for k, v in state.items() if k.startswith("sim.")})
        copy_state_into("environment", {"episode": self._episode, "ep_return": self._ep_return,
                                        "ep_len": self._ep_len, "demo_start": self._demo_start,
                                        **{k: v for k, v in (("refused", self._refused), ("scenario_of", self._scenario_of),
                                                             ("limit", self._limit)) if k in state}}, state)
        self._next_problem, self._seed = int(state["next_problem"]), int(state["seed"])
        return self._observe()


def slot_observations(sim: TwoRobotSim, images: np.ndarray, goal: np.ndarray, goal3: np.ndarray,
                      guidance: np.ndarray | None) -> dict[str, np.ndarray]:
    """Every slot's observation (module docstring, "Spaces"): ``sim``'s views and goal vectors rendered
    into the buffers ``images (W, 2, 4, P, P)`` and ``goal (W, 2, G)`` (through ``goal3 (W, 2, 3)`` when
    the ``guidance (2 W, 2)`` directions are appended), returned as copies, one row per slot."""
    if guidance is None:
        sim.observe(images, goal)
    else:
        sim.observe(images, goal3)
        goal[..., :3] = goal3
        goal[..., 3:] = guidance.reshape(goal.shape[0], 2, 2)
    n = 2 * sim.num_envs
    return {"image": images.reshape(n, *images.shape[2:]).copy(), "goal": goal.reshape(n, goal.shape[-1]).copy()}


def demonstration_states(episodes: Iterable[DemoEpisode | RolloutEpisode],
                         goal_tolerance: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every joint state ``(positions (2, 2), goals (2, 2))`` along ``episodes`` (recorded
    :class:`~narrowpass.envs.rollout.Episode` s) before both robots are within ``goal_tolerance`` of
    their goals: the reset states of a demonstration curriculum (a state in which both have arrived
    would end the episode at once)."""
    states = []
    for ep in episodes:
        running = (np.linalg.norm(ep.positions - ep.goals[None], axis=-1) > goal_tolerance).any(axis=1)
        states.extend((ep.positions[t].copy(), ep.goals.copy()) for t in np.flatnonzero(running))
    return states


def demonstration_reset_states(demos: str | Path, sim_config: SimConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The demonstration states of the dataset ``demos`` (:func:`demonstration_states`) for a
    reset curriculum on the reference map; a dataset of another map, robot or goal tolerance than
    ``sim_config``'s is a :class:`~narrowpass.core.errors.ConfigError` naming the file and the field."""
    ds = load_dataset(demos, load_observations=False)
    check_reference_demonstrations(ds, demos, sim_config, "demo_resets")
    return demonstration_states(ds.episodes, sim_config.goal_tolerance)


def check_reference_demonstrations(ds: DemoDataset, demos: str | Path, sim_config: SimConfig, field: str,
                                   names: tuple[str, ...] = ("robot_size", "margin", "goal_tolerance")) -> None:
    """A :class:`~narrowpass.core.errors.ConfigError` on ``field`` unless the dataset ``ds`` (read from
    ``demos``) was recorded on the reference map with ``sim_config``'s robot and goal tolerance
    (and the other simulator fields ``names``), the world the fast learner trains in."""
    grid, _ = resolve_map("narrow_passage")  # the map the reference-map training uses
    if ds.grid.fingerprint() != grid.fingerprint():
        raise ConfigError(field, f"{demos} was recorded on another map than the training world's")
    for name in names:
        if getattr(ds.sim_config, name) != getattr(sim_config, name):
            raise ConfigError(field, f"{demos} was recorded with {name}={getattr(ds.sim_config, name)}, "
                                     f"the training world has {getattr(sim_config, name)}")
