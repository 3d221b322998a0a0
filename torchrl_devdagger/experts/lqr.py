"""A full-state LQR expert: balances the pole and keeps the cart near the centre."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_devdagger.experts.base import CartPoleExpert

__all__ = ["LQRExpert", "cartpole_lqr_gain"]


def _cartpole_dynamics(state: np.ndarray, force: float) -> np.ndarray:
    """One Euler step of gymnasium's cart-pole (its constants), as a function of the force."""
    gravity, masscart, masspole, length, tau = 9.8, 1.0, 0.1, 0.5, 0.02
    total_mass, polemass_length = masscart + masspole, masspole * length
    x, x_dot, theta, theta_dot = state
    costheta, sintheta = np.cos(theta), np.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (gravity * sintheta - costheta * temp) / (
        length * (4.0 / 3.0 - masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return np.array([x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc])


def cartpole_lqr_gain(
    q: Sequence[float] = (1.0, 1.0, 10.0, 1.0), r: float = 1.0, force_mag: float = 10.0
) -> np.ndarray:
    """Discrete-time LQR gain ``K`` (``u = -K s``, ``u`` in units of ``force_mag``).

    The dynamics are linearized at the upright equilibrium by central differences of
    gymnasium's own update, and the Riccati equation is solved by fixed-point iteration.
    """
    eps = 1e-5
    zero = np.zeros(4)
    a = np.stack(
        [(_cartpole_dynamics(zero + eps * e, 0.0) - _cartpole_dynamics(zero - eps * e, 0.0)) / (2 * eps) for e in np.eye(4)],
        axis=1,
    )
    b = ((_cartpole_dynamics(zero, eps * force_mag) - _cartpole_dynamics(zero, -eps * force_mag)) / (2 * eps))[:, None]
    q_mat, r_mat = np.diag(np.asarray(q, dtype=np.float64)), np.array([[float(r)]])
    p = q_mat.copy()
    for _ in range(10_000):
        gain = np.linalg.solve(r_mat + b.T @ p @ b, b.T @ p @ a)
        p_next = q_mat + a.T @ p @ (a - b @ gain)
        if np.max(np.abs(p_next - p)) < 1e-10:
            p = p_next
            break
        p = p_next
    return np.linalg.solve(r_mat + b.T @ p @ b, b.T @ p @ a)[0]


class LQRExpert(CartPoleExpert):
    """``u = -K s`` with ``K`` the LQR gain of the linearized cart-pole (full state).

    The command is in units of the 10 N force: ``u > 0`` pushes right. Unlike the PID and PD
    experts it also drives ``x`` and ``x_dot`` to 0, so the cart stays near the centre.

    Args:
        q (sequence of float): diagonal state cost on ``x, x_dot, theta, theta_dot``.
        r (float): action cost.
        **kwargs: see :class:`~torchrl_devdagger.experts.CartPoleExpert`.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> make_cartpole_env().rollout(500, LQRExpert()).shape
        torch.Size([500])
    """

    def __init__(self, q: Sequence[float] = (1.0, 1.0, 10.0, 1.0), r: float = 1.0, **kwargs):
        super().__init__(**kwargs)
        self.register_buffer("gain", torch.as_tensor(cartpole_lqr_gain(q, r), dtype=torch.float32))

    def command(self, state: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        return -(state * self.gain.to(state.dtype)).sum(-1)
