"""The policy planner's options in the commands that may run it (``plan``, ``evaluate``), and the
planners and extras of a command line's planner names."""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from narrowpass.cli.common import Extra
from narrowpass.core.errors import ConfigError, require
from narrowpass.core.options import build, given_options, option, positive_int, specs
from narrowpass.planning import make_planner, runs_policy


@dataclass(frozen=True)
class PolicyPlannerOptions:
    """The policy planner's options (:class:`~narrowpass.pipelines.policy_planner.PolicyPlanner`), in
    the commands that may run it; refused where none of the command's planners is ``policy``."""

    checkpoint: str | None = option(None, "policy planner: its checkpoint (none: the shipped one)", flag="--policy")
    mask: bool = option(True, "policy planner: run the policy without its valid-action mask: its moves may then be "
                              "refused", flag="--no-mask", invert=True)
    max_steps: int | None = option(None, "policy planner: its step limit (none: 400 steps on the reference map, 100 + "
                                         "4 x the longer shortest path in steps elsewhere); a search planner's plan "
                                         "has no limit", flag="--policy-steps", metavar="N", parse=positive_int)
    runtime: str = option("numpy", "policy planner: what runs its network: numpy, or onnx (ONNX Runtime, the onnx "
                                   "extra; the same logits within 1e-5)", flag="--policy-runtime",
                          choices=("numpy", "onnx"))  # narrowpass.rl.config.POLICY_RUNTIMES (tested), which needs torch


def make_planners(args: argparse.Namespace, names: Sequence[str], field: str, owner: str,
                  scaled_limit: bool = False) -> list:
    """The planners ``names``, the :class:`PolicyPlannerOptions` going to the policy planner; given
    without it, they are refused as ``field``'s error (``owner`` says what takes them).
    ``scaled_limit``: the policy's step limit scales with the problem (maps other than the reference)."""
    return [make_planner(name, **params) for name, params in planner_specs(args, names, field, owner, scaled_limit)]


def planner_specs(args: argparse.Namespace, names: Sequence[str], field: str, owner: str,
                  scaled_limit: bool = False) -> list[tuple[str, dict[str, Any]]]:
    """:func:`make_planners`' planners as ``(name, params)`` for :func:`~narrowpass.planning.make_planner`,
    plain data that worker processes make their planners from (the options are checked here, the
    policy's checkpoint is not loaded)."""
    options = build(PolicyPlannerOptions, args)
    if not any(runs_policy(name) for name in names):
        if given_options(args) & {spec.dest for spec in specs(PolicyPlannerOptions)}:
            raise ConfigError(field, f"--policy, --policy-steps, --policy-runtime and --no-mask are options of {owner}")
        return [(name, {}) for name in names]
    import torch

    # One intra-op thread: a rollout's batch of two observations gains nothing from more, and on a
    # busy machine the extra threads made each rollout ~6 x slower (measured on 2 cores).
    torch.set_num_threads(1)
    params: dict[str, Any] = {"checkpoint": options.checkpoint}
    if not options.mask:
        params["mask"] = False
    if options.runtime != "numpy":
        require("--policy-runtime onnx", "onnx", "onnx", "onnxruntime")  # one line, before any work
        params["runtime"] = options.runtime
    if options.max_steps is not None:
        params["max_steps"] = options.max_steps
    elif scaled_limit:  # a limit given is the limit
        params["scaled_limit"] = True
    return [(name, params if runs_policy(name) else {}) for name in names]


def planner_extras(names: Iterable[str]) -> list[Extra]:
    """The extras that planners ``names`` need (the policy: torch; OMPL's: ompl)."""
    names = list(names)
    needs = []
    if any(runs_policy(name) for name in names):
        needs.append(("the policy planner (policy)", "rl", ("torch",)))
    if any(name.startswith("ompl-") for name in names):
        needs.append(("each OMPL planner (ompl-*)", "ompl", ("ompl",)))
    return needs


