"""Memory as a stack of past views: each robot's input is its own last ``k`` views, newest first.

A reactive policy sees one instant: two robots that meet head-on in a single-lane corridor cannot
tell from it whether they are backing out or just arrived, so neither commits to backing out far
enough (issue 31). With ``MaskedPolicyConfig.frames = k`` the policy's image input is the robot's
own views at steps ``t, t - 1, ..., t - k + 1`` concatenated along the channel axis (``4 k``
channels; channels ``4 j .. 4 j + 3`` are the view ``j`` steps ago). At an episode's first step
there are no older views: they are copies of the first one (the robot stood still before it
started), and each later step shifts one real view in. The policy stays decentralized: the stack
holds only the robot's own past views, nothing of the other robot's inputs or plan.

:class:`FrameStack` is the one implementation, a batch-first ring buffer of ``n`` slots; everything
that feeds a policy with memory goes through it: :class:`FrameStackVecEnv` around the training
envs (:class:`~narrowpass.rl.vec_env.RobotSlotVecEnv`, :class:`~narrowpass.rl.map_mix.MapMixVecEnv`,
whose observation dicts are the same: :func:`stack_frames`), the policy planner's loop
(:mod:`narrowpass.pipelines.policy_planner`) and the observations an ONNX export is checked on
(:func:`narrowpass.rl.export.record_inputs`). ``frames = 1`` is the policy of one view: nothing is
wrapped and nothing is copied, so it runs exactly as before the option existed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from narrowpass.core.errors import check_number
from narrowpass.rl.vec_env import StepReturn, VecEnv, VecEnvWrapper

STATE_PREFIX = "frame_stack."
"""Keys of :meth:`FrameStackVecEnv.state` that are the stack's, beside the wrapped env's own."""


class FrameStack:
    """The last ``frames`` views ``(C, P, P)`` of each of ``slots`` slots (module docstring).

    One ring of ``frames`` entries per slot, ``buffer (slots, frames, C, P, P)`` uint8, all slots
    sharing the write position ``head`` (the newest entry): a slot whose episode starts has all its
    entries set to its first view, so where its ring begins does not matter and one position serves
    every slot. :meth:`push` writes a step's views and returns the stacked inputs (the first push
    of a new stack starts every slot on its view, as :meth:`reset`), :meth:`peek` the stacked inputs
    with other newest views without storing them (an episode's last observation, after which the
    slot starts afresh)."""

    def __init__(self, slots: int, frames: int, view_shape: tuple[int, ...]) -> None:
        check_number("slots", slots, positive=True, integer=True)
        check_number("frames", frames, positive=True, integer=True)
        self.frames = int(frames)
        self.buffer = np.zeros((slots, frames, *view_shape), dtype=np.uint8)
        self.head = 0
        self.started = False  # False until a reset, a push or a state: the first push then starts every slot

    @property
    def slots(self) -> int:
        return len(self.buffer)

    def _order(self) -> np.ndarray:
        """Ring entries from the newest to the oldest."""
        return (self.head - np.arange(self.frames)) % self.frames

    def _flat(self, stacked: np.ndarray) -> np.ndarray:
        """``(n, frames, C, P, P)`` as the policy's input ``(n, frames C, P, P)``."""
        return stacked.reshape(len(stacked), -1, *stacked.shape[3:])

    def reset(self, views: np.ndarray) -> np.ndarray:
        """Start every slot afresh on its first view, ``views (slots, C, P, P)``: every entry a copy of
        it. Returns every slot's stacked input."""
        self.buffer[:] = views[:, None]
        self.started = True
        return self.stacked()

    def push(self, views: np.ndarray, reset: np.ndarray | None = None) -> np.ndarray:
        """Each slot's view of this step ``(slots, C, P, P)`` becomes its newest; slots where ``reset``
        (bool ``(slots,)``) is true start a new episode with it (:meth:`reset`). Returns the stacked
        inputs ``(slots, frames C, P, P)``, a new array."""
        if not self.started:
            return self.reset(views)
        self.head = (self.head + 1) % self.frames
        self.buffer[:, self.head] = views
        if reset is not None and reset.any():
            self.buffer[reset] = views[reset][:, None]
        return self.stacked()

    def stacked(self) -> np.ndarray:
        """Every slot's input now, ``(slots, frames C, P, P)``, newest view first (a new array)."""
        return self._flat(self.buffer[:, self._order()])

    def peek(self, views: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """The inputs of ``slots`` (indices) had their views of this step been ``views (n, C, P, P)``,
        newest first, without storing them: ``(n, frames C, P, P)``."""
        older = self.buffer[slots][:, self._order()[:-1]]
        return self._flat(np.concatenate([views[:, None], older], axis=1))

    def state(self) -> dict[str, np.ndarray | int]:
        return {"buffer": self.buffer.copy(), "head": int(self.head)}

    def set_state(self, state: dict[str, Any]) -> None:
        buffer = np.asarray(state["buffer"], dtype=np.uint8)
        if buffer.shape != self.buffer.shape:
            raise ValueError(f"a frame stack of shape {buffer.shape}, this one's is {self.buffer.shape}")
        self.buffer[:] = buffer
        self.head = int(state["head"]) % self.frames
        self.started = True


def stacked_space(space: spaces.Dict, frames: int) -> spaces.Dict:
    """A slot's observation space ``space`` with its ``image`` ``(C, P, P)`` as ``frames`` views stacked ``(frames C, P, P)``."""
    c, *pixels = space["image"].shape
    return spaces.Dict({**space.spaces, "image": spaces.Box(0, 255, (frames * c, *pixels), dtype=np.uint8)})


class FrameStackVecEnv(VecEnvWrapper):
    """A :class:`~narrowpass.rl.vec_env.VecEnv` of robot slots whose ``image`` observation is each slot's
    own last ``frames`` views (module docstring); the rest of the observation, rewards, dones and
    infos are the wrapped env's. A slot's stack starts afresh where its episode does (``dones``);
    ``info["terminal_observation"]["image"]`` is the episode's last observation stacked with the
    episode's earlier views. :meth:`state` and :meth:`set_state` carry the stack, so a run resumes
    exactly; attributes it does not have are the wrapped env's (``sim``, ``action_masks``, ``live``)."""

    def __init__(self, venv: VecEnv, frames: int) -> None:
        super().__init__(venv)
        check_number("frames", frames, positive=True, integer=True)
        self.frames = int(frames)
        self.observation_space = stacked_space(venv.observation_space, self.frames)
        self.stack = FrameStack(venv.num_envs, self.frames, venv.observation_space["image"].shape)

    def _stacked(self, obs: dict[str, np.ndarray], image: np.ndarray) -> dict[str, np.ndarray]:
        return {**obs, "image": image}

    def reset(self) -> dict[str, np.ndarray]:
        obs = self.venv.reset()
        return self._stacked(obs, self.stack.reset(obs["image"]))

    def step_wait(self) -> StepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        ended = np.flatnonzero(dones)
        if ended.size:  # the last observation of each episode that ended, stacked before its slot starts afresh
            last = np.stack([infos[k]["terminal_observation"]["image"] for k in ended])
            for k, image in zip(ended.tolist(), self.stack.peek(last, ended), strict=True):
                infos[k]["terminal_observation"] = {**infos[k]["terminal_observation"], "image": image}
        return self._stacked(obs, self.stack.push(obs["image"], reset=np.asarray(dones, dtype=bool))), rewards, dones, infos

    def state(self) -> dict[str, Any]:
        """The wrapped env's :meth:`state` and the stack's (keys :data:`STATE_PREFIX` ...)."""
        return {**self.venv.state(), **{STATE_PREFIX + k: v for k, v in self.stack.state().items()}}

    def set_state(self, state: dict[str, Any]) -> dict[str, np.ndarray]:
        """Restore a :meth:`state`; returns the stacked observation the last step (or reset) returned.
        A state whose stack does not end in the wrapped env's views is a :class:`ValueError`."""
        obs = self.venv.set_state({k: v for k, v in state.items() if not k.startswith(STATE_PREFIX)})
        self.stack.set_state({k[len(STATE_PREFIX):]: v for k, v in state.items() if k.startswith(STATE_PREFIX)})
        image = self.stack.stacked()
        if not np.array_equal(image[:, :obs["image"].shape[1]], obs["image"]):
            raise ValueError("the frame stack's newest views are not the environment's: a state of another run")
        return self._stacked(obs, image)


def stack_frames(venv: VecEnv, frames: int) -> VecEnv:
    """``venv`` with each slot's last ``frames`` views as its image (:class:`FrameStackVecEnv`); ``venv``
    itself for ``frames = 1``."""
    return venv if frames == 1 else FrameStackVecEnv(venv, frames)
