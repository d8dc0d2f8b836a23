"""Behaviour cloning of the fast learner's masked policy (:mod:`narrowpass.rl.masked_policy`) on
demonstrations: a baseline, the start of DAgger (:mod:`narrowpass.rl.dagger`) and of PPO on a
swapped-in reward (``init_policy``).

Every (observation, action) pair of every robot while it is still on its way (steps before it
first reaches its goal; waiting steps included, they are how the expert lets the other robot
pass) is a sample: its observation re-rendered at the policy's view size, its label the action of
the policy's action set nearest to the demonstrated velocity among those the robot's own mask
allows (:func:`masked_demonstration_steps`). The loss is the label's cross-entropy under the
masked categorical, the distribution the policy acts with, minimized by minibatch Adam; the best
epoch on a held-out split of whole demonstrations is kept.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from narrowpass.core.errors import ConfigError, NarrowpassError
from narrowpass.core.fileio import load_npz_arrays
from narrowpass.core.scalars import ScalarLog, tensorboard_folder
from narrowpass.demos import load_datasets
from narrowpass.rl import torch_threads
from narrowpass.rl.config import BCConfig
from narrowpass.rl.masked_policy import MaskedPolicy, masked_log_probs, save_masked_policy
from narrowpass.world.actions import nearest_valid_action, valid_action_mask
from narrowpass.world.geodesic import guidance_geodesic
from narrowpass.world.geometry import CollisionModel

if TYPE_CHECKING:
    from collections.abc import Callable

    from narrowpass.demos.dataset import DemoDataset
    from narrowpass.world.actions import ActionSet


def demonstration_steps(dataset: DemoDataset, episodes: list[int] | None = None,
                        view_pixels: int | None = None) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """``(observations {"image": (N, 4, P, P) uint8, "goal": (N, 3)}, actions (N, 2) in units of vmax,
    index (N, 3) = (episode, step, robot))`` of every robot step before its first arrival. Images
    are re-rendered at ``view_pixels`` (100, 50 or 25; default the dataset's own)."""
    cfg = dataset.sim_config
    images, goals, actions, index = [], [], [], []
    for e in episodes if episodes is not None else range(len(dataset)):
        ep = dataset.episodes[e]
        img, g = dataset.robot_observations(e, view_pixels)
        d = np.linalg.norm(ep.positions - ep.goals, axis=-1)  # (T + 1, 2)
        for i in range(2):
            arrived = np.flatnonzero(d[:, i] <= cfg.goal_tolerance)
            n = min(len(ep.actions), int(arrived[0]) if arrived.size else len(ep.actions))
            images.append(img[:n, i])
            goals.append(g[:n, i])
            actions.append(ep.actions[:n, i] / cfg.vmax)
            index.append(np.stack([np.full(n, e), np.arange(n), np.full(n, i)], axis=1))
    return ({"image": np.concatenate(images), "goal": np.concatenate(goals).astype(np.float32)},
            np.concatenate(actions).astype(np.float32), np.concatenate(index).astype(np.int64))


def split_demonstrations(n: int, config: BCConfig, rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """``(training, validation)`` demonstration indices: a seeded split of whole demonstrations."""
    order = rng.permutation(n)
    n_val = int(round(config.validation * n))
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


def _fit(policy: torch.nn.Module, n: int, loss: Callable[[np.ndarray], torch.Tensor],
         validation: tuple[int, Callable[[np.ndarray], torch.Tensor]] | None, config: BCConfig,
         rng: np.random.Generator, progress: bool, scalars: ScalarLog | None = None, first_epoch: int = 0) -> list[dict]:
    """Minibatch Adam on ``loss(rows)`` over ``n`` samples for ``config.epochs`` epochs, keeping the
    epoch with the best summed validation log-likelihood ``validation = (m, log_lik(rows))``; each
    epoch's record also goes to ``scalars`` (``bc/*`` at epoch ``first_epoch + epoch``)."""
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr)
    best, best_state, history = -np.inf, None, []
    bar = tqdm(range(config.epochs), desc="behaviour cloning", unit="epoch", disable=not progress)
    for epoch in bar:
        policy.train()
        perm = rng.permutation(n)
        losses = []
        for start in range(0, len(perm), config.batch_size):
            value = loss(perm[start:start + config.batch_size])
            opt.zero_grad()
            value.backward()
            opt.step()
            losses.append(float(value.detach()))
        rec = {"epoch": epoch + 1, "train_nll": float(np.mean(losses))}
        if validation is not None:
            m, log_lik = validation
            policy.eval()
            with torch.no_grad():
                total = sum(float(log_lik(np.arange(s, min(s + 1024, m)))) for s in range(0, m, 1024))
            rec["val_log_lik"] = total / m
            if rec["val_log_lik"] > best:
                best = rec["val_log_lik"]
                best_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        history.append(rec)
        if scalars is not None:
            scalars.add("bc", {k: v for k, v in rec.items() if k != "epoch"}, first_epoch + epoch + 1)
        bar.set_postfix({k: f"{v:.3f}" for k, v in rec.items() if k != "epoch"})
    if best_state is not None:
        policy.load_state_dict(best_state)
    return history


def masked_demonstration_steps(dataset: DemoDataset, episodes: list[int], actions: ActionSet, view_pixels: int,
                               mask_rule: str = "any", guidance: bool = False, guidance_field: str = "shrunk"
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(images (N, 4, P, P) uint8, goal (N, 3 or 5), masks (N, K), targets (N,))`` of every robot step of
    :func:`demonstration_steps`: each robot's own valid-action mask where it stood
    (:func:`~narrowpass.world.actions.valid_action_mask`, the other robot parked once it has arrived) and
    the valid action nearest to the demonstrated velocity. ``guidance``: the goal input carries the
    robot's guidance direction too, as :class:`~narrowpass.rl.vec_env.RobotSlotVecEnv` gives it, along
    ``guidance_field`` (:func:`~narrowpass.world.geodesic.guidance_geodesic`)."""
    return masked_demonstration_samples(dataset, episodes, actions, view_pixels, mask_rule, guidance, guidance_field)[:4]


def masked_demonstration_samples(dataset: DemoDataset, episodes: list[int], actions: ActionSet, view_pixels: int,
                                 mask_rule: str = "any", guidance: bool = False,
                                 guidance_field: str = "shrunk") -> tuple[np.ndarray, ...]:
    """:func:`masked_demonstration_steps` and, fifth, each row's ``(episode, step, robot)`` index ``(N, 3)``."""
    cfg = dataset.sim_config
    obs, velocity, index = demonstration_steps(dataset, episodes, view_pixels)
    model = CollisionModel(dataset.grid, cfg.robot_size, cfg.margin)
    positions = np.empty((len(index), 2, 2))
    active = np.empty((len(index), 2), dtype=bool)
    goal = obs["goal"]
    if guidance:
        guide = guidance_geodesic(model, guidance_field)
        goal = np.concatenate([goal, np.zeros((len(goal), 2), dtype=np.float32)], axis=1)
    for e in np.unique(index[:, 0]):
        ep = dataset.episodes[e]
        rows = np.flatnonzero(index[:, 0] == e)
        d = np.linalg.norm(ep.positions - ep.goals, axis=-1) <= cfg.goal_tolerance  # (T + 1, 2)
        first = np.where(d.any(axis=0), d.argmax(axis=0), len(d))  # first arrival per robot
        positions[rows] = ep.positions[index[rows, 1]]
        active[rows] = index[rows, 1][:, None] < first[None, :]
        if guidance:  # one episode at a time: the guidance field holds a bounded number of goals
            goal[rows, 3:] = guide.guide(positions[rows, index[rows, 2]], ep.goals[index[rows, 2]])
    mask = valid_action_mask(model, positions, active, actions, cfg.step_length, mask_rule)[np.arange(len(index)),
                                                                                            index[:, 2]]
    targets = nearest_valid_action(actions.velocities, velocity, mask)  # both in units of vmax
    return obs["image"], goal, mask, targets, index


STEP_FIELDS = ("image", "goal", "mask", "target")
"""A labelled robot step's arrays: its uint8 view(s) ``(C, P, P)``, goal input ``(G,)``, valid-action mask ``(K,)``
and the action it was labelled with (the rows :func:`fit_masked_steps` reads)."""


class LabelFileError(NarrowpassError, ValueError):
    """A file of labelled robot steps is missing, truncated or holds something else; the message names it."""


def load_labelled_steps(paths: Sequence[str | Path] | str | Path) -> dict[str, np.ndarray]:
    """The labelled robot steps of ``.npz`` files (arrays :data:`STEP_FIELDS`, one row per step; others are not
    read), concatenated: each path a file or a folder of them (in name order; the local
    fallback's labels, :mod:`narrowpass.pipelines.fallback_labels`). A missing, truncated or foreign
    file, or files of different inputs (views, goal input, action set), is a :class:`LabelFileError` naming it."""
    files: list[Path] = []
    for p in [paths] if isinstance(paths, (str, Path)) else paths:
        p = Path(p)
        files += sorted(p.glob("*.npz")) if p.is_dir() else [p]
    if not files:
        raise LabelFileError(f"{paths}: no label file (.npz) there")
    parts = [load_npz_arrays(f, STEP_FIELDS, "label file of robot steps", LabelFileError) for f in files]
    for f, part in zip(files, parts):
        n = len(part["target"])
        if any(len(part[k]) != n for k in STEP_FIELDS) or part["image"].ndim != 4 or part["mask"].ndim != 2:
            raise LabelFileError(f"{f}: its arrays do not hold one row per labelled robot step")
        kinds = {"image": part["image"].dtype == np.uint8, "mask": part["mask"].dtype == bool,
                 "target": np.issubdtype(part["target"].dtype, np.integer),
                 "goal": np.issubdtype(part["goal"].dtype, np.floating)}
        if not all(kinds.values()):
            raise LabelFileError(f"{f}: {', '.join(k for k, ok in kinds.items() if not ok)} of another type than a "
                                 "labelled step's (uint8 views, float goal inputs, bool masks, integer targets)")
        shapes = tuple(part[k].shape[1:] for k in ("image", "goal", "mask"))
        first = tuple(parts[0][k].shape[1:] for k in ("image", "goal", "mask"))
        if shapes != first:
            raise LabelFileError(f"{f}: rows of views, goal inputs and masks {shapes}, {files[0]} has {first}")
        if n and ((part["target"] < 0).any() or (part["target"] >= part["mask"].shape[1]).any()
                  or not part["mask"][np.arange(n), part["target"]].all()):
            raise LabelFileError(f"{f}: a target that is not one of its row's valid actions")
    return {k: np.concatenate([p[k] for p in parts]) for k in STEP_FIELDS}


def behaviour_cloning(policy: MaskedPolicy, dataset: DemoDataset, config: BCConfig | None = None,
                      progress: bool = True, scalars: ScalarLog | None = None) -> list[dict]:
    """Fit a :class:`~narrowpass.rl.masked_policy.MaskedPolicy` in place by the cross-entropy of the
    demonstrated action under the masked categorical (the distribution it acts with)."""
    config = config or BCConfig()
    rng = np.random.default_rng(config.seed)
    train_ids, val_ids = split_demonstrations(len(dataset), config, rng)
    pc = policy.config
    train = masked_demonstration_steps(dataset, train_ids, pc.actions, pc.view_pixels, pc.mask_rule, pc.guidance,
                                       pc.guidance_field)
    val = (masked_demonstration_steps(dataset, val_ids, pc.actions, pc.view_pixels, pc.mask_rule, pc.guidance,
                                      pc.guidance_field)
           if val_ids else None)
    return fit_masked_steps(policy, train, val, config, rng, progress, scalars)


def fit_masked_steps(policy: MaskedPolicy, train: tuple[np.ndarray, ...], validation: tuple[np.ndarray, ...] | None,
                     config: BCConfig, rng: np.random.Generator, progress: bool = True,
                     scalars: ScalarLog | None = None, first_epoch: int = 0) -> list[dict]:
    """Minimize the masked cross-entropy of labelled steps ``(images, goal, masks, targets)`` (as
    :func:`masked_demonstration_steps` returns them) in place, keeping the epoch with the best
    log-likelihood on ``validation`` (the same four arrays) when given; returns the epochs' records."""
    def tensors(steps: tuple[np.ndarray, ...]) -> tuple[torch.Tensor, ...]:
        return tuple(torch.from_numpy(np.ascontiguousarray(x)) for x in steps)

    def log_lik(data: tuple[torch.Tensor, ...], idx: np.ndarray) -> torch.Tensor:
        img, goal, mask, target = (x[torch.from_numpy(idx)] for x in data)
        logits, _ = policy(img, goal)
        return masked_log_probs(logits, mask).gather(1, target[:, None]).sum()

    tr = tensors(train)
    val = tensors(validation) if validation is not None else None
    return _fit(policy, len(tr[3]), lambda idx: -log_lik(tr, idx) / len(idx),
                None if val is None else (len(val[3]), lambda idx: log_lik(val, idx)), config, rng, progress,
                scalars, first_epoch)


def train_bc(config: BCConfig, out: str | Path, progress: bool = True, command: str = "",
             threads: int | None = 1) -> Path:
    """Behaviour cloning of a fresh masked policy (the fast learner's network, ``config.policy``) on
    ``config.demos`` and ``config.more_demos`` (datasets of one map, simulator and expert:
    :func:`narrowpass.demos.load_datasets`; the validation split is drawn over all their
    demonstrations); writes and returns ``<out>/policy.pt``. Nothing is saved before the fit ends:
    an interrupted run starts over. ``threads``: torch intra-op threads while fitting (1, as the
    fast learner: torch's default oversubscribes a busy machine's cores; ``None`` leaves the
    setting alone); the caller's setting is given back."""
    if not config.demos:
        raise ConfigError("demos", "behaviour cloning learns from demonstrations: give demos")
    paths = config.datasets
    ds = load_datasets(paths, load_observations=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        policy = MaskedPolicy(config.policy)
    t0 = time.perf_counter()
    with torch_threads(threads), ScalarLog(tensorboard_folder(out)) as scalars:  # bc/train_nll, bc/val_log_lik
        history = behaviour_cloning(policy, ds, config, progress=progress, scalars=scalars)
    path = Path(out) / "policy.pt"
    record = {k: v for k, v in asdict(config).items() if k not in ("demos", "more_demos")}
    save_masked_policy(path, policy.eval(), {"command": command, "algo": "bc", "fit_s": time.perf_counter() - t0,
                                             "config": {**record, "demos": paths[0] if len(paths) == 1 else paths},
                                             "history": history})
    return path
