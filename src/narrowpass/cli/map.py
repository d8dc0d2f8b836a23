"""``narrowpass map``: what a map is (size, occupancy, fingerprint, what its lattices will take), and
optionally a picture of it."""

from __future__ import annotations

import argparse

from narrowpass.cli.common import add_map_options, map_kwargs
from narrowpass.core.errors import available_memory, format_bytes
from narrowpass.envs.render import FIGURE_SUFFIXES, plot_scene, save_figure
from narrowpass.world.problems import check_map, resolve_map
from narrowpass.world.sim import SimConfig

DESCRIPTION = "Load a map (built-in or file), print what it is, and optionally plot it."
CONFIGS = ()
OUTPUTS = {"plot": FIGURE_SUFFIXES}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_map_options(p, positional=True)
    p.add_argument("--plot", default=None, help="write a PNG of the map here")


def run(args: argparse.Namespace) -> int:
    grid, _ = resolve_map(args.map, **map_kwargs(args))
    robot_size = SimConfig().robot_size
    needs = check_map(grid, robot_size)  # robots that fit nowhere, lattices larger than the memory: refused first
    w, h = grid.size_m
    print(f"map          {grid.name}")
    print(f"cells        {grid.height} rows x {grid.width} cols at {grid.resolution:g} m/cell")
    print(f"size         {w:g} m x {h:g} m, origin {grid.origin}")
    print(f"occupied     {grid.occupied.mean():.1%}")
    print(f"fingerprint  {grid.fingerprint()}")
    available = available_memory()
    short = (f"; more than the {format_bytes(available)} available: swap, follow and the policy are refused here"
             if available is not None and needs["guidance"] > available else "")
    print(f"memory       reachability lattices {format_bytes(needs['reachability'])}, guidance fields "
          f"{format_bytes(needs['guidance'])} at most ({robot_size:g} m robots){short}")
    if args.plot:
        save_figure(plot_scene(grid, title=grid.name), args.plot)
        print(f"wrote        {args.plot}")
    return 0
