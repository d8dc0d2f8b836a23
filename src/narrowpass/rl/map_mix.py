"""Training across maps: a ``VecEnv`` whose worlds each hold their own map, redrawn every few episodes.

:class:`MapMixVecEnv` steps ``num_worlds`` two-robot worlds (slot ``2 w + i`` is robot ``i`` of world
``w``, as in a :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv`), each on its own map, in one simulator
(:class:`~narrowpass.world.sim.TwoRobotSim` with per-world maps, :meth:`~narrowpass.world.sim.TwoRobotSim.set_map`).
After every ``episodes_per_map`` episodes a world draws its next map from :class:`MapMix` (a map on
which no crossing can be drawn, :func:`usable`, is passed over): the reference map (with probability
``reference_fraction``, its ``swap``/``follow`` boxes and its fixed step limit, the protocol of the
fast-learner benchmarks) or a generated map, ``generate_family_map(family, seed)`` for a seed drawn from
``seeds`` and a family from ``families`` (:mod:`narrowpass.world.map_families`; ``walls`` alone: the draws of
runs before families existed),
with :class:`~narrowpass.world.scenarios.CrossingScenario` ``swap`` and ``follow`` mixed and the step
limit scaled to each problem (:func:`~narrowpass.world.scenarios.scaled_step_limit`).

One step of all worlds is a handful of compiled calls whatever their maps: the simulator's step, the
geodesic distances of the shaping term and the guidance directions
(:class:`~narrowpass.world.geodesic.SlotGeodesics`, one guidance field per map), the render, and on
demand the valid-action masks; Python runs per world only when its episode ends (a new problem, and
every ``episodes_per_map`` episodes a new map).

Reward (per slot), the run's (:class:`WorldRewards`): the simulator's hand reward, or the expert's true
cost or the learned IRL reward of the world's step (:func:`~narrowpass.rl.reward.swapped_reward_factory`,
priced per world on its own map in one call over the simulator's stacked maps, with ``goal_bonus`` on
arrival and ``time_penalty`` while on the way, as
:class:`~narrowpass.rl.reward.RewardSwapVecEnv` does), plus the potential-based geodesic shaping
``shaping * (D(s) - D(s'))`` on the world's guidance field (:class:`~narrowpass.rl.reward.GeodesicShaping`'s
term, ``0`` where ``D`` is not finite; ``info["shaping"]``). ``info["env_reward"]`` is the simulator's
reward and ``episode["r"]`` its sum over the episode, as in ``RobotSlotVecEnv``.

Per map, computed once and cached (shared by all worlds that draw the same map): the generated map,
its collision model and its guidance :class:`~narrowpass.world.geodesic.GeodesicDistance` (the shaping
potential, the guidance input and the crossing sampler's field). Draws are
seeded: world ``w``'s ``k``-th map comes from ``default_rng([seed, first_world + w, k, 7])``, and its
problems on that map from ``default_rng([s, 0, e])`` for its ``e``-th episode there, with ``s`` drawn
from ``SeedSequence([seed, first_world + w, k])`` (an env of worlds ``first_world ...`` draws what
those worlds of a larger env draw, so rollout workers can each hold a share); a run is reproducible
and resumes exactly (:meth:`state`, :meth:`set_state`). These are the streams of the per-world
``RobotSlotVecEnv`` s this env replaced in issue 30, and it steps bit-identically to them (tested).

Spaces, info and episodes are those of ``RobotSlotVecEnv`` (``episode["map"]`` names the map).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces

from narrowpass.core.errors import InvalidStateError, check_choice, check_number
from narrowpass.core.parallel import ParallelConfig, stream_jobs
from narrowpass.envs.pettingzoo import robot_observation_space
from narrowpass.maps.builtin import narrow_passage
from narrowpass.rl.config import REFERENCE, MapMix, family_and_seed, family_map_id
from narrowpass.rl.reward import geodesic_shaping, swapped_reward_factory
from narrowpass.rl.vec_env import StepReturn, VecEnv, slot_observations
from narrowpass.world.geodesic import GUIDANCE_FIELDS, GeodesicDistance, SlotGeodesics, guidance_distance, guidance_geodesic
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_cache import cached_family_grid, cached_map_fact
from narrowpass.world.problems import resolve_map, resolve_scenario
from narrowpass.world.scenarios import CrossingScenario, Scenario, sample_problem, scaled_step_limit
from narrowpass.world.sim import SimConfig, TwoRobotSim, arrival_and_time_terms, copy_state_into

if TYPE_CHECKING:
    from narrowpass.maps.grid import OccupancyGrid
    from narrowpass.rl.reward import RewardFn
    from narrowpass.world.actions import ActionSet

_GRIDS: dict[int, OccupancyGrid] = {}
MAPS_KEPT = 48
"""Maps an env keeps prepared (collision model, guidance field, scenarios, reward) at least, those its
worlds are on included: as many as :func:`~narrowpass.world.geodesic.guidance_distance` caches."""


def map_grid(map_id: int) -> OccupancyGrid:
    """The grid of ``map_id`` (generated maps are kept in the process and on disk,
    :mod:`~narrowpass.world.map_cache`: drawing one takes 10 ms to 1 s)."""
    grid = _GRIDS.get(map_id)
    if grid is None:
        grid = narrow_passage() if map_id == REFERENCE else cached_family_grid(*family_and_seed(map_id))
        if len(_GRIDS) >= 1024:
            _GRIDS.pop(next(iter(_GRIDS)))
        _GRIDS[map_id] = grid
    return grid


_USABLE: dict[tuple, bool] = {}


def usable(map_id: int, config: SimConfig) -> bool:
    """Whether both crossings can be drawn on ``map_id`` (tried once with fixed seeds, remembered): a
    generated map whose passages are mostly chambers has no single-lane stretch long enough for a
    :class:`~narrowpass.world.scenarios.CrossingScenario`, and a world must never stop training on it."""
    if map_id == REFERENCE:
        return True
    key = (map_id, config.robot_size, config.margin, config.goal_tolerance)
    ok = _USABLE.get(key)
    if ok is None:
        def both_crossings() -> bool:
            model = CollisionModel(map_grid(map_id), config.robot_size, config.margin)
            try:
                for k, name in enumerate(("swap", "follow")):
                    sample_problem(model, CrossingScenario(name), np.random.default_rng(k), config.goal_tolerance,
                                   geodesic=guidance_distance(model))
            except InvalidStateError:
                return False
            return True

        fact = f"usable-r{float(config.robot_size)!r}-m{float(config.margin)!r}-g{float(config.goal_tolerance)!r}"
        ok = _USABLE[key] = cached_map_fact(*family_and_seed(map_id), fact, both_crossings)
    return ok


def _prepare_map(job: tuple[int, SimConfig]) -> tuple[int, bool]:
    """Job of :func:`prepare_maps`: one map drawn into the cache with its :func:`usable` fact."""
    map_id, config = job
    return map_id, usable(map_id, config)


def prepare_maps(mix: MapMix, config: SimConfig, parallel: ParallelConfig | None = None,
                 progress: bool = True) -> tuple[int, int]:
    """Every generated map ``mix`` can draw, drawn into the disk cache (:mod:`~narrowpass.world.map_cache`)
    with its :func:`usable` fact for ``config``'s robot, on ``parallel``'s workers; returns ``(maps, usable
    maps)``. A run started afterwards (its workers on the same machines) draws no map itself: a world's map
    change then reads the grid and builds its guidance field, about a third of the time of drawing it."""
    # the families interleaved, so that the bar's rate is the mix's; none when every draw is the reference map
    ids = [family_map_id(f, s) for s in range(*mix.seeds) for f in mix.families] if mix.reference_fraction < 1 else []
    ok = dict(stream_jobs(_prepare_map, [(i, config) for i in ids], parallel or ParallelConfig(), progress,
                          "maps", unit="map"))
    return len(ids), sum(ok.values())


@dataclass(frozen=True)
class WorldRewards:
    """The run's reward on every world (module docstring): ``reward`` ``"hand"`` (the simulator's),
    ``"true"`` or ``"learned"`` (with ``reward_checkpoint``), its ``goal_bonus`` and ``time_penalty``,
    the weight of the geodesic ``shaping`` term (0: none), and ``blocking_arrival``, the charge to a robot
    whose arrival cuts the other's way (:meth:`MapMixVecEnv.blocking_arrivals`; 0: none)."""

    reward: str = "hand"
    reward_checkpoint: str = ""
    goal_bonus: float = 0.0
    shaping: float = 0.0
    time_penalty: float = 0.0
    blocking_arrival: float = 0.0


@dataclass
class _MapWorld:
    """What every world on one map shares: its collision model, guidance field and scenarios."""

    name: str
    grid: OccupancyGrid
    model: CollisionModel
    geodesic: GeodesicDistance
    scenarios: list[Scenario | CrossingScenario]
    reference: bool
    guide: GeodesicDistance  # the field the robots' guidance follows (guidance_geodesic): often ``geodesic`` itself


class MapMixVecEnv(VecEnv):
    """``num_worlds`` worlds on maps drawn from ``mix``, stepped together (module docstring)."""

    def __init__(self, mix: MapMix, config: SimConfig, num_worlds: int = 32, seed: int = 0, guidance: bool = True,
                 rewards: WorldRewards | None = None, first_world: int = 0, guidance_field: str = "shrunk") -> None:
        check_number("num_worlds", num_worlds, positive=True, integer=True)
        check_number("first_world", first_world, nonnegative=True, integer=True)
        self.mix, self.num_worlds, self.guidance = mix, num_worlds, bool(guidance)
        check_choice("guidance_field", guidance_field, GUIDANCE_FIELDS)
        self.guidance_field = guidance_field
        self.config = config  # its absorbing_goal: a robot parked at its goal, or kept controlled (SimConfig)
        self.rewards = rewards or WorldRewards()
        make_reward = (swapped_reward_factory(self.rewards.reward, self.rewards.reward_checkpoint)
                       if self.rewards.reward != "hand" else None)
        self.first_world = int(first_world)
        self._seed = int(seed)
        self._maps: dict[int, _MapWorld] = {}
        n = 2 * num_worlds
        self.map_of = np.zeros(num_worlds, dtype=np.int64)
        self.maps_drawn = np.zeros(num_worlds, dtype=np.int64)  # per world: maps drawn so far
        self.episodes_on_map = np.zeros(num_worlds, dtype=np.int64)
        self._problem_seed = np.zeros(num_worlds, dtype=np.int64)  # seeds the problems of the world's current map
        self._episode = np.zeros(num_worlds, dtype=np.int64)  # episodes started on the current map
        self._scenario_of = np.zeros(num_worlds, dtype=np.int64)
        self._limit = np.zeros(num_worlds, dtype=np.int64)
        self._ep_return = np.zeros(n)
        self._ep_len = np.zeros(num_worlds, dtype=np.int64)
        self._refused = np.zeros(n, dtype=np.int64)
        self._blocked = np.zeros(n, dtype=bool)  # the slot's arrival this episode cut the other's way
        self._potential = np.zeros(n)  # D(s) of each slot's position, the shaping term's last potential
        # the simulator's own limit is only an upper bound: each world's is applied here
        self.sim = TwoRobotSim(map_grid(REFERENCE), replace(self.config, max_steps=10**9), num_envs=num_worlds)
        # one reward function over the simulator's stacked maps: every world priced on its own map in one call
        self._atlas_reward: RewardFn | None = make_reward(self.sim.atlas, self.config) if make_reward else None
        self.geodesics = SlotGeodesics(n)  # the shaping's and the limits' distances (the guidance field's)
        # the guidance directions: the same lookups, or another field's (MaskedPolicyConfig.guidance_field)
        self.guides = SlotGeodesics(n) if self.guidance and guidance_field != "shrunk" else self.geodesics
        for w in range(num_worlds):
            self._draw_map(w, reset=False)
        self.num_envs = n
        # the goal distance is bounded by the largest map the mix can draw, which is not known in advance
        self.observation_space = robot_observation_space(self.config, float("inf"), self.guidance)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        p = self.config.view_pixels
        self._images = np.empty((num_worlds, 2, 4, p, p), dtype=np.uint8)
        self._goal = np.empty((num_worlds, 2, 5 if self.guidance else 3), dtype=np.float32)
        self._goal3 = np.empty((num_worlds, 2, 3), dtype=np.float32)
        self._actions = np.zeros((num_worlds, 2, 2))

    # --- maps -----------------------------------------------------------------------------------
    def _map(self, map_id: int) -> _MapWorld:
        world = self._maps.get(map_id)
        if world is None:
            reference = map_id == REFERENCE
            grid, spec = resolve_map("narrow_passage") if reference else (map_grid(map_id), None)
            cfg = self.config
            model = CollisionModel(grid, cfg.robot_size, cfg.margin)
            geodesic = guidance_distance(model)
            world = _MapWorld(name=grid.name, grid=grid, model=model, geodesic=geodesic,
                              scenarios=[resolve_scenario(s, model, spec) for s in ("swap", "follow")],
                              reference=reference,
                              guide=guidance_geodesic(model, self.guidance_field) if self.guidance else geodesic)
            # keep the maps in use and a few more (each holds its guidance field, tens of MB on large maps)
            in_use = set(self.map_of.tolist())
            idle = [k for k in self._maps if k not in in_use]  # oldest first
            for old in idle[: max(0, len(self._maps) + 1 - max(MAPS_KEPT, self.num_worlds + 8))]:
                del self._maps[old]
            self._maps[map_id] = world
        return world

    def _draw_map(self, w: int, reset: bool = True) -> None:
        """World ``w``'s next map (its ``maps_drawn[w]``-th), and (``reset``) a first problem on it."""
        k = int(self.maps_drawn[w])
        rng = np.random.default_rng([self._seed, self.first_world + w, k, 7])
        map_id = self.mix.draw(rng)
        while not usable(map_id, self.config):
            map_id = self.mix.draw(rng)
        self._put_on_map(w, map_id, k)
        self.maps_drawn[w] += 1
        self.episodes_on_map[w] = 0
        if reset:
            self._reset_world(w)

    def _put_on_map(self, w: int, map_id: int, draw: int) -> None:
        world = self._map(map_id)
        self.map_of[w] = map_id
        self._problem_seed[w] = int(np.random.SeedSequence([self._seed, self.first_world + w, draw]).generate_state(1)[0])
        self._episode[w] = 0
        self.sim.set_map(w, world.grid)

    def _reset_world(self, w: int) -> None:
        world = self._maps[int(self.map_of[w])]
        rng = np.random.default_rng([int(self._problem_seed[w]), 0, int(self._episode[w])])
        k = int(rng.integers(len(world.scenarios)))
        self._scenario_of[w] = k
        starts, goals = sample_problem(world.model, world.scenarios[k], rng, geodesic=world.geodesic)
        self.sim.reset(starts, goals, env_index=w)
        self._limit[w] = (self.config.max_steps if world.reference else
                          scaled_step_limit(world.geodesic(starts, goals), self.config.step_length))
        self._episode[w] += 1
        self._ep_return[2 * w: 2 * w + 2] = 0.0
        self._refused[2 * w: 2 * w + 2] = 0
        self._blocked[2 * w: 2 * w + 2] = False
        self._ep_len[w] = 0
        self._set_slots(w, world, goals)
        self._potential[2 * w: 2 * w + 2] = self.geodesics.distance(starts, slots=np.array([2 * w, 2 * w + 1]))

    def _set_slots(self, w: int, world: _MapWorld, goals: np.ndarray) -> None:
        """World ``w``'s two slots on ``world``'s fields, towards its robots' ``goals (2, 2)``."""
        for i in range(2):
            self.geodesics.set_slot(2 * w + i, world.geodesic, goals[i])
            if self.guides is not self.geodesics:
                self.guides.set_slot(2 * w + i, world.guide, goals[i])

    def _observe(self) -> dict[str, np.ndarray]:
        guidance = self.guides.guide(self.sim.positions.reshape(-1, 2)) if self.guidance else None
        return slot_observations(self.sim, self._images, self._goal, self._goal3, guidance)

    # --- VecEnv API -----------------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        for w in range(self.num_worlds):
            self._reset_world(w)
        return self._observe()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_worlds, 2, 2) * self.config.vmax

    def step_wait(self) -> StepReturn:
        sim, n = self.sim, self.num_envs
        prev = sim.positions.copy()
        goals = sim.goals.copy()
        was_active = sim.active.copy()
        out = sim.step(self._actions)
        self._ep_len += 1
        cut = sim.active.any(axis=1) & (self._ep_len >= self._limit)  # the world's own step limit
        sim.active[cut] = False
        env_rewards = out.rewards.reshape(-1).astype(np.float32)
        self._ep_return += env_rewards
        self._refused += out.collisions.reshape(-1) != 0
        positions = sim.positions.copy()
        at_goal = np.linalg.norm(positions - goals, axis=-1) <= self.config.goal_tolerance
        rewards = self._swapped_rewards(prev, positions, goals) if self._atlas_reward is not None else env_rewards
        blocking = self.blocking_arrivals(was_active) if self.rewards.blocking_arrival else np.zeros(n, dtype=bool)
        if blocking.any():
            rewards = (rewards - self.rewards.blocking_arrival * blocking).astype(np.float32)
            self._blocked += blocking
        shaping = np.zeros(n)
        if self.rewards.shaping:
            potential = self.geodesics.distance(positions.reshape(-1, 2))
            shaping = geodesic_shaping(self.rewards.shaping, self._potential, potential)
            self._potential = potential
            rewards = (rewards + shaping).astype(np.float32)
        done_world = sim.done
        # plain Python numbers and one view per world, converted once: 64 info dicts a step
        worlds = [(positions[w], prev[w], goals[w]) for w in range(self.num_worlds)]
        collision, arrived = out.collisions.reshape(-1).tolist(), at_goal.reshape(-1).tolist()
        infos: list[dict[str, Any]] = [
            {"robot": k & 1, "positions": worlds[k >> 1][0], "previous_positions": worlds[k >> 1][1],
             "goals": worlds[k >> 1][2], "collision": c, "at_goal": a, "env_reward": r, "shaping": z, "blocking_arrival": b}
            for k, (c, a, r, z, b) in enumerate(zip(collision, arrived, env_rewards.tolist(), shaping.tolist(),
                                                    blocking.tolist(), strict=True))]
        if done_world.any():
            last = self._observe()
            for w in np.flatnonzero(done_world).tolist():
                world = self._maps[int(self.map_of[w])]
                episode = {"l": int(self._ep_len[w]), "success": bool(at_goal[w].all()), "reached": int(at_goal[w].sum()),
                           "scenario": world.scenarios[self._scenario_of[w]].name, "demo_start": False, "map": world.name}
                for k in (2 * w, 2 * w + 1):
                    infos[k]["terminal_observation"] = {key: v[k] for key, v in last.items()}
                    infos[k]["TimeLimit.truncated"] = bool(cut[w] or out.truncated[w].any())
                    infos[k]["episode"] = {"r": float(self._ep_return[k]), "refused": int(self._refused[k]), **episode}
                    if self.rewards.blocking_arrival:
                        infos[k]["episode"]["blocking_arrival"] = bool(self._blocked[k])
                self.episodes_on_map[w] += 1
                if self.episodes_on_map[w] >= self.mix.episodes_per_map:
                    self._draw_map(w)
                else:
                    self._reset_world(w)
        return self._observe(), rewards, np.repeat(done_world, 2), infos

    def blocking_arrivals(self, was_active: np.ndarray) -> np.ndarray:
        """``bool (num_envs,)``: slots whose robot parked at its goal in the last step while the other robot
        is still on its way, and whose parked footprint cuts every way of the other's to its goal on the
        world's guidance field (:meth:`~narrowpass.world.geodesic.GeodesicDistance.cut_by`, the robots'
        contact distance less half a lattice step). ``was_active``: the simulator's ``active`` before the step.
        Such an arrival leaves the other robot nothing to do: the reward's ``blocking_arrival`` charges it."""
        sim = self.sim
        out = np.zeros((self.num_worlds, 2), dtype=bool)
        for w, i in zip(*np.nonzero(was_active & ~sim.active & sim.active[:, ::-1])):
            j = 1 - i
            geodesic = self._maps[int(self.map_of[w])].geodesic
            reach = self.config.robot_size + self.config.margin - 0.5 * geodesic.lattice.step
            out[w, i] = geodesic.cut_by(sim.positions[w, j], sim.goals[w, j], sim.positions[w, i], reach)
        return out.reshape(-1)

    def _swapped_rewards(self, prev: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """The swapped-in reward of every slot, each world's on its own map, in one call over the simulator's
        stacked maps (module docstring)."""
        r = self._atlas_reward(prev, positions, goals, self.sim.map_of).reshape(-1)
        return arrival_and_time_terms(r, prev, positions, goals, self.config.goal_tolerance, self.rewards.goal_bonus,
                                      self.rewards.time_penalty)

    def action_masks(self, actions: ActionSet, other: str = "any") -> np.ndarray:
        """``bool (num_envs, K)``: each slot's own valid actions on its world's map (as
        :meth:`RobotSlotVecEnv.action_masks`), in one call for all worlds."""
        return self.sim.valid_action_mask(actions, other).reshape(self.num_envs, actions.size)

    @property
    def live(self) -> np.ndarray:
        """``bool (num_envs,)``: slots whose robot still acts (not parked at its goal)."""
        return self.sim.active.reshape(-1).copy()

    def map_name(self, w: int) -> str:
        """The name of world ``w``'s map."""
        return self._maps[int(self.map_of[w])].name

    # --- exact resume ---------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray | int]:
        """Everything the next steps depend on: the worlds, their maps and draws, episode counters and statistics."""
        return {**{f"sim.{k}": v for k, v in self.sim.state().items()},
                "map_of": self.map_of.copy(), "maps_drawn": self.maps_drawn.copy(),
                "episodes_on_map": self.episodes_on_map.copy(), "episode": self._episode.copy(),
                "scenario_of": self._scenario_of.copy(), "limit": self._limit.copy(), "ep_return": self._ep_return.copy(),
                "ep_len": self._ep_len.copy(), "refused": self._refused.copy(), "blocked": self._blocked.copy(),
                "seed": self._seed,
                "first_world": self.first_world, "format": 2}

    def set_state(self, state: dict[str, Any]) -> dict[str, np.ndarray]:
        """Restore a :meth:`state` (same mix, config and ``num_worlds``): each world back on its map,
        mid-episode; returns the observation the last step (or reset) returned."""
        if int(state.get("first_world", 0)) != self.first_world:
            raise ValueError(f"environment state of worlds from {int(state['first_world'])}, this environment's "
                             f"start at {self.first_world}")
        if int(state.get("format", 1)) != 2:
            raise ValueError("an environment state of the per-world across-maps env of before issue 30: its runs "
                             "resume on the code that wrote them")
        self._seed = int(state["seed"])
        maps_drawn = np.asarray(state["maps_drawn"], dtype=np.int64)
        for w in range(self.num_worlds):
            self._put_on_map(w, int(np.asarray(state["map_of"])[w]), int(maps_drawn[w]) - 1)  # the last draw's seed
        copy_state_into("environment", {"maps_drawn": self.maps_drawn, "episodes_on_map": self.episodes_on_map,
                                        "episode": self._episode, "scenario_of": self._scenario_of, "limit": self._limit,
                                        "ep_return": self._ep_return, "ep_len": self._ep_len, "refused": self._refused},
                        state)
        self._blocked[:] = np.asarray(state["blocked"], dtype=bool) if "blocked" in state else False  # older states: none
        self.sim.set_state({k[len("sim."):]: v for k, v in state.items() if k.startswith("sim.")})
        goals = self.sim.goals
        for w in range(self.num_worlds):
            self._set_slots(w, self._maps[int(self.map_of[w])], goals[w])
        self._potential = self.geodesics.distance(self.sim.positions.reshape(-1, 2))
        return self._observe()
