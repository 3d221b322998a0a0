"""Environments and env transforms: cart-pole from states or from stacked frames."""
from torchrl_devdagger.envs.action_planes import PreviousActionPlanes, action_plane_count, mirror_action_planes
from torchrl_devdagger.envs.cartpole import ENV_NAMES, RENDERERS, make_cartpole_env, make_env
from torchrl_devdagger.envs.continuous_cartpole import (
    CONTINUOUS_CARTPOLE_ID,
    ContinuousCartPoleEnv,
    register as register_continuous_cartpole,
)
from torchrl_devdagger.envs.fast_render import RenderFrames, render_cartpole
from torchrl_devdagger.envs.follow_crop import CART_WINDOW, FollowCartCrop
from torchrl_devdagger.envs.finite import NONFINITE_MODES, NonFiniteGuard, NonFiniteObservationError
from torchrl_devdagger.envs.pixels import CART_CROP, ResizeFrames
from torchrl_devdagger.envs.random_action import RandomActionTransform

register_continuous_cartpole()

__all__ = [
    "CART_CROP",
    "CART_WINDOW",
    "CONTINUOUS_CARTPOLE_ID",
    "ContinuousCartPoleEnv",
    "ENV_NAMES",
    "FollowCartCrop",
    "NONFINITE_MODES",
    "NonFiniteGuard",
    "NonFiniteObservationError",
    "PreviousActionPlanes",
    "RENDERERS",
    "RandomActionTransform",
    "RenderFrames",
    "ResizeFrames",
    "action_plane_count",
    "make_cartpole_env",
    "make_env",
    "mirror_action_planes",
    "register_continuous_cartpole",
    "render_cartpole",
]
