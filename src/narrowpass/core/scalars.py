"""Live training curves: a run's scalars written for TensorBoard beside its JSON records.

Every learner (PPO, behaviour cloning, DAgger, IRL) keeps its curve as JSON under its ``--out``
(the record a figure is read from); :class:`ScalarLog` writes the same numbers, as they are made,
as TensorBoard event files in ``<out>/tensorboard/`` (:func:`tensorboard_folder`; beside a
checkpoint file ``<out>``, as IRL's, in ``<out>.tensorboard/``), so that ``tensorboard --logdir``
on it (or on the parent of several runs) shows them while the run goes on. Tags are ``<group>/<name>``
(``train/success``, ``loss/policy``, ``irl/loss``). A resumed run opens a new event file and goes on
from the step of its checkpoint; the steps it redoes (those after the last checkpoint of the
stopped run) then appear twice in TensorBoard, the JSON record holds them once.

The writer is TensorBoard's own (``tensorboard.summary.Writer``, no TensorFlow); the
``tensorboard`` package comes with the ``rl`` and ``irl`` extras. Without it the run trains as
before, with one warning, and only the JSON records are written.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

FOLDER = "tensorboard"


def tensorboard_folder(out: str | Path) -> Path:
    """Where a run's event files go: ``<out>/tensorboard`` for a run folder, ``<out>.tensorboard``
    beside a run's single checkpoint file (a path with a suffix, e.g. ``reward.pt``)."""
    out = Path(out)
    return out.with_name(out.name + "." + FOLDER) if out.suffix else out / FOLDER


class ScalarLog:
    """Scalars of one run in ``folder`` (``enabled=False`` or ``folder=None``: writes nothing)."""

    def __init__(self, folder: str | Path | None, enabled: bool = True) -> None:
        self.folder = Path(folder) if folder is not None else None
        self._writer: Any = None
        if self.folder is None or not enabled:
            return
        try:
            from tensorboard.summary import Writer
        except ModuleNotFoundError:
            warnings.warn("tensorboard is not installed, so this run writes no live curves (its JSON record is "
                          "written as always): pip install 'narrowpass[rl]'", stacklevel=2)
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(str(self.folder))

    @property
    def active(self) -> bool:
        return self._writer is not None

    def add(self, group: str, values: Mapping[str, Any], step: int) -> None:
        """``group/name`` for each numeric, finite value of ``values`` at ``step`` (others are skipped)."""
        if self._writer is None:
            return
        for name, value in values.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                continue
            self._writer.add_scalar(f"{group}/{name}", float(value), step=int(step))

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> ScalarLog:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()


def read_scalars(folder: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of the event files in ``folder`` (a run's ``tensorboard/``), in
    file and step order: what TensorBoard shows, read back for tests and scripts."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.util import tensor_util

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(Path(folder).glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(path)).Load():
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((int(event.step), float(tensor_util.make_ndarray(value.tensor))))
    return out
