"""Reinforcement learning over the two-robot simulator (docs/learning.md): an SB3 VecEnv with one slot
per robot, a shared squashed-Gaussian CNN policy, reward wrappers, behaviour cloning and PPO.

The pieces that put the policy to work for a layer below live here too and never the other way
round: the policy as a planner (:mod:`narrowpass.rl.policy_planner`, registered with the
planners by :func:`register_planners`) and as an IRL proposal (:mod:`narrowpass.rl.policy_proposal`)."""

from __future__ import annotations


def register_planners() -> None:
    """Register the learned policy as planner ``"policy"`` with :func:`narrowpass.planning.make_planner`
    (:class:`~narrowpass.rl.policy_planner.PolicyPlanner`; torch and Stable-Baselines3 are imported
    when it is first made, not here). Idempotent; run when any module of :mod:`narrowpass.rl` is imported,
    and called by the command line and :mod:`narrowpass.evaluate`."""
    from narrowpass.planning import register_planner

    register_planner("policy", "narrowpass.rl.policy_planner:PolicyPlanner")


register_planners()
