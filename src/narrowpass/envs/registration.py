"""The Gymnasium id of :class:`~narrowpass.envs.gymnasium.NarrowPassEnv` and its registration.

The entry point is a ``"module:Class"`` string, so registering imports Gymnasium only: the
simulator, its Numba kernels and the adapters load on the first ``gymnasium.make(ENV_ID)``.
``import narrowpass`` registers the env (Gymnasium 1.x has no plugin entry points to do it);
Gymnasium is a core dependency.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "narrowpass/NarrowPass-v0"
ENTRY_POINT = "narrowpass.envs.gymnasium:NarrowPassEnv"


def register_envs() -> None:
    """Register ``narrowpass/NarrowPass-v0`` with Gymnasium (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=None)
