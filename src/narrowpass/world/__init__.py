"""The robots' world above the maps: the exact collision model (:mod:`~narrowpass.world.geometry`),
reachability proofs (:mod:`~narrowpass.world.reachability`), valid-action masks
(:mod:`~narrowpass.world.actions`), the position lattice (:mod:`~narrowpass.world.lattice`) and its
geodesic fields (:mod:`~narrowpass.world.geodesic`), scenarios and seeded problems
(:mod:`~narrowpass.world.scenarios`, :mod:`~narrowpass.world.problems`, with the one map resolver
:func:`~narrowpass.world.problems.resolve_map`), procedural maps checked for the robot
(:mod:`~narrowpass.world.generated_maps`) and the two-robot simulator (:mod:`~narrowpass.world.sim`, its maps
stacked by :mod:`~narrowpass.world.atlas`).
Pure NumPy and Numba; no environment, planner or learner."""
