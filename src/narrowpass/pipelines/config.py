"""The RL-IRL loop's settings (:class:`LoopConfig`, :mod:`narrowpass.pipelines.rl_irl_loop`),
importable without torch; each field declared with :func:`~narrowpass.core.options.option` is an
option of ``narrowpass rl-irl``."""

from __future__ import annotations

from dataclasses import dataclass

from narrowpass.core.errors import ConfigError, check_number, check_seed
from narrowpass.core.options import non_negative_int, option, parse_seed, positive_int


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings (module docstring); the learner's are a :class:`~narrowpass.rl.config.FastPPOConfig`."""

    demos: str = option(help="the dataset the reward was trained on")
    init_reward: str = option(help="starting reward, from 'narrowpass irl --estimator choice' (with --holdout > 0)",
                              flag="--reward-checkpoint")
    init_policy: str = option("", "masked policy the first round's PPO starts from (none: a random initialization)")
    rounds: int = option(3, "rounds of PPO, rollouts, the expert's choices and the reward's refit", parse=positive_int)
    policy_samples: int = option(4, "rollouts per problem and round offered to the expert with planner draws",
                                 parse=positive_int)
    irl_updates: int = option(300, "reward updates per round", parse=positive_int)
    trust_region: float = option(1.0, "weight of |theta - theta_prev|^2 in the reward updates (0: none)")
    ppo_timesteps: int = option(500_000, "agent steps per round", parse=positive_int)
    calibrate_goal_bonus: bool = True  # each round's arrival bonus calibrated on the demos (--goal-bonus auto)
    eval_queries: int = option(100, "held-out queries per scenario for each round's policy figures", parse=positive_int)
    eval_first_seed: int = option(300_000, "seed of the first held-out query", parse=parse_seed)
    select_queries: int = option(
        0, "validation queries per scenario on which a round's new policy must solve no fewer than the previous one "
           "(both scenarios pooled) to replace it (0: always replace)", parse=non_negative_int)
    select_first_seed: int = option(10_000, "seed of the first validation query of --select-queries", parse=parse_seed)
    seed: int = option(0, "seed of the rollouts, the expert's choices and each round's PPO", parse=parse_seed)

    def __post_init__(self) -> None:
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
        if not isinstance(self.calibrate_goal_bonus, bool):
            raise ConfigError("calibrate_goal_bonus", f"must be True or False, got {self.calibrate_goal_bonus!r}")
        for name in ("demos", "init_reward"):
            if not getattr(self, name):
                raise ConfigError(name, "is required")
