"""Evaluation: balanced duration of a policy under a protocol, with confidence intervals."""
from torchrl_devdagger.evaluation.protocols import PROTOCOLS, Protocol, get_protocol
from torchrl_devdagger.evaluation.rollouts import EvalStats, evaluate_policy, summarize

__all__ = ["EvalStats", "PROTOCOLS", "Protocol", "evaluate_policy", "get_protocol", "summarize"]
