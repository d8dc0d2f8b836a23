"""Validation of a learned reward against the expert's known cost (DESIGN §7)."""

from __future__ import annotations

import numpy as np
from scipy.stats import spearmanr

from narrowpass.demos.expert import ExpertCost
from narrowpass.geometry import CollisionModel


def spearman_vs_true_cost(net, problems, model: CollisionModel, cost: ExpertCost) -> dict[str, float]:
    """Spearman correlation of ``R_theta`` with ``-c*`` over the proposal samples of ``problems``.

    ``pooled``: over all samples of all problems; ``per_problem``: the mean of the per-problem
    correlations (which ignores how the reward ranks different problems against each other).
    """
    import torch

    from narrowpass.irl.maxent import trajectory_reward

    with torch.no_grad():
        r = trajectory_reward(net, torch.as_tensor(problems.sample_feats)).numpy()
    p, j = r.shape
    c = np.array([[cost.trajectory_cost(model, problems.sample_positions[a, b].reshape(-1, 4)) for b in range(j)]
                  for a in range(p)])
    per = [spearmanr(r[a], -c[a]).statistic for a in range(p)]
    return {"pooled": float(spearmanr(r.ravel(), -c.ravel()).statistic), "per_problem": float(np.nanmean(per))}
