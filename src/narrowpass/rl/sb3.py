"""Stable-Baselines3 on narrowpass's vectorized environments: a thin adapter (the ``sb3`` extra).

The library's learner is :mod:`narrowpass.rl.fast_ppo`; this module is for users of
Stable-Baselines3. :func:`sb3_vec_env` hands any :class:`narrowpass.rl.vec_env.VecEnv` (a
:class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` with one slot per robot, a
:class:`~narrowpass.rl.map_mix.MapMixVecEnv`, either with the reward wrappers of
:mod:`narrowpass.rl.reward`) to SB3 as its own ``VecEnv``::

    from stable_baselines3 import PPO
    from narrowpass.rl.sb3 import sb3_vec_env
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.world.sim import SimConfig

    env = sb3_vec_env(RobotSlotVecEnv(num_worlds=4, config=SimConfig(view_pixels=50)))
    PPO("MultiInputPolicy", env, seed=0).learn(100_000)

``PPO(seed=...)`` seeds the environment's problems through :meth:`SB3VecEnv.seed`. Observations
are uint8 images in a ``[0, 255]`` box, which SB3 treats as images; its default ``NatureCNN``
needs at least 36 pixels per side (``view_pixels`` 50 or 100; at 25 pass your own
``features_extractor_class``). SB3 samples a clipped Gaussian over ``Box(-1, 1, (2,))``
velocities; the valid-action masks (:meth:`~narrowpass.rl.vec_env.RobotSlotVecEnv.action_masks`)
are the fast learner's and are not used here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from narrowpass.core.errors import require
from narrowpass.rl.vec_env import StepReturn, VecEnv

require("narrowpass.rl.sb3 (the Stable-Baselines3 adapter)", "sb3", "stable_baselines3")

import gymnasium as gym  # noqa: E402
from stable_baselines3.common.vec_env.base_vec_env import VecEnv as BaseSB3VecEnv  # noqa: E402
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices  # noqa: E402


class SB3VecEnv(BaseSB3VecEnv):
    """``env`` as Stable-Baselines3's ``VecEnv``: steps, resets and spaces are ``env``'s own;
    attributes and methods asked of any slot are ``env``'s (every slot runs in this process)."""

    def __init__(self, env: VecEnv) -> None:
        self.env = env
        super().__init__(env.num_envs, env.observation_space, env.action_space)

    def reset(self) -> dict[str, np.ndarray]:
        obs = self.env.reset()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self.env.step_async(actions)

    def step_wait(self) -> StepReturn:
        return self.env.step_wait()

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed ``env``'s problems (``env.seed``, as :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` has)."""
        if hasattr(self.env, "seed"):
            return self.env.seed(seed)
        return [seed] * self.num_envs

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        default = () if attr_name != "render_mode" else (None,)  # narrowpass's envs do not render while training
        return [getattr(self.env, attr_name, *default) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        return [getattr(self.env, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def sb3_vec_env(env: VecEnv) -> SB3VecEnv:
    """``env`` for Stable-Baselines3 (module docstring)."""
    return SB3VecEnv(env)
