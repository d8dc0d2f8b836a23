"""The across-maps env steps all worlds in one simulator (issue 30): it must step exactly as one
``RobotSlotVecEnv`` per world with the reward wrappers around each, the design it replaced, does.

The reference below is that design, written out from the library's per-world pieces: one one-world
``RobotSlotVecEnv`` per world on its map (problems seeded as the batched env documents), wrapped in
``RewardSwapVecEnv`` and ``GeodesicShaping``, stepped in a Python loop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from narrowpass.rl.config import REFERENCE, MapMix
from narrowpass.rl.map_mix import MapMixVecEnv, WorldRewards, map_grid, usable
from narrowpass.rl.reward import GeodesicShaping, RewardSwapVecEnv, swapped_reward_factory
from narrowpass.rl.vec_env import RobotSlotVecEnv
from narrowpass.world.actions import OTHER_ROBOT, ActionSet
from narrowpass.world.geodesic import guidance_distance
from narrowpass.world.sim import SimConfig


class LoopMapMix:
    """One ``RobotSlotVecEnv`` per world, stepped one after the other (module docstring)."""

    def __init__(self, mix: MapMix, config: SimConfig, num_worlds: int, seed: int, rewards: WorldRewards) -> None:
        self.mix, self.config, self.num_worlds, self.seed = mix, config, num_worlds, seed
        make = swapped_reward_factory(rewards.reward, rewards.reward_checkpoint) if rewards.reward != "hand" else None

        def wrap(world: RobotSlotVecEnv):
            env, model = world, world.sim.collision_model
            if make is not None:
                env = RewardSwapVecEnv(env, make(model, world.sim.config), goal_bonus=rewards.goal_bonus,
                                       time_penalty=rewards.time_penalty)
            if rewards.shaping:
                env = GeodesicShaping(env, rewards.shaping, geodesic=guidance_distance(model))
            return env

        self.wrap = wrap
        self.maps_drawn = np.zeros(num_worlds, dtype=np.int64)
        self.episodes_on_map = np.zeros(num_worlds, dtype=np.int64)
        self.worlds, self.wrapped, self.names = [None] * num_worlds, [None] * num_worlds, [""] * num_worlds
        for w in range(num_worlds):
            self._new_map(w)

    def _new_map(self, w: int) -> None:
        rng = np.random.default_rng([self.seed, w, int(self.maps_drawn[w]), 7])
        map_id = self.mix.draw(rng)
        while not usable(map_id, self.config):
            map_id = self.mix.draw(rng)
        reference = map_id == REFERENCE
        seed = int(np.random.SeedSequence([self.seed, w, int(self.maps_drawn[w])]).generate_state(1)[0])
        world = RobotSlotVecEnv(map="narrow_passage" if reference else map_grid(map_id), scenario=("swap", "follow"),
                                config=self.config if reference else replace(self.config, max_steps=10**9),
                                num_worlds=1, seed=seed, guidance=True, scaled_limit=not reference)
        self.worlds[w], self.wrapped[w], self.names[w] = world, self.wrap(world), map_grid(map_id).name
        self.maps_drawn[w] += 1
        self.episodes_on_map[w] = 0

    def reset(self):
        obs = [v.reset() for v in self.wrapped]
        return {k: np.concatenate([o[k] for o in obs]) for k in obs[0]}

    def step(self, actions):
        obs, rewards, dones, infos = [], [], [], []
        for w, venv in enumerate(self.wrapped):
            o, r, d, info = venv.step(actions[2 * w: 2 * w + 2])
            if d[0]:
                for i in info:
                    i["episode"]["map"] = self.names[w]
                self.episodes_on_map[w] += 1
                if self.episodes_on_map[w] >= self.mix.episodes_per_map:
                    self._new_map(w)
                    o = self.wrapped[w].reset()
            obs.append(o), rewards.append(r), dones.append(d), infos.extend(info)
        return ({k: np.concatenate([o[k] for o in obs]) for k in obs[0]}, np.concatenate(rewards),
                np.concatenate(dones), infos)

    def action_masks(self, actions, other="any"):
        return np.concatenate([v.action_masks(actions, other) for v in self.worlds])


def _same_step(a, b):
    (oa, ra, da, ia), (ob, rb, db, ib) = a, b
    for key in ("image", "goal"):
        assert np.array_equal(oa[key], ob[key]), key
    assert ra.dtype == rb.dtype == np.float32 and np.array_equal(ra, rb)
    assert np.array_equal(da, db)
    for x, y in zip(ia, ib, strict=True):
        for key in ("positions", "previous_positions", "goals"):
            assert np.array_equal(x[key], y[key]), key
        for key in ("robot", "collision", "at_goal", "env_reward", "TimeLimit.truncated"):
            assert x.get(key) == y.get(key), key
        assert x.get("shaping", 0.0) == y.get("shaping", 0.0)
        assert ("episode" in x) == ("episode" in y)
        if "episode" in x:
            assert x["episode"] == y["episode"]
            for key in ("image", "goal"):
                assert np.array_equal(x["terminal_observation"][key], y["terminal_observation"][key])


@pytest.mark.parametrize("rewards", [WorldRewards(shaping=1.0), WorldRewards(reward="true", goal_bonus=2.0, shaping=0.5,
                                                                            time_penalty=0.01)],
                         ids=["hand-shaped", "true-cost"])
def test_the_batched_env_steps_as_one_env_per_world(rewards):
    mix = MapMix(seeds=(3, 9), reference_fraction=0.5, episodes_per_map=2)
    config = SimConfig(view_pixels=25, max_steps=60, absorbing_goal=True)
    batched = MapMixVecEnv(mix, config, num_worlds=4, seed=2, guidance=True, rewards=rewards)
    loop = LoopMapMix(mix, config, 4, 2, rewards)
    acts = ActionSet(5)
    rng = np.random.default_rng(0)
    first = batched.reset(), loop.reset()
    assert all(np.array_equal(first[0][k], first[1][k]) for k in ("image", "goal"))
    obs, episodes = first[0], []
    for t in range(700):
        for other in OTHER_ROBOT if t % 50 == 0 else ("any",):
            mask = batched.action_masks(acts, other)
            assert np.array_equal(mask, loop.action_masks(acts, other))
        # mostly the valid move nearest the guidance direction (robots arrive, park, meet), else any move
        greedy = np.where(mask, obs["goal"][:, 3:5] @ acts.velocities.T, -np.inf).argmax(axis=1)
        a = acts.velocities[np.where(rng.random(len(mask)) < 0.8, greedy, rng.integers(acts.size, size=len(mask)))]
        step = batched.step(a)
        _same_step(step, loop.step(a))
        obs = step[0]
        episodes += [i["episode"] for i in step[3][::2] if "episode" in i]
    # episodes ended on both kinds of map, some by success, and worlds moved on to new maps
    assert {e["map"] == "narrow_passage" for e in episodes} == {True, False}, [e["map"] for e in episodes]
    assert any(e["success"] for e in episodes) and not all(e["success"] for e in episodes)
    assert batched.maps_drawn.sum() > batched.num_worlds + 2
    assert len({batched.map_name(w) for w in range(4)} | set(loop.names)) > 1


def test_the_batched_env_resumes_exactly_and_refuses_another_share():
    mix = MapMix(seeds=(3, 7), reference_fraction=0.5, episodes_per_map=1)
    config = SimConfig(view_pixels=25, max_steps=40)
    acts = ActionSet(5)

    def run(env, steps, seed):
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(steps):
            mask = env.action_masks(acts)
            obs, r, d, _ = env.step(acts.velocities[[rng.choice(np.flatnonzero(m)) for m in mask]])
            out.append((obs["image"], obs["goal"], r, d))
        return out

    a = MapMixVecEnv(mix, config, num_worlds=3, seed=1, rewards=WorldRewards(shaping=1.0))
    a.reset()
    run(a, 50, 0)
    saved = a.state()
    later = run(a, 60, 1)
    b = MapMixVecEnv(mix, config, num_worlds=3, seed=8, rewards=WorldRewards(shaping=1.0))  # all from the state
    b.reset()
    b.set_state(saved)
    again = run(b, 60, 1)
    assert all(all(np.array_equal(x, y) for x, y in zip(p, q, strict=True)) for p, q in zip(later, again, strict=True))
    with pytest.raises(ValueError, match="worlds from 0"):
        MapMixVecEnv(mix, config, num_worlds=3, seed=1, first_world=2).set_state(saved)
