"""Path simplification as its own step, as OMPL's ``og.PathSimplifier``: a planner's search
returns a valid joint path, and :class:`PathSimplifier` shortens it without losing validity
(every applied shortcut is itself a checked motion). Also the time parameterization of a joint
path into executable steps (:func:`time_parameterize`) and its subdivision (:func:`subdivide`).

The simplifier needs only the :class:`~narrowpass.planning.space.ValidityChecker`; the search
(:class:`~narrowpass.planning.planner.Planner`) runs it after ``_solve`` when ``simplify`` is on,
and an expert may run it again with its own cost (``cost=``)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from narrowpass.core.errors import ConfigError
from narrowpass.planning.space import JointStateSpace, ValidityChecker


def _point_at(path: np.ndarray, cum: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points at arc lengths ``s`` along ``path`` and the index of the segment each lies on."""
    seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(path) - 2)
    length = cum[seg + 1] - cum[seg]
    frac = np.where(length > 0, (s - cum[seg]) / np.where(length > 0, length, 1.0), 0.0)
    return path[seg] + frac[:, None] * (path[seg + 1] - path[seg]), seg


def _spliced(path: np.ndarray, a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray, k: int) -> np.ndarray:
    """``path`` with the shortcut ``a[k] -> b[k]`` in place of its part between segments ``ia[k]`` and ``ib[k]``."""
    new = np.concatenate([path[: ia[k] + 1], a[k][None], b[k][None], path[ib[k] + 1:]])
    step = np.linalg.norm(np.diff(new, axis=0), axis=1)  # drop zero-length segments from snapping
    return np.concatenate([new[:1], new[1:][step > 1e-12]])


class PathSimplifier:
    """Shortens valid joint paths ``(T, 4)`` by straight shortcuts, checked by ``checker``."""

    def __init__(self, checker: ValidityChecker) -> None:
        self.checker = checker

    def shortcut(self, path: np.ndarray, rng: np.random.Generator, rounds: int = 60, batch: int = 32,
                     deadline: float | None = None, cost: Callable[[np.ndarray], float] | None = None) -> np.ndarray:
        """Improve a valid joint path ``(T, 4)`` by straight shortcuts between points on it.

        Each round draws ``batch`` pairs of points along the path (vertices or interior points, by
        arc length in the joint space), checks all the straight joint motions between them in one
        batched call, and applies the valid one that saves the most cost. The cost is the sum of the
        two robots' path lengths, or ``cost(path)`` when given (e.g. an expert's cost with clearance
        penalties; then a shortcut must lower it to be taken). Every applied shortcut is itself a
        valid motion, so validity is kept. Stops after ``rounds`` rounds, or at ``deadline`` (a
        ``time.perf_counter()`` value).
        """
        path = np.asarray(path, dtype=np.float64)
        edge = JointStateSpace.edge_cost
        current = cost(path) if cost is not None else None
        for _ in range(rounds):
            if deadline is not None and time.perf_counter() > deadline:
                break
            if len(path) < 3:
                break
            seglen = JointStateSpace.distance(path[:-1], path[1:])
            cum = np.concatenate([[0.0], np.cumsum(seglen)])
            total = cum[-1]
            if total <= 0:
                break
            s = np.sort(rng.uniform(0, total, size=(batch, 2)), axis=1)
            # Half of the candidates snap to vertices, which removes them outright.
            snap = rng.random(batch) < 0.5
            vidx = np.sort(rng.integers(0, len(path), size=(batch, 2)), axis=1)
            s[snap] = cum[vidx[snap]]
            a, ia = _point_at(path, cum, s[:, 0])
            b, ib = _point_at(path, cum, s[:, 1])
            keep = ib > ia
            if not keep.any():
                continue
            a, b, ia, ib = a[keep], b[keep], ia[keep], ib[keep]
            if cost is None:
                seg_cost = np.concatenate([[0.0], np.cumsum(edge(path[:-1], path[1:]))])
                old = edge(a, path[ia + 1]) + (seg_cost[ib] - seg_cost[ia + 1]) + edge(path[ib], b)
                gain = old - edge(a, b)
                order = np.argsort(-gain)
                order = order[gain[order] > 1e-9]
                if len(order) == 0:
                    continue
                valid = self.checker.motion_valid(a[order], b[order])
                if valid.any():
                    path = _spliced(path, a, b, ia, ib, int(order[np.argmax(valid)]))
            else:
                valid = np.flatnonzero(self.checker.motion_valid(a, b))
                if len(valid) == 0:
                    continue
                candidates = [_spliced(path, a, b, ia, ib, int(k)) for k in valid]
                costs = np.array([cost(c) for c in candidates])
                k = int(np.argmin(costs))
                if costs[k] < current - 1e-9:
                    path, current = candidates[k], float(costs[k])
        return path


def subdivide(path: np.ndarray, max_piece: float, norm: str = "euclidean") -> np.ndarray:
    """``path`` ``(T, 4)`` with each segment split into ``ceil(|delta| / max_piece)`` equal pieces,
    ``|delta|`` the segment's joint-space length (``"euclidean"``) or its largest per-axis change
    (``"max"``). The result starts and ends at the path's ends and hits every waypoint exactly."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) < 2:
        return path.copy()
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        size = np.abs(b - a).max() if norm == "max" else float(np.linalg.norm(b - a))
        n = max(1, math.ceil(size / max_piece - 1e-9))
        pts = a + (np.arange(1, n + 1)[:, None] / n) * (b - a)
        pts[-1] = b  # exactly, so waypoints (and the goal) are hit without rounding error
        out.append(pts)
    return np.concatenate(out)


def time_parameterize(path: np.ndarray, step_length: float) -> np.ndarray:
    """Subdivide a joint path so that every step moves each robot at most ``step_length`` per axis.

    ``step_length`` is ``vmax * dt``. Both robots stay synchronized: each segment is split into
    ``ceil(max |delta| / step_length)`` equal steps, so the robot with less to do moves slower. The
    result starts and ends at the path's ends, lies on the path, and is therefore valid wherever
    the path is. Returns ``(K, 4)``.
    """
    if not (step_length > 0 and math.isfinite(step_length)):
        raise ConfigError("step_length", f"must be a positive number of metres, got {step_length!r}")
    return subdivide(path, step_length, norm="max")
