"""Pictures of a learned reward: a heat map over the map next to the expert's true cost."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from narrowpass.experts.cost import ExpertCost
from narrowpass.irl.features import FEATURE_NAMES, FEATURE_RANGES, robot_features
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import SimConfig

if TYPE_CHECKING:
    import torch
    from matplotlib.figure import Figure

    from narrowpass.irl.networks import AdditiveReward


def reward_maps(net: torch.nn.Module, grid: OccupancyGrid, config: SimConfig, goal: np.ndarray, other: np.ndarray,
                cost: ExpertCost, safety_radius: float = 0.6, stride: int = 1) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Robot 0's learned step reward ``g(f)`` (standing still) and its true state cost at every cell centre.

    The other robot stands at ``other``; positions where robot 0 does not fit are NaN. Returns
    ``(learned (H, W), true_cost (H, W), extent)``.
    """
    import torch

    model = CollisionModel(grid, config.robot_size, config.margin)
    rows = np.arange(0, grid.height, stride)
    cols = np.arange(0, grid.width, stride)
    rc = np.stack(np.meshgrid(rows, cols, indexing="ij"), axis=-1).reshape(-1, 2)
    xy = grid.cell_to_world(rc)
    q = np.concatenate([xy, np.broadcast_to(other, xy.shape)], axis=1)
    ok = model.state_valid(q)
    pos = np.stack([q[:, :2], q[:, 2:]], axis=1)[:, None].repeat(2, axis=1)  # (N, 2 states, 2, 2): standing still
    goals = np.broadcast_to(np.stack([goal, other]), (len(q), 2, 2))
    f = robot_features(model, pos, goals, config.step_length, config.goal_tolerance, safety_radius)[:, 1, 0]
    with torch.no_grad():
        g = net(torch.as_tensor(f)).numpy().astype(np.float64)
    c = cost.per_robot_state_costs(model, q)[:, 0]
    shape = (len(rows), len(cols))
    g[~ok], c[~ok] = np.nan, np.nan
    return g.reshape(shape), c.reshape(shape), grid.extent


def plot_reward(net: torch.nn.Module, grid: OccupancyGrid, config: SimConfig, goal: np.ndarray, other: np.ndarray,
                cost: ExpertCost, title: str = "learned reward", safety_radius: float = 0.6) -> Figure:
    """A figure: learned per-robot reward (left) and minus the true state cost (right)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    g, c, extent = reward_maps(net, grid, config, goal, other, cost, safety_radius)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), dpi=100)
    for ax, img, name in ((axes[0], g, title), (axes[1], -c, "minus the true state cost -c*")):
        im = ax.imshow(img, origin="lower", extent=extent, cmap="viridis", interpolation="nearest")
        ax.contour(grid.occupied.astype(float), levels=[0.5], colors="k", linewidths=0.8, extent=extent, origin="lower")
        ax.plot(*goal, marker="*", color="red", markersize=14, label="robot 0's goal")
        ax.plot(*other, marker="s", color="orange", markersize=9, label="robot 1 (fixed)")
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, shrink=0.8)
    axes[0].legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig


def plot_additive_terms(net: AdditiveReward, cost: ExpertCost, config: SimConfig, beta: float, title: str = "",
                        safety_radius: float = 0.6) -> Figure:
    """The learned terms ``h_k(f_k)`` of an additive reward (:class:`~narrowpass.irl.networks.AdditiveReward`)
    next to the true reward's terms ``-beta c*`` (per robot and step; 0 where ``c*`` has none).

    Each term is drawn relative to its value at a reference point (where the true term is 0), as
    the model identifies a constant offset only in total.
    """
    import matplotlib.pyplot as plt
    import torch

    true_terms = {
        "speed": lambda x: -beta * config.step_length * x,
        "clearance": lambda x: -beta * cost.w_clearance * np.maximum(0.0, cost.clearance_margin - x) ** 2,
        # the proximity penalty is shared: half of w (r_p - d)^2 per robot, with f = (r_s - d)^2 / r_s^2
        "proximity_potential": lambda x: -beta * 0.5 * cost.w_proximity
        * np.maximum(0.0, cost.proximity_radius - safety_radius * (1 - np.sqrt(x))) ** 2,
    }
    reference = {"speed": 0.0, "clearance": 1.0, "proximity_potential": 0.0}
    fig, axes = plt.subplots(2, 4, figsize=(13, 5.5))
    for k, (name, (lo, hi)) in enumerate(zip(FEATURE_NAMES, FEATURE_RANGES)):
        ax = axes.flat[k]
        x = np.linspace(lo, hi, 200)
        ref = reference.get(name, 0.5 * (lo + hi))
        feats = np.zeros((len(x) + 1, len(FEATURE_NAMES)), dtype=np.float32)
        feats[:-1, k], feats[-1, k] = x, ref
        with torch.no_grad():
            h = net.terms(torch.as_tensor(feats))[:, k].numpy()
        ax.plot(x, h[:-1] - h[-1], label="learned h_k")
        truth = true_terms.get(name, lambda x: np.zeros_like(x))
        ax.plot(x, truth(x) - truth(np.array(ref)), "--", label="true -beta c*")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=7)
    axes.flat[-1].axis("off")
    fig.suptitle(title or "additive reward: learned terms vs the true cost's terms (per robot and step)")
    fig.tight_layout()
    return fig
