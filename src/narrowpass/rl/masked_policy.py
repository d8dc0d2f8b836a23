"""The fast learner's shared per-robot policy: a masked categorical over a fixed set of velocities.

Network (:class:`MaskedPolicy`): the robot's uint8 view ``(4, P, P)`` (scaled by 1/255 inside; with
``frames = k`` its own last ``k`` views stacked, ``(4 k, P, P)`` newest first, :mod:`narrowpass.rl.frame_stack`),
an encoder chosen by option, and the goal vector ``(ux, uy, tanh(d / 5 m))`` appended (with
``guidance=True`` also the robot's own guidance direction ``(gx, gy)``, :mod:`narrowpass.world.geodesic`); a shared
feature layer, then an actor head (one logit per action of :class:`~narrowpass.world.actions.ActionSet`)
and a critic head (the value).

* ``encoder="small"`` (for the 25 x 25 area-averaged view): ``conv 4x4/2 (8) -> conv 3x3/2 (16)
  -> linear 128``, 0.16 M multiply-adds per observation.
* ``encoder="nature"``: the layout of the Nature DQN encoder (``8x8/4 (16) -> 4x4/2 (32) ->
  3x3/2 (32) -> linear 128``, the CNN of the removed Stable-Baselines3 learner) for 100 or 50
  pixel views, 3.7 M multiply-adds at 100 pixels; kept to compare against.

Distribution: with ``l`` the logits and ``M`` the robot's own valid-action mask
(:func:`narrowpass.world.actions.valid_action_mask`), ``pi(a | o) = exp(l_a) / sum_{b in M} exp(l_b)``
for ``a in M`` and 0 otherwise. :func:`masked_log_probs` computes ``log pi`` exactly (invalid
actions get ``-inf``) and :func:`masked_entropy` ``-sum_{a in M} pi_a log pi_a``: the density
of the action actually sampled, which is what PPO's ratio and entropy bonus need. Why a masked
categorical and not a Gaussian restricted to the valid set: the valid set of a robot at a
corridor's lip is a union of boxes whose normalizer has no closed form, while a categorical's
is a sum over the mask, exact and cheap; 25 velocities cover the moves at 0.05 m resolution.

Execution: :class:`MaskedPolicyController` runs the policy for both robots of a world with a
NumPy forward pass (:class:`NumpyForward`, the same arithmetic as the torch model to 1e-5, tested),
because torch's per-call overhead (~150 us) dwarfs this network at a batch of two (or by ONNX
Runtime, :func:`narrowpass.rl.export.policy_forward`), and draws the actions in one compiled call
(:func:`masked_choice`). The PPO
update runs :meth:`MaskedPolicy.update_forward`, the same function computed channels-last with a
faster backward on one CPU thread, on minibatches of :class:`ChannelsLastImages` (with fused Adam,
1.3 to 1.9 x the plain training step on the shared development machine, ``benchmarks/policy_update.py``).
Checkpoints (:func:`save_masked_policy`, :func:`load_masked_policy`) hold tensors and a JSON
header only, read with ``weights_only=True``.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import asdict, fields, replace
from pathlib import Path

import numba
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from narrowpass.core.errors import ConfigError, NarrowpassError, check_choice, check_number
from narrowpass.core.fileio import atomic_write_bytes, load_torch_file
from narrowpass.rl.config import ENCODERS, MaskedPolicyConfig, conv_output

GOAL_DISTANCE_SCALE = 5.0
"""Metres: the network reads the goal distance ``d`` as ``tanh(d / GOAL_DISTANCE_SCALE)``."""
CHECKPOINT_FORMAT = "narrowpass-masked-policy"
REMOVED_FORMATS = {"narrowpass-policy": "a squashed-Gaussian policy of the Stable-Baselines3 learner, which narrowpass "
                                        "no longer runs (removed in issue 29): train a masked policy with narrowpass train"}
"""Checkpoint formats of earlier learners, and what to tell whoever loads one."""


class PolicyCheckpointError(NarrowpassError, ValueError):
    """A policy checkpoint is missing, truncated or does not fit; the message names the file."""


def nested_policy_fields(saved: dict) -> dict:
    """``saved``, a learner's config as JSON, with the :class:`MaskedPolicyConfig` fields at its top
    level (as learners wrote them before the policy's config nested in theirs, issue 29) moved into
    its ``"policy"`` (a complete config: the fields it lacks at their defaults)."""
    names = {f.name for f in fields(MaskedPolicyConfig)}
    out = {k: v for k, v in saved.items() if k not in names}
    out["policy"] = {**asdict(MaskedPolicyConfig()), **(saved.get("policy") or {}),
                     **{k: v for k, v in saved.items() if k in names}}
    return out


class MaskedPolicy(nn.Module):
    """Encoder, shared feature layer, actor (logits) and critic (value) heads (module docstring)."""

    def __init__(self, config: MaskedPolicyConfig | None = None) -> None:
        super().__init__()
        config = config or MaskedPolicyConfig()
        self.config = config
        layers: list[nn.Module] = []
        c = config.channels  # 4 per view, config.frames views (rl/frame_stack.py)
        for out, k, s in ENCODERS[config.encoder]:
            layers += [nn.Conv2d(c, out, k, stride=s), nn.ReLU()]
            c = out
        self.conv = nn.Sequential(*layers, nn.Flatten())
        flat = c * conv_output(config.view_pixels, config.encoder) ** 2
        self.features = nn.Sequential(nn.Linear(flat, config.features), nn.ReLU())
        self.actor = nn.Sequential(nn.Linear(config.features + config.goal_size, config.hidden), nn.ReLU(),
                                   nn.Linear(config.hidden, config.actions.size))
        self.critic = nn.Sequential(nn.Linear(config.features + config.goal_size, config.hidden), nn.ReLU(),
                                    nn.Linear(config.hidden, 1))
        with torch.no_grad():  # small last layers: a near-uniform first policy (as CleanRL initializes)
            self.actor[-1].weight.mul_(0.01)
            self.actor[-1].bias.zero_()

    def trunk(self, images: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Features ``(B, features + G)`` of uint8 (or 0..255 float) images ``(B, C, P, P)`` and goals
        ``(B, G)``, ``C = config.channels``, ``G = config.goal_size``."""
        return _with_goal(self.features(self.conv(images.float() * (1.0 / 255.0))), goal)

    def forward(self, images: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits (B, K), value (B,))``."""
        h = self.trunk(images, goal)
        return self.actor(h), self.critic(h).squeeze(-1)

    def update_forward(self, images: torch.Tensor, goal: torch.Tensor,
                       detach_critic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward`'s ``(logits, value)`` (the same function of the same parameters, to float
        rounding: tested) computed as the PPO update's forward and backward run fastest on one CPU
        thread (``benchmarks/policy_update.py``). ``detach_critic``: the critic reads the trunk's
        features detached (the learner's critic warm-up).

        * Activations channels-last (``images`` best already so, :class:`ChannelsLastImages`): oneDNN's
          weight gradients in NCHW reorder the input to a blocked layout first (4 ms of a 14 ms step).
        * The first convolution reads the 0..255 values with its weights scaled by 1/255 (its input
          needs no gradient); the later ones are :func:`conv2d_channels_last`.
        * The feature layer reads the last activations in their (H, W, C) order, its weight's columns
          permuted from torch's (C, H, W) flattening.

        Measured and left out (no gain beyond the noise here): the actor's and critic's first layers
        as one product, a hand-written backward of the whole network as one autograd function (the
        time is in oneDNN's kernels, not in autograd), NCHW for the first convolution's forward
        (0.3 ms faster, but its weight gradient then needs the images in both layouts).
        """
        convs = [m for m in self.conv if isinstance(m, nn.Conv2d)]
        x = images.float().contiguous(memory_format=torch.channels_last)
        for n, conv in enumerate(convs):
            if n == 0:
                x = F.conv2d(x, conv.weight * (1.0 / 255.0), conv.bias, conv.stride)
            else:
                x = conv2d_channels_last(x, conv.weight, conv.bias, conv.stride[0])
            x = torch.relu_(x)
        b, c, height, width = x.shape
        lin = self.features[0]
        weight = lin.weight.view(-1, c, height, width).permute(0, 2, 3, 1).reshape(lin.weight.shape[0], -1)
        h = _with_goal(torch.relu_(torch.addmm(lin.bias, x.permute(0, 2, 3, 1).reshape(b, -1), weight.t())), goal)
        return self.actor(h), self.critic(h.detach() if detach_critic else h).squeeze(-1)


def _with_goal(x: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """The image features ``x (B, F)`` with the goal vector appended: ``(ux, uy, tanh(d / 5 m)[, gx, gy])``."""
    g = goal.float()
    return torch.cat([x, g[:, :2], torch.tanh(g[:, 2:3] / GOAL_DISTANCE_SCALE), g[:, 3:]], dim=1)


@numba.njit(cache=True)
def _col2im_channels_last(cols: np.ndarray, out: np.ndarray, stride: int) -> None:
    """``out[b, i s + ki, j s + kj, c] += cols[b, i, j, ki, kj, c]`` (``s = stride``): a convolution's
    input gradient from the gradients of its input windows ``cols (B, Ho, Wo, k, k, C)``, into
    ``out (B, H, W, C)`` (zeroed by the caller)."""
    nb, ho, wo, k, _, nc = cols.shape
    for b in range(nb):
        for i in range(ho):
            for j in range(wo):
                for ki in range(k):
                    for kj in range(k):
                        for c in range(nc):
                            out[b, i * stride + ki, j * stride + kj, c] += cols[b, i, j, ki, kj, c]


class _ConvFastInputGrad(torch.autograd.Function):
    """``conv2d(x, weight, bias, stride)`` without padding, for a channels-last ``x (B, C, H, W)``,
    whose input gradient is one matrix product and a col2im: with ``G (B Ho Wo, O)`` the output's
    gradient in (b, i, j) rows and ``W (O, k k C)`` the weight in (ki, kj, c) columns, the windows'
    gradients are ``G W`` and :func:`_col2im_channels_last` adds them up. oneDNN's strided
    backward-data takes twice as long on the small encoder's second convolution (1.05 ms against
    0.59 ms at a batch of 512, one thread, here). Forward, weight and bias gradients are oneDNN's."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, x: torch.Tensor, weight: torch.Tensor,
                bias: torch.Tensor, stride: int) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.stride = stride
        return F.conv2d(x, weight, bias, stride)

    @staticmethod
    @once_differentiable
    def backward(ctx: torch.autograd.function.FunctionCtx,
                 grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor, None]:
        x, weight = ctx.saved_tensors
        s = ctx.stride
        out, c, k, _ = weight.shape
        grad_x = None
        if ctx.needs_input_grad[0]:
            b, _, height, width = x.shape
            ho, wo = grad.shape[2:]
            rows = grad.permute(0, 2, 3, 1).reshape(b * ho * wo, out)
            cols = (rows @ weight.permute(0, 2, 3, 1).reshape(out, k * k * c)).view(b, ho, wo, k, k, c)
            dx = torch.zeros((b, height, width, c), dtype=cols.dtype)
            _col2im_channels_last(cols.numpy(), dx.numpy(), s)
            grad_x = dx.permute(0, 3, 1, 2)
        _, grad_w, grad_b = torch.ops.aten.convolution_backward(
            grad, x, weight, [out], [s, s], [0, 0], [1, 1], False, [0, 0], 1, [False, True, True])
        return grad_x, grad_w, grad_b, None


def conv2d_channels_last(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, stride: int) -> torch.Tensor:
    """``F.conv2d(x, weight, bias, stride)`` (no padding) of a channels-last ``x``, with its input
    gradient computed by :class:`_ConvFastInputGrad` (the same gradient to float rounding: tested)."""
    return _ConvFastInputGrad.apply(x, weight, bias, stride)


class ChannelsLastImages:
    """A rollout's uint8 views ``(N, C, P, P)`` (``C = 4 frames``) stored once channels-last, as rows of
    ``C P^2`` bytes, and minibatches of them as channels-last ``(B, C, P, P)`` tensors, the layout
    :meth:`MaskedPolicy.update_forward` reads without a copy. :meth:`take` gathers whole rows
    (``index_select``: 26 us for 512 of 4096 views here, where ``images[idx]``, which indexes
    element by element, takes 450 us; converting a minibatch to channels-last afterwards costs 0.5 ms)."""

    def __init__(self, images: torch.Tensor) -> None:
        n, c, height, width = images.shape
        self.channels, self.height, self.width = c, height, width
        self.rows = images.permute(0, 2, 3, 1).reshape(n, height * width * c)

    def take(self, index: torch.Tensor) -> torch.Tensor:
        """The views at ``index (B,)``, ``(B, C, P, P)`` channels-last."""
        rows = self.rows.index_select(0, index)
        return rows.view(-1, self.height, self.width, self.channels).permute(0, 3, 1, 2)


GUIDANCE_STARTS = ("follow", "ignore")


def with_guidance(policy: MaskedPolicy, start: str = "follow") -> MaskedPolicy:
    """A copy of ``policy`` that takes the guidance input ``(gx, gy)``, for training it further with it.

    ``start="follow"``: the first layers of the actor and critic read the guidance where they read
    the goal direction ``(ux, uy)``, which they then ignore: the copy acts on the direction of its
    own shortest path as ``policy`` acted on the straight direction to its goal (the same function
    where the two agree, as in open space). ``start="ignore"``: zero weights for the guidance, the
    copy acts exactly as ``policy`` until training gives them weight. Measured on 24 queries of 6
    generated development maps: ``follow`` solved 14 before any training, ``ignore`` 1 (as ``policy``),
    and 7 after 200,000 agent steps across maps."""
    check_choice("start", start, GUIDANCE_STARTS)
    if policy.config.guidance:
        raise ConfigError("init_policy", "the policy already takes the guidance input")
    wide = MaskedPolicy(replace(policy.config, guidance=True))
    state = dict(policy.state_dict())
    f = policy.config.features
    for head in ("actor", "critic"):
        w = state[f"{head}.0.weight"]
        extra = torch.zeros(w.shape[0], 2, dtype=w.dtype)
        if start == "follow":
            extra = w[:, f:f + 2].clone()
            w = w.clone()
            w[:, f:f + 2] = 0.0
        state[f"{head}.0.weight"] = torch.cat([w, extra], dim=1)
    wide.load_state_dict(state)
    return wide.eval()


def expand_frames(policy: MaskedPolicy, frames: int) -> MaskedPolicy:
    """A copy of ``policy`` (of one view, ``frames=1``) that reads its own last ``frames`` views
    stacked (:mod:`narrowpass.rl.frame_stack`), for training memory from a policy that has none
    (DAgger, PPO's ``init_policy``): the first convolution reads the newest view with ``policy``'s
    weights and the older ones with zero weights, so the copy acts exactly as ``policy`` until
    training gives them weight (tested: equal logits on the same newest views)."""
    check_number("frames", frames, positive=True, integer=True)
    if policy.config.frames != 1:
        raise ConfigError("init_policy", f"the policy already reads {policy.config.frames} views; only a policy of "
                                         "one view is expanded")
    wide = MaskedPolicy(replace(policy.config, frames=frames))
    state = dict(policy.state_dict())
    w = state["conv.0.weight"]  # (out, 4, k, k)
    state["conv.0.weight"] = torch.cat([w, torch.zeros(w.shape[0], w.shape[1] * (frames - 1), *w.shape[2:],
                                                       dtype=w.dtype)], dim=1)
    wide.load_state_dict(state)
    return wide.eval()


def masked_log_probs(logits: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``log pi`` of the masked categorical, ``(B, K)``; ``-inf`` for actions outside ``mask`` (None: all valid)."""
    if mask is not None:
        logits = logits.masked_fill(~mask, float("-inf"))
    return torch.log_softmax(logits, dim=-1)


def masked_entropy(log_probs: torch.Tensor) -> torch.Tensor:
    """``-sum_a pi_a log pi_a`` over the valid actions, ``(B,)`` (masked ones contribute 0, not NaN)."""
    # -inf * 0 would be NaN, and torch.where would still pass NaN gradients from the untaken branch
    finite = log_probs.masked_fill(torch.isinf(log_probs), 0.0)
    return -(log_probs.exp() * finite).sum(-1)


def save_masked_policy(path: str | Path, policy: MaskedPolicy, meta: dict) -> None:
    """Write the weights, the network's config and ``meta`` (JSON-able) atomically."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": 1, "model": policy.state_dict(),
                "config": json.dumps(asdict(policy.config)), "meta": json.dumps(meta)}, buf)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_masked_policy(path: str | Path) -> tuple[MaskedPolicy, dict]:
    """``(policy in eval mode, meta)``; every failure names the file."""
    path = Path(path)
    ck = load_torch_file(path, "policy checkpoint", PolicyCheckpointError)
    if isinstance(ck, dict) and ck.get("format") in REMOVED_FORMATS:
        raise PolicyCheckpointError(f"{path}: {REMOVED_FORMATS[ck['format']]}")
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT or ck.get("version") != 1:
        raise PolicyCheckpointError(f"{path}: not a narrowpass masked-policy checkpoint (format/version)")
    try:
        config = MaskedPolicyConfig(**json.loads(ck["config"]))
        meta = json.loads(ck["meta"])
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyCheckpointError(f"{path}: unreadable network config: {exc}") from exc
    policy = MaskedPolicy(config)
    try:
        policy.load_state_dict(ck["model"])
    except (RuntimeError, KeyError) as exc:
        raise PolicyCheckpointError(f"{path}: the weights do not fit the policy network: {exc}") from exc
    return policy.eval(), meta


SMALL_BATCH = 16
"""Up to this many rows, :func:`_dense` multiplies in its own loops (at a batch of two 10 x faster than a
BLAS call from compiled code); above it, by BLAS."""


@numba.njit(cache=True)
def _dense(x: np.ndarray, weight_t: np.ndarray, bias: np.ndarray, relu: bool) -> np.ndarray:
    """``x W^T + b`` (and its ReLU), float32: for a few rows a loop over the inputs that skips the zero
    ones (ReLU activations), each adding its row of ``W^T`` (contiguous, vectorized); else BLAS. A NaN
    input gives NaN outputs, as NumPy's product does (no ``fastmath``)."""
    nb, k, o = x.shape[0], weight_t.shape[0], weight_t.shape[1]
    if nb <= SMALL_BATCH:
        out = np.zeros((nb, o), dtype=np.float32)
        for b in range(nb):
            for i in range(k):
                v = x[b, i]
                if v != 0.0:
                    for c in range(o):
                        out[b, c] += v * weight_t[i, c]
    else:
        out = x @ weight_t
    for b in range(nb):
        for c in range(o):
            v = out[b, c] + bias[c]
            out[b, c] = np.float32(0.0) if (relu and v <= 0.0) else v  # NaN stays NaN, as np.maximum
    return out


@numba.njit(cache=True)
def _conv_relu_kernel(x: np.ndarray, index: np.ndarray, weight_t: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """One convolution of :class:`NumpyForward` and its ReLU: ``relu(X W^T + b)`` with ``X[(b, p), j] =
    x[b, index[p, j]]`` (the input windows, gathered and cast to float32 in one pass), ``(B, P O)``
    channels-last, from ``x (B, N)`` (uint8 views or the last layer's float32 activations)."""
    nb, (positions, k) = x.shape[0], index.shape
    windows = np.empty((nb * positions, k), dtype=np.float32)
    for b in range(nb):
        for q in range(positions):
            for j in range(k):
                windows[b * positions + q, j] = x[b, index[q, j]]
    return _dense(windows, weight_t, bias, True).reshape(nb, positions * weight_t.shape[1])


@numba.njit(cache=True)
def _head_kernel(x: np.ndarray, goal: np.ndarray, feature_t: np.ndarray, feature_bias: np.ndarray,
                 hidden_t: np.ndarray, hidden_bias: np.ndarray, out_t: np.ndarray, out_bias: np.ndarray,
                 distance_scale: np.float32) -> np.ndarray:
    """:class:`NumpyForward`'s layers after the convolutions: the feature layer and its ReLU, the goal
    vector appended as ``(ux, uy, tanh(d / scale)[, gx, gy])``, the actor's hidden layer and ReLU and
    its logits, ``(B, K)``."""
    nb, g = x.shape[0], goal.shape[1]
    f = _dense(x, feature_t, feature_bias, True)
    width = f.shape[1]
    h = np.empty((nb, width + g), dtype=np.float32)
    for b in range(nb):
        for c in range(width):
            h[b, c] = f[b, c]
        for c in range(g):
            v = np.float32(goal[b, c])
            h[b, width + c] = np.tanh(v / distance_scale) if c == 2 else v
    return _dense(_dense(h, hidden_t, hidden_bias, True), out_t, out_bias, False)


@numba.njit(cache=True)
def logits_kernel(x: np.ndarray, goal: np.ndarray, convolutions: tuple, feature_t: np.ndarray, feature_bias: np.ndarray,
                  hidden_t: np.ndarray, hidden_bias: np.ndarray, out_t: np.ndarray, out_bias: np.ndarray,
                  distance_scale: np.float32) -> np.ndarray:
    """:class:`NumpyForward`'s whole forward pass in one compiled call: ``(B, K)`` logits of the flat uint8
    views ``x (B, C P P)`` and goals ``goal (B, G)`` (float32); ``convolutions`` is a tuple of each
    layer's ``(window indices, weight^T, bias)`` (:func:`_conv_relu_kernel`), then :func:`_head_kernel`'s
    arrays (:attr:`NumpyForward.kernel_args` holds them all, in this order). Compiled code that composes
    a whole decision (the policy planner's) calls it directly."""
    index, weight_t, bias = convolutions[0]
    h = _conv_relu_kernel(x, index, weight_t, bias)
    for n in range(1, len(convolutions)):
        index, weight_t, bias = convolutions[n]
        h = _conv_relu_kernel(h, index, weight_t, bias)
    return _head_kernel(h, goal, feature_t, feature_bias, hidden_t, hidden_bias, out_t, out_bias, distance_scale)


class NumpyForward:
    """The actor's logits of a :class:`MaskedPolicy` in NumPy (float32), for batches of a few
    observations where torch's per-call overhead dominates (module docstring).

    Each convolution is one gather of its input windows through precomputed indices and one matrix
    product; activations stay channels-last ``(B, H W, C)`` between layers, the 1/255 scaling is
    folded into the first layer's weights and the flattening order into the feature layer's. The whole
    pass is one compiled call (:func:`logits_kernel`: each convolution by :func:`_conv_relu_kernel`, the
    layers after them by :func:`_head_kernel`): at a batch of two, NumPy's calls one by one cost more than
    their arithmetic.
    """

    def __init__(self, policy: MaskedPolicy) -> None:
        cfg = policy.config
        convs = [m for m in policy.conv if isinstance(m, nn.Conv2d)]
        self.layers: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (window indices, weight^T, bias)
        c, size, channels_last = cfg.channels, cfg.view_pixels, False
        for n, conv in enumerate(convs):
            out, _, k, _ = conv.weight.shape
            s = conv.stride[0]
            ho = (size - k) // s + 1
            r, q, ch, ki, kj = np.ix_(np.arange(ho), np.arange(ho), np.arange(c), np.arange(k), np.arange(k))
            rows, cols = r * s + ki, q * s + kj
            flat = (rows * size + cols) * c + ch if channels_last else (ch * size + rows) * size + cols
            w = conv.weight.detach().numpy().astype(np.float32).reshape(out, c * k * k)
            if n == 0:
                w = w / np.float32(255.0)
            self.layers.append((np.ascontiguousarray(flat.reshape(ho * ho, c * k * k), dtype=np.int64), np.ascontiguousarray(w.T),
                                conv.bias.detach().numpy().astype(np.float32)))
            c, size, channels_last = out, ho, True
        lin = policy.features[0]
        wf = lin.weight.detach().numpy().astype(np.float32)  # columns in torch's (C, H, W) order
        hw = np.arange(size * size)
        order = (np.arange(c)[None, :] * size * size + hw[:, None]).reshape(-1)  # our (H W, C) order
        self.feature = (np.ascontiguousarray(wf[:, order].T), lin.bias.detach().numpy().astype(np.float32))
        self.actor = [(m.weight.detach().numpy().astype(np.float32).T.copy(), m.bias.detach().numpy().astype(np.float32))
                      for m in policy.actor if isinstance(m, nn.Linear)]
        (wf, bf), ((w1, b1), (w2, b2)) = self.feature, self.actor
        self.kernel_args = (tuple(self.layers), wf, bf, w1, b1, w2, b2, np.float32(GOAL_DISTANCE_SCALE))
        """What :func:`logits_kernel` takes after the views and goals: the convolutions' ``(window indices,
        weight^T, bias)`` as one tuple, the feature layer's weight^T and bias, the actor's two layers', and the
        goal distance's scale."""

    def __call__(self, images: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``(B, K)`` logits of uint8 images ``(B, C, P, P)`` (``C = config.channels``) and goals ``(B, G)``."""
        x = np.ascontiguousarray(images).reshape(len(images), -1)
        return logits_kernel(x, np.ascontiguousarray(goal, dtype=np.float32), *self.kernel_args)


@numba.njit(cache=True)
def masked_choice(logits: np.ndarray, mask: np.ndarray, use_mask: bool, deterministic: bool, u: np.ndarray,
                  index: np.ndarray, log_prob: np.ndarray) -> None:
    """Each row's action of the masked categorical (module docstring) into ``index (B,)`` and its
    ``log pi`` into ``log_prob (B,)``, from ``logits (B, K)`` (float32 or float64, computed in
    float64) and ``mask (B, K)`` (ignored without ``use_mask``). Sampled (``deterministic=False``)
    by inverting the cumulative distribution at ``u[b] in [0, 1)`` (one uniform draw per row, the
    caller's generator's), the first action whose cumulative probability exceeds ``u[b]``; else
    the most probable valid action (the first of equals), ``log pi`` 0. The arithmetic is
    :meth:`MaskedPolicyController.log_probs`' and the sampling NumPy's cumulative sum, step for step
    (equal actions on the same draws, tested), in one compiled call."""
    nb, k = logits.shape
    z = np.empty(k)
    for b in range(nb):
        hi = -np.inf
        for a in range(k):
            z[a] = logits[b, a] if (not use_mask or mask[b, a]) else -np.inf
            hi = max(hi, z[a])
        total = 0.0
        for a in range(k):
            z[a] -= hi
            total += np.exp(z[a])
        log_total = np.log(total)
        if deterministic:
            best = 0
            for a in range(k):
                if z[a] > z[best]:
                    best = a
            index[b] = best
            log_prob[b] = 0.0
            continue
        cdf = 0.0
        cdf_all = 0.0
        for a in range(k):
            cdf_all += np.exp(z[a] - log_total)
        threshold = u[b] * cdf_all
        count = 0
        for a in range(k):
            cdf += np.exp(z[a] - log_total)
            if cdf <= threshold:
                count += 1
        chosen = min(count, k - 1)
        index[b] = chosen
        log_prob[b] = z[chosen] - log_total


class MaskedPolicyController:
    """One shared masked policy acting for both robots of every world, each on its own view and mask.

    ``deterministic=True`` takes each robot's most probable valid action, else samples it with
    ``rng`` (a :class:`numpy.random.Generator`, one uniform draw per robot). ``use_mask=False`` drops
    the mask (the policy alone, unfiltered: its moves may then be refused). ``forward`` runs the
    network (default: :class:`NumpyForward`; :func:`narrowpass.rl.export.policy_forward` gives each
    runtime's, whose logits agree within 1e-5, tested). Returns action indices ``(W, 2)``; the
    velocities are ``actions.velocities[index] * vmax``.
    """

    def __init__(self, policy: MaskedPolicy, deterministic: bool = False, use_mask: bool = True,
                 forward: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> None:
        self.policy = policy.eval()
        self.actions = policy.config.actions
        self.velocities = self.actions.velocities
        self.deterministic = bool(deterministic)
        self.use_mask = bool(use_mask)
        self.logits = forward if forward is not None else NumpyForward(policy)
        """``(B, K)`` float32 logits of a batch of observations ``(images, goal)`` (the forward pass)."""

    def log_probs(self, images: np.ndarray, goal: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``float64 (W, 2, K)``: each robot's ``log pi`` over the actions, ``-inf`` outside its mask
        (with ``use_mask``); images ``(W, 2, C, P, P)``, goals ``(W, 2, G)``, masks ``(W, 2, K)``."""
        w = images.shape[0]
        logits = self.logits(images.reshape(2 * w, *images.shape[2:]), goal.reshape(2 * w, goal.shape[-1])).astype(np.float64)
        if self.use_mask:
            logits = np.where(mask.reshape(2 * w, -1), logits, -np.inf)
        logits = logits - logits.max(axis=1, keepdims=True)
        return (logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))).reshape(w, 2, -1)

    def __call__(self, images: np.ndarray, goal: np.ndarray, mask: np.ndarray,
                 rng: np.random.Generator | None = None) -> np.ndarray:
        return self.act(images, goal, mask, rng)[0]

    def act(self, images: np.ndarray, goal: np.ndarray, mask: np.ndarray,
            rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Action indices ``(W, 2)`` and their ``log pi`` ``(W, 2)`` (the exact probability of the
        action taken; 0 for the deterministic controller's argmax, which has no density)."""
        w = images.shape[0]
        logits = self.logits(images.reshape(2 * w, *images.shape[2:]), goal.reshape(2 * w, goal.shape[-1]))
        return self.choose(logits, mask.reshape(2 * w, -1), rng)

    def choose(self, logits: np.ndarray, mask: np.ndarray,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`act` on logits already computed, ``(2 W, K)`` with masks ``(2 W, K)``: action indices
        ``(W, 2)`` and their ``log pi`` (:func:`masked_choice`; ``2 W`` draws of ``rng``)."""
        n = len(logits)
        if self.deterministic:
            u = np.zeros(n)
        elif rng is None:
            raise ValueError("a sampling controller needs rng (a numpy Generator)")
        else:
            u = rng.random(n)
        index, log_prob = np.empty(n, dtype=np.int64), np.empty(n)
        masked_choice(logits, mask, self.use_mask, self.deterministic, u, index, log_prob)
        return index.reshape(-1, 2), log_prob.reshape(-1, 2)
