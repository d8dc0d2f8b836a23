"""Hand-made per-robot state features ``f_i(s_t)`` for the IRL reward (docs/irl.md), batched.

For robot ``i`` (other robot ``o``) at step ``t`` of a joint trajectory ``q_0 .. q_T``:

====  ==========================  ======================================================
 k    name                        value
====  ==========================  ======================================================
 0    ``goal_distance``           ``|p_i - g_i| / 5 m``
 1    ``goal_progress``           ``(|p_i(t-1) - g_i| - |p_i(t) - g_i|) / (vmax dt)`` (0 at t = 0)
 2    ``clearance``               edge clearance ``clearance(p_i) - size / 2``, clipped to ``[0, 1]`` m
 3    ``robot_distance``          ``min(|p_i - p_o| / 5 m, 1)``
 4    ``proximity_potential``     ``max(0, r_s - |p_i - p_o|)^2 / r_s^2`` (quadratic field inside the safety radius)
 5    ``speed``                   ``|p_i(t) - p_i(t-1)| / (vmax dt)`` (0 at t = 0)
 6    ``at_goal``                 1 when ``|p_i - g_i| <= goal_tolerance``
====  ==========================  ======================================================

Clearance comes from the shared collision model's distance transform. All values are O(1), so
the reward network needs no further normalization. The known expert cost of
:mod:`narrowpass.experts.expert` is a function of features 2, 4 (through 3) and 5, so the MaxEnt model
with these features is well specified.
"""

from __future__ import annotations

import numpy as np

from narrowpass.world.atlas import MapAtlas, point_clearance
from narrowpass.world.geometry import CollisionModel

FEATURE_NAMES = ("goal_distance", "goal_progress", "clearance", "robot_distance", "proximity_potential", "speed",
                 "at_goal")
NUM_FEATURES = len(FEATURE_NAMES)
# The range of each feature (speed and progress reach sqrt(2) on diagonal moves at the per-axis
# velocity limit; goal distances beyond 20 m are clamped by the additive reward's knots).
FEATURE_RANGES = ((0.0, 4.0), (-1.5, 1.5), (0.0, 1.0), (0.0, 1.0), (0.0, 1.0), (0.0, 1.5), (0.0, 1.0))


def robot_features(model: CollisionModel | MapAtlas, positions: np.ndarray, goals: np.ndarray, step_length: float,
                   goal_tolerance: float, safety_radius: float = 0.6, map_of: np.ndarray | None = None) -> np.ndarray:
    """Features ``float32 (N, T + 1, 2, F)`` of trajectories ``positions (N, T + 1, 2, 2)``.

    ``goals`` is ``(N, 2, 2)``; ``step_length`` is ``vmax * dt``. The trajectories are on ``model``'s map,
    or, with ``model`` a :class:`~narrowpass.world.atlas.MapAtlas`, trajectory ``n`` on slot ``map_of[n]``
    (``(N,)``): one call for worlds on many maps, each with exactly its own map's features.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim == 3:
        pos = pos[None]
    goals = np.asarray(goals, dtype=np.float64).reshape(-1, 1, 2, 2)
    n, t1 = pos.shape[:2]
    d_goal = np.linalg.norm(pos - goals, axis=-1)  # (N, T+1, 2)
    progress = np.zeros_like(d_goal)
    progress[:, 1:] = (d_goal[:, :-1] - d_goal[:, 1:]) / step_length
    speed = np.zeros_like(d_goal)
    speed[:, 1:] = np.linalg.norm(np.diff(pos, axis=1), axis=-1) / step_length
    point_map = None if map_of is None else np.repeat(np.asarray(map_of, dtype=np.int64).reshape(n), t1 * 2)
    clear = point_clearance(model, pos.reshape(-1, 2), point_map).reshape(n, t1, 2) - model.robot_size / 2
    d_rr = np.linalg.norm(pos[:, :, 0] - pos[:, :, 1], axis=-1)[..., None].repeat(2, axis=-1)
    feats = np.stack([
        d_goal / 5.0,
        progress,
        np.clip(clear, 0.0, 1.0),
        np.minimum(d_rr / 5.0, 1.0),
        np.maximum(0.0, safety_radius - d_rr) ** 2 / safety_radius**2,
        speed,
        (d_goal <= goal_tolerance).astype(np.float64),
    ], axis=-1)
    return feats.astype(np.float32)


def step_features(model: CollisionModel | MapAtlas, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray,
                  step_length: float, goal_tolerance: float, safety_radius: float = 0.6,
                  map_of: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(features of the state s, features of the step s -> s')``, each ``(N, 2, F)``, for worlds ``(N, 2, 2)``
    (on ``model``'s map, or each on its slot ``map_of[n]`` of an atlas, :func:`robot_features`)."""
    f = robot_features(model, np.stack([previous, positions], axis=1), goals, step_length, goal_tolerance, safety_radius,
                       map_of)
    return f[:, 0], f[:, 1]


def pad_absorbing(positions: np.ndarray, horizon: int) -> np.ndarray:
    """Pad (or refuse to cut) a trajectory ``(T_e + 1, 2, 2)`` to ``horizon + 1`` states by repeating its last state.

    A robot that reached its goal stays there: the absorbing goal of docs/irl.md, so that every
    trajectory lives in the same space.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if len(positions) > horizon + 1:
        raise ValueError(f"a trajectory of {len(positions) - 1} steps does not fit the horizon of {horizon} steps")
    pad = np.repeat(positions[-1:], horizon + 1 - len(positions), axis=0)
    return np.concatenate([positions, pad])
