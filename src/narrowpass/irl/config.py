"""The settings of MaxEnt deep IRL (:class:`IRLConfig`, recorded in every reward checkpoint), the
split of a dataset's problems into training, validation and held-out ones (:class:`DataSplit`,
:func:`split_problems`), the validation table's (:class:`ValidationConfig`) and the short names of
the estimators for tables (:func:`estimator_label`). The estimators, proposals and base measures
they choose among are described in :mod:`narrowpass.irl.maxent`. Each field declared with
:func:`~narrowpass.core.options.option` is an option of ``narrowpass irl`` or ``irl-eval``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from narrowpass.core.errors import ConfigError, check_choice, check_number, check_seed
from narrowpass.core.options import option, parse_seed, positive_int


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
    seed: int = option(0, "seed of the split, the samples and the network", parse=parse_seed)
    safety_radius: float = option(0.6, "metres within which the clearance features count")
    checkpoint_every: int = option(50, "updates between checkpoints")
    choice_candidates: int = option(
        8, "--estimator choice: the expert's number of candidates K", metavar="K", parse=positive_int)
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
        check_seed("seed", self.seed)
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


@dataclass(frozen=True)
class DataSplit:
    """How ``narrowpass irl`` splits a dataset's problems (:func:`split_problems`): ``holdout`` of
    them held out for testing, ``validation`` of the others kept for early stopping."""

    demos: tuple[str, ...] = option(help="datasets written by 'narrowpass demos': files, or folders of them (a "
                                         "collection, e.g. one dataset per map), their problems pooled in that order")
    holdout: float = option(0.2, "fraction of problems held out for testing")
    validation: float = option(0.0, "fraction of the other problems kept for early stopping on their loss (0: none)")
    seed: int = option(0, "seed of the split, the samples and the network", parse=parse_seed)
    drop_unfit: bool = option(False, "leave out the problems that do not fit --horizon (their demonstration or the "
                                     "planner's draws for them take more steps), counted in the output and the "
                                     "checkpoint, instead of refusing them (e.g. the longest crossings of large maps)")

    def __post_init__(self) -> None:
        if not isinstance(self.drop_unfit, bool):
            raise ConfigError("drop_unfit", f"must be True or False, got {self.drop_unfit!r}")
        for name in ("holdout", "validation"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value < 1):
                raise ConfigError(name, f"must be in [0, 1), got {value!r}")
        check_seed("seed", self.seed)


@dataclass(frozen=True)
class ProblemSplit:
    """Sorted problem indices of a :class:`DataSplit` (recorded in the reward checkpoint's meta)."""

    train: list[int]
    validation: list[int]
    test: list[int]


def split_problems(n: int, split: DataSplit) -> ProblemSplit:
    """The split of ``n`` problems: a seeded permutation (``split.seed``) whose first
    ``round(holdout n)`` problems (at least one and leaving one, when ``holdout > 0`` and ``n > 1``)
    are held out, the next ``round(validation m)`` of the other ``m`` kept for validation, the rest
    trained on. A validation fraction that leaves no validation or no training problem is refused."""
    n_test = min(n - 1, max(1, int(round(split.holdout * n)))) if split.holdout > 0 and n > 1 else 0
    order = np.random.default_rng(split.seed).permutation(n)
    n_val = int(round(split.validation * (n - n_test)))
    if split.validation > 0 and not 1 <= n_val < n - n_test:
        raise ConfigError("validation", f"{split.validation} of {n - n_test} training problems leaves no validation "
                                        "or no training problem")
    return ProblemSplit(train=sorted(order[n_test + n_val:].tolist()), validation=sorted(order[n_test:n_test + n_val].tolist()),
                        test=sorted(order[:n_test].tolist()))


@dataclass(frozen=True)
class ValidationConfig:
    """``narrowpass irl-eval``: learned rewards judged against the expert's known cost on held-out
    problems (:mod:`narrowpass.irl.evaluate`)."""

    demos: tuple[str, ...] = option(help="the datasets the rewards were trained on (their held-out split is used), "
                                         "or with --all-problems fresh ones: files, or folders of them (a collection, "
                                         "e.g. one dataset per map; rows per map family)")
    rewards: tuple[str, ...] = option(help="reward checkpoints written by 'narrowpass irl'")
    all_problems: bool = option(False, "evaluate on every problem of --demos, a dataset none of the rewards was "
                                       "trained on")
    seed: int = option(0, "seed of the random network and the tests", parse=parse_seed)
    horizon: int = option(0, "steps every trajectory is padded to (0: the first reward's own horizon); crossings of "
                             "a larger map than the rewards were trained on may need more", metavar="STEPS")
    drop_unfit: bool = option(False, "leave out the problems that do not fit the horizon, counted in the output, "
                                     "instead of refusing them")

    def __post_init__(self) -> None:
        if not isinstance(self.drop_unfit, bool):
            raise ConfigError("drop_unfit", f"must be True or False, got {self.drop_unfit!r}")
        check_number("horizon", self.horizon, nonnegative=True, integer=True)
        if not self.rewards:
            raise ConfigError("rewards", "give at least one reward checkpoint")
        seen: set[Path] = set()
        for path in self.rewards:
            if Path(path).resolve() in seen:
                raise ConfigError("rewards", f"{path} is given twice")
            seen.add(Path(path).resolve())
        if not isinstance(self.all_problems, bool):
            raise ConfigError("all_problems", f"must be True or False, got {self.all_problems!r}")
        check_seed("seed", self.seed)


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
