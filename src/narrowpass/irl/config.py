"""The settings of MaxEnt deep IRL (:class:`IRLConfig`, recorded in every reward checkpoint) and
the short names of its estimators for tables (:func:`estimator_label`). The estimators, proposals
and base measures they choose among are described in :mod:`narrowpass.irl.maxent`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from narrowpass.core.errors import ConfigError, check_choice, check_number
from narrowpass.core.options import option


@dataclass(frozen=True)
class IRLConfig:
    """Settings of MaxEnt deep IRL (recorded in every checkpoint); each field is an option of
    ``narrowpass irl`` (:mod:`narrowpass.core.options`)."""

    horizon: int = option(300, "fixed horizon in steps of dt; demonstrations longer than this are rejected")
    samples_per_problem: int = option(64, "proposal samples per problem", flag="--samples")
    paths_per_problem: int = option(8, "planner paths per problem that the tracker proposal follows", flag="--paths")
    sigma: float = option(0.3, "the tracker proposal's noise (before the squash)")
    hidden: int = option(32, "hidden units of the reward network")
    architecture: Literal["mlp", "additive"] = option(
        "mlp", "reward network g: one MLP over all features, or one small MLP per feature, summed")
    pin_shaping: bool = option(
        False, "additive reward: remove the linear trend of its goal-progress term, the shaping direction that "
               "goal-reaching samples cannot identify (see networks.AdditiveReward)")
    lr: float = option(3e-3, "Adam learning rate")
    weight_decay: float = option(1e-4, "Adam weight decay")
    iterations: int = option(300, "gradient updates")
    estimator: Literal["importance", "unweighted", "choice"] = option(
        "importance", "importance-sampled partition function, the seed's unweighted softmax, or the expert's "
                      "Boltzmann choice among K planner candidates (needs --proposal planner)")
    proposal: Literal["trackers", "planner"] = option(
        "trackers", "samples: noisy path trackers with exact densities, or fresh draws of the expert's planner "
                    "(MaxEnt relative to the planner's distribution; see narrowpass.irl.maxent)")
    seed: int = option(0, "seed of the samples and the network")
    safety_radius: float = option(0.6, "metres within which the clearance features count")
    checkpoint_every: int = option(50, "updates between checkpoints")
    choice_candidates: int = option(
        8, "--estimator choice: the expert's number of candidates K", metavar="K")
    choice_sets: int = option(64, "--estimator choice: random choice sets of K - 1 planner samples that estimate "
                                  "the expectation over the unseen other candidates")
    demo_rollouts: int = option(0, "noisy tracker executions of each demonstrated path that stand in for it in the "
                                   "loss (0: the recorded demonstration)")
    proposal_tilt: float = option(0.0, "--proposal planner: resample the draws towards short paths, p ~ exp(-tilt * "
                                       "length in m), a biased proposal with an exact density (0: as drawn)")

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
