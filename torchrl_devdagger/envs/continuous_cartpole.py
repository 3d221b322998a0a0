"""A continuous-force cart-pole: gymnasium's ``CartPole-v1`` with a ``Box`` action."""
from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

__all__ = ["ContinuousCartPoleEnv", "CONTINUOUS_CARTPOLE_ID"]

CONTINUOUS_CARTPOLE_ID = "torchrl_devdagger/ContinuousCartPole-v1"


class ContinuousCartPoleEnv(CartPoleEnv):
    """Cart-pole whose action is a force in ``[-1, 1]`` times ``force_mag`` (10 N).

    Same dynamics (gymnasium's Euler integration), termination, reward and rendering as
    ``CartPole-v1``; only the action space differs: ``Box(-1, 1, (1,), float32)``, clipped.
    Registered with gymnasium as ``"torchrl_devdagger/ContinuousCartPole-v1"`` (500-step limit)
    when :mod:`torchrl_devdagger.envs` is imported.
    """

    def __init__(self, render_mode: str | None = None, **kwargs):
        super().__init__(render_mode=render_mode, **kwargs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def step(self, action):
        if self.state is None:
            raise RuntimeError("Call reset before using step method.")
        force = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0)) * self.force_mag
        x, x_dot, theta, theta_dot = self.state
        costheta, sintheta = np.cos(theta), np.sin(theta)
        temp = (force + self.polemass_length * theta_dot**2 * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * costheta**2 / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        if self.kinematics_integrator == "euler":
            x, x_dot = x + self.tau * x_dot, x_dot + self.tau * xacc
            theta, theta_dot = theta + self.tau * theta_dot, theta_dot + self.tau * thetaacc
        else:
            x_dot = x_dot + self.tau * xacc
            x = x + self.tau * x_dot
            theta_dot = theta_dot + self.tau * thetaacc
            theta = theta + self.tau * theta_dot
        self.state = np.array((x, x_dot, theta, theta_dot), dtype=np.float64)
        terminated = bool(
            x < -self.x_threshold
            or x > self.x_threshold
            or theta < -self.theta_threshold_radians
            or theta > self.theta_threshold_radians
        )
        if not terminated:
            reward = 1.0
        elif self.steps_beyond_terminated is None:
            self.steps_beyond_terminated = 0
            reward = 1.0
        else:
            self.steps_beyond_terminated += 1
            reward = 0.0
        if self.render_mode == "human":
            self.render()
        return np.array(self.state, dtype=np.float32), reward, terminated, False, {}


def register() -> None:
    """Registers :class:`ContinuousCartPoleEnv` with gymnasium (idempotent)."""
    import gymnasium as gym

    if CONTINUOUS_CARTPOLE_ID not in gym.registry:
        gym.register(
            id=CONTINUOUS_CARTPOLE_ID,
            entry_point="torchrl_devdagger.envs.continuous_cartpole:ContinuousCartPoleEnv",
            max_episode_steps=500,
            reward_threshold=475.0,
        )
