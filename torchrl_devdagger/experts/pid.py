"""The DevDAgger paper's PID expert on the pole angle, with one controller state per env."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger.experts.base import CartPoleExpert

__all__ = ["PIDExpert"]


class PIDExpert(CartPoleExpert):
    """The paper's PID on the pole angle: ``u_t = kp * e_t + ki * I_t + kd * D_t``.

    With ``e_t = theta_t``, ``I_t`` the sum of ``e`` over the episode up to and including ``t``,
    and ``D_t = e_t - e_{t-1}`` (0 on an episode's first step). Defaults are the paper's gains
    (0.1, 0.01, 0.5). It ignores ``x`` and ``x_dot``.

    The PID has state, and its labels are only right if it sees every step of an episode. This
    module keeps one controller state per env of the batch and advances it once per env step:

    - an episode starts where ``step_count == 0`` (the envs of
      :func:`~torchrl_devdagger.envs.make_cartpole_env` carry TorchRL's ``StepCounter``), or
      where ``is_init`` is set (TorchRL's ``InitTracker``), or when the batch shape changes;
    - calling it again on the same step (same ``step_count`` and same angle) returns the current
      command without advancing, so a labeller that runs it every step and reads it only on the
      queried ones gets exactly the labels of a PID that drove every step.

    Without a ``step_count`` entry every call advances the controller.

    Args:
        kp, ki, kd (float): the gains.
        step_count_key (NestedKey): where the episode step is read. Defaults to ``"step_count"``.
        **kwargs: see :class:`~torchrl_devdagger.experts.CartPoleExpert`.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> env = make_cartpole_env()
        >>> data = env.rollout(500, PIDExpert(), break_when_any_done=True)
        >>> data.shape
        torch.Size([500])
    """

    # The PID's commands are small (0.1 per radian): on the continuous cart-pole a gain of 100
    # makes it nearly bang-bang, as on the discrete one, and it balances 500/500 there.
    default_action_gain = 100.0

    def __init__(
        self,
        kp: float = 0.1,
        ki: float = 0.01,
        kd: float = 0.5,
        *,
        step_count_key: NestedKey = "step_count",
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.step_count_key = step_count_key
        self.reset()

    def reset(self) -> None:
        """Forgets the controller state of every env; the next call starts fresh episodes."""
        self._integral = None
        self._previous_error = None
        self._last_step = None
        self._last_error = None
        self._command = None

    def _fresh_state(self, error: torch.Tensor) -> None:
        self._integral = torch.zeros_like(error)
        self._previous_error = error.clone()
        self._last_step = torch.full(error.shape, -1, dtype=torch.long, device=error.device)
        self._last_error = torch.full_like(error, float("nan"))
        self._command = torch.zeros_like(error)

    def command(self, state: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        error = state[..., 2]
        if self._integral is None or self._integral.shape != error.shape:
            self._fresh_state(error)
        step = tensordict.get(self.step_count_key, None)
        is_init = tensordict.get("is_init", None)
        if step is not None:
            step = step.reshape(error.shape).to(torch.long)
            advance = (step != self._last_step) | (error != self._last_error)
            episode_start = step == 0
        else:
            advance = torch.ones_like(error, dtype=torch.bool)
            episode_start = torch.zeros_like(error, dtype=torch.bool)
        if is_init is not None:
            episode_start = episode_start | is_init.reshape(error.shape)
        if not advance.any():
            return self._command.clone()
        start = advance & episode_start
        integral = torch.where(start, torch.zeros_like(error), self._integral) + error
        previous = torch.where(start, error, self._previous_error)
        command = self.kp * error + self.ki * integral + self.kd * (error - previous)
        self._integral = torch.where(advance, integral, self._integral)
        self._previous_error = torch.where(advance, error, self._previous_error)
        self._command = torch.where(advance, command, self._command)
        self._last_error = torch.where(advance, error, self._last_error)
        if step is not None:
            self._last_step = torch.where(advance, step, self._last_step)
        return self._command.clone()

    def state_dict_controller(self) -> dict[str, torch.Tensor | None]:
        """The per-env controller state, for checkpoints."""
        return {
            "integral": self._integral,
            "previous_error": self._previous_error,
            "last_step": self._last_step,
            "last_error": self._last_error,
            "command": self._command,
        }

    def load_controller_state(self, state: dict[str, torch.Tensor | None]) -> None:
        """Restores what :meth:`state_dict_controller` returned."""
        self._integral = state["integral"]
        self._previous_error = state["previous_error"]
        self._last_step = state["last_step"]
        self._last_error = state["last_error"]
        self._command = state["command"]
