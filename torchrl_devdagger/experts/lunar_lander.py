"""Gymnasium's own ``LunarLander`` heuristic (continuous branch), in torch so that it runs on batches."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_devdagger.experts.base import TaskExpert

__all__ = ["LunarLanderHeuristicExpert", "gymnasium_lunar_lander_heuristic"]

_BOX2D_HINT = 'the LunarLander env needs Box2D: pip install "torchrl-devdagger[box2d]"'


def gymnasium_lunar_lander_heuristic():
    """Gymnasium's ``heuristic(env, s)`` function, imported lazily (it needs Box2D).

    Raises:
        ImportError: if Box2D is not installed, saying how to install it.
    """
    from gymnasium.error import DependencyNotInstalled  # not an ImportError subclass

    try:
        from gymnasium.envs.box2d.lunar_lander import heuristic
    except (ImportError, DependencyNotInstalled) as error:
        raise ImportError(_BOX2D_HINT) from error
    return heuristic


class LunarLanderHeuristicExpert(TaskExpert):
    """Gymnasium's ``LunarLander`` heuristic controller, continuous branch, for ``[*batch, 8]`` observations.

    The observation ``s`` is ``[x, y, vx, vy, angle, angular velocity, leg 1 contact, leg 2
    contact]``. As in ``gymnasium.envs.box2d.lunar_lander.heuristic``::

        angle_targ = clip(s[0] * 0.5 + s[2] * 1.0, -0.4, 0.4)   # point towards the centre
        hover_targ = 0.55 * |s[0]|                              # higher when off-centre
        angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0
        hover_todo = (hover_targ - s[1]) * 0.5 - s[3] * 0.5
        if s[6] or s[7]:                                        # a leg touches: just slow the fall
            angle_todo, hover_todo = 0, -s[3] * 0.5
        a = clip([hover_todo * 20 - 1, -angle_todo * 20], -1, 1)

    computed in float32 in the same order of operations, so it equals gymnasium's function on
    float32 observations up to float32 rounding. It is meant for ``LunarLander-v3`` with
    ``continuous=True`` (action float32 ``[2]``: main and lateral engine, in ``[-1, 1]``); the
    clipped action is written both under ``command_key`` (``"expert_action"``) and ``action_key``
    (float32 ``[*batch, 2]``). The expert is stateless and needs no Box2D itself (the env does).
    Gymnasium reports its mean return as about 270 (a landing scores >= 200).

    Args:
        observation_key (NestedKey): where the observation is read. Defaults to ``"observation"``.
        command_key (NestedKey): where the action is written as the novice's target. Defaults to
            ``"expert_action"``.
        action_key (NestedKey): where the env action is written. Defaults to ``"action"``.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = GymEnv("LunarLander-v3", continuous=True)  # needs Box2D
        >>> _ = env.set_seed(0)
        >>> data = env.rollout(1000, LunarLanderHeuristicExpert())
        >>> bool(data["next", "reward"].sum() >= 200)
        True
        >>> LunarLanderHeuristicExpert().heuristic(torch.zeros(5, 8)).shape
        torch.Size([5, 2])
    """

    @staticmethod
    def heuristic(observation: torch.Tensor) -> torch.Tensor:
        """The clipped action float32 ``[*batch, 2]`` for observations ``[*batch, 8]``."""
        s = observation.to(torch.float32).unbind(-1)
        angle_targ = (s[0] * 0.5 + s[2] * 1.0).clamp(-0.4, 0.4)
        hover_targ = 0.55 * s[0].abs()
        angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0
        hover_todo = (hover_targ - s[1]) * 0.5 - s[3] * 0.5
        contact = (s[6] != 0) | (s[7] != 0)
        angle_todo = torch.where(contact, torch.zeros_like(angle_todo), angle_todo)
        hover_todo = torch.where(contact, -s[3] * 0.5, hover_todo)
        action = torch.stack([hover_todo * 20 - 1, -angle_todo * 20], dim=-1)
        return action.clamp(-1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.heuristic(tensordict.get(self.observation_key))
        tensordict.set(self.command_key, action)
        tensordict.set(self.action_key, action.clone())
        return tensordict
