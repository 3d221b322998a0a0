"""Task metrics beside the balanced duration: an episode's return, success criteria, the normalized score.

A task config names its success criterion (:data:`SUCCESS_CRITERIA`, :func:`get_success`):
``"reached_goal"`` for tasks whose termination is the goal (MountainCar: the car reached the flag),
``"survived"`` for tasks whose termination is a failure (cart-pole: the pole fell), and
``"return_at_least"`` for tasks "solved" above a return (LunarLander: 200, where termination is
a landing or a crash alike). Every criterion is a picklable callable
``success(episode_tensordict) -> bool`` on one episode's rollout (``[T]``, ``env.rollout``'s output).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = [
    "SUCCESS_CRITERIA",
    "ReturnAtLeast",
    "episode_return",
    "get_success",
    "normalized_score",
    "success_reached_goal",
    "success_return_at_least",
    "success_survived",
]

Success = Callable[[TensorDictBase], bool]


def episode_return(episode: TensorDictBase) -> float:
    """The sum of ``("next", "reward")`` over an episode's steps (float64; a multi-dimensional reward is summed too).

    Raises:
        KeyError: if the rollout has no ``("next", "reward")``.
    """
    reward = episode.get(("next", "reward"), None)
    if reward is None:
        raise KeyError("The episode has no ('next', 'reward') entry: its return cannot be computed.")
    return float(reward.to(torch.float64).sum())


def _last(episode: TensorDictBase, key: str) -> bool | None:
    value = episode.get(("next", key), None)
    if value is None or value.numel() == 0:
        return None
    return bool(value[-1].any()) if value.ndim else bool(value)


def success_reached_goal(episode: TensorDictBase) -> bool:
    """The episode ended by termination, not truncation: ``("next", "terminated")`` and not ``("next", "truncated")`` at its last step.

    For tasks whose termination is the goal (MountainCar). An episode cut by the rollout's step cap
    (no done flag at all) or by a time limit (``truncated``) is a failure. Without a
    ``"terminated"`` entry, ``("next", "done")`` stands for it; a missing ``"truncated"`` counts as
    not truncated.
    """
    if episode.numel() == 0:
        return False
    terminated = _last(episode, "terminated")
    if terminated is None:
        terminated = _last(episode, "done")
    truncated = _last(episode, "truncated")
    return bool(terminated) and not bool(truncated)


def success_survived(episode: TensorDictBase) -> bool:
    """The episode was not terminated: it ran to its cap or a time limit (cart-pole: the pole stayed up).

    For tasks whose termination is a failure. A missing ``"terminated"`` entry falls back on ``"done"``
    without ``"truncated"``.
    """
    if episode.numel() == 0:
        return False
    terminated = _last(episode, "terminated")
    if terminated is None:
        done, truncated = _last(episode, "done"), _last(episode, "truncated")
        terminated = bool(done) and not bool(truncated)
    return not terminated


class ReturnAtLeast:
    """Success when the episode's return (:func:`episode_return`) is at least ``threshold`` (LunarLander: 200).

    A plain class, so it pickles (collector workers, multiprocessing) and compares by threshold.

    Examples:
        >>> success = ReturnAtLeast(200.0)
        >>> success.threshold
        200.0
    """

    def __init__(self, threshold: float):
        threshold = float(threshold)
        if math.isnan(threshold):
            raise ValueError("ReturnAtLeast: threshold is nan; pass a number.")
        self.threshold = threshold

    def __call__(self, episode: TensorDictBase) -> bool:
        return episode_return(episode) >= self.threshold

    def __repr__(self) -> str:
        return f"ReturnAtLeast({self.threshold!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ReturnAtLeast) and other.threshold == self.threshold

    def __hash__(self) -> int:
        return hash((ReturnAtLeast, self.threshold))


def success_return_at_least(threshold: float) -> ReturnAtLeast:
    """The criterion ``return >= threshold`` (a picklable :class:`ReturnAtLeast`)."""
    return ReturnAtLeast(threshold)


# name -> criterion (a factory for those with parameters), what a task config names.
SUCCESS_CRITERIA: dict[str, Callable[..., Any]] = {
    "reached_goal": success_reached_goal,
    "survived": success_survived,
    "return_at_least": success_return_at_least,
}


def get_success(name: str | None, **options: Any) -> Success | None:
    """The criterion a task config names: ``get_success("return_at_least", threshold=200.0)``; ``None`` -> ``None``.

    Raises:
        ValueError: for an unknown name, or options given to a criterion without parameters.
    """
    if name is None:
        return None
    if name not in SUCCESS_CRITERIA:
        raise ValueError(f"success={name!r} is not a criterion: choose one of {sorted(SUCCESS_CRITERIA)}.")
    criterion = SUCCESS_CRITERIA[name]
    if name == "return_at_least":
        return criterion(**options)
    if options:
        raise ValueError(f"success={name!r} takes no options; got {sorted(options)}.")
    return criterion


def _score(name: str, value: Any) -> float:
    if isinstance(value, Mapping):
        value = value.get("mean_return", math.nan)
    elif hasattr(value, "mean_return"):
        value = value.mean_return
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"normalized_score: {name} is {type(value).__name__}; pass a float, an EvalStats or its to_dict().") from None


def normalized_score(novice: Any, expert: Any, random: Any) -> float:
    """``(novice - random) / (expert - random)``: 1 at the expert's level, 0 at a random policy's.

    Each argument is a float, an :class:`~torchrl_devdagger.evaluation.EvalStats` or its
    ``to_dict()`` (their ``mean_return`` is used; pass ``s.mean_balanced_duration`` for the
    duration). The score is paired: the three must be evaluated on the same evaluation seeds
    (the same env noise), which is the caller's job, not checked here. It can exceed 1 (better
    than the expert) or be negative (worse than random); for a task where lower is better in the
    metric, the ratio still reads "share of the way from random to expert".

    Returns:
        the score, or ``nan`` when ``expert == random`` (no scale to measure against) or any of
        the three is ``nan``.

    Examples:
        >>> normalized_score(60.0, expert=100.0, random=20.0)
        0.5
        >>> normalized_score(-128.0, expert=-110.0, random=-200.0)  # MountainCar-like negative returns
        0.8
    """
    n, e, r = _score("novice", novice), _score("expert", expert), _score("random", random)
    span = e - r
    if span == 0 or not math.isfinite(span) or math.isnan(n):
        return math.nan
    return (n - r) / span
