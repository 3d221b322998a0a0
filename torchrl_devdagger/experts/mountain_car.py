"""A scripted expert for gymnasium's ``MountainCar-v0``: push along the velocity."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from torchrl_devdagger.experts.base import TaskExpert

__all__ = ["MountainCarExpert"]

_PUSH_LEFT, _NO_PUSH, _PUSH_RIGHT = 0, 1, 2
_NUM_ACTIONS = 3
_VALLEY_BOTTOM = -math.pi / 6  # the height sin(3 x) is lowest at x = -pi / 6


class MountainCarExpert(TaskExpert):
    """Pushes the car the way it is moving, so that each swing climbs higher, until the goal.

    The observation is ``[*batch, 2] = [position, velocity]``. The action is ``2`` (push right)
    where the velocity is > 0 and ``0`` (push left) where it is < 0. At velocity 0 exactly (the
    start of every episode, and after hitting the left wall) it pushes the way gravity pulls,
    i.e. down the slope towards the valley bottom ``x = -pi/6``: left right of it, right left of
    it (right at the bottom itself). Of the tie rules this one needs the fewest steps on average
    (always left, always right and against gravity take longer). It never chooses ``1``.

    It writes the action under ``action_key`` (int64 ``[*batch]``, for an env made with
    ``categorical_action_encoding=True``) and its one-hot under ``command_key``
    (``"expert_action"``, float32 ``[*batch, 3]``): a K-way novice regresses the one-hot and
    acts by its argmax. The expert is stateless.

    It reaches the goal from gymnasium's reset in about 85 to 170 steps (mean return about
    -112 over 20 seeds; random actions do not reach it in 200 steps, return -200).

    Args:
        observation_key (NestedKey): where the observation is read. Defaults to ``"observation"``.
        command_key (NestedKey): where the one-hot is written. Defaults to ``"expert_action"``.
        action_key (NestedKey): where the env action is written. Defaults to ``"action"``.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = GymEnv("MountainCar-v0", categorical_action_encoding=True)
        >>> _ = env.set_seed(0)
        >>> data = env.rollout(200, MountainCarExpert())
        >>> bool(data["next", "terminated"][-1])
        True
        >>> data["action"].dtype, data["expert_action"].shape[-1]
        (torch.int64, 3)
    """

    num_actions: int = _NUM_ACTIONS

    def choose(self, observation: torch.Tensor) -> torch.Tensor:
        """The action (int64 ``[*batch]``) for observations ``[*batch, 2]``."""
        position, velocity = observation.unbind(-1)
        right = torch.where(velocity == 0, position <= _VALLEY_BOTTOM, velocity > 0)
        return torch.where(right, _PUSH_RIGHT, _PUSH_LEFT).to(torch.int64)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.choose(tensordict.get(self.observation_key))
        tensordict.set(self.command_key, torch.nn.functional.one_hot(action, _NUM_ACTIONS).to(torch.float32))
        tensordict.set(self.action_key, action)
        return tensordict
