"""Experts: TensorDict modules from the ground-truth cart-pole state to a command and an action."""
from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.config.env import EXPERT_NAMES
from torchrl_devdagger.experts.base import CartPoleExpert
from torchrl_devdagger.experts.lqr import LQRExpert, cartpole_lqr_gain
from torchrl_devdagger.experts.pd import PDExpert
from torchrl_devdagger.experts.pid import PIDExpert
from torchrl_devdagger.experts.reliable import ExpertUnavailableError, RetryingExpert

EXPERTS = dict(zip(EXPERT_NAMES, (PIDExpert, PDExpert, LQRExpert)))  # the names of the expert group


def make_expert(name: str = "pid", **kwargs) -> CartPoleExpert:
    """Builds an expert by name: ``"pid"`` (the paper's), ``"pd"`` or ``"lqr"``."""
    return EXPERTS[check_choice("expert.name", name, EXPERTS)](**kwargs)


__all__ = [
    "CartPoleExpert",
    "EXPERTS",
    "ExpertUnavailableError",
    "LQRExpert",
    "PDExpert",
    "PIDExpert",
    "RetryingExpert",
    "cartpole_lqr_gain",
    "make_expert",
]
