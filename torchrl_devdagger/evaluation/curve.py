"""A learning curve: the novice's balanced duration, return and success rate against the expert labels used so far."""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.evaluation.rollouts import evaluate_policy

__all__ = ["LearningCurve", "curve_frames"]


def curve_frames(points: Sequence[float], total_frames: int, batch: int) -> list[int]:
    """The collection steps at which to evaluate: fractions ``points`` of ``total_frames``, on batch ends.

    A point in ``(0, 1)`` is rounded up to the next multiple of ``batch`` (an evaluation happens at
    the end of a collector batch); ``1`` and duplicates are dropped (the run's final evaluation is
    the last point of the curve).

    Raises:
        ValueError: for a point outside ``(0, 1]``.
    """
    frames = set()
    for p in points:
        p = float(p)
        if not (0.0 < p <= 1.0) or not math.isfinite(p):
            raise ValueError(f"evaluation.curve_points: {p!r} is not a fraction in (0, 1] of the collection budget.")
        at = min(total_frames, math.ceil(p * total_frames / batch) * batch)
        if at < total_frames:
            frames.add(at)
    return sorted(frames)


class LearningCurve:
    """A :class:`~torchrl_devdagger.dagger.DAggerTrainer` callback that evaluates the novice during training.

    At the first batch end at or past each of ``at_frames`` it evaluates ``trainer.learner.policy``
    on ``make_env(seed)`` for each of ``seeds`` and appends ``{"frames_due", "frames",
    "expert_labels", "mean_balanced_duration", "ci95", "mean_return", "return_ci95", "episodes"}``
    (and ``"success_rate"`` with a ``success`` criterion) to ``trainer.result.curve`` (so it is
    checkpointed, and a resumed run does not evaluate a point twice). The evaluation runs under
    ``torch.random.fork_rng()``: the training run is the same with or without the curve.

    Args:
        make_env (callable): ``seed -> env``, the protocol's evaluation env.
        seeds (sequence of int): evaluation seeds (one episode each).
        max_steps (int): the episode cap.
        at_frames (sequence of int): collection steps of the points (see :func:`curve_frames`).
        success (callable, optional): ``success(episode) -> bool`` (see
            :mod:`~torchrl_devdagger.evaluation.metrics`); each point then has ``"success_rate"``.

    Examples:
        >>> curve = LearningCurve(make_env, seeds=[10, 11, 12], max_steps=100, at_frames=[100, 300])
        >>> trainer = DAggerTrainer(env, learner, dataset, total_frames=1000, callbacks=[curve])  # doctest: +SKIP
        >>> trainer.train().curve  # doctest: +SKIP
        [{'frames_due': 100, 'frames': 100, 'expert_labels': 20, 'mean_balanced_duration': 97.3, 'ci95': 2.1, 'mean_return': 97.3, ...}, ...]
    """

    def __init__(
        self,
        make_env: Callable[[int], EnvBase],
        seeds: Sequence[int],
        max_steps: int,
        at_frames: Sequence[int],
        success: Callable[[TensorDictBase], bool] | None = None,
    ):
        self.make_env = make_env
        self.success = success
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("evaluation.curve_episodes must be >= 1 when evaluation.curve_points is set.")
        self.max_steps = check_int("max_steps", max_steps, minimum=1)
        self.at_frames = sorted(int(f) for f in at_frames)

    def __call__(self, trainer: Any) -> None:
        result = trainer.result
        done = {point["frames_due"] for point in result.curve}
        due = [f for f in self.at_frames if f <= result.frames and f not in done]
        if not due:
            return
        with torch.random.fork_rng():
            stats = evaluate_policy(trainer.learner.policy, self.make_env, self.seeds, self.max_steps, success=self.success)
        for frames_due in due:  # one evaluation covers every point passed since the last batch
            point = {
                "frames_due": frames_due,
                "frames": result.frames,
                "expert_labels": result.expert_labels,
                "mean_balanced_duration": stats.mean_balanced_duration,
                "ci95": stats.ci95,
                "mean_return": stats.mean_return,
                "return_ci95": stats.return_ci95,
                "episodes": len(stats.episode_lengths),
            }
            if stats.success_rate is not None:
                point["success_rate"] = stats.success_rate
            result.curve.append(point)
