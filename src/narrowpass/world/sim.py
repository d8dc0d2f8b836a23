"""Pure-NumPy/Numba two-robot simulator (docs/world.md); no Gymnasium or PettingZoo imports.

:class:`TwoRobotSim` steps ``num_envs`` independent copies of the two-robot world at once
(batch-first arrays, ``(N, 2, ...)`` with axis 1 the robot). The PettingZoo and Gymnasium
adapters in :mod:`narrowpass.envs` are thin layers over it with ``num_envs == 1``.

Dynamics
    Holonomic, no rotation: ``p' = p + v * dt`` with velocity ``v = (vx, vy)`` in
    ``[-vmax, vmax]`` per axis. Out-of-range actions are clipped (``action_bounds="clip"``, the
    default) or rejected (``"error"``); NaN or infinite actions always raise
    :class:`~narrowpass.core.errors.InvalidActionError`.
Collisions (exact, :mod:`narrowpass.world.geometry`)
    A robot whose straight move would enter an obstacle or leave the map is blocked (stays where
    it was) and reports ``"obstacle"`` or ``"wall"``. Then, if the two robots' synchronized motions
    would bring them into contact, every robot that tried to move is blocked and both report
    ``"robot"``. With ``collision="terminate"`` a collision also ends the episode for both.
Goals
    A robot has reached its goal when its centre is within ``goal_tolerance`` of it. With
    ``absorbing_goal=True`` (default) it is then parked: it stays where it is (still an obstacle
    for the other robot), its actions are ignored, and it is terminated. With
    ``absorbing_goal=False`` robots stay controlled and both terminate when both are within
    tolerance at the same step.
Reward (hand-written baseline, per robot; docs/world.md)
    ``progress * (d_before - d_after) - time_penalty - collision_penalty * [collided]
    + goal_bonus * [reached this step] - team_time_penalty * [the other robot still on its way]``; a parked
    robot gets only the last term (0 by default): with it, a robot that parks in the other's way pays for
    the other's time, so the shared policy's returns credit making way.
Episode limit
    ``max_steps`` steps, then every robot still running is *truncated* (not terminated).
Observation per robot (seed Fig. 3)
    ``image``: ``uint8 (4, P, P)`` over a ``view_size x view_size`` window centred on the robot
    (``V = view_size``, 6 m by default, whatever ``P``), row 0 at the *bottom*, like the grid.
    Channels: 0 obstacles (outside the map is obstacle), 1 the other robot's footprint, 2 the
    robot's own goal drawn as a footprint-sized square (when in view), 3 the other robot's goal
    likewise. ``P = view_pixels`` is 100 (the default), 50 or 25; nothing else is accepted.

    * ``P = 100``: binary, 0 or 255. Pixel ``(r, c)`` samples the world at
      ``(cx - V/2 + (c + 0.5) V/100, cy - V/2 + (r + 0.5) V/100)``; 255 marks "present", so
      Stable-Baselines3 sees a standard image.
    * ``P = 50, 25``: area-averaged. Coarse pixel ``(r, c)`` covers the ``f x f`` block of fine
      pixels ``(f r + a, f c + b)``, ``0 <= a, b < f``, of the 100 x 100 view (``f = 100 / P``,
      ``m = f**2`` = 4 or 16). With ``k`` the number of those fine pixels that are present, its value
      is the occupied fraction ``k / m`` times 255, rounded half up, in integers:
      ``(255 k + m // 2) // m`` (``k / m`` = 1/2 gives 128). So the direct ``P x P`` rendering is
      exactly :func:`area_average_view` of the 100 x 100 one (tested), and ``k`` is recovered as
      ``round(value * m / 255)``. The renderer counts the fine samples straight into the coarse
      pixel; it never writes the 100 x 100 image.
    ``goal``: ``float32 (3,)``: unit vector from the robot to its goal (zero at the goal) and the
    Euclidean distance to it in metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Literal, NamedTuple

import numba
import numpy as np

from narrowpass.core.errors import ConfigError, InvalidActionError, InvalidStateError, check_choice, check_number
from narrowpass.core.options import option
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.actions import ActionSet, _stacked_valid_action_mask, valid_action_kernel_args
from narrowpass.world.atlas import MapAtlas, slot_map
from narrowpass.world.geometry import EPS, CollisionModel, _outside, _segment_enters_box, _sweep_hits

COLLISION_NONE, COLLISION_OBSTACLE, COLLISION_WALL, COLLISION_ROBOT = 0, 1, 2, 3
COLLISION_NAMES = (None, "obstacle", "wall", "robot")
"""``COLLISION_NAMES[code]`` is the name reported in ``info["collision"]``."""

NUM_CHANNELS = 4
FINE_VIEW_PIXELS = 100
"""Pixels per side of the finest (binary) view; coarser views are its area averages."""
VIEW_PIXELS = (100, 50, 25)
"""The accepted ``SimConfig.view_pixels`` (divisors of :data:`FINE_VIEW_PIXELS`)."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the hand-written reward (see the module docstring)."""

    progress: float = 1.0
    time_penalty: float = 0.01
    collision_penalty: float = 0.5
    goal_bonus: float = 10.0
    team_time_penalty: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            check_number(f"reward.{f.name}", getattr(self, f.name))


def check_view_pixels(value: object) -> None:
    """Raise :class:`ConfigError` naming ``view_pixels`` unless ``value`` is an integer in :data:`VIEW_PIXELS`."""
    check_number("view_pixels", value, positive=True, integer=True)
    check_choice("view_pixels", value, VIEW_PIXELS)


@dataclass(frozen=True)
class SimConfig:
    """Parameters of the two-robot world; defaults are docs/world.md."""

    robot_size: float = 0.40
    dt: float = 0.1
    vmax: float = 1.0
    goal_tolerance: float = 0.10
    max_steps: int = option(400, "episode limit in steps of dt", flag="--steps")
    collision: Literal["block", "terminate"] = option("block", "a colliding move is blocked, or ends the episode")
    absorbing_goal: bool = True
    margin: float = 0.0
    action_bounds: Literal["clip", "error"] = "clip"
    view_size: float = 6.0
    view_pixels: int = 100
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        for name in ("robot_size", "dt", "vmax", "goal_tolerance", "view_size"):
            check_number(name, getattr(self, name), positive=True)
        check_number("margin", self.margin, nonnegative=True)
        check_number("max_steps", self.max_steps, positive=True, integer=True)
        check_view_pixels(self.view_pixels)
        check_choice("collision", self.collision, ("block", "terminate"))
        check_choice("action_bounds", self.action_bounds, ("clip", "error"))
        if not isinstance(self.absorbing_goal, bool):
            raise ConfigError("absorbing_goal", f"must be True or False, got {self.absorbing_goal!r}")
        if not isinstance(self.reward, RewardConfig):
            raise ConfigError("reward", f"must be a RewardConfig, got {type(self.reward).__name__}")

    @property
    def step_length(self) -> float:
        """Largest displacement per axis in one step (``vmax * dt``)."""
        return self.vmax * self.dt


def sim_config_to_dict(cfg: SimConfig) -> dict:
    """``cfg`` as plain JSON-able values (the reward weights nested under ``"reward"``)."""
    return asdict(cfg)


def sim_config_from_dict(d: Mapping[str, object]) -> SimConfig:
    """The :class:`SimConfig` of :func:`sim_config_to_dict`'s dict (fields it lacks at their defaults);
    an unknown field is a :class:`ConfigError` naming it."""
    d = dict(d)
    reward = d.pop("reward", {})
    for cls, values, prefix in ((SimConfig, d, ""), (RewardConfig, reward, "reward.")):
        if not isinstance(values, Mapping):
            raise ConfigError(prefix.rstrip(".") or "config", f"must be a mapping of fields, got {type(values).__name__}")
        unknown = sorted(set(values) - {f.name for f in fields(cls)})
        if unknown:
            raise ConfigError(prefix + str(unknown[0]), f"is not a field of {cls.__name__}")
    return SimConfig(**d, reward=RewardConfig(**reward))


class StepOutcome(NamedTuple):
    """What one :meth:`TwoRobotSim.step` produced (arrays over ``(N, 2)`` = env, robot)."""

    rewards: np.ndarray  # float64 (N, 2)
    collisions: np.ndarray  # int8 (N, 2): COLLISION_* codes
    reached: np.ndarray  # bool (N, 2): centre within tolerance after the step
    terminated: np.ndarray  # bool (N, 2): ended this step (goal, or collision in terminate mode)
    truncated: np.ndarray  # bool (N, 2): ended this step by the step limit


def arrival_and_time_terms(rewards: np.ndarray, previous: np.ndarray, positions: np.ndarray, goals: np.ndarray,
                           goal_tolerance: float, goal_bonus: float, time_penalty: float,
                           dtype: type = np.float32) -> np.ndarray:
    """``(2 W,)`` of ``dtype`` (the vec envs' float32): the swapped-in ``rewards (2 W,)`` of the world steps
    ``previous -> positions`` (``(W, 2, 2)`` each, with ``goals``) plus ``goal_bonus`` for a robot that
    arrives and minus ``time_penalty`` for each robot still on its way (not parked before the step): the
    terms ``narrowpass.rl.reward.RewardSwapVecEnv`` adds and those of ``irl.evaluate.HandReward``;
    the simulator's own step (:func:`_step_kernel`) pays the same."""
    on_the_way = np.linalg.norm(previous - goals, axis=-1) > goal_tolerance  # (W, 2): not parked before the step
    if goal_bonus:
        arrived = (np.linalg.norm(positions - goals, axis=-1) <= goal_tolerance) & on_the_way
        rewards = rewards + goal_bonus * arrived.reshape(-1)
    if time_penalty:
        rewards = rewards - time_penalty * on_the_way.reshape(-1)
    return rewards.astype(dtype)


@numba.njit(cache=True)
def _step_kernel(occupied: np.ndarray, shapes: np.ndarray, origins: np.ndarray, resolutions: np.ndarray,
                 half_cells: np.ndarray, reach: float, map_of: np.ndarray, pos: np.ndarray, goals: np.ndarray,
                 active: np.ndarray, vel: np.ndarray, vmax: float, dt: float, goal_tol: float, absorbing: bool,
                 terminate_on_collision: bool, w_progress: float, w_time: float, w_collision: float, w_goal: float,
                 w_team: float, steps: np.ndarray, max_steps: int, rewards: np.ndarray, codes: np.ndarray, reached: np.ndarray,
                 terminated: np.ndarray, truncated: np.ndarray) -> int:
    """One step of every world ``k`` on its map ``map_of[k]`` of the stacked maps
    (:attr:`narrowpass.world.atlas.MapAtlas.kernel_args`) at the velocities ``vel`` clipped to ``[-vmax, vmax]``
    per axis; updates ``pos``, ``steps`` and ``active`` (a robot ended by its goal, a collision or the step limit
    ``max_steps`` no longer is) and fills the outcome arrays. Returns ``-1``, or, changing nothing, ``2 k + i``
    of the first robot whose velocity is not finite."""
    n = pos.shape[0]
    for k in range(n):
        for i in range(2):
            if not (np.isfinite(vel[k, i, 0]) and np.isfinite(vel[k, i, 1])):
                return 2 * k + i
    new = np.empty((2, 2))
    moved = np.zeros(2, dtype=np.bool_)
    for k in range(n):
        m = map_of[k]
        occ, ox, oy, res, half = slot_map(occupied, shapes, origins, resolutions, half_cells, m)
        rows, cols = occ.shape
        for i in range(2):
            codes[k, i] = 0
            new[i, 0] = pos[k, i, 0]
            new[i, 1] = pos[k, i, 1]
            moved[i] = False
            if not active[k, i]:
                continue
            nx = pos[k, i, 0] + min(max(vel[k, i, 0], -vmax), vmax) * dt  # np.clip's, element by element
            ny = pos[k, i, 1] + min(max(vel[k, i, 1], -vmax), vmax) * dt
            if nx == pos[k, i, 0] and ny == pos[k, i, 1]:
                continue
            ux = (nx - ox) / res
            uy = (ny - oy) / res
            if _outside(ux, uy, half, rows, cols, EPS):
                codes[k, i] = 2
                continue
            ux0 = (pos[k, i, 0] - ox) / res
            uy0 = (pos[k, i, 1] - oy) / res
            if _sweep_hits(occ, ux0, uy0, ux - ux0, uy - uy0, half, EPS):
                codes[k, i] = 1
                continue
            new[i, 0] = nx
            new[i, 1] = ny
            moved[i] = True
        if moved[0] or moved[1]:
            px = pos[k, 0, 0] - pos[k, 1, 0]
            py = pos[k, 0, 1] - pos[k, 1, 1]
            dx = (new[0, 0] - pos[k, 0, 0]) - (new[1, 0] - pos[k, 1, 0])
            dy = (new[0, 1] - pos[k, 0, 1]) - (new[1, 1] - pos[k, 1, 1])
            if _segment_enters_box(px, py, dx, dy, -reach, reach, -reach, reach):
                for i in range(2):
                    if moved[i]:
                        new[i, 0] = pos[k, i, 0]
                        new[i, 1] = pos[k, i, 1]
                        codes[k, i] = 3
                if codes[k, 0] == 0:
                    codes[k, 0] = 3
                if codes[k, 1] == 0:
                    codes[k, 1] = 3
        any_collision = codes[k, 0] != 0 or codes[k, 1] != 0
        for i in range(2):
            d_before = math.hypot(goals[k, i, 0] - pos[k, i, 0], goals[k, i, 1] - pos[k, i, 1])
            d_after = math.hypot(goals[k, i, 0] - new[i, 0], goals[k, i, 1] - new[i, 1])
            pos[k, i, 0] = new[i, 0]
            pos[k, i, 1] = new[i, 1]
            reached[k, i] = d_after <= goal_tol
            terminated[k, i] = False
            team = w_team if active[k, 1 - i] else 0.0  # the other robot on its way this step
            if not active[k, i]:
                rewards[k, i] = -team if team else 0.0
                continue
            r = w_progress * (d_before - d_after) - w_time - team
            if codes[k, i] != 0:
                r -= w_collision
            if reached[k, i] and (absorbing or reached[k, 1 - i]):
                r += w_goal
            rewards[k, i] = r
        for i in range(2):
            if not active[k, i]:
                continue
            if terminate_on_collision and any_collision:
                terminated[k, i] = True
            elif absorbing:
                terminated[k, i] = reached[k, i]
            else:
                terminated[k, i] = reached[k, 0] and reached[k, 1]
        steps[k] += 1
        for i in range(2):
            truncated[k, i] = active[k, i] and not terminated[k, i] and steps[k] >= max_steps
            if terminated[k, i] or truncated[k, i]:
                active[k, i] = False
    return -1


@numba.njit(cache=True, inline="always")
def _square_pixel_range(v0x: float, v0y: float, pix: float, cx: float, cy: float, half: float,
                        p: int) -> tuple[int, int, int, int]:
    """``(c_lo, c_hi, r_lo, r_hi)``: the pixels of a ``p x p`` view with pixel size ``pix`` whose
    centres lie in the closed square around ``(cx, cy)`` (empty when ``lo > hi``)."""
    c_lo = max(int(math.ceil((cx - half - v0x) / pix - 0.5)), 0)
    c_hi = min(int(math.floor((cx + half - v0x) / pix - 0.5)), p - 1)
    r_lo = max(int(math.ceil((cy - half - v0y) / pix - 0.5)), 0)
    r_hi = min(int(math.floor((cy + half - v0y) / pix - 0.5)), p - 1)
    return c_lo, c_hi, r_lo, r_hi


@numba.njit(cache=True, inline="always")
def _fill_square(img: np.ndarray, ch: int, v0x: float, v0y: float, pix: float, cx: float, cy: float, half: float) -> None:
    """Set the pixels of channel ``ch`` whose centres lie in the closed square around ``(cx, cy)``."""
    c_lo, c_hi, r_lo, r_hi = _square_pixel_range(v0x, v0y, pix, cx, cy, half, img.shape[1])
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            img[ch, r, c] = 255


@numba.njit(cache=True, inline="always")
def _fill_square_coarse(img: np.ndarray, ch: int, v0x: float, v0y: float, pix: float, cx: float, cy: float,
                        half: float, f: int, fine: int, value: np.ndarray) -> None:
    """Area-averaged :func:`_fill_square`: ``pix`` and the index range are those of the ``fine``-pixel
    view, and each coarse pixel gets the count of its ``f x f`` fine pixels inside the square (the
    overlap of two index ranges per axis, exactly what summing the fine pixels gives), as
    ``value[k]``."""
    p = img.shape[1]
    c_lo, c_hi, r_lo, r_hi = _square_pixel_range(v0x, v0y, pix, cx, cy, half, fine)
    if c_lo > c_hi or r_lo > r_hi:
        return
    for r in range(r_lo // f, min(r_hi // f, p - 1) + 1):
        nr = min(r_hi, f * r + f - 1) - max(r_lo, f * r) + 1
        for c in range(c_lo // f, min(c_hi // f, p - 1) + 1):
            nc = min(c_hi, f * c + f - 1) - max(c_lo, f * c) + 1
            img[ch, r, c] = value[nr * nc]


@numba.njit(cache=True)
def _render_kernel(padded_stack: np.ndarray, padded_shapes: np.ndarray, pads: np.ndarray, origins: np.ndarray,
                   resolutions: np.ndarray, map_of: np.ndarray, pos: np.ndarray, goals: np.ndarray, view_size: float,
                   half: float, fine: int, images: np.ndarray, goal_vec: np.ndarray) -> None:
    """Render every robot's view into ``images (N, 2, 4, P, P)``, world ``k`` on slot ``map_of[k]`` of the
    stacked padded maps (:attr:`narrowpass.world.atlas.MapAtlas.render_args`); ``fine`` (100) is the
    binary view's size, and ``P < fine`` writes its ``f x f`` area averages (module docstring)."""
    n = pos.shape[0]
    p = images.shape[3]
    f = fine // p
    m = f * f
    pix = view_size / fine
    rows_idx = np.empty(fine, dtype=np.int64)
    cols_idx = np.empty(fine, dtype=np.int64)
    perm = np.empty(fine, dtype=np.int64)
    acc = np.empty(p, dtype=np.int32)
    value = np.empty(m + 1, dtype=np.uint8)  # value[k]: k of the m fine pixels present (a table: no division per pixel)
    for j in range(m + 1):
        value[j] = (255 * j + m // 2) // m
    for k in range(n):
        slot = map_of[k]
        padded = padded_stack[slot]  # the slot's padded map is padded[:hp, :wp]; every index is clamped into it
        hp = padded_shapes[slot, 0]
        wp = padded_shapes[slot, 1]
        pad = pads[slot]
        ox = origins[slot, 0]
        oy = origins[slot, 1]
        res = resolutions[slot]
        for i in range(2):
            img = images[k, i]
            cx = pos[k, i, 0]
            cy = pos[k, i, 1]
            v0x = cx - 0.5 * view_size
            v0y = cy - 0.5 * view_size
            for t in range(fine):
                col = int(math.floor((v0x + (t + 0.5) * pix - ox) / res)) + pad
                row = int(math.floor((v0y + (t + 0.5) * pix - oy) / res)) + pad
                cols_idx[t] = min(max(col, 0), wp - 1)
                rows_idx[t] = min(max(row, 0), hp - 1)
            img[1:] = 0
            o = 1 - i
            if f == 1:
                for r in range(p):
                    src = padded[rows_idx[r]]
                    for c in range(p):
                        img[0, r, c] = src[cols_idx[c]]
                _fill_square(img, 1, v0x, v0y, pix, pos[k, o, 0], pos[k, o, 1], half)
                _fill_square(img, 2, v0x, v0y, pix, goals[k, i, 0], goals[k, i, 1], half)
                _fill_square(img, 3, v0x, v0y, pix, goals[k, o, 0], goals[k, o, 1], half)
            else:
                # Fine column f c + b is read through perm[b p + c], so that each of the f x f
                # fine samples of a coarse row is added into acc in one contiguous sweep.
                for b in range(f):
                    for c in range(p):
                        perm[b * p + c] = cols_idx[f * c + b]
                for r in range(p):
                    acc[:] = 0
                    for a in range(f):
                        src = padded[rows_idx[f * r + a]]
                        for b in range(f):
                            for c in range(p):
                                acc[c] += src[perm[b * p + c]]
                    for c in range(p):  # padded is 0 or 255: acc is 255 k
                        img[0, r, c] = value[acc[c] // 255]
                _fill_square_coarse(img, 1, v0x, v0y, pix, pos[k, o, 0], pos[k, o, 1], half, f, fine, value)
                _fill_square_coarse(img, 2, v0x, v0y, pix, goals[k, i, 0], goals[k, i, 1], half, f, fine, value)
                _fill_square_coarse(img, 3, v0x, v0y, pix, goals[k, o, 0], goals[k, o, 1], half, f, fine, value)
            gx = goals[k, i, 0] - cx
            gy = goals[k, i, 1] - cy
            d = math.hypot(gx, gy)
            if d > 0.0:
                goal_vec[k, i, 0] = gx / d
                goal_vec[k, i, 1] = gy / d
            else:
                goal_vec[k, i, 0] = 0.0
                goal_vec[k, i, 1] = 0.0
            goal_vec[k, i, 2] = d


def area_average_view(images: np.ndarray, view_pixels: int) -> np.ndarray:
    """The ``view_pixels`` rendering computed from binary 100 x 100 views ``(..., P, P)`` uint8:
    each ``f x f`` block's count ``k`` of present (non-zero) pixels becomes ``(255 k + m // 2) // m``
    (``f = 100 / view_pixels``, ``m = f**2``). The definition the renderer's direct coarse views
    are tested against (module docstring); the renderer itself never pools."""
    check_view_pixels(view_pixels)
    images = np.asarray(images)
    if images.shape[-2:] != (FINE_VIEW_PIXELS, FINE_VIEW_PIXELS):
        raise ValueError(f"images must end in ({FINE_VIEW_PIXELS}, {FINE_VIEW_PIXELS}), got {images.shape}")
    f = FINE_VIEW_PIXELS // view_pixels
    m = f * f
    k = (images != 0).reshape(*images.shape[:-2], view_pixels, f, view_pixels, f).sum(axis=(-3, -1), dtype=np.int64)
    return ((255 * k + m // 2) // m).astype(np.uint8)


class TwoRobotSim:
    """``num_envs`` copies of the two-robot world, stepped together (see the module docstring).

    Parameters
    ----------
    grid:
        The map of every world to begin with (:meth:`set_map` moves a world to another map).
    config:
        World parameters.
    num_envs:
        Number of independent worlds stepped at once (batch axis 0 of every array).

    Call :meth:`reset` with starts and goals (e.g. from :func:`narrowpass.world.scenarios.sample_problem`),
    then :meth:`step`, :meth:`observe` and :meth:`valid_action_mask`.

    Worlds on different maps
        The maps are stacked in :attr:`atlas` (:class:`~narrowpass.world.atlas.MapAtlas`), world ``k``
        on slot :attr:`map_of` ``[k]``. :meth:`step`, :meth:`observe` and :meth:`valid_action_mask` are
        each one compiled call over all worlds, whatever their maps, and give world ``k`` exactly what a
        one-map simulator on its map gives. :meth:`grid_of` and :meth:`collision_model_of` are world
        ``k``'s map and collision model (one model per distinct map, shared by the worlds on it);
        :attr:`grid` and :attr:`collision_model` are defined while every world is on one map.
    """

    def __init__(self, grid: OccupancyGrid, config: SimConfig | None = None, num_envs: int = 1) -> None:
        self.config = config or SimConfig()
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ConfigError("num_envs", f"must be a positive integer, got {num_envs!r}")
        cfg = self.config
        self.num_envs = num_envs
        self.atlas = MapAtlas(cfg.robot_size, cfg.margin, cfg.view_size)
        self._map_of = np.full(num_envs, self.atlas.acquire(grid, num_envs), dtype=np.int64)
        self._needs_reset = np.zeros(num_envs, dtype=bool)  # moved to another map and not placed on it since
        self._moved = False  # whether set_map ever moved a world (until then every world is placed)
        self._one_slot: int | None = int(self._map_of[0])  # the slot of every world, None when there are several
        self.positions = np.zeros((num_envs, 2, 2))
        self.goals = np.zeros((num_envs, 2, 2))
        self.active = np.zeros((num_envs, 2), dtype=bool)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self._buffers = (  # the last step's rewards, collision codes, reached, terminated and truncated
            np.zeros((num_envs, 2)), np.zeros((num_envs, 2), dtype=np.int8),
            np.zeros((num_envs, 2), dtype=bool), np.zeros((num_envs, 2), dtype=bool), np.zeros((num_envs, 2), dtype=bool),
        )

    # --- maps ---------------------------------------------------------------------------------
    @property
    def map_of(self) -> np.ndarray:
        """``int64 (N,)``, read-only: each world's slot in :attr:`atlas`."""
        view = self._map_of.view()
        view.flags.writeable = False
        return view

    def _world(self, env_index: int) -> int:
        if isinstance(env_index, bool) or not isinstance(env_index, (int, np.integer)) \
                or not 0 <= env_index < self.num_envs:
            raise IndexError(f"env_index must be a world of this simulator, 0 to {self.num_envs - 1}, got {env_index!r}")
        return int(env_index)

    def grid_of(self, env_index: int) -> OccupancyGrid:
        """The map world ``env_index`` is on."""
        return self.atlas.grids[self._map_of[self._world(env_index)]]

    def collision_model_of(self, env_index: int) -> CollisionModel:
        """The collision model of world ``env_index``'s map (the same object for every world on that map)."""
        return self.atlas.models[self._map_of[self._world(env_index)]]

    def _shared_slot(self, what: str) -> int:
        if self._one_slot is None:
            raise InvalidStateError(f"TwoRobotSim.{what} is defined only while every world is on one map; the "
                                    f"{self.num_envs} worlds are on {len(np.unique(self._map_of))} maps: use "
                                    f"{what}_of(env_index)")
        return self._one_slot

    @property
    def grid(self) -> OccupancyGrid:
        """The map of every world (:class:`InvalidStateError` when the worlds are on several maps)."""
        return self.atlas.grids[self._shared_slot("grid")]

    @property
    def collision_model(self) -> CollisionModel:
        """The collision model of every world's map (:class:`InvalidStateError` when there are several)."""
        return self.atlas.models[self._shared_slot("collision_model")]

    def set_map(self, env_index: int, grid: OccupancyGrid) -> None:
        """Put world ``env_index`` on ``grid`` (the other worlds are untouched).

        Its robots are taken off the world: it is inactive (:attr:`done`), and :meth:`step`,
        :meth:`observe` and :meth:`valid_action_mask` raise :class:`InvalidStateError` until
        :meth:`reset` (checked against the new map) or :meth:`set_state` has placed them. The map
        takes its slot in :attr:`atlas`: the one it already has, else one no world uses any more.
        """
        k = self._world(env_index)
        self.atlas.release(int(self._map_of[k]))
        self._map_of[k] = self.atlas.acquire(grid)
        self.active[k] = False
        self._needs_reset[k] = True
        self._moved = True
        self._one_slot = int(self._map_of[0]) if (self._map_of == self._map_of[0]).all() else None

    def _check_placed(self, what: str) -> None:
        if not self._moved:  # no world ever moved to another map: every world is placed
            return
        if self._needs_reset.any():
            worlds = np.flatnonzero(self._needs_reset).tolist()
            raise InvalidStateError(f"cannot {what}: world(s) {worlds} moved to another map (set_map) and were "
                                    "not reset since")

    # --- episode control --------------------------------------------------------------------
    def check_problem(self, starts: np.ndarray, goals: np.ndarray, env_index: int | None = None) -> None:
        """Raise :class:`InvalidStateError` unless the starts and goals (each ``(2, 2)``) are valid on world
        ``env_index``'s map (``None``: the map every world is on)."""
        cm = self.collision_model if env_index is None else self.collision_model_of(env_index)
        for what, q in (("start", starts), ("goal", goals)):
            q = np.asarray(q, dtype=np.float64)
            if q.shape != (2, 2) or not np.all(np.isfinite(q)):
                raise InvalidStateError(f"{what}s must be a finite (2, 2) array of robot positions, got {q.tolist()!r}")
            if cm.state_valid(q.reshape(1, 4))[0]:  # one compiled test; the words only for an invalid one
                continue
            raise InvalidStateError(cm.why_invalid(q, what) or f"the {what}s {q.tolist()} are not a valid joint state")

    def reset(self, starts: np.ndarray, goals: np.ndarray, env_index: int | slice | None = None) -> None:
        """Place the robots; ``starts``/``goals`` are ``(N, 2, 2)`` (or ``(2, 2)`` for one env).

        ``env_index`` resets only the selected worlds (for auto-reset in vectorized training); one
        problem given for several worlds is placed in each. Each problem is checked against its
        world's own map.
        """
        idx = slice(None) if env_index is None else env_index
        worlds = np.arange(self.num_envs)[idx].reshape(-1)
        starts = np.asarray(starts, dtype=np.float64).reshape((-1, 2, 2))
        goals = np.asarray(goals, dtype=np.float64).reshape((-1, 2, 2))
        if len(starts) != len(goals) or len(starts) not in (1, len(worlds)):
            raise InvalidStateError(f"reset got {len(starts)} starts and {len(goals)} goals for {len(worlds)} worlds")
        if len(starts) == len(worlds):
            checks = zip(worlds, starts, goals, strict=True)
        else:  # one problem for several worlds: checked once on each of their maps
            one_per_map = {int(self._map_of[w]): int(w) for w in worlds}
            checks = ((w, starts[0], goals[0]) for w in one_per_map.values())
        for w, s, g in checks:
            self.check_problem(s, g, env_index=int(w))
        self.positions[idx] = starts
        self.goals[idx] = goals
        self.steps[idx] = 0
        self._buffers[1][idx] = COLLISION_NONE
        self._needs_reset[idx] = False
        dist = np.linalg.norm(self.goals[idx] - self.positions[idx], axis=-1)
        # A robot that starts at its goal is parked from the outset (absorbing mode only).
        self.active[idx] = True if not self.config.absorbing_goal else dist > self.config.goal_tolerance

    def step(self, actions: np.ndarray) -> StepOutcome:
        """Advance every world one step; ``actions`` are velocities ``(N, 2, 2)`` (or ``(2, 2)``)."""
        cfg = self.config
        a = np.asarray(actions, dtype=np.float64)
        if a.shape == (2, 2) and self.num_envs == 1:
            a = a[None]
        if a.shape != (self.num_envs, 2, 2):
            raise InvalidActionError(f"actions must have shape ({self.num_envs}, 2, 2) = (env, robot, (vx, vy)), got {a.shape}")
        if cfg.action_bounds == "error" and not np.abs(a).max() <= cfg.vmax and np.isfinite(a).all():
            bad = np.argwhere(np.abs(a) > cfg.vmax)[0]  # (a non-finite action is the kernel's error below)
            raise InvalidActionError(
                f"action of robot {bad[1]} in env {bad[0]} exceeds vmax={cfg.vmax}: {a[bad[0], bad[1]].tolist()}")
        if self._moved and not np.isfinite(a).all():  # the kernel's own error below, before _check_placed's
            world, robot = np.argwhere(~np.isfinite(a))[0, :2]
            self._raise_non_finite(a, 2 * int(world) + int(robot))
        self._check_placed("step")
        rewards, codes, reached, terminated, truncated = self._buffers
        rw = cfg.reward
        bad = _step_kernel(
            *self.atlas.kernel_args, self._map_of, self.positions, self.goals, self.active, a, cfg.vmax, cfg.dt,
            cfg.goal_tolerance, cfg.absorbing_goal, cfg.collision == "terminate", rw.progress, rw.time_penalty,
            rw.collision_penalty, rw.goal_bonus, rw.team_time_penalty, self.steps, cfg.max_steps, rewards, codes,
            reached, terminated, truncated,
        )
        if bad >= 0:  # nothing moved
            self._raise_non_finite(a, bad)
        return StepOutcome(rewards.copy(), codes.copy(), reached.copy(), terminated.copy(), truncated.copy())

    @staticmethod
    def _raise_non_finite(actions: np.ndarray, bad: int) -> None:
        """The error for robot ``bad % 2`` of world ``bad // 2``, whose velocity is not finite."""
        raise InvalidActionError(f"action of robot {bad % 2} in env {bad // 2} is not finite: "
                                 f"{actions[bad // 2, bad % 2].tolist()}")

    def observe(self, images: np.ndarray | None = None, goal_vec: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Observations ``(images uint8 (N, 2, 4, P, P), goal float32 (N, 2, 3))`` of every robot.

        Pass preallocated arrays to render in place; by default new arrays are returned.
        """
        p = self.config.view_pixels
        if images is None:
            images = np.empty((self.num_envs, 2, NUM_CHANNELS, p, p), dtype=np.uint8)
        if goal_vec is None:
            goal_vec = np.empty((self.num_envs, 2, 3), dtype=np.float32)
        if images.shape != (self.num_envs, 2, NUM_CHANNELS, p, p) or images.dtype != np.uint8:
            raise ValueError(f"images must be uint8 {(self.num_envs, 2, NUM_CHANNELS, p, p)} (view_pixels={p}), "
                             f"got {images.dtype} {images.shape}")
        self._check_placed("observe")
        _render_kernel(*self.render_kernel_args(images, goal_vec))
        return images, goal_vec

    def render_kernel_args(self, images: np.ndarray, goal_vec: np.ndarray) -> tuple:
        """The arguments of :func:`_render_kernel` with which :meth:`observe` renders into ``images`` and
        ``goal_vec`` (taken as they are, unchecked): the simulator's own arrays, so compiled code that
        renders with them step after step (the policy planner's decision) sees the robots where they are."""
        return (*self.atlas.render_args, self._map_of, self.positions, self.goals, float(self.config.view_size),
                0.5 * self.config.robot_size, FINE_VIEW_PIXELS, images, goal_vec)

    def mask_kernel_args(self, actions: ActionSet, other: str = "any", out: np.ndarray | None = None) -> tuple:
        """The arguments of :func:`narrowpass.world.actions._valid_action_kernel` with which
        :meth:`valid_action_mask` computes the masks into ``out`` (its last), the simulator's own arrays
        (as :meth:`render_kernel_args`)."""
        self._check_placed("compute action masks")
        return valid_action_kernel_args(self.atlas.kernel_args, self._map_of, self.positions, self.active, actions,
                                        self.config.step_length, other, out)

    def valid_action_mask(self, actions: ActionSet, other: str = "any", out: np.ndarray | None = None) -> np.ndarray:
        """``bool (N, 2, K)``: each robot's own valid actions on its world's map, in one compiled call
        (:func:`narrowpass.world.actions.valid_action_mask`, rule ``other``; a parked robot: standing)."""
        self._check_placed("compute action masks")
        return _stacked_valid_action_mask(self.atlas.kernel_args, self._map_of, self.positions, self.active, actions,
                                         self.config.step_length, other, out)

    @property
    def done(self) -> np.ndarray:
        """``(N,)``: worlds in which no robot is still running."""
        return ~self.active.any(axis=1)

    def _state_arrays(self) -> dict[str, np.ndarray]:
        """Every array that the next :meth:`step` and :meth:`observe` depend on (the maps and the config aside)."""
        rewards, codes, reached, terminated, _ = self._buffers
        return {"positions": self.positions, "goals": self.goals, "active": self.active, "steps": self.steps,
                "rewards": rewards, "codes": codes, "reached": reached, "terminated": terminated}

    def state(self) -> dict[str, np.ndarray]:
        """Copies of :meth:`_state_arrays`: restored by :meth:`set_state`, e.g. to resume training exactly."""
        return {k: v.copy() for k, v in self._state_arrays().items()}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state` of a simulator with the same ``num_envs`` (copied in place). The maps are
        not part of the state: put each world on the map it had (:meth:`set_map`) first; this places
        every world's robots, as :meth:`reset` does."""
        copy_state_into("simulator", self._state_arrays(), state)
        self._needs_reset[:] = False


def copy_state_into(owner: str, targets: dict[str, np.ndarray], state: Mapping[str, object]) -> None:
    """Copy each ``state[name]`` into ``targets[name]`` in place, refusing one whose shape differs
    (``owner``, e.g. ``"simulator"``, names whose state it is in the message)."""
    for name, target in targets.items():
        value = np.asarray(state[name])
        if value.shape != target.shape:
            raise ValueError(f"{owner} state {name!r} has shape {value.shape}, this {owner} {target.shape}")
        np.copyto(target, value, casting="same_kind")
