"""Maximum-Entropy inverse reinforcement learning: features, reward models, estimators and exact references."""

from narrowpass.core.errors import require

# The reward networks and their training run on torch: without it, importing any module of this
# layer is one line naming the extra.
require("narrowpass.irl", "irl", "torch")
