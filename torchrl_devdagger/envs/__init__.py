"""Environments and env transforms: cart-pole from states or from stacked frames."""
from torchrl_devdagger.envs.cartpole import ENV_NAMES, make_cartpole_env, make_env
from torchrl_devdagger.envs.continuous_cartpole import (
    CONTINUOUS_CARTPOLE_ID,
    ContinuousCartPoleEnv,
    register as register_continuous_cartpole,
)
from torchrl_devdagger.envs.pixels import CART_CROP, ResizeFrames
from torchrl_devdagger.envs.random_action import RandomActionTransform

register_continuous_cartpole()

__all__ = [
    "CART_CROP",
    "CONTINUOUS_CARTPOLE_ID",
    "ContinuousCartPoleEnv",
    "ENV_NAMES",
    "RandomActionTransform",
    "ResizeFrames",
    "make_cartpole_env",
    "make_env",
    "register_continuous_cartpole",
]
