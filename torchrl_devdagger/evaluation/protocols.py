"""The two evaluation protocols of the project (../shared/PROTOCOLS.md)."""
from __future__ import annotations

from dataclasses import dataclass

from torchrl_devdagger._validation import check_choice

__all__ = ["Protocol", "PROTOCOLS", "get_protocol"]


@dataclass(frozen=True)
class Protocol:
    """How a run trains and is evaluated.

    Attributes:
        name: ``"paper"`` or ``"standard"``.
        max_steps: episode cap, training and evaluation.
        eval_random_action_prob: evaluation noise (uniform random action replaces the policy's).
        eval_episodes: evaluation episodes per trained novice.
        train_frames: collection steps of a DAgger run.
        bc_demo_steps: expert steps a behaviour-cloning run learns from (state-based).
        visual_bc_demo_steps: expert steps a visual behaviour-cloning run learns from.
    """

    name: str
    max_steps: int
    eval_random_action_prob: float
    eval_episodes: int
    train_frames: int
    bc_demo_steps: int
    visual_bc_demo_steps: int = 1000


PROTOCOLS = {
    # Table 1 of the paper: 100-step episodes, 10 x 100 training steps, 0.2 evaluation noise,
    # 10 trials per seed.
    "paper": Protocol("paper", max_steps=100, eval_random_action_prob=0.2, eval_episodes=10,
                      train_frames=1000, bc_demo_steps=200, visual_bc_demo_steps=1000),
    # CartPole-v1 as shipped: 500-step episodes, no noise, 20 evaluation episodes.
    "standard": Protocol("standard", max_steps=500, eval_random_action_prob=0.0, eval_episodes=20,
                         train_frames=1000, bc_demo_steps=500, visual_bc_demo_steps=1000),
}


def get_protocol(name: str) -> Protocol:
    """The protocol called ``name`` (``"paper"`` or ``"standard"``)."""
    return PROTOCOLS[check_choice("protocol.name", name, PROTOCOLS)]
