"""Roll a policy out on fresh, seeded envs and summarise its balanced duration."""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["EvalStats", "evaluate_policy", "summarize"]


@dataclass
class EvalStats:
    """Balanced durations of evaluation episodes: mean, 95% confidence half-width, all lengths."""

    mean_balanced_duration: float
    ci95: float
    episode_lengths: list[int]

    def to_dict(self) -> dict:
        return {
            "mean_balanced_duration": self.mean_balanced_duration,
            "ci95": self.ci95,
            "episode_lengths": list(self.episode_lengths),
        }

    def __str__(self) -> str:
        return f"{self.mean_balanced_duration:.1f} +- {self.ci95:.1f}"


def summarize(lengths: Sequence[int]) -> EvalStats:
    """Mean and the half-width of a 95% normal confidence interval (1.96 standard errors)."""
    lengths = [int(x) for x in lengths]
    n = len(lengths)
    if n == 0:
        raise ValueError("No episode lengths to summarise.")
    mean = sum(lengths) / n
    var = sum((x - mean) ** 2 for x in lengths) / (n - 1) if n > 1 else 0.0
    return EvalStats(mean, 1.96 * math.sqrt(var / n), lengths)


@torch.no_grad()
def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    make_env: Callable[[int], EnvBase],
    seeds: Sequence[int],
    max_steps: int,
    reset_policy: Callable[[], None] | None = None,
) -> EvalStats:
    """One episode per seed on ``make_env(seed)``, the policy deterministic; ``None`` acts at random.

    Args:
        policy: a TensorDict policy (a novice acts by its mean), or ``None`` for uniform random actions.
        make_env: builds a seeded env (the evaluation protocol's noise included).
        seeds: one evaluation episode each; keep them disjoint from training seeds.
        max_steps: the episode cap.
        reset_policy: called before each episode (e.g. ``expert.reset``).
    """
    lengths = []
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
            env.close()
    return summarize(lengths)
