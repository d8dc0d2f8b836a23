"""Maximum-Entropy deep IRL in continuous state and action spaces (docs/irl.md; seed eq. 1-5).

Model. For one problem (starts, goals) the demonstrations' action sequences have density
``P(a) = exp(R_theta(zeta(a))) / Z(theta)`` with the reward summed over robots and steps

``R_theta(zeta) = sum_{t=1..T} sum_i g_theta(f_i(s_t))``

(``g_theta`` a small MLP, or an additive model, over the per-robot features of
:mod:`narrowpass.irl.features`; a fixed horizon ``T`` with the absorbing goal: trajectories are
padded with their last state, a robot at its goal has no more actions, and once both robots are
at their goals the episode is over and the remaining steps earn nothing,
:func:`~narrowpass.irl.loss.live_steps`; so
``R = -beta c*`` is the true reward, ``c*`` summed over the executed steps as the expert does).

Estimator (Guided Cost Learning form). ``Z`` is estimated per problem by self-normalized
importance sampling from a proposal ``q`` with an exact density
(:class:`~narrowpass.irl.proposals.PathTrackerMixture`):

``L(theta) = mean_problems [ -R_theta(zeta_demo) + log mean_j exp(R_theta(tau_j) - log q(tau_j)) ]``

plus weight decay. ``-L`` estimates the demonstrations' mean log-likelihood (up to the estimate
of ``log Z``). The weights ``w_j ∝ exp(R(tau_j) - log q(tau_j))`` are reported through their
effective sample size ``ESS = 1 / sum_j w_j^2`` (1 = one sample carries everything, J = uniform).

Base measure (``proposal="planner"``). The density above is relative to Lebesgue measure on
action sequences, under which the noise-free demonstrations are extreme points: the fit can
raise their likelihood without bound by rewarding whatever tells smooth from noisy motion, and
the importance weights of tracker samples are degenerate (the benchmark measures both). The
Boltzmann expert of :mod:`narrowpass.experts.expert` instead chooses among draws of its planner,
``P(demo = tau) ∝ p_plan(tau) exp(-beta c*(tau))``, which is MaxEnt *relative to the planner's
distribution* ``p_plan``. With samples that are fresh draws of the same planner (same cost-aware
smoothing, speed and execution, :func:`~narrowpass.irl.samples.planner_samples`) the density relative to that base
measure is ``q = 1`` (``log q = 0``), and the same loss is relative-entropy IRL's estimator
(Boularias, Kober & Peters 2011), with ``R = -beta c*`` the truth.

Finite choice sets (``estimator="choice"``, with ``proposal="planner"``). The expert does not
tilt ``p_plan`` over an unlimited pool: it draws ``K`` candidates (``ExpertConfig.candidates``)
and picks one with probability ``exp(R) / sum_{k<=K} exp(R_k)``, ``R = -beta c*``. Marginally
over the ``K - 1`` candidates it did not pick (i.i.d. draws of ``p_plan``, unseen), the density of
the demonstration relative to ``p_plan`` is exactly

``P(demo) / p_plan(demo) = K E_{S ~ p_plan^(K-1)} [ exp(R(demo)) / (exp(R(demo)) + sum_{tau in S} exp(R(tau))) ]``

(the conditional-logit / McFadden choice model with sampled alternatives). The expectation is
estimated with ``choice_sets`` random subsets ``S`` of the problem's fresh planner samples
(:func:`~narrowpass.irl.loss.random_choice_sets`), and the loss is the negative mean log of the estimate. It is the
tilt model above as ``K -> infinity``; for the expert's ``K = 8`` the tilt model is misspecified
(the true reward's held-out tilt log-likelihood is *below* a flat reward's, see docs/irl.md),
while this one is the expert's own model. A flat reward scores 0 under every estimator.

The seed's Alg. 1 is kept as ``estimator="unweighted"``: ``log sum exp R`` over the sample set
*with the demonstration added* and no ``1/q`` correction. It learns roughly ``r - log q`` of the
sampler, which is biased whenever the samples are not uniform.

Biased planner samples (``proposal_tilt = alpha > 0``, with ``proposal="planner"``). Fresh planner
draws are uniform relative to the base measure, so there the two estimators coincide. An
adaptive sampler concentrates on promising paths instead; :func:`~narrowpass.irl.samples.tilt_planner_samples` stands for
one: it resamples each problem's ``J`` draws with replacement with probabilities
``p_j ∝ exp(-alpha L_j)`` (``L`` the executed path length of both robots, m), whose density
relative to the drawn pool is exactly ``q_j = J p_j``. The importance-weighted estimator then
still estimates the pool's ``Z``; the unweighted one learns about ``R + alpha L``.

Samples may come from several proposals, each with its own exact density (the trackers here, the
policy of :class:`~narrowpass.pipelines.policy_proposal.PolicyProposal` through
:func:`~narrowpass.irl.samples.with_samples`); the estimate is then stratified (see there).

Training (:func:`train`, this module) is full-batch Adam over all problems; samples are drawn
once per call (the proposals do not depend on ``theta``); checkpoints are written atomically every
``checkpoint_every`` iterations and ``train`` resumes from one (``torch.load(weights_only=True)``),
also to train further with a larger ``iterations`` (the RL-IRL loop of :mod:`narrowpass.pipelines.rl_irl_loop`
does so with new samples).

The pieces, in the order the data flows: :mod:`narrowpass.irl.config` (the settings),
:mod:`narrowpass.irl.samples` (demonstrations, proposal samples and features per problem, the
sample cache, parallel sampling), :mod:`narrowpass.irl.networks` (``g_theta``),
:mod:`narrowpass.irl.loss` (returns and the estimators' loss), :mod:`narrowpass.irl.checkpoint`
(reward checkpoints) and this module (training).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from narrowpass.core.scalars import ScalarLog, tensorboard_folder
from narrowpass.irl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from narrowpass.irl.config import IRLConfig
from narrowpass.irl.features import NUM_FEATURES
from narrowpass.irl.loss import ChoiceRecords, irl_loss, loss_inputs, random_choice_sets
from narrowpass.irl.networks import reward_network
from narrowpass.irl.samples import ProblemSet


@dataclass
class TrainResult:
    net: object
    history: list[dict] = field(default_factory=list)


def resumable_checkpoint(out: str | Path, config: IRLConfig, meta: dict | None = None) -> dict | None:
    """The checkpoint at ``out`` that :func:`train` with ``config`` (and ``meta``'s ``datasets``, ``train``
    and ``validation`` problems) resumes from, ``None`` if there is none; :class:`CheckpointError` if it
    is unreadable or was trained with other settings or problems (cheap: call it before the work)."""
    out = Path(out)
    if not out.exists():
        return None
    ck = load_checkpoint(out)
    if {**asdict(ck["config"]), "iterations": 0} != {**asdict(config), "iterations": 0}:
        raise CheckpointError(f"{out}: it was trained with other settings; remove it or pass the same settings "
                              f"(only iterations may change, to train further)")
    for key, what in (("datasets", "datasets (maps, scenarios, seeds)"), ("train", "train problems"),
                      ("validation", "validation problems")):
        if meta and key in meta and key in ck["meta"] and list(meta[key]) != list(ck["meta"][key]):
            raise CheckpointError(f"{out}: it was trained on other {what}; remove it or use the same data and split")
    return ck


def train(problems: ProblemSet, config: IRLConfig, out: str | Path | None = None, resume: bool = True,
          progress: bool = True, meta: dict | None = None, validation: ProblemSet | None = None,
          choices: ChoiceRecords | None = None, validation_choices: ChoiceRecords | None = None,
          anchor: dict | None = None, trust_region: float = 0.0) -> TrainResult:
    """Fit ``g_theta`` on ``problems`` by minimizing the estimator's loss; checkpoint to ``out``.

    With ``validation`` problems, their loss is recorded at every update (``val_loss``) and the
    returned network is the one with the lowest validation loss (early stopping; it is kept in
    the checkpoint as ``best``, which :func:`~narrowpass.irl.checkpoint.load_reward` reads).

    ``choices`` (:class:`~narrowpass.irl.loss.ChoiceRecords`, the RL-IRL loop's expert choices among
    observed sets) join the loss, each record weighing as much as one problem's demonstration:
    ``(P L_demos + N L_choices) / (P + N)``, and ``validation_choices`` the validation loss alike.
    ``trust_region > 0`` adds ``trust_region * sum (theta - anchor)^2`` over the parameters
    (``anchor``: a state dict, e.g. the previous round's reward), a proximal step. The
    initial weights are drawn with ``torch.manual_seed(config.seed)`` inside
    ``torch.random.fork_rng``, so the caller's random state is left as it was.
    """
    import torch

    with torch.random.fork_rng(devices=[]):  # the initial weights are seeded; the caller's random state stays
        torch.manual_seed(config.seed)
        net = reward_network(NUM_FEATURES, config.hidden, config.architecture, config.pin_shaping)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict] = []
    start = 0
    best: dict | None = None
    out = Path(out) if out is not None else None
    ck = resumable_checkpoint(out, config, meta) if out is not None and resume else None
    if ck is not None:
        net.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        start, history = int(ck["iteration"]), ck["history"]
        best = ck.get("best") if validation is not None else None  # a best state means something only with validation

    demo, samp, log_q, demo_log_q = loss_inputs(problems)
    val = loss_inputs(validation) if validation is not None else None
    sets = random_choice_sets(config)
    if trust_region and anchor is None:
        raise ValueError("a trust region needs the anchor parameters")
    anchored = {k: v.detach().clone() for k, v in anchor.items()} if trust_region else {}

    def total_loss(inputs: tuple, records: ChoiceRecords | None) -> tuple[torch.Tensor, torch.Tensor]:
        loss, ess = irl_loss(net, *inputs, config.estimator, sets)
        if records is not None and len(records):
            p, n = inputs[2].shape[0], len(records)
            loss = (p * loss + n * records.loss(net)[0]) / (p + n)
        return loss, ess
    bar = tqdm(range(start, config.iterations), desc="IRL", unit="update", disable=not progress, initial=start,
               total=config.iterations)
    scalars = ScalarLog(tensorboard_folder(out) if out is not None else None)  # irl/loss, irl/ess_mean, ...
    for it in bar:
        t0 = time.perf_counter()
        optimizer.zero_grad()
        loss, ess = total_loss((demo, samp, log_q, demo_log_q), choices)
        rec = {"iteration": it + 1, "loss": float(loss.detach()), "ess_mean": float(ess.mean()), "ess_min": float(ess.min())}
        if anchored:
            loss = loss + trust_region * sum(((prm - anchored[k]) ** 2).sum() for k, prm in net.named_parameters())
        if val is not None:  # the same parameters as "loss": before this update's step
            with torch.no_grad():
                rec["val_loss"] = float(total_loss(val, validation_choices)[0])
            if best is None or rec["val_loss"] < best["val_loss"]:
                best = {"model": {k: v.detach().clone() for k, v in net.state_dict().items()}, "iteration": it,
                        "val_loss": rec["val_loss"]}
        loss.backward()
        optimizer.step()
        rec["seconds"] = time.perf_counter() - t0
        history.append(rec)
        scalars.add("irl", {k: v for k, v in rec.items() if k != "iteration"}, it + 1)
        bar.set_postfix(loss=f"{rec['loss']:.3f}", ess=f"{rec['ess_mean']:.1f}")
        if val is not None and it + 1 == config.iterations:  # the final state too
            with torch.no_grad():
                final = float(total_loss(val, validation_choices)[0])
            if final < best["val_loss"]:
                best = {"model": {k: v.detach().clone() for k, v in net.state_dict().items()}, "iteration": it + 1,
                        "val_loss": final}
        if out is not None and ((it + 1) % config.checkpoint_every == 0 or it + 1 == config.iterations):
            save_checkpoint(out, net, optimizer, it + 1, config, history, meta or {}, best)
            scalars.flush()
    scalars.close()
    if best is not None:
        net.load_state_dict(best["model"])
    return TrainResult(net.eval(), history)
