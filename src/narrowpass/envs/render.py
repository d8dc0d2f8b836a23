"""Pictures of the two-robot world: fast RGB frames, matplotlib figures, and GIF export."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.maps.grid import OccupancyGrid

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

ROBOT_COLORS = ((31, 119, 180), (255, 127, 14))
"""RGB colour of robot 0 and robot 1 (matplotlib's first two)."""
FREE_RGB = (255, 255, 255)
OCCUPIED_RGB = (64, 64, 64)
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")
"""File name endings :func:`save_figure` writes (matplotlib's formats that need no extra library)."""
GIF_SUFFIXES = (".gif",)


def frame_scale(grid: OccupancyGrid, target_width: int = 500) -> int:
    """Pixels per cell that make a frame about ``target_width`` pixels wide (at least 1)."""
    return max(1, int(round(target_width / grid.width)))


def render_rgb(grid: OccupancyGrid, positions: np.ndarray, goals: np.ndarray, robot_size: float,
               trails: Sequence[np.ndarray] | None = None, scale: int | None = None) -> np.ndarray:
    """An ``(H, W, 3) uint8`` picture of the map (row 0 at the top, as images go).

    Robots are filled squares of their true size, goals are square outlines of the same size,
    and ``trails`` (one ``(T, 2)`` array of centres per robot) are drawn as dots.
    """
    s = scale or frame_scale(grid)
    base = np.where(grid.occupied[::-1, :, None], np.uint8(OCCUPIED_RGB), np.uint8(FREE_RGB))
    img = np.repeat(np.repeat(base, s, axis=0), s, axis=1).copy()
    h_px = img.shape[0]
    px_per_m = s / grid.resolution
    x0, y0 = grid.origin

    def to_px(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.atleast_2d(xy)
        cols = (xy[:, 0] - x0) * px_per_m
        rows = h_px - (xy[:, 1] - y0) * px_per_m
        return rows, cols

    def square(center: np.ndarray, color: tuple[int, int, int], filled: bool) -> None:
        r, c = to_px(center)
        half = 0.5 * robot_size * px_per_m
        r0, r1 = int(np.clip(np.round(r[0] - half), 0, h_px)), int(np.clip(np.round(r[0] + half), 0, h_px))
        c0, c1 = int(np.clip(np.round(c[0] - half), 0, img.shape[1])), int(np.clip(np.round(c[0] + half), 0, img.shape[1]))
        if r1 <= r0 or c1 <= c0:
            return
        if filled:
            img[r0:r1, c0:c1] = color
        else:
            t = max(1, s // 2)
            img[r0:r0 + t, c0:c1] = color
            img[max(r1 - t, r0):r1, c0:c1] = color
            img[r0:r1, c0:c0 + t] = color
            img[r0:r1, max(c1 - t, c0):c1] = color

    positions = np.asarray(positions, dtype=np.float64).reshape(2, 2)
    goals = np.asarray(goals, dtype=np.float64).reshape(2, 2)
    for i in range(2):
        square(goals[i], ROBOT_COLORS[i], filled=False)
    if trails is not None:
        for i, trail in enumerate(trails):
            if len(trail) == 0:
                continue
            r, c = to_px(np.asarray(trail))
            r = np.clip(r.astype(int), 0, h_px - 1)
            c = np.clip(c.astype(int), 0, img.shape[1] - 1)
            img[r, c] = ROBOT_COLORS[i]
    for i in range(2):
        square(positions[i], ROBOT_COLORS[i], filled=True)
    return img


def plot_scene(grid: OccupancyGrid, positions: np.ndarray | None = None, goals: np.ndarray | None = None,
               robot_size: float = 0.4, trajectories: Sequence[np.ndarray] | None = None,
               goal_tolerance: float | None = None, title: str | None = None, ax: Axes | None = None) -> Figure:
    """A matplotlib figure of the map (metres on the axes) with robots, goals and trajectories.

    Returns the figure. ``trajectories`` is one ``(T, 2)`` array of centres per robot.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    if ax is None:
        w, h = grid.size_m
        fig, ax = plt.subplots(figsize=(min(12.0, 1.0 + 0.9 * w), min(9.0, 0.9 * h + 0.8)), dpi=100)
    else:
        fig = ax.figure
    ax.imshow(grid.occupied, origin="lower", extent=grid.extent, cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")
    colors = [tuple(c / 255 for c in rgb) for rgb in ROBOT_COLORS]
    half = robot_size / 2
    if trajectories is not None:
        for i, traj in enumerate(trajectories):
            traj = np.asarray(traj)
            if len(traj):
                ax.plot(traj[:, 0], traj[:, 1], "-", color=colors[i], lw=1.5, alpha=0.8, label=f"robot {i} path")
    if goals is not None:
        for i, g in enumerate(np.asarray(goals).reshape(2, 2)):
            ax.add_patch(Rectangle((g[0] - half, g[1] - half), robot_size, robot_size, fill=False, ls="--",
                                   lw=1.5, ec=colors[i]))
            if goal_tolerance:
                ax.add_patch(Circle(tuple(g), goal_tolerance, fill=False, lw=1, ec=colors[i]))
            ax.annotate(f"G{i}", tuple(g), ha="center", va="center", fontsize=8, color=colors[i])
    if positions is not None:
        for i, p in enumerate(np.asarray(positions).reshape(2, 2)):
            ax.add_patch(Rectangle((p[0] - half, p[1] - half), robot_size, robot_size, fc=colors[i], ec="k", lw=0.8,
                                   alpha=0.9, label=f"robot {i}"))
    ax.set_xlim(grid.extent[0], grid.extent[1])
    ax.set_ylim(grid.extent[2], grid.extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    if trajectories is not None or positions is not None:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Save a matplotlib figure atomically (format from the file suffix) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=dpi)
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write ``(H, W, 3) uint8`` frames as a looping GIF, atomically."""
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("save_gif needs at least one frame")
    path = Path(path)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path
