"""The RL-IRL loop's settings (:class:`LoopConfig`, :mod:`narrowpass.pipelines.rl_irl_loop`),
importable without torch; each field declared with :func:`~narrowpass.core.options.option` is an
option of ``narrowpass rl-irl``, the learner's nested config's among them."""

from __future__ import annotations

from dataclasses import dataclass

from narrowpass.core.errors import ConfigError, check_number, check_seed
from narrowpass.core.options import nested, non_negative_int, option, parse_seed, positive_int
from narrowpass.pipelines.evaluate import EvaluationConfig
from narrowpass.pipelines.map_suite import MapSuiteConfig, parse_seed_range
from narrowpass.rl.config import FastPPOConfig
from narrowpass.world.map_families import MAP_FAMILIES, map_family

EVAL_TIME = 2.0
"""Seconds per query of a round's policy on ``eval_families`` (the design's reporting protocol's budget)."""


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings (module docstring) and its learner's (``ppo``).

    ``ppo`` holds the loop's start: ``reward_checkpoint`` the starting reward (from ``narrowpass irl
    --estimator choice`` with ``--holdout`` > 0), ``init_policy`` the starting policy (``""``: the
    first round's PPO starts from a random initialization) and ``demos`` the dataset the reward was
    trained on; ``goal_bonus="auto"`` calibrates each round's arrival bonus on ``demos`` (across maps
    without them: on every dataset of ``reward_demos``) for that round's reward. Each round's PPO is
    ``ppo`` with that round's reward, start, ``ppo_timesteps`` and seed
    (:func:`~narrowpass.pipelines.rl_irl_loop.round_learner`): ``ppo.total_timesteps`` and ``ppo.seed``
    are not read."""

    rounds: int = option(3, "rounds of PPO, rollouts, the expert's choices and the reward's refit", parse=positive_int)
    policy_samples: int = option(4, "rollouts per problem and round offered to the expert with planner draws",
                                 parse=positive_int)
    irl_updates: int = option(300, "reward updates per round", parse=positive_int)
    trust_region: float = option(1.0, "weight of |theta - theta_prev|^2 in the reward updates (0: none)")
    # the loop's own: the budget of each round (the learner's total_timesteps is not read: set to it every round)
    ppo_timesteps: int = option(500_000, "agent steps per round", parse=positive_int)
    eval_queries: int = option(100, "held-out queries per scenario for each round's policy figures", parse=positive_int)
    eval_first_seed: int = option(300_000, "seed of the first held-out query", parse=parse_seed)
    select_queries: int = option(
        0, "validation queries per scenario on which a round's new policy must solve no fewer than the previous one "
           "(both scenarios pooled) to replace it (0: always replace)", parse=non_negative_int)
    select_first_seed: int = option(10_000, "seed of the first validation query of --select-queries", parse=parse_seed)
    # the loop's own, not the learner's: it draws the rollouts and the expert's choices, and gives each round's PPO
    # its own seed (seed * 1000 + round), so the rounds' PPO runs differ
    seed: int = option(0, "seed of the rollouts, the expert's choices and each round's PPO", parse=parse_seed)
    reward_demos: tuple[str, ...] = option(
        (), "the datasets (files or collection folders) the starting reward was fitted on, in the order narrowpass irl "
            "--demos named them: the loop across their maps (none: --demos, one map)", metavar="PATH")
    heldout_demos: tuple[str, ...] = option(
        (), "datasets on maps the reward was not fitted on: every problem of them gives the held-out figures (none: the "
            "reward's held-out split)", metavar="PATH")
    eval_families: tuple[str, ...] = option(
        (), "each round's policy alone, and the expert, on generated maps of these families (none: the reference map's "
            "--eval-queries queries per scenario)", metavar="FAMILY")
    eval_map_seeds: range | None = option(None, "with --eval-families: the map seeds A:B of each family",
                                          parse=parse_seed_range, metavar="A:B")
    eval_queries_per_map: int = option(2, "with --eval-families: crossings per map, swap and follow alternating",
                                       parse=positive_int)
    ppo: FastPPOConfig = nested(FastPPOConfig, "the learner, on reward='learned', and the loop's start (class docstring)")

    def __post_init__(self) -> None:
        if not isinstance(self.ppo, FastPPOConfig):
            raise ConfigError("ppo", f"must be a FastPPOConfig, got {self.ppo!r}")
        if self.ppo.reward != "learned":
            raise ConfigError("reward", f"the loop trains PPO on the reward it learns: reward='learned' (its "
                                        f"reward_checkpoint the starting reward), got {self.ppo.reward!r}")
        if not self.ppo.demos and not self.reward_demos:
            raise ConfigError("demos", "the loop needs the dataset its starting reward was trained on (--demos, or "
                                       "--reward-demos across maps)")
        if self.heldout_demos and not self.reward_demos:
            raise ConfigError("heldout_demos", "held-out maps are for the loop across maps (--reward-demos)")
        if self.select_queries and self.reward_demos:
            raise ConfigError("select_queries", "the policy selection compares reference-map queries; across maps "
                                                "(--reward-demos) judge each round's policy on --eval-families")
        for family in self.eval_families:
            map_family(family, field="eval_families")
        if len(set(self.eval_families)) != len(self.eval_families):
            raise ConfigError("eval_families", f"names a family twice: {list(self.eval_families)}")
        if self.eval_families and self.eval_map_seeds is None:
            raise ConfigError("eval_map_seeds", "--eval-families needs the seeds of their maps, A:B (the maps A..B-1)")
        if self.eval_map_seeds is not None and not self.eval_families:
            raise ConfigError("eval_map_seeds", f"is for --eval-families (of {', '.join(MAP_FAMILIES)})")
        for name in ("rounds", "policy_samples", "irl_updates", "ppo_timesteps", "eval_queries", "eval_queries_per_map"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        check_number("select_queries", self.select_queries, nonnegative=True, integer=True)
        for name in ("eval_first_seed", "select_first_seed", "seed"):
            check_seed(name, getattr(self, name))
        if self.eval_families:
            try:  # a bad seed range, refused in the evaluation's words under the loop's own field
                self.eval_suite(self.eval_families[0])
            except ConfigError as exc:
                field = {"map_seeds": "eval_map_seeds", "first_seed": "eval_first_seed"}.get(exc.field, exc.field)
                raise ConfigError(field, str(exc).partition(": ")[2]) from None
        check_number("trust_region", self.trust_region, nonnegative=True)
        if (self.select_queries and self.select_first_seed < self.eval_first_seed + self.eval_queries
                and self.eval_first_seed < self.select_first_seed + self.select_queries):
            raise ConfigError("select_first_seed", "the validation queries of the policy selection overlap the held-out "
                                                   "queries (eval_first_seed, eval_queries)")

    def eval_suite(self, family: str) -> MapSuiteConfig:
        """The generated maps of ``family`` on which each round's policy is judged (``eval_families``), as
        ``narrowpass evaluate --map generated:FAMILY`` draws them, in :data:`EVAL_TIME` seconds a query."""
        return MapSuiteConfig(maps=f"generated:{family}", map_seeds=self.eval_map_seeds,
                              queries_per_map=self.eval_queries_per_map,
                              evaluation=EvaluationConfig(methods="policy", first_seed=self.eval_first_seed,
                                                          time_budget=EVAL_TIME))

    @property
    def across_maps(self) -> bool:
        """Whether the loop runs across the maps of ``reward_demos`` (the class docstring's "Across maps")."""
        return bool(self.reward_demos)

    @property
    def calibrates_goal_bonus(self) -> bool:
        """Whether each round's arrival bonus is calibrated (``ppo.goal_bonus == "auto"``)."""
        return self.ppo.goal_bonus == "auto"
