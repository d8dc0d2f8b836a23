"""The settings of the learners, importable without torch: the policy's network
(:class:`MaskedPolicyConfig`), the maps it trains on (:class:`MapMix`), a discriminator's
(:class:`DiscriminatorConfig`), and the three learners that nest them: PPO (:class:`FastPPOConfig`,
:mod:`narrowpass.rl.fast_ppo`), behaviour cloning (:class:`BCConfig`, :mod:`narrowpass.rl.bc`) and
DAgger (:class:`DAggerConfig`, :mod:`narrowpass.rl.dagger`).

Each config's ``__post_init__`` is the one home of its rules, for the Python API and
``narrowpass train`` alike, whose options are generated from the fields declared with
:func:`~narrowpass.core.options.option` (:mod:`narrowpass.core.options`).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

import numpy as np

from narrowpass.core.errors import ConfigError, check_choice, check_number, check_seed
from narrowpass.core.options import nested, non_negative_int, option, parse_seed, positive_int
from narrowpass.world.actions import OTHER_ROBOT, ActionSet
from narrowpass.world.geodesic import GUIDANCE_FIELDS
from narrowpass.world.map_families import MAP_FAMILIES, map_family
from narrowpass.world.sim import NUM_CHANNELS, VIEW_PIXELS, check_view_pixels

ENCODERS = {"small": ((8, 4, 2), (16, 3, 2)), "nature": ((16, 8, 4), (32, 4, 2), (32, 3, 2))}
"""Convolutions ``(channels, kernel, stride)`` of each encoder (no padding, ReLU after each)."""
MAX_FRAMES = 16
"""The most views :attr:`MaskedPolicyConfig.frames` stacks (1.6 s of memory at 10 decisions a second)."""
POLICY_RUNTIMES = ("numpy", "onnx")
"""What runs a masked policy's network when it acts (:func:`narrowpass.rl.masked_policy.policy_forward`):
NumPy (the default) or ONNX Runtime (the ``onnx`` extra)."""

SWAPPED_REWARDS = ("true", "learned")
"""Rewards swapped in for the simulator's (:class:`~narrowpass.rl.reward.RewardSwapVecEnv`)."""
ADVERSARIAL_REWARDS = ("gail", "airl")
"""Rewards learned by a discriminator alongside the policy: they need a ``reward_hook``."""
REWARDS = ("hand", *SWAPPED_REWARDS, *ADVERSARIAL_REWARDS)
"""``FastPPOConfig.reward``'s choices: the simulator's hand reward, a swapped-in one, a discriminator's."""

DISCRIMINATOR_REWARDS = ("log_d", "logit")
"""The forms of the policy's reward from a discriminator (:mod:`narrowpass.rl.adversarial`)."""

SCENARIO_MIXES = {"swap": ("swap",), "follow": ("follow",), "both": ("swap", "follow"), "random": ("random",)}
"""Names of the training scenario mixes (``FastPPOConfig.scenario``) and the scenarios each episode draws from."""

REFERENCE = -1
"""The map id of the reference map in a :class:`MapMix` (generated maps are their seeds)."""

FAMILY_SEED_BITS = 40
"""A map of another family than ``walls`` has the id ``-2 - (k << 40 | seed)`` (``k``: the family's
place in :data:`~narrowpass.world.map_families.MAP_FAMILIES`), so that a ``walls`` map keeps its
seed as its id (the ids of runs before families existed) and no id collides."""


def family_map_id(family: str, seed: int) -> int:
    """The :class:`MapMix` id of ``family``'s map ``seed`` (:data:`FAMILY_SEED_BITS`)."""
    k = list(MAP_FAMILIES).index(map_family(family).name)
    if k == 0:
        return int(seed)
    if not 0 <= seed < 2 ** FAMILY_SEED_BITS:
        raise ConfigError("seeds", f"a {family} map seed in a mix must be below 2**{FAMILY_SEED_BITS}, got {seed}")
    return -2 - ((k << FAMILY_SEED_BITS) | int(seed))


def family_and_seed(map_id: int) -> tuple[str, int]:
    """``(family, seed)`` of a generated map's :class:`MapMix` id (the inverse of :func:`family_map_id`)."""
    if map_id >= 0:
        return next(iter(MAP_FAMILIES)), int(map_id)
    value = -2 - int(map_id)
    return list(MAP_FAMILIES)[value >> FAMILY_SEED_BITS], value & (2 ** FAMILY_SEED_BITS - 1)


def conv_output(pixels: int, encoder: str) -> int:
    """Pixels per side after the encoder's convolutions (< 1: the view is too small for it)."""
    for _, k, s in ENCODERS[encoder]:
        pixels = (pixels - k) // s + 1
        if pixels < 1:
            return 0
    return pixels


def _check_bool(name: str, value: object) -> None:
    if not isinstance(value, bool):
        raise ConfigError(name, f"must be True or False, got {value!r}")


@dataclass(frozen=True)
class MaskedPolicyConfig:
    """Shape of a :class:`~narrowpass.rl.masked_policy.MaskedPolicy`; stored in its checkpoint."""

    view_pixels: int = option(25, "pixels per side of each robot's view (area-averaged)", choices=VIEW_PIXELS)
    encoder: str = option("small", "the view encoder: small, or nature (the Nature DQN CNN, for 50 or 100 pixel "
                                   "views)", choices=tuple(ENCODERS))
    action_levels: int = 5
    features: int = 128
    hidden: int = 64
    mask_rule: str = option("any", "each robot's valid moves keep clear of any move of the other robot (any), only "
                                   "of it standing where it is (standing), or: the robot that has the way by the rule "
                                   "both read (convention_order) of it standing, the other of any move (convention; no "
                                   "move is refused, as under any) (narrowpass.world.actions)", choices=OTHER_ROBOT)
    guidance: bool = option(False, "each robot also observes the direction of its own shortest path to its goal "
                                   "(narrowpass.world.geodesic; an --init-policy without it is widened to read the "
                                   "guidance where it read the straight goal direction, masked_policy.with_guidance)")
    guidance_field: str = option("shrunk", "the field the guidance direction follows: the guidance lattice of a robot "
                                           "shrunk by 0.12 m, whose way may lead through a gap the real robot does not "
                                           "pass (shrunk), or the real robot's own snapped lattice (real) "
                                           "(narrowpass.world.geodesic.guidance_geodesic)", choices=GUIDANCE_FIELDS)
    parked_at_goal: bool = option(True, "a robot that reaches its goal is parked there for the rest of the episode "
                                        "(the simulator's absorbing goal); --no-parked-at-goal keeps it controlled, so "
                                        "that it can make way for the other robot, and the episode ends when both are at "
                                        "their goals at once (narrowpass.world.sim); the policy planner runs the policy "
                                        "as it was trained")
    frames: int = option(1, "memory: each robot's input is its own last K views stacked, newest first (4 K "
                            "channels; at an episode's start the older ones are copies of its first view, "
                            "narrowpass.rl.frame_stack; an --init-policy of one view is widened with zero weights "
                            "for the older ones, masked_policy.expand_frames)", metavar="K", parse=positive_int)

    def __post_init__(self) -> None:
        _check_bool("guidance", self.guidance)
        _check_bool("parked_at_goal", self.parked_at_goal)
        check_number("frames", self.frames, positive=True, integer=True)
        if self.frames > MAX_FRAMES:
            raise ConfigError("frames", f"at most {MAX_FRAMES} views are stacked, got {self.frames}")
        check_view_pixels(self.view_pixels)
        check_choice("mask_rule", self.mask_rule, OTHER_ROBOT)
        check_choice("guidance_field", self.guidance_field, GUIDANCE_FIELDS)
        check_choice("encoder", self.encoder, tuple(ENCODERS))
        ActionSet(self.action_levels)  # validates the levels
        for name in ("features", "hidden"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        if conv_output(self.view_pixels, self.encoder) < 1:
            usable = [p for p in VIEW_PIXELS if conv_output(p, self.encoder) >= 1]
            raise ConfigError("view_pixels", f"the {self.encoder!r} encoder does not fit {self.view_pixels} x "
                                             f"{self.view_pixels} views; use view_pixels in {usable}")

    @property
    def actions(self) -> ActionSet:
        return ActionSet(self.action_levels)

    @property
    def goal_size(self) -> int:
        """Length of the goal input: ``(ux, uy, d)``, with guidance also ``(gx, gy)``."""
        return 5 if self.guidance else 3

    @property
    def channels(self) -> int:
        """Channels of the image input: the 4 of one view (:data:`~narrowpass.world.sim.NUM_CHANNELS`)
        times ``frames``, the newest view's first."""
        return NUM_CHANNELS * self.frames


@dataclass(frozen=True)
class MapMix:
    """Which maps the worlds draw: generated seeds in ``[seeds[0], seeds[1])`` and the reference map
    (:mod:`narrowpass.rl.map_mix`)."""

    seeds: tuple[int, int] = option((0, 400), "--maps mix: generated maps from seeds FIRST..END-1", flag="--map-seeds",
                                    metavar=("FIRST", "END"), parse=non_negative_int)
    reference_fraction: float = option(0.25, "--maps mix: probability that a world's next map is the reference map")
    episodes_per_map: int = option(4, "--maps mix: episodes a world plays on a map before it draws the next",
                                   parse=positive_int)
    families: tuple[str, ...] = option(("walls",), "--maps mix: the generator families of the generated maps, each "
                                                   "as likely (narrowpass.world.map_families)", flag="--map-families",
                                       metavar="FAMILY")

    def __post_init__(self) -> None:
        if len(self.seeds) != 2 or not all(isinstance(s, int) and s >= 0 for s in self.seeds) or self.seeds[0] >= self.seeds[1]:
            raise ConfigError("seeds", f"must be a range (first, end) of map seeds with first < end, got {self.seeds!r}")
        for seed in self.seeds:
            check_seed("seeds", seed)
        check_number("reference_fraction", self.reference_fraction, nonnegative=True, at_most=1.0)
        check_number("episodes_per_map", self.episodes_per_map, positive=True, integer=True)
        if not self.families or len(set(self.families)) != len(self.families):
            raise ConfigError("families", f"must name one or more distinct map families, got {self.families!r}")
        for family in self.families:
            map_family(family, "families")
        if self.families != ("walls",) and self.seeds[1] > 2 ** FAMILY_SEED_BITS:
            raise ConfigError("seeds", f"with other families than walls, map seeds end at most at 2**{FAMILY_SEED_BITS}")

    def draw(self, rng: np.random.Generator) -> int:
        """A map id: :data:`REFERENCE` or a generator seed."""
        if rng.random() < self.reference_fraction:
            return REFERENCE
        if self.families == ("walls",):  # one family: the draws of runs before families existed
            return int(rng.integers(self.seeds[0], self.seeds[1]))
        family = self.families[int(rng.integers(len(self.families)))]
        return family_map_id(family, int(rng.integers(self.seeds[0], self.seeds[1])))


@dataclass(frozen=True)
class DiscriminatorConfig:
    """A discriminator's network, its training after each rollout and the policy's reward from it."""

    hidden: int = 32  # hidden width of the feature MLPs
    lr: float = 3e-4  # Adam's step
    epochs: int = 1  # passes over each rollout's policy steps
    minibatch_size: int = 512
    reward_form: str = option(
        "log_d", "--reward gail or airl: the policy's reward from the discriminator, log D (a cost) or the logit "
                 "log D - log(1 - D) (narrowpass.rl.gail, narrowpass.rl.airl)",
        flag="--disc-reward", aliases=("--gail-reward",), choices=DISCRIMINATOR_REWARDS)
    clip: float = 10.0  # bound on the reward's magnitude

    def __post_init__(self) -> None:
        for name in ("hidden", "epochs", "minibatch_size"):
            check_number(f"discriminator.{name}", getattr(self, name), positive=True, integer=True)
        for name in ("lr", "clip"):
            check_number(f"discriminator.{name}", getattr(self, name), positive=True)
        check_choice("discriminator.reward_form", self.reward_form, DISCRIMINATOR_REWARDS)


def parse_goal_bonus(text: str) -> float | str:
    """``--goal-bonus``: a non-negative number, or ``auto``."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number or 'auto', got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a non-negative number or 'auto', got {text!r}")
    return value


@dataclass(frozen=True)
class FastPPOConfig:
    """The learner's settings (:mod:`narrowpass.rl.fast_ppo`); the network's (``policy``), the maps'
    (``map_mix``) and the discriminator's (``discriminator``) are configs of their own, nested here."""

    reward: str = option("hand", "PPO reward: the simulator's hand reward, the expert's true cost c*, a learned IRL "
                                 "reward (--reward-checkpoint), or GAIL's (narrowpass.rl.gail) or AIRL's "
                                 "(narrowpass.rl.airl) discriminator, learned adversarially from --demos",
                         choices=REWARDS)
    reward_checkpoint: str = option("", "the IRL reward for --reward learned (from 'narrowpass irl')")
    goal_bonus: float | str = option(
        0.0, "reward on arrival added to a swapped-in reward (the true cost has no goal term); 'auto': 1.5 x the "
             "smallest bonus under which every demonstrated robot beats standing still (calibrated on --demos, or "
             "the learned reward's own demonstrations, by narrowpass.rl.fast_ppo.prepared_config)",
        parse=parse_goal_bonus)
    time_penalty: float = option(0.0, "subtract C from a swapped-in reward on every step of a robot not yet at its goal "
                                      "(not policy-invariant: it trades the reward for time)", metavar="C")
    normalize_reward: bool = option(False, "divide a swapped-in reward by the running std of the discounted return")
    scenario: str = option("both", "training problems (both = swap and follow mixed)", choices=tuple(SCENARIO_MIXES))
    policy: MaskedPolicyConfig = nested(MaskedPolicyConfig, "the network (view, encoder, actions, mask rule, guidance)")
    valid_actions_only: bool = option(True, "sample every action, not only the valid ones (the simulator refuses the "
                                            "invalid ones; for comparison)", flag="--all-actions", invert=True)
    total_timesteps: int = option(1_000_000, "PPO agent steps", flag="--timesteps", parse=positive_int)
    num_worlds: int = option(32, "two-robot worlds stepped together", flag="--worlds", parse=positive_int)
    n_steps: int = 64
    n_epochs: int = 4
    minibatch_size: int = 512
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    geodesic_shaping: float = option(1.0, "weight of the potential-based geodesic progress term (0 = off)",
                                     flag="--shaping", metavar="W")
    collision_penalty: float = option(0.05, "--reward hand: subtract P for each move the simulator refuses (a move "
                                            "into a wall or the other robot)", flag="--refused-penalty", metavar="P")
    team_time_penalty: float = option(0.0, "--reward hand: each robot, parked or not, also pays T for every step "
                                           "the other robot is still on its way (0 = off): a robot that parks in the "
                                           "other's way pays for the other's time (narrowpass.world.sim)",
                                      metavar="T")
    blocking_arrival_penalty: float = option(0.0, "--maps mix: charge P to a robot whose arrival at its goal, the other "
                                                  "robot still on its way, cuts every way of the other's to its goal "
                                                  "(narrowpass.rl.map_mix.MapMixVecEnv.blocking_arrivals)",
                                             metavar="P")
    straight_progress: float = option(
        1.0, "--reward hand: weight of its straight-line progress term (0 leaves progress to the geodesic shaping, "
             "for maps where the way to the goal leaves the straight line)", flag="--progress", metavar="W")
    init_policy: str = option("", "start PPO from this masked-policy checkpoint (e.g. --algo bc's; none: a random "
                                  "initialization); its network must be this run's, its mask rule and parking may "
                                  "differ (the run's own apply)")
    critic_warmup: int = option(0, "first agent steps in which only the value function learns, the shared trunk frozen "
                                   "(for an --init-policy trained on another reward)", metavar="STEPS")
    imitation: str = option("", "labelled robot steps, a folder or .npz file of them (the local fallback's, narrowpass "
                                "labels): every PPO minibatch adds --imitation-coef times their masked cross-entropy "
                                "on --imitation-batch of them (DAPG's term)", metavar="PATH")
    imitation_coef: float = option(0.5, "weight of the --imitation term", metavar="C")
    imitation_batch: int = option(256, "labelled steps in each minibatch's --imitation term", metavar="N",
                                  parse=positive_int)
    max_steps: int = 400
    maps: str = option("reference", "train on the reference map, or across maps (mix): generated maps and the "
                                    "reference map, each world on its own map, redrawn every few episodes "
                                    "(narrowpass.rl.map_mix)", choices=("reference", "mix"))
    map_mix: MapMix = nested(MapMix, "which maps the worlds draw with maps='mix'")
    demo_resets: float = option(
        0.0, "probability that an episode starts from a state along one of --demos instead of a fresh problem (a "
             "reset curriculum, Salimans & Chen 2018; on the reference map)", metavar="P")
    demos: str = option("", "demonstrations: those behaviour cloning and DAgger learn from, GAIL's and AIRL's "
                            "discriminators', --demo-resets', --goal-bonus auto's, and the RL-IRL loop's (its starting "
                            "reward's)")
    discriminator: DiscriminatorConfig = nested(DiscriminatorConfig, "reward='gail' or 'airl'")
    seed: int = option(0, "seed of the worlds, the network and the actions", parse=parse_seed)
    checkpoint_every: int = 200_000

    def __post_init__(self) -> None:
        check_choice("reward", self.reward, REWARDS)
        for name, kind in (("policy", MaskedPolicyConfig), ("map_mix", MapMix), ("discriminator", DiscriminatorConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(name, f"must be a {kind.__name__}, got {getattr(self, name)!r}")
        if self.reward in ADVERSARIAL_REWARDS:
            if not self.demos:
                raise ConfigError("demos", f"reward={self.reward!r} needs the demonstrations its discriminator learns from")
            if self.maps != "reference":
                raise ConfigError("maps", f"reward={self.reward!r} trains on the reference map (maps='reference')")
            if self.goal_bonus == "auto":
                raise ConfigError("goal_bonus", f"'auto' calibrates on a fixed reward; {self.reward.upper()}'s changes "
                                                "as its discriminator learns: give a number (0: none)")
        elif self.discriminator != DiscriminatorConfig():
            changed = "discriminator.reward_form" if self.discriminator.reward_form != "log_d" else "discriminator"
            raise ConfigError(changed, "configures the discriminator of reward='gail' or 'airl', not of "
                                       f"reward={self.reward!r}")
        if self.reward == "airl" and self.policy.frames > 1:
            raise ConfigError("frames", "reward='airl' prices log pi at the demonstrations' single views: it trains a "
                                        "policy of one view (frames=1)")
        if self.reward == "airl" and not self.valid_actions_only:
            raise ConfigError("valid_actions_only", "reward='airl' compares log pi of the masked categorical at the "
                                                    "demonstrations with the policy's: it samples valid actions only")
        check_choice("scenario", self.scenario, tuple(SCENARIO_MIXES))
        if self.reward == "learned" and not self.reward_checkpoint:
            raise ConfigError("reward_checkpoint", "reward='learned' needs the IRL reward checkpoint")
        for name in ("total_timesteps", "num_worlds", "n_steps", "n_epochs", "minibatch_size", "max_steps",
                     "checkpoint_every"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        check_number("critic_warmup", self.critic_warmup, nonnegative=True, integer=True)
        check_number("imitation_coef", self.imitation_coef, nonnegative=True)
        check_number("imitation_batch", self.imitation_batch, positive=True, integer=True)
        if self.imitation and self.reward in ADVERSARIAL_REWARDS:
            raise ConfigError("imitation", f"reward={self.reward!r} learns its discriminator beside the policy; an "
                                           "imitation term on top trains with the hand, true or learned reward")
        check_choice("maps", self.maps, ("reference", "mix"))
        check_number("demo_resets", self.demo_resets, nonnegative=True, at_most=1.0)
        if self.demo_resets and not self.demos:
            raise ConfigError("demo_resets", "resets to demonstration states need demonstrations (demos)")
        if self.demo_resets and self.maps != "reference":
            raise ConfigError("demo_resets", "resets to demonstration states are on the reference map (maps='reference')")
        if self.blocking_arrival_penalty and self.maps != "mix":
            raise ConfigError("blocking_arrival_penalty", f"is charged by the across-maps env: it needs maps='mix', got "
                                                          f"{self.maps!r}")
        if self.blocking_arrival_penalty and not self.policy.parked_at_goal:
            raise ConfigError("blocking_arrival_penalty", "charges a robot that parks at its goal; this run keeps robots "
                                                          "controlled there (parked_at_goal=False)")
        if self.team_time_penalty and self.reward != "hand":
            raise ConfigError("team_time_penalty", f"is a term of the hand reward; reward={self.reward!r} is swapped in")
        check_seed("seed", self.seed)
        for name in ("lr", "clip_range", "max_grad_norm"):
            check_number(name, getattr(self, name), positive=True)
        for name in ("ent_coef", "vf_coef", "geodesic_shaping", "collision_penalty", "time_penalty", "straight_progress",
                     "team_time_penalty", "blocking_arrival_penalty"):
            check_number(name, getattr(self, name), nonnegative=True)
        if self.goal_bonus != "auto":
            check_number("goal_bonus", self.goal_bonus, nonnegative=True)
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            check_number(name, v, positive=True)
            if v > 1:
                raise ConfigError(name, f"must be in (0, 1], got {v!r}")
        for name in ("normalize_reward", "valid_actions_only"):
            _check_bool(name, getattr(self, name))
        if (self.goal_bonus or self.normalize_reward or self.time_penalty) and self.reward == "hand":
            raise ConfigError("goal_bonus" if self.goal_bonus else "time_penalty" if self.time_penalty else "normalize_reward",
                              "applies to a swapped-in reward ('true' or 'learned'); the hand reward has its own goal bonus")

    @property
    def reads_demos(self) -> bool:
        """Whether a run reads ``demos``: for ``demo_resets``, a discriminator or ``goal_bonus='auto'``."""
        return bool(self.demo_resets) or self.reward in ADVERSARIAL_REWARDS or self.goal_bonus == "auto"


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning (:func:`narrowpass.rl.bc.train_bc`): the demonstrations, the fit and the
    network (``policy``)."""

    demos: str = option("", "demonstrations: those behaviour cloning and DAgger learn from, GAIL's and AIRL's "
                            "discriminators', --demo-resets' and --goal-bonus auto's")
    more_demos: tuple[str, ...] = option((), "--algo bc and dagger: further datasets of the same map, simulator and "
                                             "expert, cloned together with --demos (e.g. follow demonstrations beside swap "
                                             "ones)", metavar="DEMOS")
    epochs: int = option(15, "behaviour-cloning epochs", flag="--bc-epochs")
    batch_size: int = 256
    lr: float = 1e-3
    validation: float = 0.1  # fraction of demonstrations held out
    policy: MaskedPolicyConfig = nested(MaskedPolicyConfig, "the network")
    seed: int = option(0, "seed of the worlds, the network and the actions", parse=parse_seed)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(name, f"must be a positive integer, got {v!r}")
        if not (self.lr > 0):
            raise ConfigError("lr", f"must be positive, got {self.lr!r}")
        if not (0 <= self.validation < 1):
            raise ConfigError("validation", f"must be in [0, 1), got {self.validation!r}")
        check_seed("seed", self.seed)
        if not isinstance(self.policy, MaskedPolicyConfig):
            raise ConfigError("policy", f"must be a MaskedPolicyConfig, got {self.policy!r}")
        if self.more_demos and not self.demos:
            raise ConfigError("more_demos", "are cloned together with demos: give demos first")
        if self.demos and self.policy.frames > 1:
            raise ConfigError("frames", "behaviour cloning learns from the demonstrations' single views: a policy with "
                                        "memory (frames > 1) starts from one of one view (--init-policy, widened by "
                                        "masked_policy.expand_frames)")

    @property
    def datasets(self) -> list[str]:
        """Every dataset cloned: ``demos`` and ``more_demos``."""
        return [self.demos, *self.more_demos] if self.demos else []


DAGGER_TIMESTEPS = 98_304
"""``narrowpass train --algo dagger``'s rollout agent steps in all when ``--timesteps`` is not given
(:meth:`DAggerConfig.with_total_timesteps`; the default iterations of the default ``rollout_steps``)."""


@dataclass(frozen=True)
class DAggerConfig:
    """DAgger (:mod:`narrowpass.rl.dagger`): behaviour cloning (``bc``), then rounds of the policy's
    own states labelled by the planner expert."""

    bc: BCConfig = nested(BCConfig, "pi_0: behaviour cloning of the demonstrations (D_0; their held-out split scores "
                                    "every iteration's fit), whose batch size and step each iteration's fit keeps; its "
                                    "network (no guidance input: the expert labels without it) and seed are the run's "
                                    "(the seed also draws the rollouts and the labels)")
    iterations: int = option(6, "--algo dagger: rollout-and-label rounds after behaviour cloning",
                             flag="--dagger-iterations", parse=positive_int)
    rollout_steps: int = 16_384  # agent steps of policy rollouts per iteration (with_total_timesteps: from a total)
    num_worlds: int = option(16, "two-robot worlds stepped together", flag="--worlds", parse=positive_int)
    label_every: int = 8  # world steps between two labelled states of a world
    candidates: int = 1  # expert solutions per labelled state (the best for c* is the label)
    expert_rounds: int = 10  # shortcut rounds improving each candidate for c* (the demonstrations' expert: 40)
    expert_iterations: int = 20_000  # RRT-Connect iterations per candidate: labels independent of the machine's load
    epochs: int = 3  # per iteration, on the aggregate (pi_0's: bc.epochs)
    scenario: str = option("both", "training problems (both = swap and follow mixed)", choices=tuple(SCENARIO_MIXES))
    max_steps: int = 400
    init_policy: str = option("", "--algo dagger: pi_0 is this masked-policy checkpoint (its network and guidance "
                                  "input) instead of behaviour cloning of --demos", flag="--init-policy")
    maps: str = option("reference", "--algo dagger: the rollouts' maps, the reference map or 'mix' (generated maps and "
                                    "the reference map, as PPO's --maps mix draws them; needs a guided --init-policy)",
                       flag="--maps", choices=("reference", "mix"))
    map_mix: MapMix = nested(MapMix, "which maps the worlds draw with maps='mix'")
    teacher: str = option("expert", "--algo dagger: who labels the visited states: 'expert' (the demonstrations' "
                                    "RRT-Connect expert, an iteration budget) or 'joint' (the first of M*, prioritized "
                                    "and RRT-Connect that solves, narrowpass.experts.expert.teacher_plan)",
                          flag="--teacher", choices=("expert", "joint"))
    teacher_time: float = option(5.0, "--teacher joint: seconds each planner of the chain gets at most per labelled "
                                      "state, beside its iteration budget (narrowpass.experts.expert.TEACHER_BUDGETS)")
    failure_repeat: int = option(1, "--algo dagger: copies in the aggregate of each labelled state of an episode the "
                                    "policy failed (timed out), as MAPF-GPT-DDG oversamples its failures",
                                 parse=positive_int)

    def __post_init__(self) -> None:
        if not isinstance(self.bc, BCConfig):
            raise ConfigError("bc", f"must be a BCConfig, got {self.bc!r}")
        if not self.bc.demos and not self.init_policy:
            raise ConfigError("demos", "DAgger starts from demonstrations (their behaviour cloning is pi_0) or from "
                                       "--init-policy")
        for name in ("iterations", "rollout_steps", "num_worlds", "label_every", "candidates", "expert_rounds",
                     "expert_iterations", "epochs", "max_steps", "failure_repeat"):
            check_number(name, getattr(self, name), positive=True, integer=True)
        check_number("teacher_time", self.teacher_time, positive=True)
        check_choice("scenario", self.scenario, tuple(SCENARIO_MIXES))
        check_choice("maps", self.maps, ("reference", "mix"))
        check_choice("teacher", self.teacher, ("expert", "joint"))
        if not isinstance(self.map_mix, MapMix):
            raise ConfigError("map_mix", f"must be a MapMix, got {self.map_mix!r}")
        if self.maps == "mix" and not self.init_policy:
            raise ConfigError("maps", "--maps mix needs --init-policy (a policy with the guidance input: behaviour "
                                      "cloning of the reference map's demonstrations has none)")
        if self.bc.policy.guidance and self.maps != "mix":
            raise ConfigError("guidance", "DAgger's policy takes no guidance input on the reference map (its rollouts "
                                          "there have none): use --maps mix")
        if self.bc.policy.encoder != "small":
            raise ConfigError("encoder", "DAgger trains the small encoder")

    def with_total_timesteps(self, total_timesteps: int) -> DAggerConfig:
        """This config with ``total_timesteps`` agent steps of rollouts in all, spread over its
        ``iterations``: ``rollout_steps`` rounded up (``narrowpass train --algo dagger --timesteps``)."""
        check_number("total_timesteps", total_timesteps, positive=True, integer=True)
        return replace(self, rollout_steps=-(-total_timesteps // self.iterations))
