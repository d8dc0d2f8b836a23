"""The expert's known cost ``c*``: the ground truth that IRL is evaluated against and that the
experts of :mod:`narrowpass.experts.expert`, the IRL metrics and plots and the RL baseline on the
true cost all share (docs/irl.md).

:class:`ExpertCost` defines ``c*`` on an *executed* joint trajectory ``q_0 .. q_T`` (the steps
the simulator actually takes, ``dt`` apart):

``c*(zeta) = sum_t sum_i |p_i(t+1) - p_i(t)|                                  (path length)
          + w_clearance * sum_{t>=1} sum_i max(0, m_c - clear_i(t))^2            (near obstacles)
          + w_proximity * sum_{t>=1} max(0, r_p - |p_1(t) - p_2(t)|)^2          (near each other)``

where ``clear_i`` is the distance from robot i's centre to the nearest obstacle (or map edge)
minus half the robot's side (its edge clearance along the nearest direction), ``m_c`` is
``clearance_margin`` and ``r_p`` is ``proximity_radius`` (centre distance). Every term is a sum
over states, so the cost is state-based like the IRL reward, and it splits per robot (the
proximity term half to each).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from narrowpass.core.errors import check_number
from narrowpass.core.options import option
from narrowpass.planning.simplify import time_parameterize
from narrowpass.world.atlas import MapAtlas, point_clearance
from narrowpass.world.geometry import CollisionModel


@dataclass(frozen=True)
class ExpertCost:
    """Weights of the known expert cost ``c*`` (see the module docstring)."""

    w_clearance: float = option(20.0, "weight of the clearance penalty in c*")
    clearance_margin: float = 0.15
    w_proximity: float = option(20.0, "weight of the robot-proximity penalty in c*")
    proximity_radius: float = 0.6

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            check_number(f"cost.{name}", value, nonnegative=True)

    def per_robot_state_costs(self, model: CollisionModel | MapAtlas, states: np.ndarray,
                              map_of: np.ndarray | None = None) -> np.ndarray:
        """``(T, 2)``: each robot's penalty at each state of ``states (T, 4)`` (no length term), on ``model``'s
        map, or with ``model`` a :class:`~narrowpass.world.atlas.MapAtlas` state ``t`` on slot ``map_of[t]``."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, 4)
        both = np.concatenate([states[:, :2], states[:, 2:]])
        point_map = None if map_of is None else np.tile(np.asarray(map_of, dtype=np.int64).reshape(-1), 2)
        clear = point_clearance(model, both, point_map) - model.robot_size / 2
        pen_c = self.w_clearance * np.maximum(0.0, self.clearance_margin - clear) ** 2
        d = np.linalg.norm(states[:, :2] - states[:, 2:], axis=1)
        pen_p = self.w_proximity * np.maximum(0.0, self.proximity_radius - d) ** 2
        n = len(states)
        return np.stack([pen_c[:n], pen_c[n:]], axis=1) + 0.5 * pen_p[:, None]

    def per_robot_step_costs(self, model: CollisionModel, trajectory: np.ndarray) -> np.ndarray:
        """``(T, 2)``: each robot's cost of each step of ``trajectory (T + 1, 4)``."""
        q = np.asarray(trajectory, dtype=np.float64).reshape(-1, 4)
        d = np.diff(q, axis=0)
        length = np.stack([np.hypot(d[:, 0], d[:, 1]), np.hypot(d[:, 2], d[:, 3])], axis=1)
        return length + self.per_robot_state_costs(model, q[1:])

    def trajectory_cost(self, model: CollisionModel, trajectory: np.ndarray) -> float:
        """``c*`` of an executed trajectory ``(T + 1, 4)``."""
        return float(self.per_robot_step_costs(model, trajectory).sum())

    def path_cost(self, model: CollisionModel, path: np.ndarray, step_length: float) -> float:
        """``c*`` of a joint waypoint path once time-parameterized into steps of ``step_length``."""
        return self.trajectory_cost(model, time_parameterize(path, step_length))
