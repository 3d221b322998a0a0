"""A closed-form swing-up expert for gymnasium's ``Pendulum-v1``: energy pumping, then a linear stabilizer."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_positive
from torchrl_devdagger.experts.base import TaskExpert

__all__ = ["PendulumSwingUpExpert"]

# Pendulum-v1's constants: theta_ddot = 3 g / (2 l) * sin(theta) + 3 / (m l^2) * u, with g = 10, m = l = 1.
_GRAVITY_TERM = 15.0  # 3 g / (2 l)
_PENDULUM_MAX_TORQUE = 2.0  # the env's action bounds
_KICK_SPEED = 1e-3  # below this |th_dot| (rad/s) the swing-up kicks with the full torque


class PendulumSwingUpExpert(TaskExpert):
    """Swings the pendulum up by energy pumping and holds it upright with a PD (LQR) law.

    The state is read from the observation ``[*batch, 3] = [cos th, sin th, th_dot]`` (``th = 0``
    upright). With the pendulum's dynamics ``th_ddot = 15 sin th + 3 u``, the quantity
    ``E = th_dot^2 / 2 + 15 (cos th - 1)`` is 0 at rest upright, -30 at rest hanging down, and
    ``dE/dt = 3 u th_dot``. The torque is:

    - near upright (``cos th > switch_cos``): ``u = -(kp * th + kd * th_dot)``, ``th`` wrapped
      to ``[-pi, pi]``; the default gains are the discrete-time LQR gain of the env's update
      linearized at the top, with the env's own cost weights (1 on ``th^2``, 0.1 on
      ``th_dot^2``, 0.001 on ``u^2``);
    - elsewhere: ``u = energy_gain * th_dot * (energy_target - E)``, which pumps energy in (or
      out) until the pendulum reaches the top. Where ``th_dot`` is nearly 0 (as hanging at
      rest) the product vanishes, so where ``|th_dot| < 1e-3`` it kicks with the full torque
      instead, along ``th_dot`` (positive at ``th_dot == 0``), to start the swing.

    Both branches are saturated at ``max_torque``. The torque is written under ``command_key``
    (``"expert_action"``, float32 ``[*batch, 1]``, the regression target of a novice) and the
    same clamped to the env's bounds ``[-2, 2]`` under ``action_key`` (float32 ``[*batch, 1]``).
    The expert is stateless, so a batch gives the same as its rows one by one.

    ``energy_gain``, ``energy_target`` and ``switch_cos`` were chosen by a grid search for the
    mean return over 2000 random resets. With the defaults it swings up and holds the pole from
    every one of them, and from 4000 starts with ``|th_dot|`` up to 8 (mean return about -150
    over 200 steps from gymnasium's reset; random torques score about -1200).

    Args:
        energy_gain (float): gain of the energy pump (per unit of ``th_dot * E``). Defaults to 0.3.
        energy_target (float): the energy the pump drives to; 0 is that of rest upright.
        switch_cos (float): the stabilizer acts where ``cos th > switch_cos``. Defaults to 0.7
            (within about 46 degrees of upright).
        kp (float): stabilizer gain on the wrapped angle (rad). Defaults to 19.7.
        kd (float): stabilizer gain on the angular velocity (rad/s). Defaults to 5.26.
        max_torque (float): saturation of the torque. Defaults to 2.0 (the env's bound).
        observation_key (NestedKey): where the observation is read. Defaults to ``"observation"``.
        command_key (NestedKey): where the torque is written. Defaults to ``"expert_action"``.
        action_key (NestedKey): where the env action is written. Defaults to ``"action"``.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = GymEnv("Pendulum-v1")
        >>> _ = env.set_seed(0)
        >>> data = env.rollout(200, PendulumSwingUpExpert())
        >>> bool((data["next", "observation"][-50:, 0] > 0.95).all())
        True
        >>> PendulumSwingUpExpert()(data[:4].exclude("action", "expert_action"))["action"].shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        energy_gain: float = 0.3,
        energy_target: float = 0.0,
        switch_cos: float = 0.7,
        kp: float = 19.7,
        kd: float = 5.26,
        max_torque: float = _PENDULUM_MAX_TORQUE,
        *,
        observation_key: NestedKey = "observation",
        command_key: NestedKey = "expert_action",
        action_key: NestedKey = "action",
    ):
        super().__init__(observation_key=observation_key, command_key=command_key, action_key=action_key)
        self.energy_gain = check_positive("energy_gain", energy_gain)
        self.energy_target = float(energy_target)
        self.switch_cos = float(switch_cos)
        if not -1.0 <= self.switch_cos < 1.0:
            raise ValueError(f"switch_cos must be in [-1, 1), got {switch_cos!r}")
        self.kp, self.kd = float(kp), float(kd)
        self.max_torque = check_positive("max_torque", max_torque)

    def torque(self, observation: torch.Tensor) -> torch.Tensor:
        """The saturated torque ``[*batch]`` for observations ``[*batch, 3]``."""
        cos_th, sin_th, th_dot = observation.unbind(-1)
        theta = torch.atan2(sin_th, cos_th)  # wrapped to [-pi, pi]
        energy = 0.5 * th_dot * th_dot + _GRAVITY_TERM * (cos_th - 1.0)
        pump = self.energy_gain * th_dot * (self.energy_target - energy)
        # Nearly at rest the pump gives (almost) nothing: kick with the full torque along th_dot
        # (positive at th_dot == 0) to start swinging.
        kick = torch.where(th_dot < 0, -self.max_torque, self.max_torque).to(pump.dtype)
        pump = torch.where(th_dot.abs() < _KICK_SPEED, kick, pump)
        stabilize = -(self.kp * theta + self.kd * th_dot)
        torque = torch.where(cos_th > self.switch_cos, stabilize, pump)
        return torque.clamp(-self.max_torque, self.max_torque)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        torque = self.torque(observation.to(torch.float32)).unsqueeze(-1)
        tensordict.set(self.command_key, torque)
        tensordict.set(self.action_key, torque.clamp(-_PENDULUM_MAX_TORQUE, _PENDULUM_MAX_TORQUE))
        return tensordict
