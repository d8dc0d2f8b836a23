"""A masked policy as an ONNX file a robot stack can load, and a runner of that file (the ``onnx`` extra).

:func:`export_onnx` writes the actor of a masked-policy checkpoint (:mod:`narrowpass.rl.masked_policy`)
as one ONNX graph with a dynamic batch axis; :class:`OnnxPolicy` runs such a file with ONNX Runtime.
docs/policy-contract.md is the manual: what each input holds, in which units and frame.

The graph (``B`` observations, ``P`` view pixels, ``K`` actions)
    inputs ``view`` uint8 ``(B, C, P, P)`` (``C = 4``; ``4 k`` for a policy with memory,
    ``MaskedPolicyConfig.frames = k``: the robot's own last ``k`` views, newest first,
    :mod:`narrowpass.rl.frame_stack`), ``goal`` float32 ``(B, 3)``, ``guidance`` float32 ``(B, 2)``
    (only for a policy trained with guidance, ``MaskedPolicyConfig.guidance``) and ``mask`` bool
    ``(B, K)``; outputs ``logits`` float32 ``(B, K)`` (the network's, before the mask: what
    :meth:`MaskedPolicy.forward` gives), ``log_probs`` float32 ``(B, K)`` (``log pi`` of the masked
    categorical, :func:`~narrowpass.rl.masked_policy.masked_log_probs`: ``-inf`` outside the mask)
    and ``action`` int64 ``(B,)`` (the most probable valid action, the first of equals). The mask is
    an input applied inside the graph, so that no caller can forget it: a policy trained with the
    mask has never learnt to avoid the moves it removes. The scaling of the view (1/255) and of the
    goal distance (``tanh(d / 5 m)``) are inside the graph too: a caller passes what the simulator
    renders. The critic is left out (acting needs no value).
Metadata (``metadata_props`` of the model)
    ``narrowpass.format`` (:data:`ONNX_FORMAT`), ``narrowpass.version``, ``narrowpass.policy_config``
    (the :class:`MaskedPolicyConfig` as JSON), ``narrowpass.contract`` (the figures of
    :func:`policy_contract` as JSON: control period, speeds, view size, the action table) and the
    checkpoint's name and SHA-256.

The export checks itself before it writes: ONNX Runtime's outputs on observations recorded in
the simulator (:func:`record_inputs`, two seeded queries of the reference map) must match torch's,
logits within :data:`PARITY_TOLERANCE`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn as nn

from narrowpass.core.errors import ConfigError, NarrowpassError, check_choice, check_number, check_seed, require
from narrowpass.core.fileio import atomic_write_bytes, check_output_path
from narrowpass.planning.space import PlanningProblem
from narrowpass.rl.config import POLICY_RUNTIMES, MaskedPolicyConfig
from narrowpass.rl.frame_stack import FrameStack
from narrowpass.rl.masked_policy import (
    GOAL_DISTANCE_SCALE,
    MaskedPolicy,
    MaskedPolicyController,
    NumpyForward,
    PolicyCheckpointError,
    load_masked_policy,
    masked_log_probs,
)
from narrowpass.world.actions import valid_action_mask
from narrowpass.world.geodesic import GUIDE_SLACK, GUIDE_STEP, guidance_geodesic
from narrowpass.world.problems import draw_problem
from narrowpass.world.sim import FINE_VIEW_PIXELS, NUM_CHANNELS, SimConfig, TwoRobotSim

ONNX_FORMAT = "narrowpass-masked-policy-onnx"
ONNX_VERSION = 1
OPSET = 18
"""ONNX opset of the exported graph, written in the file format of ONNX 1.13 (IR version 8), which
ONNX Runtime 1.14 and later read."""
OUTPUTS = ("logits", "log_probs", "action")
PARITY_TOLERANCE = 1e-5
"""Largest difference of a logit between ONNX Runtime and torch that :func:`export_onnx` accepts."""
VIEW_CHANNELS = ("obstacles", "the other robot", "the robot's own goal", "the other robot's goal")
"""What channel ``c`` of the view holds (:mod:`narrowpass.world.sim`)."""
_EXTRA = "onnx"


class OnnxExportError(NarrowpassError, RuntimeError):
    """The exported graph does not give the torch model's outputs (the message says by how much)."""


def input_names(config: MaskedPolicyConfig) -> tuple[str, ...]:
    """The graph's inputs, in order: ``guidance`` only for a policy that takes it."""
    return ("view", "goal", "guidance", "mask") if config.guidance else ("view", "goal", "mask")


def policy_contract(config: MaskedPolicyConfig, sim: SimConfig | None = None) -> dict[str, Any]:
    """The figures a robot stack needs to feed and obey the policy, read from the code: the world it
    was trained in is ``sim`` (default: the simulator's defaults at the policy's view size, as the
    learners make it). Stored in the exported file as ``narrowpass.contract``."""
    sim = sim or SimConfig(view_pixels=config.view_pixels)
    return {
        "inputs": list(input_names(config)),
        "outputs": list(OUTPUTS),
        "view_channels": list(VIEW_CHANNELS),
        "view_pixels": config.view_pixels,
        "frames": config.frames,
        "view_size_m": sim.view_size,
        "metres_per_pixel": sim.view_size / config.view_pixels,
        "fine_samples_per_pixel": (FINE_VIEW_PIXELS // config.view_pixels) ** 2,
        "goal_distance_scale_m": GOAL_DISTANCE_SCALE,
        "guidance": config.guidance,
        "guidance_lattice_step_m": GUIDE_STEP,
        "guidance_field": config.guidance_field,
        "guidance_robot_shrink_m": GUIDE_SLACK if config.guidance_field == "shrunk" else 0.0,
        "mask_rule": config.mask_rule,
        "dt_s": sim.dt,
        "vmax_m_per_s": sim.vmax,
        "step_length_m": sim.step_length,
        "robot_size_m": sim.robot_size,
        "goal_tolerance_m": sim.goal_tolerance,
        "velocities_m_per_s": (config.actions.velocities * sim.vmax).tolist(),
        "stop_action": config.actions.stop,
    }


class PolicyInputs(NamedTuple):
    """Observations of ``B`` robots in the graph's terms (:func:`input_names`)."""

    view: np.ndarray  # uint8 (B, C, P, P), C = config.channels
    goal: np.ndarray  # float32 (B, 3)
    guidance: np.ndarray | None  # float32 (B, 2), None for a policy without guidance
    mask: np.ndarray  # bool (B, K)

    def network_goal(self) -> np.ndarray:
        """The goal input of :class:`MaskedPolicy` ``(B, G)``: ``goal`` with ``guidance`` appended."""
        return self.goal if self.guidance is None else np.concatenate([self.goal, self.guidance], axis=1)


class PolicyOutputs(NamedTuple):
    """What the graph returns for ``B`` observations (module docstring)."""

    logits: np.ndarray  # float32 (B, K)
    log_probs: np.ndarray  # float32 (B, K), -inf outside the mask
    action: np.ndarray  # int64 (B,)


def record_inputs(policy: MaskedPolicy, problems: Sequence[PlanningProblem], count: int, seed: int = 0,
                  max_steps: int = 400) -> PolicyInputs:
    """``count`` robot observations recorded while ``policy`` solves ``problems`` in turn in the simulator,
    as the policy planner runs it (:mod:`narrowpass.pipelines.policy_planner`: each robot on its own
    view, goal, guidance and mask, actions sampled with ``np.random.default_rng(seed)``; with memory
    the views stacked as there, :class:`~narrowpass.rl.frame_stack.FrameStack`), both robots every step,
    a robot parked at its goal included (or kept controlled there, as the policy was trained:
    ``parked_at_goal``). Raises :class:`ConfigError` naming ``problems``
    when their episodes end before ``count`` observations."""
    check_number("count", count, positive=True, integer=True)
    check_seed("seed", seed)
    cfg = policy.config
    controller = MaskedPolicyController(policy)
    rng = np.random.default_rng(seed)
    parts: list[tuple[np.ndarray, ...]] = []
    recorded = 0
    for problem in problems:
        sim_config = SimConfig(robot_size=problem.robot_size, margin=problem.margin, view_pixels=cfg.view_pixels,
                               max_steps=max_steps, absorbing_goal=cfg.parked_at_goal)
        sim = TwoRobotSim(problem.grid, sim_config, num_envs=1)
        sim.reset(problem.starts[None], problem.goals[None])
        geodesic = guidance_geodesic(sim.collision_model, cfg.guidance_field) if cfg.guidance else None
        stack = FrameStack(2, cfg.frames, (NUM_CHANNELS, cfg.view_pixels, cfg.view_pixels)) if cfg.frames > 1 else None
        while not sim.done[0] and recorded < count:
            images, goal = sim.observe()
            if stack is not None:
                images = stack.push(images[0])[None]
            mask = valid_action_mask(sim.collision_model, sim.positions, sim.active, cfg.actions,
                                     sim_config.step_length, cfg.mask_rule)
            guidance = (None if geodesic is None
                        else geodesic.guide(sim.positions[0], sim.goals[0]).astype(np.float32)[None])
            network_goal = goal if guidance is None else np.concatenate([goal, guidance], axis=-1)
            parts.append((images[0], goal[0], mask[0]) + (() if guidance is None else (guidance[0],)))
            recorded += 2
            sim.step(controller.velocities[controller(images, network_goal, mask, rng)] * sim_config.vmax)
        if recorded >= count:
            break
    if recorded < count:
        raise ConfigError("problems", f"their episodes gave {recorded} observations, fewer than the {count} asked")
    view, goal, mask = (np.concatenate([p[k] for p in parts])[:count] for k in range(3))
    guidance = np.concatenate([p[3] for p in parts])[:count] if cfg.guidance else None
    return PolicyInputs(view, goal.astype(np.float32), guidance, mask)


class _ActorGraph(nn.Module):
    """The policy's actor with the mask applied: the function that is exported."""

    def __init__(self, policy: MaskedPolicy) -> None:
        super().__init__()
        self.policy = policy

    def outputs(self, view: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        logits = self.policy.actor(self.policy.trunk(view, goal))
        log_probs = masked_log_probs(logits, mask)
        return logits, log_probs, log_probs.argmax(dim=-1)

    def forward(self, view: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.outputs(view, goal, mask)


class _GuidedActorGraph(_ActorGraph):
    def forward(self, view: torch.Tensor, goal: torch.Tensor, guidance: torch.Tensor,
                mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.outputs(view, torch.cat([goal, guidance], dim=1), mask)


def _require_onnx(what: str) -> None:
    require(what, _EXTRA, "onnx", "onnxruntime")


def export_onnx(checkpoint: str | Path, out: str | Path, check_observations: int = 256, seed: int = 0) -> Path:
    """Write the policy of the masked-policy ``checkpoint`` to ``out`` (``.onnx``) as the graph of the
    module docstring, atomically, and return ``out``.

    Before writing, ONNX Runtime runs the graph on ``check_observations`` observations recorded in
    the simulator (:func:`record_inputs` on the reference map's swap and follow queries drawn with
    ``seed``): :class:`OnnxExportError` unless every logit is within :data:`PARITY_TOLERANCE` of
    torch's and the graph's actions are the most probable valid ones. A bad ``out`` is refused
    before any work (:class:`ConfigError` naming ``out``), an unreadable checkpoint by
    :class:`PolicyCheckpointError` naming it; nothing is written then.
    """
    out = check_output_path("out", out, suffixes=(".onnx",))
    check_number("check_observations", check_observations, positive=True, integer=True)
    check_seed("seed", seed)
    _require_onnx("exporting a policy to ONNX")
    checkpoint = Path(checkpoint)
    policy, _ = load_masked_policy(checkpoint)
    data = _graph_bytes(policy, checkpoint.name, hashlib.sha256(checkpoint.read_bytes()).hexdigest())
    problems = [PlanningProblem(d.grid, d.starts, d.goals)
                for d in (draw_problem("narrow_passage", scenario, seed) for scenario in ("swap", "follow"))]
    inputs = record_inputs(policy, problems, check_observations, seed)
    got = OnnxPolicy.from_bytes(data, f"the export of {checkpoint}").run(*inputs[:2], inputs.mask, inputs.guidance)
    with torch.no_grad():
        want = policy(torch.from_numpy(inputs.view), torch.from_numpy(inputs.network_goal()))[0].numpy()
    gap = float(np.abs(got.logits - want).max())
    best = np.where(inputs.mask, got.logits, -np.inf).argmax(axis=1)
    if not gap <= PARITY_TOLERANCE or not np.array_equal(got.action, best):
        raise OnnxExportError(f"{checkpoint}: the ONNX graph differs from the torch model on {len(want)} recorded "
                              f"observations (largest logit difference {gap:.2e}, tolerance {PARITY_TOLERANCE:g}; "
                              f"{int((got.action != best).sum())} actions differ); nothing written to {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, data)
    return out


def _graph_bytes(policy: MaskedPolicy, checkpoint_name: str, digest: str) -> bytes:
    """The serialized ONNX model of ``policy`` (the module docstring's graph and metadata; the
    checkpoint's file name and SHA-256 as given), checked by ONNX's checker, not yet run."""
    import onnx

    config = policy.config
    names = input_names(config)
    graph = (_GuidedActorGraph if config.guidance else _ActorGraph)(policy).eval()
    p, k = config.view_pixels, config.actions.size
    example = {"view": torch.zeros(2, config.channels, p, p, dtype=torch.uint8), "goal": torch.zeros(2, 3),
               "guidance": torch.zeros(2, 2), "mask": torch.ones(2, k, dtype=torch.bool)}
    batch = torch.export.Dim("batch")
    torch_onnx_log = logging.getLogger("torch.onnx")
    level = torch_onnx_log.level
    torch_onnx_log.setLevel(logging.ERROR)  # the exporter logs optional operator sets it skips (torchvision's)
    try:
        with warnings.catch_warnings():  # and warns of its own internals; the result is checked below
            warnings.simplefilter("ignore")
            program = torch.onnx.export(graph, tuple(example[n] for n in names), input_names=list(names),
                                        output_names=list(OUTPUTS), dynamic_shapes={n: {0: batch} for n in names},
                                        opset_version=OPSET, dynamo=True, verbose=False)
    finally:
        torch_onnx_log.setLevel(level)
    model = program.model_proto
    # the oldest file format that holds this opset (the exporter writes its newest): older runtimes read it
    model.ir_version = onnx.helper.find_min_ir_version_for(list(model.opset_import), True)
    model.doc_string = "narrowpass masked policy (actor, mask applied); contract: docs/policy-contract.md"
    metadata = {"narrowpass.format": ONNX_FORMAT, "narrowpass.version": str(ONNX_VERSION),
                "narrowpass.policy_config": json.dumps(asdict(config)),
                "narrowpass.contract": json.dumps(policy_contract(config)),
                "narrowpass.checkpoint": checkpoint_name, "narrowpass.checkpoint_sha256": digest}
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    return model.SerializeToString()


class OnnxForward:
    """The actor's logits of a :class:`MaskedPolicy` by ONNX Runtime (one thread), a drop-in for
    :class:`~narrowpass.rl.masked_policy.NumpyForward` (``runtime="onnx"`` of
    :class:`~narrowpass.rl.masked_policy.MaskedPolicyController`): the network is exported in memory
    (the graph of :func:`export_onnx`, a few seconds once per controller) and only its ``logits``
    output is asked for, the caller masking and sampling as with NumPy's logits. Before use it runs
    on :data:`CHECK_OBSERVATIONS` seeded random observations: :class:`OnnxExportError` unless every
    logit is within :data:`PARITY_TOLERANCE` of :class:`NumpyForward`'s, relative to the largest
    logit where that exceeds 1 (random views give logits of hundreds; on recorded ones the
    tolerance is absolute, tests/test_policy_runtime.py). ONNX Runtime is called
    directly (no input checks: the controller passes the simulator's arrays), 25-40 us for two
    observations where :meth:`OnnxPolicy.run` adds its checks (docs/results/policy-step.md)."""

    CHECK_OBSERVATIONS = 16

    def __init__(self, policy: MaskedPolicy) -> None:
        _require_onnx("the policy's ONNX runtime (runtime='onnx')")
        digest = hashlib.sha256(b"".join(t.detach().numpy().tobytes() for t in policy.state_dict().values())).hexdigest()
        self._runner = OnnxPolicy.from_bytes(_graph_bytes(policy, "(in memory)", digest), "the policy's ONNX graph")
        self._session = self._runner._session
        self._guided = policy.config.guidance
        self._masks: dict[int, np.ndarray] = {}
        rng = np.random.default_rng(0)
        n, p = self.CHECK_OBSERVATIONS, policy.config.view_pixels
        view = np.where(rng.random((n, policy.config.channels, p, p)) < 0.2, 255, 0).astype(np.uint8)
        goal = rng.uniform(-1.0, 1.0, (n, policy.config.goal_size)).astype(np.float32)
        want = NumpyForward(policy)(view, goal)
        gap = float(np.abs(self(view, goal) - want).max())
        scale = max(1.0, float(np.abs(want).max()))  # random views give logits far larger than real ones
        if not gap <= PARITY_TOLERANCE * scale:
            raise OnnxExportError(f"the policy's ONNX graph differs from its NumPy forward pass by {gap:.2e} "
                                  f"(tolerance {PARITY_TOLERANCE:g} x {scale:.3g}) on {n} observations")

    def __call__(self, images: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``(B, K)`` float32 logits of uint8 images ``(B, C, P, P)`` and goals ``(B, G)``."""
        b = len(images)
        mask = self._masks.get(b)
        if mask is None:  # the logits do not depend on the mask: one all-valid mask per batch size
            mask = self._masks[b] = np.ones((b, self._runner.actions.size), dtype=np.bool_)
        goal = np.ascontiguousarray(goal, dtype=np.float32)
        feeds = {"view": np.ascontiguousarray(images, dtype=np.uint8), "goal": np.ascontiguousarray(goal[:, :3]),
                 "mask": mask}
        if self._guided:
            feeds["guidance"] = np.ascontiguousarray(goal[:, 3:5])
        return self._session.run(_LOGITS, feeds)[0]


_LOGITS = ["logits"]


def policy_forward(policy: MaskedPolicy, runtime: str = "numpy") -> NumpyForward | OnnxForward:
    """The forward pass of ``policy``'s actor by ``runtime`` (:data:`~narrowpass.rl.config.POLICY_RUNTIMES`),
    the ``forward`` of :class:`~narrowpass.rl.masked_policy.MaskedPolicyController`: a callable
    ``(images (B, C, P, P) uint8, goal (B, G)) -> logits (B, K) float32``, :class:`NumpyForward` or
    :class:`OnnxForward` (:class:`~narrowpass.core.errors.MissingDependencyError`, one line naming
    the extra, without it). A hand-written compiled forward pass (Numba, the convolutions as loops
    over their non-zero inputs) was measured and not kept: 57-82 us for both robots against NumPy's
    66-97 us in the same runs on the loaded development machine."""
    check_choice("runtime", runtime, POLICY_RUNTIMES)
    return OnnxForward(policy) if runtime == "onnx" else NumpyForward(policy)


class OnnxPolicy:
    """An exported policy (:func:`export_onnx`) run by ONNX Runtime on the CPU with ``threads`` threads.

    Loading refuses, in one line naming the file, anything that is not such an export: a missing or
    unreadable file, another kind of file, another ONNX model, or one whose graph does not have the
    inputs and outputs its own metadata promises. :meth:`run` gives the graph's outputs
    (:class:`PolicyOutputs`), :meth:`act` an action per robot. ``config`` is the policy's
    :class:`MaskedPolicyConfig`, ``contract`` the figures of :func:`policy_contract`.
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        path = Path(path)
        if path.is_dir():
            raise PolicyCheckpointError(f"{path}: is a folder, not an ONNX policy file")
        if not path.is_file():
            raise PolicyCheckpointError(f"{path}: file does not exist")
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise PolicyCheckpointError(f"{path}: cannot be read: {exc.strerror or exc}") from exc
        self._load(data, str(path), threads)

    @classmethod
    def from_bytes(cls, data: bytes, name: str, threads: int = 1) -> OnnxPolicy:
        """The policy of a serialized ONNX model; ``name`` stands for the file in messages."""
        runner = cls.__new__(cls)
        runner._load(data, name, threads)
        return runner

    def _load(self, data: bytes, name: str, threads: int) -> None:
        check_number("threads", threads, positive=True, integer=True)
        _require_onnx("running an ONNX policy")
        import onnx
        import onnxruntime
        from google.protobuf.message import DecodeError

        self.name = name
        try:
            model = onnx.load_model_from_string(data)
        except (DecodeError, ValueError, RuntimeError) as exc:
            raise PolicyCheckpointError(f"{name}: not an ONNX model (truncated, or another kind of file): "
                                        f"{_first_line(exc)}") from exc
        meta = {p.key: p.value for p in model.metadata_props}
        if meta.get("narrowpass.format") != ONNX_FORMAT:
            raise PolicyCheckpointError(f"{name}: not a narrowpass policy exported to ONNX (no "
                                        f"narrowpass.format = {ONNX_FORMAT!r} in its metadata)")
        if meta.get("narrowpass.version") != str(ONNX_VERSION):
            raise PolicyCheckpointError(f"{name}: ONNX policy version {meta.get('narrowpass.version')!r}; this "
                                        f"narrowpass reads version {ONNX_VERSION}")
        try:
            self.config = MaskedPolicyConfig(**json.loads(meta["narrowpass.policy_config"]))
            self.contract: dict[str, Any] = json.loads(meta["narrowpass.contract"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PolicyCheckpointError(f"{name}: unreadable narrowpass metadata: {_first_line(exc)}") from exc
        self.meta = meta
        self._check_signature(model)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: ORT warns about shapes of empty batches
        try:
            self._session = onnxruntime.InferenceSession(data, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT's own exception types (Fail, InvalidGraph, ...) share no base class
            raise PolicyCheckpointError(f"{name}: ONNX Runtime cannot load it: {_first_line(exc)}") from exc
        self.actions = self.config.actions
        self.velocities = self.actions.velocities * float(self.contract["vmax_m_per_s"])
        """``float64 (K, 2)``: action ``a``'s velocity ``(vx, vy)`` in m/s, in the map's frame."""

    def _check_signature(self, model: Any) -> None:
        """Refuse a graph whose inputs and outputs are not those of :attr:`config` (module docstring)."""
        from onnx import TensorProto

        p, k = self.config.view_pixels, self.config.actions.size
        want_in = {"view": (TensorProto.UINT8, (self.config.channels, p, p)), "goal": (TensorProto.FLOAT, (3,)),
                   "guidance": (TensorProto.FLOAT, (2,)), "mask": (TensorProto.BOOL, (k,))}
        want_out = {"logits": (TensorProto.FLOAT, (k,)), "log_probs": (TensorProto.FLOAT, (k,)),
                    "action": (TensorProto.INT64, ())}
        for kind, values, names, want in (("inputs", model.graph.input, input_names(self.config), want_in),
                                          ("outputs", model.graph.output, OUTPUTS, want_out)):
            got = {v.name: (v.type.tensor_type.elem_type,
                            tuple(d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim))
                   for v in values}
            expected = {n: (want[n][0], (None, *want[n][1])) for n in names}
            if got != expected:
                raise PolicyCheckpointError(f"{self.name}: its graph's {kind} {_describe(got)} are not those of the "
                                            f"policy its metadata names ({_describe(expected)})")

    def run(self, view: np.ndarray, goal: np.ndarray, mask: np.ndarray,
            guidance: np.ndarray | None = None) -> PolicyOutputs:
        """The graph's outputs for ``B`` observations: ``view`` uint8 ``(B, C, P, P)`` (``C = 4 frames``), ``goal``
        ``(B, 3)``, ``mask`` bool ``(B, K)`` and, for a guided policy, ``guidance`` ``(B, 2)``."""
        p, k = self.config.view_pixels, self.actions.size
        view = _checked("view", view, np.uint8, (self.config.channels, p, p))
        b = len(view)
        feeds = {"view": view, "goal": _checked("goal", goal, np.float32, (3,), b),
                 "mask": _checked("mask", mask, np.bool_, (k,), b)}
        if self.config.guidance:
            if guidance is None:
                raise ConfigError("guidance", "this policy takes each robot's guidance direction (B, 2); none given")
            feeds["guidance"] = _checked("guidance", guidance, np.float32, (2,), b)
        elif guidance is not None:
            raise ConfigError("guidance", "this policy was trained without the guidance input; pass None")
        return PolicyOutputs(*self._session.run(list(OUTPUTS), feeds))

    __call__ = run

    def act(self, view: np.ndarray, goal: np.ndarray, mask: np.ndarray, guidance: np.ndarray | None = None,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """Action indices ``(B,)``: drawn from the masked categorical with ``rng``, as the policy planner
        acts by default, or the most probable valid action when ``rng`` is None. Velocities in m/s
        are ``self.velocities[index]``."""
        out = self.run(view, goal, mask, guidance)
        if rng is None:
            return out.action
        cdf = np.cumsum(np.exp(out.log_probs.astype(np.float64)), axis=1)
        u = rng.random((len(cdf), 1)) * cdf[:, -1:]
        return np.minimum((cdf <= u).sum(axis=1), cdf.shape[1] - 1)


def _checked(field: str, value: np.ndarray, dtype: type, shape: tuple[int, ...], batch: int | None = None) -> np.ndarray:
    """``value`` as a contiguous ``dtype`` array ``(B, *shape)``, or :class:`ConfigError` naming ``field``.
    Floats are cast to float32; the view and the mask must already have their dtype (a float view
    or an integer mask is a caller's mistake the cast would hide)."""
    a = np.asarray(value)
    ok_dtype = a.dtype == dtype or (dtype is np.float32 and np.issubdtype(a.dtype, np.floating))
    if not ok_dtype or a.ndim != len(shape) + 1 or a.shape[1:] != shape or (batch is not None and len(a) != batch):
        rows = "B" if batch is None else str(batch)
        want = f"{np.dtype(dtype).name} ({', '.join([rows, *map(str, shape)])})"
        raise ConfigError(field, f"must be {want}, got {a.dtype.name} {a.shape}")
    return np.ascontiguousarray(a, dtype=dtype)


def _describe(signature: dict[str, tuple[int, tuple]]) -> str:
    from onnx import TensorProto

    return ", ".join(f"{n} {TensorProto.DataType.Name(t).lower()} {tuple('B' if d is None else d for d in s)}"
                     for n, (t, s) in signature.items())


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines() or [type(exc).__name__])[0][:200] if text else type(exc).__name__


__all__ = ["ONNX_FORMAT", "OnnxExportError", "OnnxForward", "OnnxPolicy", "PolicyInputs", "PolicyOutputs", "export_onnx",
           "input_names", "policy_contract", "policy_forward", "record_inputs"]
