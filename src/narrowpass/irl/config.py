"""The settings of MaxEnt deep IRL (:class:`IRLConfig`, recorded in every reward checkpoint) and
the short names of its estimators for tables (:func:`estimator_label`). The estimators, proposals
and base measures they choose among are described in :mod:`narrowpass.irl.maxent`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from narrowpass.errors import ConfigError, check_choice, check_number


@dataclass(frozen=True)
class IRLConfig:
    """Settings of MaxEnt deep IRL (recorded in every checkpoint)."""

    horizon: int = 300  # steps of dt; demonstrations longer than this are rejected
    samples_per_problem: int = 64
    paths_per_problem: int = 8  # planner paths the proposal tracks
    sigma: float = 0.3  # proposal noise (pre-squash)
    hidden: int = 32
    architecture: Literal["mlp", "additive"] = "mlp"  # of g_theta, see reward_network
    # Additive reward only: remove the linear trend of its goal_progress term, the shaping direction
    # that goal-reaching samples cannot identify (see networks.AdditiveReward).
    pin_shaping: bool = False
    lr: float = 3e-3
    weight_decay: float = 1e-4
    iterations: int = 300
    estimator: Literal["importance", "unweighted", "choice"] = "importance"
    # Where the samples come from: noisy path trackers with an exact density ("trackers"), or fresh
    # draws of the expert's own candidate planner paths ("planner"; log q = 0 relative to that base
    # measure, see the module docstring).
    proposal: Literal["trackers", "planner"] = "trackers"
    seed: int = 0
    safety_radius: float = 0.6
    checkpoint_every: int = 50
    # estimator="choice": the expert's number of candidates K, and how many random choice sets of
    # K - 1 planner samples estimate the expectation over the unseen other candidates.
    choice_candidates: int = 8
    choice_sets: int = 64
    # Noisy executions of each demonstrated path (the proposal's tracker noise) that stand in for
    # the recorded, noise-free demonstration in the loss; 0 = use the recorded demonstration.
    demo_rollouts: int = 0
    # proposal="planner": resample the planner draws towards short paths, p ∝ exp(-tilt * length in m)
    # (a biased proposal with an exact density; see the module docstring). 0 = the draws as they are.
    proposal_tilt: float = 0.0

    def __post_init__(self) -> None:
        for name in ("horizon", "samples_per_problem", "paths_per_problem", "hidden", "iterations", "checkpoint_every",
                     "choice_candidates", "choice_sets"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        check_number("demo_rollouts", self.demo_rollouts, nonnegative=True, integer=True)
        for name in ("sigma", "lr", "safety_radius"):
            check_number(name, getattr(self, name), positive=True)
        for name in ("weight_decay", "proposal_tilt"):
            check_number(name, getattr(self, name), nonnegative=True)
        check_choice("architecture", self.architecture, ("mlp", "additive"))
        check_choice("estimator", self.estimator, ("importance", "unweighted", "choice"))
        check_choice("proposal", self.proposal, ("trackers", "planner"))
        if not isinstance(self.pin_shaping, bool):
            raise ConfigError("pin_shaping", f"must be True or False, got {self.pin_shaping!r}")
        if self.pin_shaping and self.architecture != "additive":
            raise ConfigError("pin_shaping", "pinning the shaping direction needs architecture='additive'")
        if self.proposal_tilt and self.proposal != "planner":
            raise ConfigError("proposal_tilt", "tilting resamples planner draws: it needs proposal='planner'")
        if self.proposal_tilt and self.estimator == "choice":
            raise ConfigError("proposal_tilt", "the choice estimator needs untilted planner draws (its choice sets "
                                               "stand for the expert's other candidates)")
        if self.proposal == "planner" and self.demo_rollouts:
            raise ConfigError("demo_rollouts", "noisy demonstration rollouts need proposal='trackers'")
        if self.estimator == "choice":
            if self.proposal != "planner":
                raise ConfigError("estimator", "the choice estimator needs proposal='planner' (its samples stand for "
                                               "the expert's other candidates)")
            if not 2 <= self.choice_candidates <= self.samples_per_problem + 1:
                raise ConfigError("choice_candidates", f"must be in [2, samples_per_problem + 1 = "
                                                       f"{self.samples_per_problem + 1}], got {self.choice_candidates}")


def estimator_label(config: IRLConfig) -> str:
    """A short name of the estimator and its samples, for tables: ``importance``, ``unweighted``,
    ``planner base measure`` or ``choice among K``; ``, additive`` for the additive network and
    ``, pinned`` when its shaping direction is pinned."""
    if config.proposal == "trackers":
        label = config.estimator
    else:
        label = {"choice": f"choice among {config.choice_candidates}", "importance": "planner base measure",
                 "unweighted": "unweighted, planner samples"}[config.estimator]
        if config.proposal_tilt:
            label += f", tilted {config.proposal_tilt:g}/m"
    return label + (", additive" if config.architecture == "additive" else "") + (", pinned" if config.pin_shaping else "")
