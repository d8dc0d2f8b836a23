"""Occupancy grids, the built-in reference map, and loaders for real map formats."""

from narrowpass.maps.builtin import NarrowPassageSpec, narrow_passage
from narrowpass.maps.grid import OccupancyGrid
from narrowpass.maps.io import (
    load_image_map,
    load_map,
    load_movingai_map,
    load_npy_map,
    load_ros_map,
    save_npy_map,
    save_ros_map,
)

__all__ = [
    "NarrowPassageSpec",
    "OccupancyGrid",
    "narrow_passage",
    "load_image_map",
    "load_map",
    "load_movingai_map",
    "load_npy_map",
    "load_ros_map",
    "save_npy_map",
    "save_ros_map",
]
