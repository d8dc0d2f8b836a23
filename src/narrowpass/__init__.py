"""narrowpass: two square robots pass a narrow corridor that fits only one of them."""

from narrowpass.envs.registration import register_envs

__version__ = "0.1.0"

register_envs()  # gymnasium.make("narrowpass/NarrowPass-v0"); imports Gymnasium, not the simulator
