"""The expert whose cost is known: the cost ``c*`` (:mod:`~narrowpass.experts.cost`), the expert that
picks among planner candidates by it (:mod:`~narrowpass.experts.expert`), and the conversion of a
joint path into the simulator's steps (:mod:`~narrowpass.experts.convert`)."""
