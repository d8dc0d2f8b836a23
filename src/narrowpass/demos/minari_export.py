"""Export a demonstration dataset to Minari (Farama's offline-RL format), one episode per robot.

Minari has no multi-agent format, so each two-robot demonstration becomes two single-robot
episodes (robot 0's, then robot 1's). Per step:

* observation - by default the vector ``float32 (8,)``: own position, own goal, the other robot's
  position, the other's goal (metres); with ``images=True`` the robot's full observation
  ``Dict(image=uint8 (4, 100, 100), goal=float32 (3,))`` re-rendered from the positions
  (40 kB per step: large);
* action - the robot's velocity ``float32 (2,)``;
* reward - minus that robot's share of the expert's known step cost ``c*``;
* termination on the last step (both robots at their goals), never truncation.

Written with the ``hdf5`` backend and ``jpeg_encoding=False`` (JPEG is lossy and would corrupt
the binary image channels). ``MINARI_DATASETS_PATH`` chooses the folder, as in Minari.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from narrowpass.demos.dataset import DemoDataset
from narrowpass.envs.pettingzoo import robot_observation_space
from narrowpass.experts.expert import ExpertConfig
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.sim import TwoRobotSim


def export_minari(ds: DemoDataset, dataset_id: str, images: bool = False, author: str = "narrowpass") -> str:
    """Write ``ds`` as the Minari dataset ``dataset_id``; returns the id."""
    import minari
    from minari.data_collector import EpisodeBuffer

    cfg = ds.sim_config
    model = CollisionModel(ds.grid, cfg.robot_size, cfg.margin)
    cost = ExpertConfig.from_dict(ds.expert).cost
    diag = float(np.hypot(*ds.grid.size_m))
    xmin, xmax, ymin, ymax = ds.grid.extent
    lo = np.tile(np.array([xmin, ymin], dtype=np.float32), 4)
    hi = np.tile(np.array([xmax, ymax], dtype=np.float32), 4)
    obs_space = robot_observation_space(cfg, diag) if images else spaces.Box(lo, hi, dtype=np.float32)
    act_space = spaces.Box(-cfg.vmax, cfg.vmax, (2,), dtype=np.float32)
    buffers = []
    for e, ep in enumerate(ds.episodes):
        step_costs = cost.per_robot_step_costs(model, ep.positions.reshape(-1, 4))
        if images:
            sim = TwoRobotSim(ds.grid, cfg, num_envs=len(ep.positions))
            sim.positions[:] = ep.positions
            sim.goals[:] = ep.goals
            imgs, goal_vec = sim.observe()
        t = len(ep.actions)
        for i in range(2):
            o = 1 - i
            if images:
                obs = {"image": imgs[:, i], "goal": goal_vec[:, i]}
            else:
                g = np.broadcast_to(ep.goals, ep.positions.shape)
                obs = np.concatenate([ep.positions[:, i], g[:, i], ep.positions[:, o], g[:, o]], axis=1).astype(np.float32)
            term = np.zeros(t, dtype=bool)
            term[-1] = True
            buffers.append(EpisodeBuffer(
                id=2 * e + i, seed=int(ep.seed), observations=obs, actions=ep.actions[:, i].astype(np.float32),
                rewards=(-step_costs[:, i]).tolist(), terminations=term.tolist(), truncations=[False] * t,
            ))
    minari.create_dataset_from_buffers(
        dataset_id, buffers, observation_space=obs_space, action_space=act_space, algorithm_name=f"narrowpass expert "
        f"({ds.expert['mode']}, {ds.expert['planner']})", author=author, data_format="hdf5", jpeg_encoding=False,
        description=f"narrowpass demonstrations on {ds.grid.name} ({ds.scenario}); one episode per robot.",
    )
    return dataset_id
