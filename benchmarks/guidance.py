"""What each robot's own guidance costs (issue: generalization): on the largest map of the
scaling study (30 x 21 m, three walls, ``benchmarks/generalization.py --scaling``), the guidance
lattice's construction (once per map), one goal field (one search per attachment, and the one
multi-source search that the guidance uses), ``guide`` for two robots (every policy step), and the
single-lane cells of the crossing scenarios (once per map). Medians of repeated calls, in ms.

``--slots``: the lookups of one training step across maps instead (issue 30): 64 robot slots in 32
worlds, world ``w`` on its own map (the reference map and ``generate_map(1 ... 31)``), each robot with
its own goal; the geodesic distance and the guidance of every slot per step, by each world's own
``GeodesicDistance`` calls (two per world) and by one
:class:`~narrowpass.world.geodesic.SlotGeodesics` (two calls in all). Median us per step.

Usage::

    .venv/bin/python benchmarks/guidance.py [--repeats 20] [--slots [--worlds 32]]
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


def slot_lookups(worlds: int, repeats: int, steps: int = 50) -> None:
    """Print the median us per step of both robots' distance and guidance in ``worlds`` worlds on
    ``worlds`` maps: per world, and in one :class:`SlotGeodesics` (checked equal first)."""
    from narrowpass.maps.builtin import narrow_passage
    from narrowpass.world.generated_maps import generate_map
    from narrowpass.world.geodesic import SlotGeodesics, guidance_distance
    from narrowpass.world.geometry import CollisionModel
    from narrowpass.world.sim import SimConfig

    config = SimConfig()
    grids = [narrow_passage()] + [generate_map(seed).grid for seed in range(1, worlds)]
    geos = [guidance_distance(CollisionModel(g, config.robot_size, config.margin)) for g in grids]
    rng = np.random.default_rng(0)

    def free_points(geo, shape: tuple[int, ...]) -> np.ndarray:
        lat = geo.lattice
        return lat.positions[rng.choice(np.flatnonzero(lat.free), shape)] + rng.uniform(-0.05, 0.05, (*shape, 2))

    goals = np.stack([free_points(g, (2,)) for g in geos])  # (W, 2 robots, 2)
    positions = np.stack([free_points(g, (steps, 2)) for g in geos], axis=1)  # (steps, W, 2, 2)
    slots = SlotGeodesics(2 * worlds)
    slots.set_slots(np.arange(2 * worlds), [g for g in geos for _ in range(2)], goals.reshape(-1, 2))

    def per_world(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = [g(p[w], goals[w]) for w, g in enumerate(geos)]
        return np.concatenate(d), np.concatenate([g.guide(p[w], goals[w]) for w, g in enumerate(geos)])

    def batched(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        flat = p.reshape(-1, 2)
        return slots.distance(flat), slots.guide(flat)

    for p in positions:  # the same numbers, inf included
        assert all(np.array_equal(a, b) for a, b in zip(per_world(p), batched(p), strict=True))
    print(f"{2 * worlds} slots on {worlds} maps ({sum(g.lattice.num_nodes for g in geos)} lattice nodes), "
          f"distance + guide of every slot, median of {repeats} x {steps} steps:")
    for name, fn in (("per world (GeodesicDistance call + guide)", per_world), ("SlotGeodesics", batched)):
        us = 1e3 * median_ms(lambda fn=fn: [fn(p) for p in positions], repeats) / steps
        print(f"  {name:54s} {us:9.1f} us per step")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--slots", action="store_true", help="the lookups of a training step across maps instead")
    ap.add_argument("--worlds", type=int, default=32, help="--slots: worlds, each on its own map, two robots each")
    args = ap.parse_args()
    if args.slots:
        slot_lookups(args.worlds, args.repeats)
        return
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
