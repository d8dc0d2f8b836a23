"""Experts whose cost is known: the ground truth that IRL is evaluated against (DESIGN §7).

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

:func:`expert_path` plans ``candidates`` solutions of one problem with a randomized planner,
improves each for ``c*`` with cost-aware shortcutting, and returns either the cheapest
(``mode="best"``) or one drawn with probability ``exp(-beta c*) / sum exp(-beta c*)``
(``mode="boltzmann"``, so that demonstrations follow the MaxEnt model exactly among the
candidates).

Demonstrations are executed at ``speed_fraction`` (0.95) of the velocity limit so that every
recorded action lies strictly inside ``(-vmax, vmax)``, where tanh-squashed Gaussian policies
and proposals have a positive, exact density.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from narrowpass.errors import ConfigError
from narrowpass.geometry import CollisionModel
from narrowpass.planning import PlanningProblem, ValidityChecker, make_planner, shortcut, time_parameterize


def _check(name: str, value: float, positive: bool = False) -> None:
    ok = isinstance(value, (int, float)) and math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ConfigError(name, f"must be a {'positive' if positive else 'non-negative'} finite number, got {value!r}")


@dataclass(frozen=True)
class ExpertCost:
    """Weights of the known expert cost ``c*`` (see the module docstring)."""

    w_clearance: float = 20.0
    clearance_margin: float = 0.15
    w_proximity: float = 20.0
    proximity_radius: float = 0.6

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            _check(f"cost.{name}", value)

    def per_robot_state_costs(self, model: CollisionModel, states: np.ndarray) -> np.ndarray:
        """``(T, 2)``: each robot's penalty at each state of ``states (T, 4)`` (no length term)."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, 4)
        both = np.concatenate([states[:, :2], states[:, 2:]])
        clear = model.clearance(both) - model.robot_size / 2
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


@dataclass(frozen=True)
class ExpertConfig:
    """How demonstrations are chosen (all recorded in the dataset)."""

    mode: Literal["boltzmann", "best"] = "boltzmann"
    beta: float = 2.0  # 1/m: inverse temperature of the Boltzmann choice
    candidates: int = 8  # solutions planned per problem
    planner: str = "rrtconnect"
    time_budget: float = 2.0  # seconds per candidate
    smoothing_rounds: int = 40
    speed_fraction: float = 0.95  # demos move at most this fraction of vmax per axis
    cost: ExpertCost = field(default_factory=ExpertCost)

    def __post_init__(self) -> None:
        if self.mode not in ("boltzmann", "best"):
            raise ConfigError("mode", f"must be 'boltzmann' or 'best', got {self.mode!r}")
        _check("beta", self.beta)
        _check("time_budget", self.time_budget, positive=True)
        if not (isinstance(self.speed_fraction, (int, float)) and 0 < self.speed_fraction <= 1):
            raise ConfigError("speed_fraction", f"must be in (0, 1], got {self.speed_fraction!r}")
        for name in ("candidates", "smoothing_rounds"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        make_planner(self.planner)  # raises ConfigError naming an unknown planner

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cost"] = asdict(self.cost)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ExpertConfig:
        d = dict(d)
        d["cost"] = ExpertCost(**d.get("cost", {}))
        return cls(**d)


@dataclass
class ExpertChoice:
    """The chosen path and what it was chosen from."""

    path: np.ndarray  # (K, 4) waypoints
    cost: float  # c* of the chosen path
    candidate_costs: np.ndarray  # c* of every candidate that was found (inf for failures)
    chosen: int
    planning_time: float


def boltzmann_probabilities(costs: np.ndarray, beta: float) -> np.ndarray:
    """``exp(-beta c) / sum exp(-beta c)`` computed stably (infinite costs get probability 0)."""
    costs = np.asarray(costs, dtype=np.float64)
    finite = np.isfinite(costs)
    logits = np.where(finite, -beta * costs, -np.inf)
    logits -= logits[finite].max()
    p = np.exp(logits)
    return p / p.sum()


def candidate_paths(problem: PlanningProblem, config: ExpertConfig, step_length: float,
                    rng: np.random.Generator) -> tuple[list[np.ndarray | None], np.ndarray, float, list[str]]:
    """``config.candidates`` planner solutions improved for ``c*``: ``(paths, costs, seconds, reasons)``.

    A failed candidate has path ``None`` and cost ``inf``; ``reasons`` says why candidates failed.
    """
    model = CollisionModel(problem.grid, problem.robot_size, problem.margin)
    checker = ValidityChecker(model)
    planner = make_planner(config.planner, simplify=False)

    def c_star(path: np.ndarray) -> float:
        return config.cost.path_cost(model, path, step_length)

    paths, costs, total_time, reasons = [], [], 0.0, []
    for _ in range(config.candidates):
        result = planner.solve(problem, config.time_budget, seed=int(rng.integers(2**31)))
        total_time += result.planning_time
        if not result.solved:
            reasons.append(f"{result.status.value}: {result.message}")
            if result.status.value in ("invalid start", "invalid goal") or "cannot reach" in result.message:
                break  # no other candidate can do better
            paths.append(None)
            costs.append(math.inf)
            continue
        path = shortcut(result.path, checker, rng, rounds=config.smoothing_rounds, cost=c_star)
        paths.append(path)
        costs.append(c_star(path))
    return paths, np.asarray(costs, dtype=np.float64), total_time, reasons


def expert_path(problem: PlanningProblem, config: ExpertConfig, step_length: float,
                rng: np.random.Generator) -> ExpertChoice | str:
    """Plan ``config.candidates`` solutions and choose one; returns the reason instead when none is found."""
    paths, costs_a, total_time, reasons = candidate_paths(problem, config, step_length, rng)
    if not np.isfinite(costs_a).any():
        return "; ".join(dict.fromkeys(reasons)) or "no candidate found"
    if config.mode == "best":
        k = int(np.argmin(costs_a))
    else:
        k = int(rng.choice(len(costs_a), p=boltzmann_probabilities(costs_a, config.beta)))
    return ExpertChoice(paths[k], float(costs_a[k]), costs_a, k, total_time)
