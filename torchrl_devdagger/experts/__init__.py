"""Experts: TensorDict modules from a task's ground-truth state to a label (``"expert_action"``) and an action."""
from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.config.env import EXPERT_NAMES
from torchrl_devdagger.experts.base import CartPoleExpert
from torchrl_devdagger.experts.lqr import LQRExpert, cartpole_lqr_gain
from torchrl_devdagger.experts.lunar_lander import LunarLanderHeuristicExpert
from torchrl_devdagger.experts.mountain_car import MountainCarExpert
from torchrl_devdagger.experts.pd import PDExpert
from torchrl_devdagger.experts.pendulum import PendulumSwingUpExpert
from torchrl_devdagger.experts.pid import PIDExpert
from torchrl_devdagger.experts.reliable import ExpertUnavailableError, RetryingExpert

#: The shipped experts by name (the ``expert.name`` / ``task.expert`` values).
EXPERTS = dict(zip(EXPERT_NAMES, (PIDExpert, PDExpert, LQRExpert, PendulumSwingUpExpert, MountainCarExpert,
                                  LunarLanderHeuristicExpert)))
assert len(EXPERTS) == len(EXPERT_NAMES), "EXPERT_NAMES and the expert classes are out of step"


def make_expert(name: str = "pid", **kwargs):
    """Builds an expert by name: cart-pole's ``"pid"`` (the paper's), ``"pd"`` or ``"lqr"`` (``action_type``:
    ``"discrete"`` or ``"continuous"``), ``"pendulum_swingup"``, ``"mountain_car"`` or ``"lunar_lander_heuristic"``."""
    return EXPERTS[check_choice("expert.name", name, EXPERTS)](**kwargs)


__all__ = [
    "CartPoleExpert",
    "EXPERTS",
    "ExpertUnavailableError",
    "LQRExpert",
    "LunarLanderHeuristicExpert",
    "MountainCarExpert",
    "PDExpert",
    "PIDExpert",
    "PendulumSwingUpExpert",
    "RetryingExpert",
    "cartpole_lqr_gain",
    "make_expert",
]
