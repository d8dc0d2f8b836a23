"""A fixed set of velocity vectors and each robot's own valid-action mask (docs/learning.md).

Pure NumPy/Numba, no learning framework. The environment's action stays a continuous velocity
in ``[-vmax, vmax]^2``; a discrete policy picks one of :attr:`ActionSet.velocities` (in units of
``vmax``) and the simulator executes it like any other velocity.

Action set
    ``levels`` speeds per axis, evenly spaced in ``[-1, 1]`` (odd, so 0 is one of them), and
    every pair of them: ``levels = 5`` gives the 25 velocities ``{-1, -1/2, 0, 1/2, 1}^2``
    (0.05 m resolution per step at ``vmax * dt = 0.1 m``, against the 0.1 m of lateral play a
    0.40 m robot has in a 0.60 m corridor). Standing still is always one of them.
Valid-action mask (decentralized; the design's "valid actions only")
    Robot ``i``'s action ``a`` is valid when its straight move ``p_i -> p_i + a vmax dt`` keeps
    its footprint inside the map, enters no occupied cell (the simulator's exact swept test) and
    cannot touch the other robot. That is everything robot ``i`` sees on its own: the obstacles
    within ``vmax dt + size / 2`` of it and the other robot's footprint, both inside its 6 m view
    (the other robot matters only within ``size + 2 vmax dt`` of it, far inside the view), and
    whether the other robot is parked (its footprint on its own goal, both in the view); no
    message and no knowledge of the other's move. Against the other robot, three rules:

    * ``other="any"`` (the default): the move keeps clear of the other robot *whatever* it does
      in the same step (any move up to ``vmax dt`` per axis; standing, once it is parked). Then no
      joint move of two masked robots is ever refused: each is safe against the other's actual move.
    * ``other="standing"``: the move does not touch the other robot where it stands now. Less
      conservative, but when both robots step into the same gap at once the simulator refuses both
      moves.
    * ``other="convention"``: who has the way is a rule both robots read from where they see each
      other (:func:`convention_order`: along the axis on which they are further apart, the robot with
      the larger coordinate). The robot with the way keeps clear of the other standing, the robot that
      yields of anything the other does ("any"). No joint move is refused, as under "any", since the
      yielding robot's move is safe against the actual move of the other; but the robot with the way
      may come as close as "standing" lets it, and the other can then only stand or back away. The
      guarantee needs both robots to read the rule from the same positions, as in the simulator: the
      rule flips where the robots are as far apart in x as in y (x on a tie), so a robot that sees the
      other a little off where the other sees itself may, near that diagonal, take the way the other
      also takes.

    Standing still is always valid. A parked robot (at its goal, absorbing) has only standing still.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from narrowpass.core.errors import ConfigError, check_choice, check_number
from narrowpass.world.atlas import MapAtlas, model_kernel_args, slot_map
from narrowpass.world.geometry import EPS, CollisionModel, _outside, _segment_enters_box, _sweep_hits


@dataclass(frozen=True)
class ActionSet:
    """``levels`` evenly spaced speeds per axis in ``[-1, 1]`` and all their pairs (module docstring)."""

    levels: int = 5

    def __post_init__(self) -> None:
        check_number("levels", self.levels, positive=True, integer=True)
        if self.levels < 3 or self.levels % 2 == 0:
            raise ConfigError("levels", f"must be an odd integer >= 3 (so that 0 is a speed), got {self.levels!r}")

    @property
    def size(self) -> int:
        return self.levels * self.levels

    @cached_property
    def velocities(self) -> np.ndarray:
        """``float64 (K, 2)`` in units of ``vmax`` (read-only); row ``a`` is ``(s[a // L], s[a % L])``."""
        s = np.linspace(-1.0, 1.0, self.levels)
        v = np.stack(np.meshgrid(s, s, indexing="ij"), axis=-1).reshape(-1, 2)
        v.flags.writeable = False
        return v

    @property
    def stop(self) -> int:
        """Index of the zero velocity."""
        return self.size // 2

    def nearest(self, velocity: np.ndarray, vmax: float) -> np.ndarray:
        """Index of the action closest to each velocity ``(..., 2)`` in m/s (per axis, ties to the slower)."""
        u = np.clip(np.asarray(velocity, dtype=np.float64) / vmax, -1.0, 1.0)
        k = np.rint((u + 1.0) * 0.5 * (self.levels - 1) - 1e-9 * np.sign(u)).astype(np.int64)
        return k[..., 0] * self.levels + k[..., 1]


def nearest_valid_action(velocities: np.ndarray, velocity: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Index of the action of ``mask (..., K)`` nearest (Euclidean) to each ``velocity (..., 2)``, with
    ``velocities (K, 2)`` the action set (:attr:`ActionSet.velocities`) in the same units: how a planner's
    step becomes a robot's label (a demonstration's, a teacher's, the local fallback's)."""
    distance = np.linalg.norm(np.asarray(velocities) - np.asarray(velocity, dtype=np.float64)[..., None, :], axis=-1)
    return np.where(mask, distance, np.inf).argmin(axis=-1)


@numba.njit(cache=True, inline="always")
def _worst_case_gap(d0: float, d1: float, v0: float, v1: float, other_step: float) -> float:
    """:func:`narrowpass.world.geometry.worst_case_separation` of one pair (same candidate times)."""
    best = np.inf
    for c in range(6):
        if c == 0:
            t = 0.0
        elif c == 1:
            t = 1.0
        elif c == 2:
            t = -d0 / v0 if v0 != 0.0 else 0.0
        elif c == 3:
            t = -d1 / v1 if v1 != 0.0 else 0.0
        elif c == 4:
            t = (d1 - d0) / (v0 - v1) if v0 != v1 else 0.0
        else:
            t = (-d1 - d0) / (v0 + v1) if v0 != -v1 else 0.0
        t = min(max(t, 0.0), 1.0)
        gap = max(abs(d0 + t * v0), abs(d1 + t * v1)) - t * other_step
        best = min(best, max(gap, 0.0))
    return best


@numba.njit(cache=True, inline="always")
def _first_robot(x0: float, y0: float, x1: float, y1: float) -> int:
    """The robot that has the way by :func:`convention_order`'s rule (0 or 1)."""
    dx = x1 - x0
    dy = y1 - y0
    d = dx if abs(dx) >= abs(dy) else dy
    return 1 if d > 0.0 else 0


def convention_order(positions: np.ndarray) -> str:
    """The priority order (``"01"`` or ``"10"``, :class:`~narrowpass.planning.prioritized.PrioritizedPlanner`'s)
    of the yielding rule both robots read: of the axis on which the robots ``positions (2, 2)`` are further
    apart (x on a tie), the robot with the larger coordinate goes first. Each robot reads it from where it
    sees the other (the rule is the same for both: swapping them swaps the order). The mask rule
    ``other="convention"`` and the local fallback's ``FallbackConfig.convention`` both follow it."""
    p = np.asarray(positions, dtype=np.float64).reshape(2, 2)
    return "10" if _first_robot(p[0, 0], p[0, 1], p[1, 0], p[1, 1]) == 1 else "01"


@numba.njit(cache=True)
def _valid_action_kernel(occupied: np.ndarray, shapes: np.ndarray, origins: np.ndarray, resolutions: np.ndarray,
                         half_cells: np.ndarray, reach: float, map_of: np.ndarray, pos: np.ndarray, active: np.ndarray,
                         moves: np.ndarray, stop: int, other_step: float, convention: bool,
                         out: np.ndarray) -> None:
    """The masks of every world ``k`` on its map ``map_of[k]`` of the stacked maps
    (:attr:`narrowpass.world.atlas.MapAtlas.kernel_args`) into ``out (N, 2, K)``. ``other_step > 0``: a
    robot keeps clear of any move of the other (``other="any"``), with ``convention`` only the robot
    that yields (``other="convention"``); ``other_step == 0``: of the other standing."""
    n = pos.shape[0]
    largest_move = 0.0  # per axis, in metres
    for a in range(moves.shape[0]):
        largest_move = max(largest_move, abs(moves[a, 0]), abs(moves[a, 1]))
    for k in range(n):
        m = map_of[k]
        occ, ox, oy, res, half = slot_map(occupied, shapes, origins, resolutions, half_cells, m)
        rows, cols = occ.shape
        reach_cells = largest_move / res
        first = _first_robot(pos[k, 0, 0], pos[k, 0, 1], pos[k, 1, 0], pos[k, 1, 1])
        for i in range(2):
            worst_case = other_step > 0.0 and active[k, 1 - i] and not (convention and i == first)
            px = pos[k, i, 0]
            py = pos[k, i, 1]
            ux0 = (px - ox) / res
            uy0 = (py - oy) / res
            # every move stays inside the footprint grown by the largest move: when no occupied cell is
            # there (a robot in the open, the usual case), no move needs the exact swept test
            grown = half + reach_cells
            near = False
            for ci in range(max(int(np.floor(uy0 - grown)), 0), min(int(np.ceil(uy0 + grown)), rows)):
                for cj in range(max(int(np.floor(ux0 - grown)), 0), min(int(np.ceil(ux0 + grown)), cols)):
                    if occ[ci, cj]:
                        near = True
                        break
                if near:
                    break
            rx = px - pos[k, 1 - i, 0]
            ry = py - pos[k, 1 - i, 1]
            for a in range(moves.shape[0]):
                if not active[k, i]:
                    out[k, i, a] = a == stop
                    continue
                dx = moves[a, 0]
                dy = moves[a, 1]
                if dx == 0.0 and dy == 0.0:
                    out[k, i, a] = True
                    continue
                ux = ux0 + dx / res
                uy = uy0 + dy / res
                if _outside(ux, uy, half, rows, cols, EPS) or (near and _sweep_hits(occ, ux0, uy0, dx / res, dy / res,
                                                                                   half, EPS)):
                    out[k, i, a] = False
                    continue
                if worst_case:  # safe whatever the other robot does this step
                    out[k, i, a] = _worst_case_gap(rx, ry, dx, dy, other_step) >= reach + 2e-9
                else:  # the other robot standing (or parked)
                    out[k, i, a] = not _segment_enters_box(rx, ry, dx, dy, -reach, reach, -reach, reach)


OTHER_ROBOT = ("any", "standing", "convention")
"""What a robot's mask assumes about the other robot's move this step (module docstring)."""


def valid_action_mask(model: CollisionModel | MapAtlas, positions: np.ndarray, active: np.ndarray, actions: ActionSet,
                      step_length: float, other: str = "any", out: np.ndarray | None = None,
                      map_of: np.ndarray | None = None) -> np.ndarray:
    """``bool (N, 2, K)``: each robot's own valid actions (module docstring), in one compiled call.

    ``positions (N, 2, 2)`` of both robots of ``N`` worlds, ``active (N, 2)`` (False: parked),
    ``step_length = vmax * dt`` (:attr:`narrowpass.world.sim.SimConfig.step_length`). The worlds are all
    on ``model``'s map, or, with ``model`` a :class:`~narrowpass.world.atlas.MapAtlas`, world ``k`` on its
    slot ``map_of[k]`` (``int (N,)``; :meth:`narrowpass.world.sim.TwoRobotSim.valid_action_mask` passes
    the simulator's own); one kernel serves both, so a world's mask does not depend on which. The map test is
    the simulator's own (:class:`~narrowpass.world.sim.TwoRobotSim`); against the other robot,
    ``other="standing"`` is the simulator's test with the other robot standing where it is, and
    ``other="any"`` keeps clear of every move the other could make (up to ``step_length`` per axis;
    :func:`~narrowpass.world.geometry.worst_case_separation`), or of it standing once it is parked;
    ``other="convention"`` is "standing" for the robot that has the way (:func:`convention_order`) and
    "any" for the other.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 2, 2)
    n = len(positions)
    if isinstance(model, MapAtlas):
        if map_of is None:
            raise ValueError("valid_action_mask on a MapAtlas needs map_of, each world's slot (N,)")
        slots = np.require(map_of, dtype=np.int64, requirements=["C", "W"]).reshape(-1)
        if slots.shape != (n,) or (n and not (0 <= slots.min() and slots.max() < model.num_slots)):
            raise ValueError(f"map_of must hold one slot of the atlas's {model.num_slots} per world ({n}), "
                             f"got {np.asarray(map_of).tolist()!r}")
        return _stacked_valid_action_mask(model.kernel_args, slots, positions, active, actions, step_length, other, out)
    if map_of is not None:
        raise ValueError("map_of selects slots of a MapAtlas; a CollisionModel has one map")
    return _stacked_valid_action_mask(model_kernel_args(model), np.zeros(n, dtype=np.int64), positions, active, actions,
                                     step_length, other, out)


def _stacked_valid_action_mask(maps: tuple, map_of: np.ndarray, positions: np.ndarray, active: np.ndarray,
                              actions: ActionSet, step_length: float, other: str = "any",
                              out: np.ndarray | None = None) -> np.ndarray:
    """:func:`valid_action_mask` of worlds on stacked maps: ``maps`` is
    :attr:`narrowpass.world.atlas.MapAtlas.kernel_args` and ``map_of`` (``int64 (N,)``, C-contiguous and
    writable) each world's slot, taken as they are (the simulator passes its own)."""
    args = valid_action_kernel_args(maps, map_of, positions, active, actions, step_length, other, out)
    _valid_action_kernel(*args)
    return args[-1]


def valid_action_kernel_args(maps: tuple, map_of: np.ndarray, positions: np.ndarray, active: np.ndarray,
                             actions: ActionSet, step_length: float, other: str = "any",
                             out: np.ndarray | None = None) -> tuple:
    """The arguments of :func:`_valid_action_kernel` for :func:`_stacked_valid_action_mask`'s masks, the
    last one ``out`` (allocated when ``None``). ``positions`` and ``active`` are taken as views where they
    are contiguous arrays of the kernel's types (a simulator's own): compiled code that calls the kernel
    with these arguments step after step (the policy planner's decision) sees the robots where they are."""
    check_choice("other", other, OTHER_ROBOT)
    pos = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 2, 2)
    act = np.ascontiguousarray(active, dtype=np.bool_).reshape(len(pos), 2)
    if out is None:
        out = np.empty((len(pos), 2, actions.size), dtype=np.bool_)
    moves = actions.velocities * float(step_length)
    other_step = 0.0 if other == "standing" else float(step_length)
    return (*maps, map_of, pos, act, moves, actions.stop, other_step, other == "convention", out)
