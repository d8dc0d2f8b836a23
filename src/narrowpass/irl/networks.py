"""The reward network ``g_theta`` of MaxEnt deep IRL (:func:`reward_network`): a plain MLP, or the
neural additive model :class:`AdditiveReward`."""

from __future__ import annotations

import torch
import torch.nn as nn

from narrowpass.core.errors import ConfigError
from narrowpass.irl.features import FEATURE_NAMES, FEATURE_RANGES


class AdditiveReward(nn.Module):
    """Neural additive reward (after Agarwal et al. 2021): ``g(f) = b + sum_k h_k(f_k)``.

    Each ``h_k`` is an MLP ``1 -> H -> H -> 1`` (SiLU) evaluated at ``knots`` evenly spaced points
    of feature ``k``'s range (:data:`~narrowpass.irl.features.FEATURE_RANGES`) and linearly
    interpolated between them (clamped outside the range). Being linear in its knot values, the
    return of a trajectory is ``sum_k sum_b L_kb(tau) h_k(x_kb)`` with "hat" weights ``L`` that do
    not depend on the parameters: :meth:`hat_sums` computes them once per sample set, after which
    an update costs ``F x knots`` MLP evaluations instead of one network pass per step of every
    trajectory (exact, not an approximation of the interpolated model).

    ``detrended`` lists features whose term has its linear trend removed: ``h_k`` minus its
    least-squares line over the knots (the constant stays; :meth:`knot_values`). For
    ``goal_progress`` this pins the one direction that goal-reaching sample sets cannot identify:
    ``sum_t w * progress_t = w (d_0 - d_T) / (vmax dt)`` is a potential-based shaping term (Ng et
    al. 1999), a per-problem constant on trajectories that all end at the goal, so any slope ``w``
    fits them equally well but shifts whole problems against each other. The true costs of
    docs/irl.md do not depend on progress, so the pinned representative is theirs.
    """

    def __init__(self, num_features: int, hidden: int, knots: int = 64, detrended: tuple[int, ...] = ()) -> None:
        super().__init__()
        if len(FEATURE_RANGES) != num_features:
            raise ValueError(f"the additive reward needs the {len(FEATURE_RANGES)} features of narrowpass.irl.features")
        f, h = num_features, hidden
        lo = torch.tensor([r[0] for r in FEATURE_RANGES], dtype=torch.float32)
        hi = torch.tensor([r[1] for r in FEATURE_RANGES], dtype=torch.float32)
        self.register_buffer("lo", lo)
        self.register_buffer("hi", hi)
        self.knots = knots
        grid = lo[:, None] + (hi - lo)[:, None] * torch.linspace(0.0, 1.0, knots)[None, :]  # (F, B)
        self.register_buffer("unit_grid", (grid - lo[:, None]) / (hi - lo)[:, None])  # MLP inputs in [0, 1]
        if any(not 0 <= k < f for k in detrended):
            raise ValueError(f"detrended features must be indices in [0, {f}), got {detrended}")
        self.detrended = tuple(sorted(set(int(k) for k in detrended)))
        centred = grid - grid.mean(dim=1, keepdim=True)
        # (F, B): the centred knot positions of the detrended features, zero rows for the others
        trend = torch.zeros_like(grid)
        trend[list(self.detrended)] = centred[list(self.detrended)]
        self.register_buffer("trend_basis", trend, persistent=False)
        bound = h**-0.5  # PyTorch's default Linear initialization, per feature
        self.w1 = nn.Parameter(torch.empty(f, h).uniform_(-1.0, 1.0))
        self.b1 = nn.Parameter(torch.empty(f, h).uniform_(-1.0, 1.0))
        self.w2 = nn.Parameter(torch.empty(f, h, h).uniform_(-bound, bound))
        self.b2 = nn.Parameter(torch.empty(f, h).uniform_(-bound, bound))
        self.w3 = nn.Parameter(torch.empty(f, h).uniform_(-bound, bound))
        self.b3 = nn.Parameter(torch.zeros(()))

    def knot_values(self) -> torch.Tensor:
        """``h_k`` at the knots: ``(F, knots)`` (detrended rows with zero least-squares slope)."""
        x = nn.functional.silu(self.unit_grid[..., None] * self.w1[:, None, :] + self.b1[:, None, :])  # (F, B, H)
        x = nn.functional.silu(torch.einsum("fbh,fhk->fbk", x, self.w2) + self.b2[:, None, :])
        v = (x * self.w3[:, None, :]).sum(-1)
        if not self.detrended:
            return v
        t = self.trend_basis
        slope = (v * t).sum(-1, keepdim=True) / (t * t).sum(-1, keepdim=True).clamp(min=1e-12)
        return v - slope * t

    def _position(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Left knot index ``(..., F)`` and the fraction towards the next knot."""
        u = ((feats - self.lo) / (self.hi - self.lo)).clamp(0.0, 1.0) * (self.knots - 1)
        left = u.floor().clamp(max=self.knots - 2)
        return left.long(), u - left

    def terms(self, feats: torch.Tensor) -> torch.Tensor:
        """``h_k(f_k)`` of features ``(..., F)``: ``(..., F)`` (the bias ``b`` not included)."""
        left, frac = self._position(feats)
        v = self.knot_values()
        flat = left.reshape(-1, left.shape[-1]).T  # (F, N)
        v_left = torch.gather(v, 1, flat).T.reshape(left.shape)
        v_right = torch.gather(v, 1, flat + 1).T.reshape(left.shape)
        return v_left * (1 - frac) + v_right * frac

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.terms(feats).sum(-1) + self.b3

    def hat_sums(self, rows: torch.Tensor, weight: torch.Tensor, segment: torch.Tensor, n: int) -> torch.Tensor:
        """``L (n, F, knots)``: for each of ``n`` trajectories, the sum over its rows (``rows (R, 2, F)``,
        each with ``weight``, belonging to trajectory ``segment``) of the interpolation weights; then
        ``R(tau) = sum L * knot_values() + (rows per trajectory) b``, see :meth:`return_from_hat_sums`."""
        f, b = len(self.lo), self.knots
        with torch.no_grad():
            left, frac = self._position(rows)  # (R, 2, F)
            base = (segment[:, None, None] * f + torch.arange(f)[None, None, :]) * b + left  # flat (traj, F, knot)
            out = torch.zeros(n * f * b, dtype=torch.float64)
            w = weight[:, None, None].to(torch.float64)
            out.index_add_(0, base.reshape(-1), (w * (1 - frac)).reshape(-1))
            out.index_add_(0, (base + 1).reshape(-1), (w * frac).reshape(-1))
        return out.reshape(n, f, b).to(torch.float32)

    def return_from_hat_sums(self, hat: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Returns ``(n,)`` from :meth:`hat_sums` and the number of robot-steps per trajectory ``steps (n,)``."""
        return (hat * self.knot_values()).sum(dim=(-1, -2)) + steps * self.b3


def reward_network(num_features: int, hidden: int, architecture: str = "mlp", pin_shaping: bool = False) -> nn.Module:
    """``g_theta``: features ``(..., F)`` -> per-robot step reward ``(...,)``.

    ``"mlp"``: one MLP over all features. ``"additive"``: a neural additive model (Agarwal et al.
    2021), ``g(f) = sum_k h_k(f_k)`` with one small MLP per feature. The expert costs of docs/irl.md
    are sums of per-feature terms, so the additive model keeps their form while it cannot explain
    choices by interactions of features that merely correlate with them; each ``h_k`` can be
    plotted against the true term. ``pin_shaping`` (additive only) removes the linear trend of its
    ``goal_progress`` term.
    """
    if architecture == "additive":
        return AdditiveReward(num_features, hidden,
                              detrended=(FEATURE_NAMES.index("goal_progress"),) if pin_shaping else ())
    if pin_shaping:
        raise ConfigError("pin_shaping", "pinning the shaping direction needs architecture='additive'")
    if architecture != "mlp":
        raise ConfigError("architecture", f"must be 'mlp' or 'additive', got {architecture!r}")
    return nn.Sequential(nn.Linear(num_features, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                         nn.Linear(hidden, 1), nn.Flatten(-2))
