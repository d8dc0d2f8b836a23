"""Reward checkpoints: ``g_theta``, its optimizer, the :class:`~narrowpass.irl.config.IRLConfig`
it was trained with, the training history and, with validation problems, the best state so far.

They are written atomically (:func:`save_checkpoint`) and read without unpickling arbitrary
objects (``torch.load(weights_only=True)``, :func:`load_checkpoint`); :func:`load_reward` gives
the network. :func:`narrowpass.irl.maxent.train` resumes from one.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from narrowpass.core.errors import NarrowpassError
from narrowpass.core.fileio import atomic_write_bytes, load_torch_file
from narrowpass.irl.config import IRLConfig
from narrowpass.irl.features import NUM_FEATURES
from narrowpass.irl.networks import reward_network

if TYPE_CHECKING:
    import torch


class CheckpointError(NarrowpassError, ValueError):
    """A reward checkpoint is missing, truncated or does not fit; the message names the file."""


def save_checkpoint(path: Path, net: torch.nn.Module, optimizer: torch.optim.Optimizer, iteration: int, config: IRLConfig,
                    history: list[dict], meta: dict, best: dict | None = None) -> None:
    """Write a reward checkpoint (``g_theta`` and its optimizer) atomically; :func:`load_reward` reads it.

    ``best`` (``{"model": state_dict, "iteration": int, "val_loss": float}``) is the state with the
    lowest validation loss so far, when training watches validation problems.
    """
    import torch

    buf = io.BytesIO()
    state = {"format": "narrowpass-reward", "version": 1, "model": net.state_dict(),
             "optimizer": optimizer.state_dict(), "iteration": iteration, "config": json.dumps(asdict(config)),
             "history": json.dumps(history), "meta": json.dumps(meta)}
    if best is not None:
        state["best"] = best
    torch.save(state, buf)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict:
    """Read a reward checkpoint (never unpickles arbitrary objects: ``weights_only=True``)."""
    path = Path(path)
    ck = load_torch_file(path, "reward checkpoint", CheckpointError)
    if not isinstance(ck, dict) or ck.get("format") != "narrowpass-reward" or ck.get("version") != 1:
        raise CheckpointError(f"{path}: not a narrowpass reward checkpoint (format/version)")
    ck["config"] = IRLConfig(**json.loads(ck["config"]))
    ck["history"] = json.loads(ck["history"])
    ck["meta"] = json.loads(ck["meta"])
    return ck


def load_reward(path: str | Path) -> tuple[torch.nn.Module, IRLConfig]:
    """The reward network ``g_theta`` of a checkpoint, in eval mode, and its config: the state with
    the best validation loss when it was trained with validation problems, else the last one."""
    ck = load_checkpoint(path)
    net = reward_network(NUM_FEATURES, ck["config"].hidden, ck["config"].architecture, ck["config"].pin_shaping)
    try:
        net.load_state_dict(ck["best"]["model"] if "best" in ck else ck["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit the network: {exc}") from exc
    return net.eval(), ck["config"]
