"""PPO (Stable-Baselines3) for the shared per-robot CNN policy (docs/learning.md).

One :class:`~narrowpass.rl.policy.SquashedGaussianPolicy` acts for every robot slot of a
:class:`~narrowpass.rl.vec_env.RobotSlotVecEnv`; the reward is the simulator's hand-written one
(``reward="hand"``), the expert's true cost (``"true"``), a learned IRL reward network
(``"learned"``, via :class:`~narrowpass.rl.reward.RewardSwapVecEnv`), or AIRL's adversarially
learned reward (``"airl"``: :mod:`narrowpass.rl.airl`, its discriminator trained on ``demos``
after every rollout and written to ``<out>/reward.pt``), plus by default the
potential-based geodesic progress term of :class:`~narrowpass.rl.reward.GeodesicShaping` (it
does not change which policies are optimal; Euclidean progress points robots into walls on this
map). The policy can start from another policy checkpoint (``init_policy``, e.g. to see what a
learned reward does to a working policy) or be warm
started by behaviour cloning on demonstrations (:mod:`narrowpass.rl.bc`).

A swapped-in reward (``"true"``, ``"learned"``) has no arrival term: the expert arrives because
its planner proposes only arriving paths. ``goal_bonus`` puts that constraint back
(:func:`calibrated_goal_bonus` sizes it on the demonstrations so that every demonstrated robot's
discounted return beats standing still). Fine-tuning a policy trained on another reward then
needs two more things, both measured in docs/results-log.md: ``critic_warmup`` (only the value function
learns at first, so the mismatched critic's gradient does not undo the policy through the
shared CNN) and ``normalize_reward`` (returns of the order of the bonus would otherwise keep
the value loss in the hundreds).

Checkpoints (``<out>/state.pt``: policy and optimizer tensors, step count, config; read with
``weights_only=True``) are written atomically after the first update past every
``checkpoint_every`` steps and at the end;
calling :func:`train_ppo` again with the same config resumes from it (a larger
``total_timesteps`` trains further). The resume is exact: the state also holds the worlds
mid-episode, the reward normalization's statistics and the random generators, so training N
steps, stopping and resuming to 2 N gives the same parameters as training 2 N steps at once.
``<out>/policy.pt`` is the
policy alone in the format :func:`~narrowpass.rl.policy.load_policy` reads; ``<out>/curve.json``
holds the learning curve (per finished episode: steps, success, return); TensorBoard logs go to
``<out>/tb``.
"""

from __future__ import annotations

import io
import json
import math
import random
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from narrowpass.errors import ConfigError
from narrowpass.fileio import atomic_write_bytes, load_torch_file

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv

    from narrowpass.maps.grid import OccupancyGrid
    from narrowpass.rl.airl import AIRLCallback
    from narrowpass.rl.policy import SquashedGaussianPolicy
    from narrowpass.rl.reward import LearnedReward, TrueCostReward
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.sim import SimConfig


@dataclass(frozen=True)
class PPOConfig:
    reward: Literal["hand", "true", "learned", "airl"] = "hand"
    reward_checkpoint: str = ""  # the IRL reward for reward="learned"
    demos: str = ""  # demonstrations: the behaviour-cloning warm start, AIRL's expert data, demo resets ("" = none)
    init_policy: str = ""  # start from this policy checkpoint instead ("" = none; not with a BC warm start)
    bc_epochs: int = 15  # 0 = no behaviour-cloning warm start even with demos
    airl_updates: int = 16  # discriminator minibatch steps per rollout (reward="airl")
    airl_lr: float = 1e-3
    airl_hidden: int = 32
    total_timesteps: int = 200_000
    scenario: str = "swap"
    num_worlds: int = 8
    n_steps: int = 128
    batch_size: int = 256
    n_epochs: int = 4
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    log_std_init: float = -0.5  # initial log std of the squashed Gaussian (also after a warm start)
    goal_bonus: float = 0.0  # added to a swapped-in reward on arrival
    # Agent steps at the start during which only the value function learns (the actor and the shared
    # CNN are frozen): a policy started from a checkpoint trained on another reward meets a critic
    # whose value loss is in the hundreds, and its gradient through the shared CNN undoes the policy.
    critic_warmup: int = 0
    # Divide a swapped-in reward by a running estimate of the discounted return's standard deviation
    # (SB3's VecNormalize, rewards only): a large goal bonus otherwise makes the value loss dominate
    # the shared CNN's gradient. A positive rescaling leaves the optimal policies unchanged; the
    # running estimate drifts slowly, so the scale is almost constant over an update.
    normalize_reward: bool = False
    # Probability that a world's episode starts from a state along one of the ``demos`` instead of a
    # fresh problem (a curriculum: the passage is practised from the outset; 0 = off)
    demo_resets: float = 0.0
    # Each robot also observes its last executed displacement and whether its move was blocked
    # (``TwoRobotSim.motion``); a starting policy without it is widened with zero weights for it
    proprioception: bool = False
    geodesic_shaping: float = 1.0  # weight of the potential-based geodesic progress term (0 = off)
    collision_penalty: float = 0.05  # per blocked move, in the hand reward (the simulator's default 0.5 taught standing still)
    seed: int = 0
    checkpoint_every: int = 10_000

    def __post_init__(self) -> None:
        if self.reward not in ("hand", "true", "learned", "airl"):
            raise ConfigError("reward", f"must be 'hand', 'true', 'learned' or 'airl', got {self.reward!r}")
        if self.init_policy and self.demos and self.bc_epochs:
            raise ConfigError("init_policy", "start from a policy checkpoint or from behaviour cloning (bc_epochs > 0), "
                                             "not both (demos with init_policy need bc_epochs=0)")
        if self.proprioception and self.demos and self.bc_epochs and not self.init_policy:
            # the demonstration's last move is almost its next action: cloning would learn to repeat it
            # (causal confusion, de Haan et al. 2019)
            raise ConfigError("proprioception", "no behaviour-cloning warm start with the motion input: start from "
                                                "init_policy, or set bc_epochs=0")
        if self.reward == "airl" and not self.demos:
            raise ConfigError("demos", "reward='airl' needs demonstrations for its discriminator")
        if not (isinstance(self.demo_resets, (int, float)) and not isinstance(self.demo_resets, bool)
                and 0.0 <= self.demo_resets <= 1.0):
            raise ConfigError("demo_resets", f"must be a probability in [0, 1], got {self.demo_resets!r}")
        if self.demo_resets and not self.demos:
            raise ConfigError("demo_resets", "resets to demonstration states need demonstrations (demos)")
        if self.reward == "learned" and not self.reward_checkpoint:
            raise ConfigError("reward_checkpoint", "reward='learned' needs the IRL reward checkpoint")
        for name in ("bc_epochs", "total_timesteps", "num_worlds", "n_steps", "batch_size", "n_epochs", "checkpoint_every",
                     "airl_updates", "airl_hidden", "critic_warmup"):
            v = getattr(self, name)
            zero_ok = name in ("bc_epochs", "critic_warmup")
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= (0 if zero_ok else 1)):
                raise ConfigError(name, f"must be a {'non-negative' if zero_ok else 'positive'} integer, got {v!r}")
        for name in ("lr", "clip_range", "airl_lr"):
            if not getattr(self, name) > 0:
                raise ConfigError(name, f"must be positive, got {getattr(self, name)!r}")
        if not (isinstance(self.goal_bonus, (int, float)) and not isinstance(self.goal_bonus, bool)
                and math.isfinite(self.goal_bonus) and self.goal_bonus >= 0):
            raise ConfigError("goal_bonus", f"must be a non-negative number, got {self.goal_bonus!r}")
        if self.goal_bonus and self.reward not in ("true", "learned"):
            raise ConfigError("goal_bonus", "the goal bonus is added to a swapped-in reward ('true' or 'learned'); "
                                            "the hand reward has its own")
        if not isinstance(self.proprioception, bool):
            raise ConfigError("proprioception", f"must be True or False, got {self.proprioception!r}")
        if not isinstance(self.normalize_reward, bool):
            raise ConfigError("normalize_reward", f"must be True or False, got {self.normalize_reward!r}")
        if self.normalize_reward and self.reward not in ("true", "learned"):
            raise ConfigError("normalize_reward", "only a swapped-in reward ('true' or 'learned') is normalized")
        if not (0 < self.gamma <= 1 and 0 < self.gae_lambda <= 1):
            raise ConfigError("gamma", "gamma and gae_lambda must be in (0, 1]")


def make_env(config: PPOConfig) -> VecEnv:
    """The training VecEnv: robot slots, with the configured reward swapped in."""
    from narrowpass.rl.reward import GeodesicShaping
    from narrowpass.rl.vec_env import RobotSlotVecEnv
    from narrowpass.sim import RewardConfig, SimConfig

    sim_config = SimConfig(reward=RewardConfig(collision_penalty=config.collision_penalty))
    reset_states = None
    if config.demo_resets:
        from narrowpass.rl.vec_env import demonstration_reset_states

        reset_states = demonstration_reset_states(config.demos, sim_config)
    venv = RobotSlotVecEnv(scenario=config.scenario, config=sim_config, num_worlds=config.num_worlds, seed=config.seed,
                           reset_states=reset_states, reset_state_prob=config.demo_resets,
                           proprioception=config.proprioception)
    shaped = (lambda v: GeodesicShaping(v, config.geodesic_shaping)) if config.geodesic_shaping else (lambda v: v)
    if config.reward in ("hand", "airl"):  # AIRL's callback replaces the hand reward after each rollout
        return shaped(venv)
    from narrowpass.rl.reward import RewardSwapVecEnv

    env = shaped(RewardSwapVecEnv(venv, swapped_reward(config, venv.sim.grid, venv.sim.config),
                                  goal_bonus=config.goal_bonus))
    if config.normalize_reward:
        from stable_baselines3.common.vec_env import VecNormalize

        # no clipping: a rare arrival's bonus is the signal, not an outlier
        env = VecNormalize(env, norm_obs=False, norm_reward=True, clip_reward=np.inf, gamma=config.gamma)
    return env


def swapped_reward(config: PPOConfig, grid: OccupancyGrid, sim_config: SimConfig) -> LearnedReward | TrueCostReward:
    """The per-robot reward function that replaces the simulator's for ``reward="true"`` or ``"learned"``."""
    from narrowpass.geometry import CollisionModel
    from narrowpass.rl.reward import LearnedReward, TrueCostReward

    model = CollisionModel(grid, sim_config.robot_size, sim_config.margin)
    if config.reward == "true":
        from narrowpass.cost import ExpertCost

        return TrueCostReward(ExpertCost(), model)
    if config.reward != "learned":
        raise ConfigError("reward", f"only 'true' and 'learned' swap in a reward, got {config.reward!r}")
    from narrowpass.irl.checkpoint import load_reward

    net, irl_cfg = load_reward(config.reward_checkpoint)
    return LearnedReward(net, model, sim_config, irl_cfg.safety_radius)


def calibrated_goal_bonus(config: PPOConfig, demos: str | Path, margin: float = 1.5) -> float:
    """:func:`~narrowpass.rl.reward.arrival_bonus` of the swapped-in reward on the demonstrations
    ``demos``, at the PPO discount: the goal bonus under which every demonstrated robot's return
    beats standing still, times ``margin``."""
    from narrowpass.demos import load_dataset
    from narrowpass.rl.reward import arrival_bonus

    ds = load_dataset(demos, load_observations=False)
    fn = swapped_reward(config, ds.grid, ds.sim_config)
    try:
        return arrival_bonus(fn, ds.episodes, ds.sim_config.goal_tolerance, config.gamma, margin,
                             horizon=ds.sim_config.max_steps)
    except ValueError as exc:
        raise ConfigError("goal_bonus", f"cannot calibrate on {demos}: {exc}") from exc


def set_critic_only(policy: SquashedGaussianPolicy, critic_only: bool) -> None:
    """Let only the value function (``mlp_extractor.value_net``, ``value_net``) learn, or everything
    again; Adam skips parameters without gradients, so the frozen ones do not move at all."""
    for name, prm in policy.named_parameters():
        if not name.startswith(("mlp_extractor.value_net.", "value_net.")):
            prm.requires_grad_(not critic_only)


def _save_state(path: Path, model: PPO, config: PPOConfig, curve: list, airl: AIRLCallback | None = None) -> None:
    buf = io.BytesIO()
    state = {"format": "narrowpass-ppo-state", "version": 1, "policy": model.policy.state_dict(),
             "optimizer": model.policy.optimizer.state_dict(), "num_timesteps": int(model.num_timesteps),
             "config": json.dumps(asdict(config)), "curve": json.dumps(curve)}
    norm = model.get_vec_normalize_env()
    if norm is not None:  # the running return statistics and the per-slot discounted returns
        rms = norm.ret_rms
        state["reward_rms"] = json.dumps({"mean": float(rms.mean), "var": float(rms.var), "count": float(rms.count)})
        state["reward_returns"] = torch.from_numpy(np.array(norm.returns, dtype=np.float64))
    if airl is not None:
        state["airl"] = {"discriminator": airl.disc.state_dict(), "optimizer": airl.opt.state_dict(),
                         "history": json.dumps(airl.history), "rng": json.dumps(airl.rng.bit_generator.state)}
    if model._last_obs is not None:  # the worlds have started (not so for an old state resumed with nothing to do)
        state["resume"] = _resume_state(model)
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _base_env(env: VecEnv) -> RobotSlotVecEnv:
    """The :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` under the reward wrappers."""
    while hasattr(env, "venv"):
        env = env.venv
    return env


def _resume_state(model: PPO) -> dict:
    """What an exact resume needs besides the tensors: the worlds mid-episode, SB3's last
    observation flags, and the random number generators (torch samples the actions, numpy's global
    generator shuffles PPO's minibatches). Only tensors, numbers and strings (``weights_only``)."""
    import random

    env = {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
           for k, v in _base_env(model.get_env()).state().items()}
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"env": env, "last_episode_starts": torch.from_numpy(np.array(model._last_episode_starts, dtype=bool)),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                          "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python_rng": json.dumps(random.getstate())}


def _restore_resume_state(model: PPO, st: dict) -> None:
    """Undo :func:`_resume_state` on a freshly built model (its environment not reset yet)."""
    import random

    env = {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in st["env"].items()}
    model._last_obs = _base_env(model.get_env()).set_state(env)  # set: SB3's learn() does not reset the env
    model._last_episode_starts = st["last_episode_starts"].numpy().copy()
    torch.set_rng_state(st["torch_rng"])
    r = st["numpy_rng"]
    np.random.set_state((r["kind"], r["keys"].numpy().astype(np.uint32), r["pos"], r["has_gauss"], r["cached_gaussian"]))
    version, internal, gauss = json.loads(st["python_rng"])
    random.setstate((version, tuple(internal), gauss))


def _airl_callback(config: PPOConfig, env: VecEnv) -> AIRLCallback:
    """The AIRL discriminator and its callback (:mod:`narrowpass.rl.airl`), on ``config.demos``."""
    from narrowpass.demos import load_dataset
    from narrowpass.geometry import CollisionModel
    from narrowpass.irl.config import IRLConfig
    from narrowpass.rl.airl import AIRLCallback, AIRLDiscriminator, demonstration_robot_steps

    safety_radius = IRLConfig().safety_radius
    demos = demonstration_robot_steps(load_dataset(config.demos, load_observations=False), safety_radius)
    sim = env.get_attr("sim")[0]
    torch.manual_seed(config.seed)
    disc = AIRLDiscriminator(config.airl_hidden, config.gamma)
    opt = torch.optim.Adam(disc.parameters(), lr=config.airl_lr)
    return AIRLCallback(disc, opt, demos, CollisionModel(sim.grid, sim.config.robot_size, sim.config.margin),
                        sim.config.step_length, sim.config.goal_tolerance, safety_radius, updates=config.airl_updates,
                        seed=config.seed)


def _save_airl_reward(path: Path, airl: AIRLCallback, config: PPOConfig, command: str) -> None:
    from narrowpass.rl.airl import save_airl_reward

    save_airl_reward(path, airl.disc.g, airl.opt, len(airl.history), config.airl_hidden, airl.history,
                     {"command": command, "algo": "airl", "config": asdict(config)})


@contextmanager
def _caller_random_state_kept() -> Iterator[None]:
    """Run the block on the global generators (Python's, NumPy's, torch's CPU one) and give the
    caller its own states back afterwards, whatever the block seeded or drew."""
    py, np_state, torch_state = random.getstate(), np.random.get_state(), torch.random.get_rng_state()
    try:
        yield
    finally:
        random.setstate(py)
        np.random.set_state(np_state)
        torch.random.set_rng_state(torch_state)


def train_ppo(config: PPOConfig, out: str | Path, progress: bool = True, command: str = "") -> Path:
    """Train (or resume) and return the path of ``<out>/policy.pt``.

    Stable-Baselines3's ``PPO(seed=...)`` seeds the global random generators (Python's, NumPy's and
    torch's) with ``config.seed`` and draws from them; the run is seeded by ``config.seed`` alone,
    and the caller's global random states are restored when it returns (or raises)."""
    with _caller_random_state_kept():
        return _train_ppo(config, out, progress, command)


def _train_ppo(config: PPOConfig, out: Path | str, progress: bool, command: str) -> Path:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from narrowpass.rl.policy import PolicyCheckpointError, SquashedGaussianPolicy, save_policy

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "state.pt"
    env = make_env(config)
    model = PPO(SquashedGaussianPolicy, env, learning_rate=config.lr, n_steps=config.n_steps, batch_size=config.batch_size,
                n_epochs=config.n_epochs, gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip_range,
                ent_coef=config.ent_coef, seed=config.seed, verbose=0, tensorboard_log=str(out / "tb"), device="cpu")
    curve: list[dict] = []
    airl = _airl_callback(config, env) if config.reward == "airl" else None
    if state_path.exists():
        st = load_torch_file(state_path, "PPO training state", PolicyCheckpointError)
        # settings added since a run was saved take their defaults (older runs meant them)
        defaults = {f.name: f.default for f in fields(PPOConfig)}
        saved = {k: v for k, v in {**defaults, **json.loads(st["config"])}.items() if k != "total_timesteps"}
        if saved != {k: v for k, v in asdict(config).items() if k != "total_timesteps"}:
            raise ConfigError("out", f"{state_path} was written with other settings; use another --out or the same "
                                     f"settings (only --timesteps may change, to train longer)")
        model.policy.load_state_dict(st["policy"])
        model.policy.optimizer.load_state_dict(st["optimizer"])
        model.num_timesteps = int(st["num_timesteps"])
        curve = json.loads(st["curve"])
        norm = model.get_vec_normalize_env()
        if norm is not None and "reward_rms" in st:
            rms = json.loads(st["reward_rms"])
            norm.ret_rms.mean, norm.ret_rms.var, norm.ret_rms.count = rms["mean"], rms["var"], rms["count"]
            if "reward_returns" in st:
                norm.returns = st["reward_returns"].numpy().copy()
        if airl is not None:
            airl.disc.load_state_dict(st["airl"]["discriminator"])
            airl.opt.load_state_dict(st["airl"]["optimizer"])
            airl.history = json.loads(st["airl"]["history"])
            airl.rng.bit_generator.state = json.loads(st["airl"]["rng"])
        if "resume" in st:  # older states resume from fresh episodes and generators
            _restore_resume_state(model, st["resume"])
    elif config.init_policy:
        from narrowpass.rl.policy import load_policy, load_widened, uses_proprioception

        init, _ = load_policy(config.init_policy)
        if uses_proprioception(init) and not config.proprioception:
            raise ConfigError("proprioception", f"{config.init_policy} observes its motion; train with proprioception")
        load_widened(model.policy, init.state_dict())
    elif config.demos and config.bc_epochs:
        from narrowpass.demos import load_dataset
        from narrowpass.rl.bc import BCConfig, behaviour_cloning

        behaviour_cloning(model.policy, load_dataset(config.demos, load_observations=False),
                          BCConfig(epochs=config.bc_epochs, seed=config.seed), progress=progress)
        torch.manual_seed(config.seed)  # PPO's sampling after a warm start starts from the seed (as it always has)
        with torch.no_grad():
            model.policy.log_std.fill_(config.log_std_init)
    meta = {"command": command, "config": asdict(config)}

    saved_at = [int(model.num_timesteps)]

    class Progress(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                ep = info.get("episode")
                if ep is not None and info["robot"] == 0:
                    curve.append({"steps": int(self.num_timesteps), "success": ep["success"], "reached": ep["reached"],
                                  "length": ep["l"], "demo_start": ep["demo_start"]})
            return True

        def _on_rollout_start(self) -> None:  # after the update on the previous rollout
            # Checkpoints fall between updates: a state written mid-rollout would count steps whose
            # data no update has seen, and could not resume exactly.
            if self.num_timesteps // config.checkpoint_every > saved_at[0] // config.checkpoint_every:
                _save_state(state_path, self.model, config, curve, airl)
                saved_at[0] = self.num_timesteps

        def _on_rollout_end(self) -> None:  # before PPO's update on this rollout
            set_critic_only(self.model.policy, self.num_timesteps < config.critic_warmup)
            recent = [c for c in curve if not c.get("demo_start")][-50:]  # episodes of fresh problems
            if recent:
                self.logger.record("narrowpass/success_rate", float(np.mean([c["success"] for c in recent])))
                self.logger.record("narrowpass/robots_reached", float(np.mean([c["reached"] for c in recent])))

    remaining = config.total_timesteps - model.num_timesteps
    if remaining > 0:
        callbacks = [Progress()] if airl is None else [Progress(), airl]
        model.learn(remaining, callback=callbacks, reset_num_timesteps=False, progress_bar=progress, tb_log_name="ppo")
    _save_state(state_path, model, config, curve, airl)
    if airl is not None:
        _save_airl_reward(out / "reward.pt", airl, config, command)
    atomic_write_bytes(out / "curve.json", json.dumps(curve).encode())
    meta["num_timesteps"] = int(model.num_timesteps)
    save_policy(out / "policy.pt", model.policy, meta)
    return out / "policy.pt"
