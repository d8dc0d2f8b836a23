"""The RL-IRL loop's settings (:class:`LoopConfig`, :mod:`narrowpass.pipelines.rl_irl_loop`),
importable without torch; each field declared with :func:`~narrowpass.core.options.option` is an
option of ``narrowpass rl-irl``, the learner's nested config's among them."""

from __future__ import annotations

from dataclasses import dataclass

from narrowpass.core.errors import ConfigError, check_number, check_seed
from narrowpass.core.options import nested, non_negative_int, option, parse_seed, positive_int
from narrowpass.rl.config import FastPPOConfig


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings (module docstring) and its learner's (``ppo``).

    ``ppo`` holds the loop's start: ``reward_checkpoint`` the starting reward (from ``narrowpass irl
    --estimator choice`` with ``--holdout`` > 0), ``init_policy`` the starting policy (``""``: the
    first round's PPO starts from a random initialization) and ``demos`` the dataset the reward was
    trained on; ``goal_bonus="auto"`` calibrates each round's arrival bonus on ``demos`` for that
    round's reward. Each round's PPO is ``ppo`` with that round's reward, start, ``ppo_timesteps``
    and seed (:func:`~narrowpass.pipelines.rl_irl_loop.round_learner`): ``ppo.total_timesteps`` and
    ``ppo.seed`` are not read."""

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
    ppo: FastPPOConfig = nested(FastPPOConfig, "the learner, on reward='learned', and the loop's start (class docstring)")

    def __post_init__(self) -> None:
        if not isinstance(self.ppo, FastPPOConfig):
            raise ConfigError("ppo", f"must be a FastPPOConfig, got {self.ppo!r}")
        if self.ppo.reward != "learned":
            raise ConfigError("reward", f"the loop trains PPO on the reward it learns: reward='learned' (its "
                                        f"reward_checkpoint the starting reward), got {self.ppo.reward!r}")
        if not self.ppo.demos:
            raise ConfigError("demos", "the loop needs the dataset its starting reward was trained on")
        for name in ("rounds", "policy_samples", "irl_updates", "ppo_timesteps", "eval_queries"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        check_number("select_queries", self.select_queries, nonnegative=True, integer=True)
        for name in ("eval_first_seed", "select_first_seed", "seed"):
            check_seed(name, getattr(self, name))
        check_number("trust_region", self.trust_region, nonnegative=True)
        if (self.select_queries and self.select_first_seed < self.eval_first_seed + self.eval_queries
                and self.eval_first_seed < self.select_first_seed + self.select_queries):
            raise ConfigError("select_first_seed", "the validation queries of the policy selection overlap the held-out "
                                                   "queries (eval_first_seed, eval_queries)")

    @property
    def calibrates_goal_bonus(self) -> bool:
        """Whether each round's arrival bonus is calibrated (``ppo.goal_bonus == "auto"``)."""
        return self.ppo.goal_bonus == "auto"
