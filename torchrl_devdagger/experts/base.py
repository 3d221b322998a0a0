"""The common shape of a cart-pole expert: a TensorDict module from state to command and action."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_choice, check_positive

__all__ = ["CartPoleExpert", "TaskExpert"]


class CartPoleExpert(TensorDictModuleBase):
    """Base class of the experts: reads the ground-truth state, writes a command and an action.

    Subclasses implement :meth:`command`, mapping the state ``[*batch, 4]`` (``x, x_dot, theta,
    theta_dot``) to a continuous command ``[*batch]`` whose sign is the push direction. The
    module writes the command under ``command_key`` (``"expert_action"``, shape ``[*batch, 1]``,
    the regression target of a novice) and the env action derived from it under ``action_key``:

    - ``action_type="discrete"`` (``CartPole-v1``): ``1`` (push right) if the command is > 0,
      else ``0``; int64 of shape ``[*batch]``.
    - ``action_type="continuous"`` (the continuous-force cart-pole): ``clamp(command *
      action_gain, -1, 1)``, float32 ``[*batch, 1]``.

    An expert is therefore both a TorchRL policy (``env.rollout(500, PIDExpert())``) and the
    labeller of DAgger.

    Args:
        observation_key (NestedKey): where the state is read. Defaults to ``"observation"``.
        command_key (NestedKey): where the command is written. Defaults to ``"expert_action"``.
        action_key (NestedKey): where the env action is written. Defaults to ``"action"``.
        action_type (str): ``"discrete"`` or ``"continuous"``.
        action_gain (float): command-to-force gain of the continuous action.
    """

    default_action_gain: float = 1.0

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        command_key: NestedKey = "expert_action",
        action_key: NestedKey = "action",
        action_type: str = "discrete",
        action_gain: float | None = None,
    ):
        super().__init__()
        self.observation_key = observation_key
        self.command_key = command_key
        self.action_key = action_key
        self.action_type = check_choice("action_type", action_type, ("discrete", "continuous"))
        self.action_gain = check_positive(
            "action_gain", self.default_action_gain if action_gain is None else action_gain
        )
        self.in_keys = [observation_key]
        self.out_keys = [command_key, action_key]

    def command(self, state: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Continuous command ``[*batch]`` for the states ``[*batch, 4]``."""
        raise NotImplementedError

    def action_from_command(self, command: torch.Tensor) -> torch.Tensor:
        """The env action for a command ``[*batch]``, as described in the class docstring."""
        if self.action_type == "discrete":
            return (command > 0).long()
        return (command * self.action_gain).clamp(-1.0, 1.0).unsqueeze(-1).to(torch.float32)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.observation_key)
        command = self.command(state, tensordict)
        tensordict.set(self.command_key, command.unsqueeze(-1).to(state.dtype))
        tensordict.set(self.action_key, self.action_from_command(command))
        return tensordict

    def reset(self) -> None:
        """Forgets any internal state (no-op for stateless experts)."""


class TaskExpert(TensorDictModuleBase):
    """Base class of a stateless expert of another task: reads ``observation_key``, writes the label under
    ``command_key`` and the env action under ``action_key`` (subclasses implement ``forward``).

    Args:
        observation_key (NestedKey): where the state is read. Defaults to ``"observation"``.
        command_key (NestedKey): where the label is written. Defaults to ``"expert_action"``.
        action_key (NestedKey): where the env action is written. Defaults to ``"action"``.
    """

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        command_key: NestedKey = "expert_action",
        action_key: NestedKey = "action",
    ):
        super().__init__()
        self.observation_key = observation_key
        self.command_key = command_key
        self.action_key = action_key
        self.in_keys = [observation_key]
        self.out_keys = [command_key, action_key]

    def reset(self) -> None:
        """No-op: the expert keeps no state."""
