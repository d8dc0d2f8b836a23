"""Training across maps: a ``VecEnv`` whose worlds each hold their own map, redrawn every few episodes.

:class:`MapMixVecEnv` keeps ``num_worlds`` one-world :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` s
side by side (slot ``2 w + i`` is robot ``i`` of world ``w``, as in one ``RobotSlotVecEnv``), each
wrapped with the run's reward (:class:`~narrowpass.rl.reward.RewardSwapVecEnv`,
:class:`~narrowpass.rl.reward.GeodesicShaping`). After every ``episodes_per_map`` episodes a world
draws its next map from :class:`MapMix` (a map on which no crossing can be drawn, :func:`usable`,
is passed over): the reference map (with probability
``reference_fraction``, its ``swap``/``follow`` boxes and its fixed step limit, the protocol of
the fast-learner benchmarks) or a generated map, ``generate_map(seed)`` for a seed drawn from
``seeds``, with :class:`~narrowpass.world.scenarios.CrossingScenario` ``swap`` and ``follow`` mixed and
the step limit scaled to each problem (:func:`~narrowpass.world.scenarios.scaled_step_limit`).

Per map, computed once and cached (maps, collision models and guidance fields are shared by all
worlds that draw the same map): the generated map, its guidance
:class:`~narrowpass.world.geodesic.GeodesicDistance` (the shaping potential and the guidance input),
and the reward function. Draws are seeded: world ``w``'s ``k``-th map comes from
``default_rng([seed, w, k])``, its problems from the world's own seeded stream, so a run is
reproducible and resumes exactly (:meth:`state`, :meth:`set_state`).

Spaces, rewards, info and episodes are those of ``RobotSlotVecEnv`` (``episode["map"]`` names the
map); :meth:`action_masks` and :attr:`live` concatenate the worlds'.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from narrowpass.core.errors import InvalidStateError, check_number
from narrowpass.maps.builtin import narrow_passage
from narrowpass.rl.config import REFERENCE, MapMix
from narrowpass.rl.reward import GeodesicShaping, RewardSwapVecEnv, swapped_reward_factory
from narrowpass.rl.vec_env import RobotSlotVecEnv, StepReturn, VecEnv
from narrowpass.world.generated_maps import generate_map
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.scenarios import CrossingScenario, sample_problem

if TYPE_CHECKING:
    from narrowpass.maps.grid import OccupancyGrid
    from narrowpass.world.actions import ActionSet
    from narrowpass.world.sim import SimConfig

_GRIDS: dict[int, OccupancyGrid] = {}


def map_grid(map_id: int) -> OccupancyGrid:
    """The grid of ``map_id`` (generated maps are cached: drawing one takes 10 ms to 1 s)."""
    grid = _GRIDS.get(map_id)
    if grid is None:
        grid = narrow_passage() if map_id == REFERENCE else generate_map(map_id).grid
        if len(_GRIDS) >= 1024:
            _GRIDS.pop(next(iter(_GRIDS)))
        _GRIDS[map_id] = grid
    return grid


_USABLE: dict[int, bool] = {}


def usable(map_id: int, config: SimConfig) -> bool:
    """Whether both crossings can be drawn on ``map_id`` (tried once with fixed seeds, remembered): a
    generated map whose passages are mostly chambers has no single-lane stretch long enough for a
    :class:`~narrowpass.world.scenarios.CrossingScenario`, and a world must never stop training on it."""
    if map_id == REFERENCE:
        return True
    ok = _USABLE.get(map_id)
    if ok is None:
        model = CollisionModel(map_grid(map_id), config.robot_size, config.margin)
        try:
            for k, name in enumerate(("swap", "follow")):
                sample_problem(model, CrossingScenario(name), np.random.default_rng(k), config.goal_tolerance,
                               geodesic=guidance_distance(model))
            ok = True
        except InvalidStateError:
            ok = False
        _USABLE[map_id] = ok
    return ok


class MapMixVecEnv(VecEnv):
    """``num_worlds`` worlds on maps drawn from ``mix`` (module docstring).

    ``wrap(venv)`` puts the run's reward wrappers around each world's ``RobotSlotVecEnv``
    (identity by default); it is called again whenever a world changes map.
    """

    def __init__(self, mix: MapMix, config: SimConfig, num_worlds: int = 32, seed: int = 0, guidance: bool = True,
                 wrap: Callable[[RobotSlotVecEnv], VecEnv] | None = None) -> None:
        check_number("num_worlds", num_worlds, positive=True, integer=True)
        self.mix, self.config, self.num_worlds, self.guidance = mix, config, num_worlds, bool(guidance)
        self._wrap = wrap or (lambda v: v)
        self._seed = int(seed)
        self.map_of = np.zeros(num_worlds, dtype=np.int64)
        self.maps_drawn = np.zeros(num_worlds, dtype=np.int64)  # per world: maps drawn so far
        self.episodes_on_map = np.zeros(num_worlds, dtype=np.int64)
        self.worlds: list[RobotSlotVecEnv] = []
        self.wrapped: list[VecEnv] = []
        for w in range(num_worlds):
            self._new_map(w, reset=False)
        self.num_envs = 2 * num_worlds
        self.observation_space, self.action_space = self.worlds[0].observation_space, self.worlds[0].action_space
        self._actions = np.zeros((2 * num_worlds, 2))

    # --- maps -----------------------------------------------------------------------------------
    def _build(self, w: int, map_id: int, draw: int) -> None:
        """World ``w`` on map ``map_id``, its ``draw``-th map (which seeds its problems)."""
        grid = map_grid(map_id)
        reference = map_id == REFERENCE
        config = self.config if reference else replace(self.config, max_steps=10**9)  # the world's own limit
        world = RobotSlotVecEnv(map="narrow_passage" if reference else grid, scenario=("swap", "follow"), config=config,
                                num_worlds=1, seed=int(np.random.SeedSequence([self._seed, w, draw]).generate_state(1)[0]),
                                guidance=self.guidance,
                                scaled_limit=not reference)
        world.map_name = grid.name
        if w < len(self.worlds):
            self.worlds[w], self.wrapped[w] = world, self._wrap(world)
        else:
            self.worlds.append(world)
            self.wrapped.append(self._wrap(world))
        self.map_of[w] = map_id

    def _new_map(self, w: int, reset: bool = True) -> dict[str, np.ndarray] | None:
        rng = np.random.default_rng([self._seed, w, int(self.maps_drawn[w]), 7])
        map_id = self.mix.draw(rng)
        while not usable(map_id, self.config):
            map_id = self.mix.draw(rng)
        self._build(w, map_id, int(self.maps_drawn[w]))
        self.maps_drawn[w] += 1
        self.episodes_on_map[w] = 0
        return self.wrapped[w].reset() if reset else None

    # --- VecEnv API -----------------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        obs = [v.reset() for v in self.wrapped]
        return {k: np.concatenate([o[k] for o in obs]) for k in obs[0]}

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 2)

    def step_wait(self) -> StepReturn:
        obs, rewards, dones, infos = [], [], [], []
        for w, venv in enumerate(self.wrapped):
            venv.step_async(self._actions[2 * w: 2 * w + 2])
            o, r, d, info = venv.step_wait()
            if d[0]:
                for i in info:
                    i["episode"]["map"] = self.worlds[w].map_name
                self.episodes_on_map[w] += 1
                if self.episodes_on_map[w] >= self.mix.episodes_per_map:
                    o = self._new_map(w)
            obs.append(o)
            rewards.append(r)
            dones.append(d)
            infos.extend(info)
        return ({k: np.concatenate([o[k] for o in obs]) for k in obs[0]}, np.concatenate(rewards),
                np.concatenate(dones), infos)

    def action_masks(self, actions: ActionSet, other: str = "any") -> np.ndarray:
        return np.concatenate([v.action_masks(actions, other) for v in self.worlds])

    @property
    def live(self) -> np.ndarray:
        return np.concatenate([v.live for v in self.worlds])

    # --- exact resume ---------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray | int]:
        out: dict[str, Any] = {"map_of": self.map_of.copy(), "maps_drawn": self.maps_drawn.copy(),
                               "episodes_on_map": self.episodes_on_map.copy(), "seed": self._seed}
        for w, v in enumerate(self.worlds):
            out.update({f"world{w}.{k}": val for k, val in v.state().items()})
        return out

    def set_state(self, state: dict[str, Any]) -> dict[str, np.ndarray]:
        """Restore a :meth:`state` (same mix, config and ``num_worlds``): each world rebuilt on its map."""
        self._seed = int(state["seed"])
        maps_drawn = np.asarray(state["maps_drawn"], dtype=np.int64)
        obs = []
        for w in range(self.num_worlds):
            self._build(w, int(np.asarray(state["map_of"])[w]), int(maps_drawn[w]) - 1)  # the last draw's seed
            self.maps_drawn[w] = maps_drawn[w]
            prefix = f"world{w}."
            obs.append(self.worlds[w].set_state({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}))
        self.episodes_on_map[:] = np.asarray(state["episodes_on_map"])
        return {k: np.concatenate([o[k] for o in obs]) for k in obs[0]}


def world_reward_wrapper(reward: str, reward_checkpoint: str, goal_bonus: float, shaping: float,
                         time_penalty: float = 0.0) -> Callable[[RobotSlotVecEnv], VecEnv]:
    """``wrap(world)`` for :class:`MapMixVecEnv`: the swapped-in reward on the world's map
    (:func:`~narrowpass.rl.reward.swapped_reward_factory`: the IRL network loaded once; none for
    ``reward="hand"``) and the geodesic shaping on the map's guidance field."""
    make_reward = swapped_reward_factory(reward, reward_checkpoint) if reward != "hand" else None

    def wrap(world: RobotSlotVecEnv) -> VecEnv:
        env: VecEnv = world
        model = world.sim.collision_model
        if make_reward is not None:
            env = RewardSwapVecEnv(env, make_reward(model, world.sim.config), goal_bonus=goal_bonus,
                                   time_penalty=time_penalty)
        if shaping:
            env = GeodesicShaping(env, shaping, geodesic=guidance_distance(model))
        return env

    return wrap
