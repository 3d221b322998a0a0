"""What a DAgger run collected, counted batch by batch: labels, takeovers, episodes, thresholds, per env."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = ["TrainResult", "time_ordered"]


def time_ordered(data: TensorDictBase, num_envs: int, start: int) -> TensorDictBase:
    """A collector batch as rows in time order, env by env within a step, with ``"collection_step"``.

    ``data`` is ``[T]`` (one env), ``[N, T]`` (a fleet) or ``[W, E, T]`` (W workers of E envs); the
    label of env ``i`` at fleet step ``t`` gets ``collection_step = start + t * N + i``: the order in
    which the gate decided and the novice conditioned on the labels.
    """
    if num_envs > 1:
        data = data.reshape(num_envs, -1).permute(1, 0)
    data = data.reshape(-1)
    data.set("collection_step", torch.arange(start, start + data.shape[0]))
    return data


@dataclass
class TrainResult:
    """What a training run produced (also in the checkpoint and the logs).

    ``frames`` counts env steps over all envs (``num_envs`` per collection step). The per-env
    figures (lists of ``num_envs`` values) sum to the totals: ``labels_per_env`` to
    ``expert_labels``, ``novice_steps_per_env`` (steps the expert did not drive) to ``frames -
    expert_steps``, ``denied_per_env`` (queries a fleet budget refused) to ``denied_queries``.
    ``max_labels_per_step`` is the most labels taken in one collection step, over all envs.
    """

    frames: int = 0
    expert_labels: int = 0
    forced_labels: int = 0
    self_labels: int = 0
    expert_steps: int = 0
    context_switches: int = 0
    refits: int = 0
    failed_fits: int = 0
    refit_seconds: float = 0.0
    wall_seconds: float = 0.0
    episode_lengths: list[int] = field(default_factory=list)
    thresholds: list[float] = field(default_factory=list)
    query_rates: list[float] = field(default_factory=list)
    labels_per_batch: list[int] = field(default_factory=list)
    curve: list[dict[str, float]] = field(default_factory=list)
    num_envs: int = 1
    labels_per_env: list[int] = field(default_factory=list)
    novice_steps_per_env: list[int] = field(default_factory=list)
    denied_queries: int = 0
    denied_per_env: list[int] = field(default_factory=list)
    max_labels_per_step: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> "TrainResult":
        result = cls(**state)
        if not result.labels_per_env:  # a checkpoint from before the per-env figures
            result.labels_per_env = [result.expert_labels]
            result.novice_steps_per_env = [result.frames - result.expert_steps]
            result.denied_per_env = [result.denied_queries]
        return result

    def novice_share_per_env(self) -> list[float]:
        """Per env, the share of its steps that the novice drove (the expert did not)."""
        steps = self.frames / max(self.num_envs, 1)
        return [n / steps if steps else math.nan for n in self.novice_steps_per_env]

    def record(self, data: TensorDictBase, rows: TensorDictBase, previous_executed: torch.Tensor | None) -> tuple[torch.Tensor, float, list[int]]:
        """Counts a time-ordered batch (:func:`time_ordered`) and its stored ``rows``.

        ``previous_executed`` (``[num_envs]``, or None at the start) is whether the expert drove each
        env at the step before the batch, for the hand-over count. Returns the same for the batch's last
        step, the threshold in force at its end (``nan`` if the gate has none) and the lengths of the
        episodes that ended in it.
        """
        n_envs = self.num_envs
        self.frames += data.shape[0]
        queried = data.get(("next", "expert_queried")).reshape(-1)
        executed = data.get(("next", "expert_executed")).reshape(-1)
        self.expert_labels += int(queried.sum())
        self.forced_labels += int(data.get(("next", "expert_forced")).sum())
        self.self_labels += int(rows["self_labelled"].sum()) if len(rows) else 0
        self.expert_steps += int(executed.sum())
        # expert <-> novice hand-overs within episodes (each env's), across batch boundaries too
        by_env = executed.reshape(-1, n_envs)  # [T, N]
        first_of_episode = data.get("step_count").reshape(-1, n_envs) == 0
        shifted = torch.cat([by_env[:1] if previous_executed is None else previous_executed.reshape(1, n_envs), by_env[:-1]])
        self.context_switches += int(((by_env != shifted) & ~first_of_episode).sum())
        self._count_per_env(data, queried, executed)
        self.labels_per_batch.append(int(queried.sum()))
        self.query_rates.append(float(queried.float().mean()))
        done = data.get(("next", "done")).reshape(-1)
        lengths = [int(x) for x in data.get(("next", "step_count")).reshape(-1)[done].tolist()] if done.any() else []
        self.episode_lengths.extend(lengths)
        thresholds = data.get(("next", "query_threshold")).reshape(-1)
        finite = thresholds[torch.isfinite(thresholds)]
        threshold = float(finite[-1]) if finite.numel() else math.nan
        self.thresholds.append(threshold)
        return by_env[-1].clone(), threshold, lengths

    def _count_per_env(self, data: TensorDictBase, queried: torch.Tensor, executed: torch.Tensor) -> None:
        n_envs = self.num_envs
        queried, executed = queried.reshape(-1, n_envs), executed.reshape(-1, n_envs)  # [T, N]
        denied = data.get(("next", "expert_denied"), None)
        denied = torch.zeros_like(queried) if denied is None else denied.reshape(-1, n_envs)
        for name, counts in (
            ("labels_per_env", queried.sum(0)),
            ("novice_steps_per_env", (~executed).sum(0)),
            ("denied_per_env", denied.sum(0)),
        ):
            current = getattr(self, name)
            if len(current) != n_envs:
                current = [0] * n_envs
            setattr(self, name, [a + int(b) for a, b in zip(current, counts.tolist())])
        self.denied_queries += int(denied.sum())
        self.max_labels_per_step = max(self.max_labels_per_step, int(queried.sum(1).max()))
