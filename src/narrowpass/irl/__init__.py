"""Maximum-Entropy inverse reinforcement learning: features, reward models, estimators and exact references."""
