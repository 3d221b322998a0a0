"""A stateless PD expert on the pole angle and angular velocity."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_devdagger.experts.base import CartPoleExpert

__all__ = ["PDExpert"]


class PDExpert(CartPoleExpert):
    """``u = kp * theta + kd * theta_dot``: no state, so any query pattern gives the same labels.

    Args:
        kp (float): gain on the pole angle (rad). Defaults to 1.0.
        kd (float): gain on the pole angular velocity (rad/s). Defaults to 0.3.
        **kwargs: see :class:`~torchrl_devdagger.experts.CartPoleExpert`.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> make_cartpole_env().rollout(500, PDExpert()).shape
        torch.Size([500])
    """

    default_action_gain = 2.0

    def __init__(self, kp: float = 1.0, kd: float = 0.3, **kwargs):
        super().__init__(**kwargs)
        self.kp, self.kd = float(kp), float(kd)

    def command(self, state: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        return self.kp * state[..., 2] + self.kd * state[..., 3]
