"""Orchestration above the planners, IRL and RL: the evaluation protocol
(:mod:`~narrowpass.pipelines.evaluate`), the RL-IRL loop (:mod:`~narrowpass.pipelines.rl_irl_loop`),
the learned policy as a planner (:mod:`~narrowpass.pipelines.policy_planner`, registered with the
planners through the ``narrowpass.planners`` entry point) and as an IRL proposal
(:mod:`~narrowpass.pipelines.policy_proposal`)."""
