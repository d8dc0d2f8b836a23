"""Reinforcement learning over the two-robot simulator (DESIGN §8): an SB3 VecEnv with one slot
per robot, a shared squashed-Gaussian CNN policy, reward wrappers, behaviour cloning and PPO."""
