"""The RL-IRL loop (seed Fig. 2; docs/learning.md "The RL-IRL loop"): PPO on the learned reward,
the policy's rollouts back to IRL, the reward refitted, and again.

Start: a MaxEnt reward fitted on planner samples (``narrowpass irl --estimator choice``, with a
training / validation / held-out split; its settings are reused) and optionally a masked policy
(``""``: PPO starts from a random initialization), the learner's ``reward_checkpoint`` and
``init_policy`` (:class:`~narrowpass.pipelines.config.LoopConfig`). Round ``r = 1 .. rounds``:

1. **Policy.** ``ppo_timesteps`` agent steps of the fast learner (:mod:`narrowpass.rl.fast_ppo`,
   the settings of ``ppo``, :func:`round_learner`) on reward ``R_{r-1}``, from the previous round's
   policy.
   With ``select_queries``, the new policy replaces the previous one only if its success, policy
   alone, on ``select_queries`` validation queries of each scenario (seeds from
   ``select_first_seed``, disjoint from the held-out ones), both scenarios pooled, is no lower;
   else the previous policy stays for this round (its rollouts, figures and next round's start).
   Pooled, because a rule per scenario would keep a policy that never solves swap over one that
   solves all of it for one follow query fewer. The comparison is recorded in
   ``<round>/selection.json`` and ``loop.json``.
2. **Rollouts.** ``policy_samples`` rollouts of the new policy on every problem of the split
   (:class:`~narrowpass.pipelines.policy_proposal.MaskedPolicyRollouts`, seeded by ``[seed, r]``), each
   with the exact probability ``pi(tau)`` of its action sequence (blocked moves aside, the
   trajectory's: under the mask no valid move is refused by the map).
3. **The expert's choices.** For every training and validation problem, the expert is offered a
   set of ``K = choice_candidates`` solutions: the rollouts that reached both goals, and fresh
   draws of its planner for the rest (from the problem's planner samples); it takes one with
   probability ``exp(-beta c*) / sum exp(-beta c*)``, the same Boltzmann choice among ``K``
   candidates that made the demonstrations (:mod:`narrowpass.experts.expert`), with ``c*`` of the
   executed trajectories (:func:`narrowpass.irl.metrics.true_returns`). Records of every round
   are kept (aggregated).
4. **Reward.** ``irl_updates`` more updates of the choice estimator's loss from ``R_{r-1}``:
   the demonstrations with sampled alternatives (:mod:`narrowpass.irl.maxent`), plus the observed
   choices' exact conditional-logit likelihood (:class:`~narrowpass.irl.loss.ChoiceRecords`), with
   a proximal term ``trust_region * |theta - theta_{r-1}|^2`` and early stopping on the
   validation problems' demonstrations and choices. This is ``R_r``. It starts from ``R_{r-1}``'s
   best validation state; Adam's moments carry over from ``R_{r-1}``'s last update.

**Across maps** (``LoopConfig.reward_demos``, issue 32): the reward's problems are those of every dataset it
was fitted on (``narrowpass irl --demos`` of a collection, given again in the same order and checked against
the checkpoint's record), each on its own map; the problems the fit dropped for outlasting the horizon are
dropped again. Every computation on positions (rollouts, features, the expert's costs) runs map by map
(:class:`ProblemMaps`), in one pass over the maps in order, so the draws are reproducible by seed. The
held-out figures come from ``heldout_demos`` (every problem of datasets on maps the reward never saw: the
validation table of each map, pooled over the maps weighted by their problems and per map family,
``by_family``), and the policy's from the many-maps evaluation on ``eval_families`` (:func:`maps_policy_figures`,
the expert answering the same queries once for every round). PPO's maps are its own (``ppo.maps``, e.g. a mix
of generated maps), so its rollouts are on maps the reward was not fitted on. On one map (no
``reward_demos``) everything is as before.

Why not the policy's rollouts as an importance-sampling stratum (what this loop did before,
and the design's third proposal): the weight of a rollout is ``exp(R(tau)) / pi(tau)`` over a
whole trajectory of about 300 steps of two robots, and ``log pi(tau)`` spreads by tens of nats
between rollouts of the same problem (measured each round: ``log_pi_std``), so one rollout takes
all the weight (``importance_ess`` about 1). A density of the planner's draws, which a mixture with the
balance heuristic would need, does not exist in closed form (RRT-Connect), and the choice
estimator's base measure is the planner's. An observed choice needs no density of how the set
was drawn: the policy's rollouts enter the likelihood as candidates the expert turned down or
took, which is what tells the reward about the places the policy goes.

Each round writes ``<out>/round_<r>/`` (``ppo/``, ``rollouts.npz``, ``choices.npz``,
``reward.pt``) and appends to ``<out>/loop.json``: the reward's held-out Spearman with ``-c*``
(on planner samples, and on planner samples together with the policy's rollouts), EPIC and
DARD to the true reward, the held-out log-likelihood, the choice records' and the importance
stratum's ESS, and the policy's success, refused moves, and path length and true cost relative
to the expert's (:func:`policy_figures`) on ``eval_queries`` held-out queries of each scenario
(seeds from ``eval_first_seed``). Round 0 is the starting reward (and policy, when given).
``<out>/loop.png`` plots the rounds (:func:`plot_loop`). Every step resumes: a finished round is not
redone, PPO and IRL resume inside one, and a larger ``rounds`` runs more.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.stats import spearmanr

from narrowpass.core.errors import ConfigError
from narrowpass.core.fileio import atomic_write_bytes, load_npz_arrays, load_torch_file, save_npz_arrays
from narrowpass.core.parallel import ParallelConfig
from narrowpass.demos import load_collection, load_dataset
from narrowpass.demos.dataset import check_one_expert, dataset_identity
from narrowpass.envs.render import save_figure
from narrowpass.experts.expert import ExpertConfig, boltzmann_probabilities
from narrowpass.irl.checkpoint import CheckpointError, load_checkpoint, load_reward
from narrowpass.irl.evaluate import pooled_rows, validation_rows_by_group
from narrowpass.irl.loss import ChoiceRecords, PackedTrajectories, random_choice_sets, trajectory_reward
from narrowpass.irl.maxent import train
from narrowpass.irl.metrics import true_returns
from narrowpass.irl.samples import build_problem_sets, concat_problems, dataset_parts, empty_problems, problem_features
from narrowpass.pipelines.config import LoopConfig
from narrowpass.pipelines.evaluate import (
    EXPERT_METHOD,
    cached_expert_reference,
    evaluate_method,
    held_out_problems,
    summarize,
)
from narrowpass.pipelines.map_suite import evaluate_maps
from narrowpass.pipelines.policy_proposal import MaskedPolicyRollouts
from narrowpass.rl.config import FastPPOConfig
from narrowpass.rl.fast_ppo import saved_config, train_fast_ppo
from narrowpass.rl.masked_policy import load_masked_policy
from narrowpass.rl.reward import calibrated_goal_bonus
from narrowpass.world.geometry import CollisionModel
from narrowpass.world.map_families import map_group

if TYPE_CHECKING:
    from collections.abc import Callable

    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.experts.cost import ExpertCost
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.samples import ProblemSet
    from narrowpass.world.sim import SimConfig

EVAL_SCENARIOS = ("swap", "follow")


class _RoundFileError(ConfigError):
    def __init__(self, message: str) -> None:
        super().__init__("out", message)


def _start_from(src: Path, dst: Path) -> None:
    """Copy reward checkpoint ``src`` to ``dst`` to train further, from its best validation state when it
    has one (the reward ``load_reward`` and ``irl-eval`` report), else from its last state."""
    ck = load_torch_file(src, "reward checkpoint", CheckpointError)
    if "best" in ck:
        ck["model"] = ck.pop("best")["model"]
    buf = io.BytesIO()
    torch.save(ck, buf)
    atomic_write_bytes(dst, buf.getvalue())


def expert_choices(set_positions: np.ndarray, goals: np.ndarray, model: CollisionModel, cost: ExpertCost,
                   goal_tolerance: float, beta: float, rng: np.random.Generator) -> np.ndarray:
    """The Boltzmann expert's pick in each offered set ``(N, K, T + 1, 2, 2)`` of problems with goals
    ``(N, 2, 2)``: index ``k`` with probability ``exp(-beta c*_k) / sum_j exp(-beta c*_j)``."""
    return boltzmann_picks(-true_returns(set_positions, goals, model, cost, goal_tolerance), beta, rng)


def boltzmann_picks(costs: np.ndarray, beta: float, rng: np.random.Generator) -> np.ndarray:
    """Index ``k`` of each row of ``costs (N, K)`` with probability ``exp(-beta c_k) / sum_j exp(-beta c_j)``,
    the rows in order (one draw of ``rng`` each)."""
    return np.array([rng.choice(costs.shape[1], p=boltzmann_probabilities(row, beta)) for row in costs], dtype=np.int64)


class ProblemMaps:
    """Which map each problem of a :class:`~narrowpass.irl.samples.ProblemSet` is on: ``models`` (one
    collision model per map) and ``map_of (P,)``, each problem's index into them. Everything the loop
    computes on positions (features, the true cost, rollouts) runs one map at a time through :meth:`apply`;
    on one map (:meth:`one`) that is one call on all rows, as before the loop ran across maps."""

    def __init__(self, models: list[CollisionModel], map_of: np.ndarray) -> None:
        self.models, self.map_of = list(models), np.asarray(map_of, dtype=np.int64)

    @classmethod
    def one(cls, model: CollisionModel, problems: int) -> ProblemMaps:
        return cls([model], np.zeros(problems, dtype=np.int64))

    def apply(self, fn: Callable[..., np.ndarray | tuple[np.ndarray, ...]], problem: np.ndarray,
              *arrays: np.ndarray) -> np.ndarray | tuple[np.ndarray, ...]:
        """``fn(model, *rows)`` on each map's rows of ``arrays`` (row ``i`` belongs to problem ``problem[i]``),
        the maps in order, each result's rows put back where their rows were; ``fn`` returns one array or a
        tuple of arrays with one leading row per input row."""
        on = self.map_of[np.asarray(problem, dtype=np.int64)]
        out: list[np.ndarray] | None = None
        single = False
        for m in np.unique(on):
            rows = np.flatnonzero(on == m)
            got = fn(self.models[m], *(a[rows] for a in arrays))
            single = not isinstance(got, tuple)
            got = (got,) if single else got
            if out is None:
                out = [np.empty((len(on), *g.shape[1:]), dtype=g.dtype) for g in got]
            for o, g in zip(out, got):
                o[rows] = g
        if out is None:
            raise ValueError("ProblemMaps.apply needs at least one row")
        return out[0] if single else tuple(out)


def offered_sets(rollouts: np.ndarray, reached: np.ndarray, planner_samples: np.ndarray, size: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sets offered to the expert: for each problem, its rollouts that reached both goals
    (``rollouts (P, n, T + 1, 2, 2)``, ``reached (P, n)``; at most ``size - 1``) and fresh planner
    draws (``planner_samples (P, J, T + 1, 2, 2)``, without replacement) for the rest, in a random
    order. Returns ``(sets (N, size, T + 1, 2, 2), problem (N,), from_policy (N, size))``; a
    problem with no reaching rollout offers nothing."""
    sets, problem, tags = [], [], []
    for p in range(len(rollouts)):
        own = rollouts[p][reached[p]][: size - 1]
        if not len(own):
            continue
        draws = planner_samples[p][rng.choice(planner_samples.shape[1], size=size - len(own), replace=False)]
        order = rng.permutation(size)
        sets.append(np.concatenate([own, draws])[order])
        tags.append((np.arange(size) < len(own))[order])
        problem.append(p)
    if not sets:
        return (np.zeros((0, size, *rollouts.shape[2:])), np.zeros(0, dtype=np.int64), np.zeros((0, size), dtype=bool))
    return np.stack(sets), np.asarray(problem, dtype=np.int64), np.stack(tags)


def importance_stratum_ess(r: np.ndarray, log_q: np.ndarray) -> np.ndarray:
    """Per problem, the ESS ``1 / sum w^2`` of the normalized weights ``w ∝ exp(R - log q)`` of its
    rollouts (``(P, n)`` each): what the policy's stratum would give the importance estimator."""
    logw = r - log_q
    w = np.exp(logw - logw.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    return 1.0 / (w**2).sum(axis=1)


def policy_figures(policy_path: Path, queries: int, first_seed: int, expert_cache: str | Path | None = None,
                   progress: bool = True) -> dict:
    """The policy alone on ``queries`` held-out queries of each scenario (seeds from ``first_seed``):
    success, refused moves per query, and the solved queries' median path length and true cost
    ``c*`` relative to the expert's (:func:`narrowpass.pipelines.evaluate.cached_expert_reference`), as in
    ``benchmarks/learning_vs_planning.py``."""
    out = {}
    for scenario in EVAL_SCENARIOS:
        problems = held_out_problems(scenario, queries, first_seed)
        lengths, costs = cached_expert_reference(problems, scenario, first_seed, expert_cache)
        rows = evaluate_method("policy", problems, lengths, 30.0, seed=first_seed, progress=progress,
                               expert_costs=costs, checkpoint=str(policy_path))
        s = summarize(rows)
        out[scenario] = {"success": s["success_rate"], "refused_per_query": s["collisions"] / len(rows),
                         "length_over_expert": s["relative_length"], "cost_over_expert": s["relative_cost"]}
    return out


def selection_success(policy_path: Path, queries: int, first_seed: int, progress: bool = True) -> dict[str, float]:
    """The policy alone's success on ``queries`` validation queries of each scenario (seeds from
    ``first_seed``): what the loop's policy selection compares."""
    out = {}
    for scenario in EVAL_SCENARIOS:
        problems = held_out_problems(scenario, queries, first_seed)
        rows = evaluate_method("policy", problems, np.full(queries, math.nan), 30.0, seed=first_seed, progress=progress,
                               checkpoint=str(policy_path))
        out[scenario] = float(np.mean([r.success for r in rows]))
    return out


def plot_loop(logs: dict[str, dict], path: str | Path) -> Path:
    """``loop.png``: per round, the reward's held-out Spearman and DARD, the policy's held-out success
    per scenario (per map family across maps), and the ESS of the choice records against the importance stratum's; one line per
    run of ``logs`` (name -> ``loop.json`` content)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for i, (name, log) in enumerate(logs.items()):
        c = f"C{i}"
        rounds = log["rounds"]
        r = [x["round"] for x in rounds]
        axes[0].plot(r, [x["spearman_pooled"] for x in rounds], "o-", color=c, label=name)
        axes[1].plot(r, [x["dard"] for x in rounds], "o-", color=c, label=name)
        played = [x for x in rounds if "policy" in x]
        groups = list(played[0]["policy"]) if played else []  # the scenarios, or the families across maps
        for j, group in enumerate(groups):
            axes[2].plot([x["round"] for x in played], [100 * x["policy"][group]["success"] for x in played],
                         ("o-", "s--", "^:", "d-.", "v-")[j % 5], color=c, label=f"{name} {group}")
        chosen = [x for x in rounds if "importance_ess" in x]
        k = chosen[0].get("choice_set_size", 8) if chosen else 8
        n = log["loop"]["policy_samples"]
        nan = float("nan")
        axes[3].plot([x["round"] for x in chosen], [nan if x["records_ess"] is None else x["records_ess"] for x in chosen],
                     "o-", color=c, label=f"{name} choices (of {k})")
        axes[3].plot([x["round"] for x in chosen], [x["importance_ess"] for x in chosen], "x:", color=c,
                     label=f"{name} IS stratum (of {n})")
    for ax, title in zip(axes, ("held-out Spearman(R, -c*)", "DARD to the true reward", "policy alone, held-out success %",
                                "ESS per problem")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("round")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[2].legend(fontsize=6)
    axes[3].legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def training_success(curve: list[dict], last: int = 100) -> float | None:
    """The share of the ``last`` episodes on fresh problems that both robots finished, of a fast-learner
    run's ``curve.json`` rows (its episodes' and its updates'), as the learner's progress bar shows it;
    ``None`` before any episode ended."""
    episodes = [c for c in curve if "success" in c and not c.get("demo_start")][-last:]
    return float(np.mean([bool(c["success"]) for c in episodes])) if episodes else None


def _log_bytes(log: dict) -> bytes:
    """``loop.json`` as strict JSON: a figure that does not exist (no record, nothing solved) is ``null``."""
    def plain(x: object) -> object:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, list):
            return [plain(v) for v in x]
        return x

    return json.dumps(plain(log), indent=2, allow_nan=False).encode()


def _load_round_file(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    return load_npz_arrays(path, keys, "loop round file; delete it to redo that step", _RoundFileError)


_ROLLOUT_KEYS = ("train_positions", "train_log_q", "train_reached", "validation_positions", "validation_log_q",
                 "validation_reached", "test_positions", "test_reached")
_CHOICE_KEYS = ("train_sets", "train_chosen", "train_from_policy", "validation_sets", "validation_chosen",
                "validation_from_policy")
_SET_BY_LOOP = ("reward", "reward_checkpoint", "init_policy", "total_timesteps", "seed", "goal_bonus", "demos")
"""The learner's fields that :func:`round_learner` sets each round (the loop's start is logged under ``"loop"``)."""
_LOGGED_DEFAULTS = {"init_policy": "", "calibrate_goal_bonus": True}
"""The defaults of the settings ``loop.json`` records under ``"loop"`` beside the loop's own fields."""


def round_learner(config: LoopConfig, r: int, reward_checkpoint: str, init_policy: str,
                  goal_bonus: float) -> FastPPOConfig:
    """Round ``r``'s PPO: ``config.ppo`` on the reward ``reward_checkpoint`` from the policy
    ``init_policy`` (``""``: a random initialization), for ``config.ppo_timesteps`` agent steps,
    seeded ``config.seed * 1000 + r``, with the arrival bonus ``goal_bonus`` (the calibrated one
    where ``config.calibrates_goal_bonus``); with the demonstrations only where PPO reads them
    (demo resets), so that its record names no dataset it did not use."""
    ppo = replace(config.ppo, reward_checkpoint=reward_checkpoint, init_policy=init_policy,
                  total_timesteps=config.ppo_timesteps, seed=config.seed * 1_000 + r, goal_bonus=goal_bonus)
    return ppo if ppo.reads_demos else replace(ppo, demos="")


def _logged_settings(config: LoopConfig) -> dict:
    """The settings ``loop.json`` records: under ``"loop"`` the loop's own but ``rounds`` (which may
    grow) and, as they were logged before the learner's config nested in the loop's, the start that
    the learner holds (``demos``, ``init_reward``, ``init_policy``) and ``calibrate_goal_bonus``;
    under ``"ppo"`` the learner's but those each round sets (:data:`_SET_BY_LOOP`)."""
    ppo = config.ppo
    own = {f.name: getattr(config, f.name) for f in fields(config) if f.name not in ("ppo", "rounds")}
    own = {k: f"{v.start}:{v.stop}" if isinstance(v, range) else v for k, v in own.items()}
    return {"loop": {"demos": ppo.demos, "init_reward": ppo.reward_checkpoint, "init_policy": ppo.init_policy, **own,
                     "calibrate_goal_bonus": config.calibrates_goal_bonus},
            "ppo": {k: v for k, v in asdict(ppo).items() if k not in _SET_BY_LOOP}}


def spearman_with_rollouts(net: torch.nn.Module, held_out: ProblemSet, rollouts: np.ndarray, reached: np.ndarray,
                            model: CollisionModel | ProblemMaps, sim_config: SimConfig, cost: ExpertCost,
                            safety_radius: float) -> dict[str, float]:
    """Spearman of ``R`` with ``-c*`` on the held-out problems' planner samples together with the
    policy's rollouts that reached both goals (pooled, and per problem), and on those rollouts alone;
    ``model`` the map's, or each problem's (:class:`ProblemMaps`). Across maps the pooled figures rank every
    map's trajectories together (where :meth:`RLIRLLoop.reward_figures`' own ``spearman_pooled`` is the mean of
    each map's)."""
    maps = model if isinstance(model, ProblemMaps) else ProblemMaps.one(model, len(held_out))
    problem = np.arange(len(held_out))
    feats = maps.apply(lambda m, pos, goals: problem_features(m, sim_config, pos, goals, safety_radius), problem,
                       rollouts, held_out.goals)
    with torch.no_grad():
        r_roll = trajectory_reward(net, PackedTrajectories(feats)).numpy().astype(np.float64)
        r_plan = trajectory_reward(net, PackedTrajectories(held_out.sample_feats)).numpy().astype(np.float64)

    def truth(m: CollisionModel, pos: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return true_returns(pos, goals, m, cost, sim_config.goal_tolerance)

    t_roll = maps.apply(truth, problem, rollouts, held_out.goals)
    t_plan = maps.apply(truth, problem, held_out.sample_positions, held_out.goals)
    per, pooled_r, pooled_t = [], [], []
    for p in range(len(rollouts)):
        r = np.concatenate([r_plan[p], r_roll[p][reached[p]]])
        t = np.concatenate([t_plan[p], t_roll[p][reached[p]]])
        per.append(spearmanr(r, t).statistic)
        pooled_r.append(r)
        pooled_t.append(t)
    only = spearmanr(r_roll[reached], t_roll[reached]).statistic if reached.sum() > 2 else math.nan
    return {"spearman_with_rollouts_pooled": float(spearmanr(np.concatenate(pooled_r), np.concatenate(pooled_t)).statistic),
            "spearman_with_rollouts_per_problem": float(np.nanmean(per)), "spearman_rollouts_only": float(only)}


def maps_policy_figures(policy_path: Path, config: LoopConfig, out: Path, expert_out: Path,
                        parallel: ParallelConfig | None = None, progress: bool = True) -> dict:
    """The policy alone and the expert on the generated maps of ``config.eval_families`` (the many-maps
    evaluation, :func:`~narrowpass.pipelines.map_suite.evaluate_maps`; the policy's rows under ``out``,
    the expert's under ``expert_out``, answered once for every round and resumed), per family: success,
    refused moves per query, the median path length over the robots' own shortest paths, and, on the
    queries both solved, the mean true cost ``c*`` of each and the mean of the policy's over the expert's,
    query by query (``benchmarks/protocol_table.py --cost``; on the reference map, :func:`policy_figures`
    gives the median ratio)."""
    figures = {}
    for family in config.eval_families:
        suite = config.eval_suite(family)
        expert = evaluate_maps(replace(suite, evaluation=replace(suite.evaluation, methods=EXPERT_METHOD)),
                               parallel=parallel, out=expert_out / family, progress=progress)
        mine = evaluate_maps(suite, {"policy": {"checkpoint": str(policy_path), "scaled_limit": True}}, parallel=parallel,
                             out=out / family, progress=progress)
        if [(b.map, len(b.rows)) for b in mine] != [(b.map, len(b.rows)) for b in expert]:
            raise ValueError(f"{family}: the policy's and the expert's rows are not of the same queries")
        rows, expert_rows = ([r for b in blocks for r in b.rows] for blocks in (mine, expert))
        both = [(r.true_cost, e.true_cost) for r, e in zip(rows, expert_rows)
                if r.success and e.success and math.isfinite(r.true_cost) and math.isfinite(e.true_cost)]
        s = summarize(rows)
        figures[family] = {"success": s["success_rate"], "refused_per_query": s["collisions"] / len(rows),
                           "length_over_shortest": s["relative_length"],
                           "expert_success": summarize(expert_rows)["success_rate"],
                           "both_solved": len(both),
                           "true_cost": float(np.mean([c for c, _ in both])) if both else math.nan,
                           "expert_true_cost": float(np.mean([c for _, c in both])) if both else math.nan,
                           "cost_over_expert": float(np.mean([c / e for c, e in both])) if both else math.nan}
    return figures


@dataclass
class _Split:
    """One split's problems across its maps: the pooled set and each problem's map."""

    problems: ProblemSet
    maps: ProblemMaps
    datasets: list[DemoDataset]


def _split_of(parts: list[tuple[DemoDataset, list[int] | None]], sets: list[ProblemSet], config: IRLConfig) -> _Split:
    """The :class:`_Split` of the datasets' problem sets (one per part; parts left with no problem skipped)."""
    kept = [(ds, ps) for (ds, _), ps in zip(parts, sets) if len(ps)]
    if not kept:
        return _Split(empty_problems(config), ProblemMaps([], np.zeros(0, dtype=np.int64)), [])
    models = [CollisionModel(ds.grid, ds.sim_config.robot_size, ds.sim_config.margin) for ds, _ in kept]
    map_of = np.concatenate([np.full(len(ps), m, dtype=np.int64) for m, (_, ps) in enumerate(kept)])
    return _Split(concat_problems([ps for _, ps in kept]) if len(kept) > 1 else kept[0][1], ProblemMaps(models, map_of),
                  [ds for ds, _ in kept])


class RLIRLLoop:
    """One run of the loop under ``out`` (see the module docstring): the settings checked against
    ``<out>/loop.json``, the reward's dataset, split and sample sets loaded once, and one method
    per step of a round. :func:`rl_irl_loop` runs it."""

    def __init__(self, config: LoopConfig, out: str | Path, progress: bool = True, command: str = "", workers: int = 1,
                 sample_cache: str | Path | None = None, expert_cache: str | Path | None = None) -> None:
        self.config, self.progress, self.command = config, progress, command
        self.workers, self.sample_cache, self.expert_cache = workers, sample_cache, expert_cache
        self.out = Path(out).resolve()  # the rounds' PPO runs record paths under it; a resume may spell it otherwise
        self.out.mkdir(parents=True, exist_ok=True)
        self.log_path = self.out / "loop.json"
        self.log = self._checked_log()

    def _checked_log(self) -> dict:
        """``loop.json``'s contents (a new log if none), refused when written with other settings; a
        setting newer than the log counts as its default (as a fast-learner state does)."""
        settings = _logged_settings(self.config)
        fresh = {**json.loads(json.dumps(settings)), "rounds": []}  # as it reads back
        log = json.loads(self.log_path.read_text()) if self.log_path.exists() else fresh
        defaults = {**{f.name: f.default for f in fields(LoopConfig) if f.name != "ppo"}, **_LOGGED_DEFAULTS}
        wanted = json.loads(json.dumps(settings))
        logged_loop = dict(log.get("loop") or {})
        saved = {"loop": {**{k: json.loads(json.dumps(defaults[k])) for k in wanted["loop"]
                             if k not in logged_loop and k in defaults}, **logged_loop},
                 "ppo": {k: v for k, v in saved_config(log.get("ppo") or {}).items() if k not in _SET_BY_LOOP}}
        differ = [f"{sec}.{k}" for sec in settings for k in sorted(set(wanted[sec]) | set(saved[sec]))
                  if saved[sec].get(k, "<absent>") != wanted[sec].get(k, "<absent>")]
        if differ:
            raise ConfigError("out", f"{self.log_path} was written with other settings ({', '.join(differ)}); use "
                                     f"another --out or the same settings (only rounds may change, to run more)")
        return log

    def _load(self) -> None:
        """The datasets, the starting reward's settings and split, the sample sets, the maps' collision models."""
        config = self.config
        start = config.ppo.reward_checkpoint
        # the datasets first: a missing one is refused before the checkpoint is read
        collection = load_collection(config.reward_demos) if config.across_maps else None
        single = None if config.across_maps else load_dataset(config.ppo.demos, load_observations=False)
        self.init = load_checkpoint(start)
        self.irl_cfg = self.init["config"]
        if self.irl_cfg.estimator != "choice":
            raise ConfigError("reward_checkpoint", f"{start} was trained with estimator="
                                             f"{self.irl_cfg.estimator!r}; the loop's records are the expert's choices "
                                             "among K candidates, which extend the choice estimator (narrowpass irl "
                                             "--estimator choice)")
        self.split = {k: list(self.init["meta"].get(k) or []) for k in ("train", "validation", "test")}
        if not self.split["train"] or (not self.split["test"] and not config.heldout_demos):
            raise ConfigError("reward_checkpoint", f"{start} records no training/held-out split (train it with "
                                             f"narrowpass irl --holdout > 0)")
        if collection is not None:
            datasets = self._reward_datasets(collection)
            parts = {k: dataset_parts(datasets, ids) for k, ids in self.split.items() if ids}
            if config.heldout_demos:
                parts["test"] = [(ds, None) for ds in self._heldout_datasets(datasets)]
            # the problems the fit left out for outlasting the horizon are left out again (the sample cache knows them)
            dropped: list | None = []
        else:
            recorded = self.init["meta"].get("datasets") or []
            if len(recorded) > 1:
                raise ConfigError("reward_demos", f"{start} was fitted on {len(recorded)} datasets (across maps), whose "
                                                  "pooled problems its split numbers: give them with --reward-demos")
            datasets = [single]
            parts = {k: [(datasets[0], ids)] for k, ids in self.split.items() if ids}
            dropped = None
        self.ds = datasets[0]  # the simulator and the expert of every dataset (checked)
        # what goal_bonus="auto" calibrates on: --demos, else every dataset the reward was fitted on
        self.calibration_demos: str | list[str] = config.ppo.demos or [str(f) for f, _ in collection or []]
        names = list(parts)
        flat = [p for k in names for p in parts[k]]
        built = build_problem_sets(flat, self.irl_cfg, progress=self.progress, workers=self.workers,
                                   cache=self.sample_cache, dropped=dropped)
        self.dropped = len(dropped or [])  # left out for outlasting the horizon, every split's together
        self.splits: dict[str, _Split] = {}
        for k in names:
            self.splits[k] = _split_of(parts[k], built[:len(parts[k])], self.irl_cfg)
            built = built[len(parts[k]):]
        self.sets = {k: sp.problems for k, sp in self.splits.items() if len(sp.problems)}
        if "train" not in self.sets or "test" not in self.sets:
            raise ConfigError("horizon", f"no {'training' if 'train' not in self.sets else 'held-out'} problem fits the "
                                         f"horizon of {self.irl_cfg.horizon} steps")
        self.expert = ExpertConfig.from_dict(self.ds.expert)
        self.choice_sets = random_choice_sets(self.irl_cfg)

    def _reward_datasets(self, collection: list[tuple[Path, DemoDataset]]) -> list[DemoDataset]:
        """``reward_demos`` (``collection``): the datasets the reward was fitted on, in its order, checked
        against its record."""
        check_one_expert(collection, field="reward_demos")
        recorded = self.init["meta"].get("datasets")
        mine = [json.loads(json.dumps(dataset_identity(ds))) for _, ds in collection]
        if recorded is not None and mine != [list(r) for r in recorded]:
            raise ConfigError("reward_demos", f"{self.config.ppo.reward_checkpoint} was fitted on {len(recorded)} "
                                              f"datasets that these {len(mine)} are not (map, scenario, seed, size, in "
                                              "order): give the datasets narrowpass irl --demos named, in that order")
        return [ds for _, ds in collection]

    def _heldout_datasets(self, fitted: list[DemoDataset]) -> list[DemoDataset]:
        """``heldout_demos``, refused where one is on a map the reward was fitted on (its record's, or one of
        ``fitted``, the reward's datasets), or of another expert or simulator."""
        collection = load_collection(self.config.heldout_demos)
        check_one_expert([(Path(self.config.reward_demos[0]), fitted[0]), *collection], field="heldout_demos")
        seen_maps = {r[0] for r in self.init["meta"].get("datasets") or []} | {ds.grid.fingerprint() for ds in fitted}
        for path, ds in collection:
            if ds.grid.fingerprint() in seen_maps:
                raise ConfigError("heldout_demos", f"{path} is on a map the reward was fitted on; held-out figures need "
                                                   "maps it never saw")
        return [ds for _, ds in collection]

    def kept_policy(self, r: int, previous: str) -> str:
        """The policy finished round ``r`` left (its own, or with a selection that kept it, ``previous``),
        found under ``out`` rather than by the path its record holds (written from another directory)."""
        sel = self.log["rounds"][r].get("selection")
        return previous if sel is not None and sel["kept"] == "incumbent" else str(self.out / f"round_{r}" / "ppo" /
                                                                                    "policy.pt")

    def reward_figures(self, net: torch.nn.Module, rollouts: dict[str, np.ndarray] | None) -> dict:
        """The reward's held-out figures: the validation table's (:func:`~narrowpass.irl.evaluate.validation_rows`)
        on each held-out map, pooled over the maps (:func:`~narrowpass.irl.evaluate.pooled_rows`) and, on
        several maps, per map family too (``by_family``); with ``rollouts``, Spearman with the policy's
        rollouts of the held-out problems."""
        held_out = self.splits["test"]
        keys = ("spearman_pooled", "spearman_per_problem", "epic", "dard", "heldout_loglik")
        parts = [(ds, held_out.problems.subset(np.flatnonzero(held_out.maps.map_of == m).tolist()))
                 for m, ds in enumerate(held_out.datasets)]
        groups = validation_rows_by_group(parts, {"reward": net}, self.expert.cost, self.irl_cfg.safety_radius,
                                          seed=self.config.seed, estimator=self.irl_cfg.estimator,
                                          choice_sets=self.choice_sets)
        every = [b for g in groups.values() for b in g]
        row = pooled_rows(every)[0] if len(every) > 1 else every[0][1][0]
        fig = {k: row[k] for k in keys}
        if len(every) > 1:  # several datasets (swap and follow ones may share a map): the maps counted apart
            maps_of = {name: {ds.grid.fingerprint() for ds in held_out.datasets if map_group(ds.grid.name) == name}
                       for name in groups}
            fig["maps"] = len(set().union(*maps_of.values()))
            fig["by_family"] = {name: {"maps": len(maps_of[name]), **{k: pooled_rows(g)[0][k] for k in keys}}
                                for name, g in groups.items()}
        if rollouts is not None:
            fig.update(spearman_with_rollouts(net, held_out.problems, rollouts["test_positions"],
                                              rollouts["test_reached"], held_out.maps, self.ds.sim_config,
                                              self.expert.cost, self.irl_cfg.safety_radius))
        return fig

    def draw_rollouts(self, policy_path: Path, r: int) -> dict[str, np.ndarray]:
        """Step 2: ``policy_samples`` rollouts of the policy on every problem of the split (each on its own
        map, the maps in order), with log pi."""
        policy, _ = load_masked_policy(policy_path)
        sampler = MaskedPolicyRollouts(policy, self.ds.sim_config)
        rng = np.random.default_rng([self.config.seed, r])
        n, horizon = self.config.policy_samples, self.irl_cfg.horizon
        res = {}
        for k in ("train", "validation", "test"):
            if k not in self.sets:
                res.update({f"{k}_positions": np.zeros((0, n, horizon + 1, 2, 2)), f"{k}_log_q": np.zeros((0, n)),
                            f"{k}_reached": np.zeros((0, n), dtype=bool)})
                continue
            ps = self.sets[k]

            def sample(model: CollisionModel, starts: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, ...]:
                pos, lq, reached = sampler.sample(model.grid, starts, goals, n, horizon, rng)
                p = len(starts)
                return pos.reshape(p, n, *pos.shape[1:]), lq.reshape(p, n), reached.reshape(p, n)

            pos, lq, reached = self.splits[k].maps.apply(sample, np.arange(len(ps)), ps.demo_positions[:, 0], ps.goals)
            res.update({f"{k}_positions": pos, f"{k}_log_q": lq, f"{k}_reached": reached})
        res.pop("test_log_q")
        return res

    def expert_choice_arrays(self, rollouts: dict[str, np.ndarray], r: int) -> dict[str, np.ndarray]:
        """Step 3: the expert's choice in each offered set of reached rollouts and planner draws."""
        rng = np.random.default_rng([self.config.seed, r, 1])
        size, arrays = self.irl_cfg.choice_candidates, {}
        tolerance = self.ds.sim_config.goal_tolerance
        for k in ("train", "validation"):
            if k not in self.sets:
                arrays.update({f"{k}_sets": np.zeros((0, size, self.irl_cfg.horizon + 1, 2, 2)),
                               f"{k}_chosen": np.zeros(0, dtype=np.int64), f"{k}_from_policy": np.zeros((0, size), bool),
                               f"{k}_problem": np.zeros(0, dtype=np.int64)})
                continue
            offered, problem, from_policy = offered_sets(rollouts[f"{k}_positions"], rollouts[f"{k}_reached"],
                                                         self.sets[k].sample_positions, size, rng)
            chosen = np.zeros(0, dtype=np.int64)
            if len(offered):
                costs = self.splits[k].maps.apply(
                    lambda model, pos, goals: -true_returns(pos, goals, model, self.expert.cost, tolerance), problem,
                    offered, self.sets[k].goals[problem])
                chosen = boltzmann_picks(costs, self.expert.beta, rng)
            arrays.update({f"{k}_sets": offered, f"{k}_chosen": chosen, f"{k}_from_policy": from_policy,
                           f"{k}_problem": problem})
        return arrays

    def features(self, k: str, problem: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """:func:`~narrowpass.irl.samples.problem_features` of trajectories ``positions (N, M, T + 1, 2, 2)`` with
        ``goals (N, 2, 2)``, row ``i`` on the map of split ``k``'s problem ``problem[i]``."""
        return self.splits[k].maps.apply(
            lambda model, pos, g: problem_features(model, self.ds.sim_config, pos, g, self.irl_cfg.safety_radius),
            problem, positions, goals)

    @staticmethod
    def choice_records(choices: list[dict], k: str) -> ChoiceRecords | None:
        parts = [c for c in choices if len(c[f"{k}_chosen"])]
        if not parts:
            return None
        return ChoiceRecords(np.concatenate([c[f"{k}_feats"] for c in parts]),
                             np.concatenate([c[f"{k}_chosen"] for c in parts]))

    def load_choices(self, rdir: Path) -> dict:
        """A round's records, with the features of the offered trajectories (computed once per round)."""
        c = _load_round_file(rdir / "choices.npz", (*_CHOICE_KEYS, "train_problem", "validation_problem"))
        for k in ("train", "validation"):
            pos = c[f"{k}_sets"]
            n, size = pos.shape[:2]
            if not n:
                continue
            problem = c[f"{k}_problem"]
            c[f"{k}_feats"] = self.features(k, problem, pos, self.sets[k].goals[problem])
        return c

    def select_policy(self, rdir: Path, candidate: Path, incumbent: str, r: int) -> dict:
        """Step 1b, round ``r``'s policy selection, recorded in ``<round>/selection.json``: the candidate
        is kept unless its validation success, both scenarios pooled, is lower than the incumbent's."""
        path = rdir / "selection.json"
        if path.exists():
            return json.loads(path.read_text())
        queries, first = self.config.select_queries, self.config.select_first_seed
        cand = selection_success(candidate, queries, first, self.progress)
        if not incumbent:  # round 1 from a random initialization: nothing to compare with
            inc, keep = None, True
        else:
            before = rdir.parent / f"round_{r - 1}" / "selection.json"
            inc = (json.loads(before.read_text())["kept_success"] if before.exists() else
                   selection_success(Path(incumbent), queries, first, self.progress))
            keep = sum(cand[sc] for sc in EVAL_SCENARIOS) >= sum(inc[sc] for sc in EVAL_SCENARIOS)
        sel = {"candidate_success": cand, "incumbent_success": inc, "kept": "candidate" if keep else "incumbent",
               "kept_policy": str(Path(candidate if keep else incumbent).resolve()), "kept_success": cand if keep else inc}
        atomic_write_bytes(path, json.dumps(sel, indent=2).encode())
        return sel

    def refit_reward(self, rdir: Path, reward_path: Path, choices: list[dict], r: int) -> tuple[Path, torch.nn.Module]:
        """Step 4, ``R_r``: the choice estimator on the demonstrations and every round's choices, near ``R_{r-1}``."""
        new_reward = rdir / "reward.pt"
        start_iteration = int(load_checkpoint(reward_path)["iteration"])
        if not new_reward.exists():
            _start_from(reward_path, new_reward)
        prev_net, _ = load_reward(reward_path)
        result = train(self.sets["train"], replace(self.irl_cfg, iterations=start_iteration + self.config.irl_updates),
                       new_reward, progress=self.progress, meta={**self.init["meta"], "loop_round": r,
                                                                 "command": self.command},
                       validation=self.sets.get("validation"), choices=self.choice_records(choices, "train"),
                       validation_choices=self.choice_records(choices, "validation"),
                       anchor=dict(prev_net.named_parameters()), trust_region=self.config.trust_region)
        return new_reward, result.net

    def round_record(self, r: int, rdir: Path, new_policy: Path, new_reward: Path, net: torch.nn.Module,
                     rollouts: dict[str, np.ndarray], choices: list[dict], bonus: float,
                     selection: dict | None) -> dict:
        """Step 5: round ``r``'s figures for ``loop.json``."""
        train_records = self.choice_records(choices[-1:], "train")
        with torch.no_grad():
            train = self.sets["train"]
            feats = self.features("train", np.arange(len(train)), rollouts["train_positions"], train.goals)
            r_roll = trajectory_reward(net, PackedTrajectories(feats)).numpy().astype(np.float64)
            records_ess = float(train_records.loss(net)[1].mean()) if train_records is not None else math.nan
        lq = rollouts["train_log_q"]
        this = choices[-1]
        curve = json.loads((rdir / "ppo" / "curve.json").read_text())
        return {"round": r, "policy_path": str(new_policy), "reward": str(new_reward), "goal_bonus": bonus,
                "ppo_training_success_last": training_success(curve),
                "rollouts_reached": float(rollouts["train_reached"].mean()),
                "records": int(len(this["train_chosen"])), "choice_set_size": int(self.irl_cfg.choice_candidates),
                "records_total": int(sum(len(c["train_chosen"]) for c in choices)),
                "expert_took_a_rollout": float(this["train_from_policy"][np.arange(len(this["train_chosen"])),
                                                                         this["train_chosen"]].mean())
                if len(this["train_chosen"]) else math.nan,
                "records_ess": records_ess, "log_pi_std": float(lq.std(axis=1).mean()),
                "importance_ess": float(importance_stratum_ess(r_roll, lq).mean()),
                "irl_best_iteration": int(load_checkpoint(new_reward).get("best", {}).get("iteration", -1)),
                **self.reward_figures(net, rollouts),
                **({"selection": selection} if selection is not None else {}),
                "policy": self.policy_figures(new_policy, rdir)}

    def policy_figures(self, policy: Path, rdir: Path) -> dict:
        """A round's policy figures: on the generated maps of ``eval_families`` (:func:`maps_policy_figures`,
        the rows under ``<round>/evaluation``, the expert's under ``<out>/evaluation_expert``), else on the
        reference map's held-out queries (:func:`policy_figures`)."""
        if self.config.eval_families:
            return maps_policy_figures(policy, self.config, rdir / "evaluation", self.out / "evaluation_expert",
                                       ParallelConfig(workers=self.workers), self.progress)
        return policy_figures(policy, self.config.eval_queries, self.config.eval_first_seed, self.expert_cache,
                              self.progress)

    def _write_log(self) -> None:
        atomic_write_bytes(self.log_path, _log_bytes(self.log))

    def run(self) -> Path:
        """Run (or resume) every round; returns the last round's policy checkpoint."""
        config = self.config
        if len(self.log["rounds"]) > config.rounds:  # round 0 is the start
            policy_path = config.ppo.init_policy
            for r in range(1, config.rounds + 1):
                policy_path = self.kept_policy(r, policy_path)
            return Path(policy_path)
        self._load()
        if not self.log["rounds"]:  # round 0: the starting reward (and policy)
            net0, _ = load_reward(config.ppo.reward_checkpoint)
            rec0 = {"round": 0, "reward": str(config.ppo.reward_checkpoint), **self.reward_figures(net0, None)}
            if config.across_maps:
                rec0["problems"] = {k: len(v) for k, v in self.sets.items()}
                rec0["dropped_problems"] = self.dropped
            if config.ppo.init_policy:
                rec0["policy"] = self.policy_figures(Path(config.ppo.init_policy), self.out / "round_0")
            self.log["rounds"].append(rec0)
            self._write_log()
        reward_path, policy_path = Path(config.ppo.reward_checkpoint), config.ppo.init_policy
        choices: list[dict] = []
        for r in range(1, config.rounds + 1):
            rdir = self.out / f"round_{r}"
            rdir.mkdir(exist_ok=True)
            if r < len(self.log["rounds"]):  # finished earlier: its records still count
                choices.append(self.load_choices(rdir))
                reward_path, policy_path = rdir / "reward.pt", self.kept_policy(r, str(policy_path))
                continue
            # 1. PPO on R_{r-1} from the previous policy
            bonus = config.ppo.goal_bonus
            if config.calibrates_goal_bonus:
                bonus = round(calibrated_goal_bonus("learned", reward_path, self.calibration_demos, config.ppo.gamma), 3)
            ppo_cfg = round_learner(config, r, str(reward_path), str(policy_path), bonus)
            new_policy = train_fast_ppo(ppo_cfg, rdir / "ppo", progress=self.progress, command=self.command)
            selection = None
            if config.select_queries:  # 1b. keep the new policy only where it is no worse on validation queries
                selection = self.select_policy(rdir, new_policy, str(policy_path), r)
                new_policy = new_policy if selection["kept"] == "candidate" else Path(policy_path)
            # 2. rollouts of the new policy, with log pi(tau)
            roll_path = rdir / "rollouts.npz"
            if not roll_path.exists():
                save_npz_arrays(roll_path, **self.draw_rollouts(new_policy, r))
            rollouts = _load_round_file(roll_path, _ROLLOUT_KEYS)
            # 3. the expert's choices among the reached rollouts and planner draws
            choice_path = rdir / "choices.npz"
            if not choice_path.exists():
                save_npz_arrays(choice_path, **self.expert_choice_arrays(rollouts, r))
            choices.append(self.load_choices(rdir))
            # 4. R_r, near R_{r-1}; 5. the round's figures
            new_reward, net = self.refit_reward(rdir, reward_path, choices, r)
            self.log["rounds"].append(self.round_record(r, rdir, new_policy, new_reward, net, rollouts, choices, bonus,
                                                        selection))
            self._write_log()
            plot_loop({self.out.name: self.log}, self.out / "loop.png")
            reward_path, policy_path = new_reward, str(new_policy)
        return Path(policy_path)


def rl_irl_loop(config: LoopConfig, out: str | Path, progress: bool = True, command: str = "", workers: int = 1,
                sample_cache: str | Path | None = None, expert_cache: str | Path | None = None) -> Path:
    """Run (or resume) the loop; returns the last round's policy checkpoint. ``config.ppo``: the fast
    learner's settings (reward shaping, normalization, guidance, resets, ...) and the loop's start
    (:class:`~narrowpass.pipelines.config.LoopConfig`); ``sample_cache``: the IRL sample cache
    (``narrowpass irl --sample-cache``); ``expert_cache``: where the expert's reference costs of
    the evaluation queries are kept."""
    return RLIRLLoop(config, out, progress, command, workers, sample_cache, expert_cache).run()
