"""Roll a policy out on fresh, seeded envs and summarise it: balanced duration, return, success rate."""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_devdagger.evaluation.metrics import episode_return

__all__ = ["EvalStats", "evaluate_policy", "mean_ci95", "summarize"]


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """Mean and the half-width of a 95% normal confidence interval (1.96 standard errors); ``(nan, nan)`` for none.

    One value has a half-width of 0 (no spread to estimate).
    """
    values = [float(x) for x in values]
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    mean = sum(values) / n
    var = sum((x - mean) ** 2 for x in values) / (n - 1) if n > 1 else 0.0
    return mean, 1.96 * math.sqrt(var / n)


@dataclass
class EvalStats:
    """Evaluation episodes: balanced durations (lengths), returns and, with a success criterion, successes.

    ``mean_balanced_duration`` and ``ci95`` are the episode lengths' mean and 95% half-width (the
    paper's cart-pole metric); ``mean_return`` and ``return_ci95`` the same of ``returns`` (each
    episode's sum of ``("next", "reward")``; ``nan`` when no returns were recorded). ``successes``
    and ``success_rate`` are ``None`` when no success criterion was given. On cart-pole (reward 1
    per step) the return equals the length.
    """

    mean_balanced_duration: float
    ci95: float
    episode_lengths: list[int]
    returns: list[float] | None = None
    mean_return: float = math.nan
    return_ci95: float = math.nan
    successes: list[bool] | None = None
    success_rate: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain values: the duration keys, ``returns``, ``mean_return``, ``return_ci95``, and
        ``successes``, ``success_rate`` only where a success criterion was given."""
        out: dict[str, Any] = {
            "mean_balanced_duration": self.mean_balanced_duration,
            "ci95": self.ci95,
            "episode_lengths": list(self.episode_lengths),
            "returns": list(self.returns or []),
            "mean_return": self.mean_return,
            "return_ci95": self.return_ci95,
        }
        if self.successes is not None:
            out["successes"] = [bool(s) for s in self.successes]
            out["success_rate"] = self.success_rate
        return out

    @classmethod
    def from_dict(cls, state: Mapping[str, Any]) -> "EvalStats":
        """The inverse of :meth:`to_dict`; a dict from before the returns (only the duration keys) loads with ``nan`` returns."""
        successes = state.get("successes")
        return summarize(
            state["episode_lengths"],
            returns=state.get("returns") or None,
            successes=None if successes is None else [bool(s) for s in successes],
        )

    def __str__(self) -> str:
        text = f"{self.mean_balanced_duration:.1f} +- {self.ci95:.1f}"
        if self.returns:
            text += f" (return {self.mean_return:.1f} +- {self.return_ci95:.1f})"
        if self.success_rate is not None:
            text += f" (success {self.success_rate:.0%})"
        return text


def summarize(lengths: Sequence[int], returns: Sequence[float] | None = None, successes: Sequence[bool] | None = None) -> EvalStats:
    """Means and 95% normal half-widths (1.96 standard errors) of the episodes' lengths and returns; the success rate.

    Args:
        lengths: one episode length each.
        returns: the episodes' returns (one per length), or ``None``: ``mean_return`` is then ``nan``.
        successes: the episodes' successes (one per length), or ``None``: no success rate.

    Raises:
        ValueError: for no lengths, or returns/successes of another count.
    """
    lengths = [int(x) for x in lengths]
    n = len(lengths)
    if n == 0:
        raise ValueError("No episode lengths to summarise.")
    mean, ci = mean_ci95(lengths)
    stats = EvalStats(mean, ci, lengths)
    if returns is not None:
        returns = [float(x) for x in returns]
        if len(returns) != n:
            raise ValueError(f"{len(returns)} returns for {n} episode lengths: pass one return per episode.")
        stats.returns = returns
        stats.mean_return, stats.return_ci95 = mean_ci95(returns)
    if successes is not None:
        successes = [bool(x) for x in successes]
        if len(successes) != n:
            raise ValueError(f"{len(successes)} successes for {n} episode lengths: pass one per episode.")
        stats.successes = successes
        stats.success_rate = sum(successes) / n
    return stats


@torch.no_grad()
def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    make_env: Callable[[int], EnvBase],
    seeds: Sequence[int],
    max_steps: int,
    reset_policy: Callable[[], None] | None = None,
    success: Callable[[TensorDictBase], bool] | None = None,
) -> EvalStats:
    """One episode per seed on ``make_env(seed)``, the policy deterministic; ``None`` acts at random.

    Each episode gives its length (the balanced duration), its return (the sum of ``("next",
    "reward")`` over the rollout) and, with ``success``, whether it succeeded.

    Args:
        policy: a TensorDict policy (a novice acts by its mean), or ``None`` for uniform random actions.
        make_env: builds a seeded env (the evaluation protocol's noise included).
        seeds: one evaluation episode each; keep them disjoint from training seeds (and the same
            for the policies a normalized score compares).
        max_steps: the episode cap.
        reset_policy: called before each episode (e.g. ``expert.reset``).
        success: ``success(episode) -> bool`` on each episode's rollout (``[T]``), e.g.
            :func:`~torchrl_devdagger.evaluation.metrics.success_reached_goal`; ``None``: no success rate.
    """
    lengths, returns, successes = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for seed in seeds:
            env = make_env(int(seed))
            if reset_policy is not None:
                reset_policy()
            if policy is None:
                # env.rollout without a policy draws uniform actions from the action spec.
                with torch.random.fork_rng():
                    torch.manual_seed(int(seed))
                    data = env.rollout(max_steps)
            else:
                data = env.rollout(max_steps, policy)
            lengths.append(int(data.shape[0]))
            returns.append(episode_return(data))
            if success is not None:
                successes.append(bool(success(data)))
            env.close()
    return summarize(lengths, returns=returns, successes=successes if success is not None else None)
