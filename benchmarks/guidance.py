"""What each robot's own guidance costs (issue: generalization): on the largest map of the
scaling study (30 x 21 m, three walls, ``benchmarks/generalization.py --scaling``), the guidance
lattice's construction (once per map), one goal field (one search per attachment, and the one
multi-source search that the guidance uses), ``guide`` for two robots (every policy step), and the
single-lane cells of the crossing scenarios (once per map). Medians of repeated calls, in ms.

Usage::

    .venv/bin/python benchmarks/guidance.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def median_ms(fn, repeats: int) -> float:
    fn()  # compile / warm caches
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    from narrowpass.world.generated_maps import MapGeneratorConfig, generate_map
    from narrowpass.world.geodesic import GUIDE_SLACK, GUIDE_STEP, GeodesicDistance
    from narrowpass.world.geometry import CollisionModel
    from narrowpass.world.scenarios import single_lane_cells

    cfg = MapGeneratorConfig(width=(30.0, 30.0), height=(21.0, 21.0), walls=(3, 3), passages_per_wall=(2, 3),
                             thickness=(1.0, 3.0))
    grid = generate_map(2_000_400, cfg).grid  # the scaling study's first 30 x 21 m map
    model = CollisionModel(grid, 0.4)

    def build() -> GeodesicDistance:
        return GeodesicDistance(model, GUIDE_STEP, clearance_slack=GUIDE_SLACK, exact=False)

    geo = build()
    lat = geo.lattice
    free = np.flatnonzero(lat.free)
    goal = lat.positions[free[len(free) // 3]]
    pos = lat.positions[free[[len(free) // 2, 2 * len(free) // 3]]]
    goals = np.stack([goal, lat.positions[free[len(free) // 5]]])
    rows = {
        f"guidance lattice, once per map ({lat.num_nodes} nodes)": lambda: build(),
        "one goal field, a search per attachment (exact)": lambda: lat.distances_to(goal, exact=True),
        "one goal field, one multi-source search (guidance)": lambda: lat.distances_to(goal, exact=False),
        "guide() for both robots, one policy step": lambda: geo.guide(pos, goals),
        "single-lane cells, once per map": lambda: single_lane_cells(grid.occupied, grid.resolution, 0.4),
    }
    print(f"{grid.name}: {grid.size_m[0]:g} x {grid.size_m[1]:g} m, {grid.shape[0]} x {grid.shape[1]} cells")
    for name, fn in rows.items():
        print(f"{name:56s} {median_ms(fn, args.repeats):9.3f} ms")


if __name__ == "__main__":
    main()
