"""What a DAgger run collected, counted batch by batch: labels, takeovers, episodes, returns, thresholds, per env."""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["TIMELINE_POINTS", "TrainResult", "empty_timeline", "time_ordered"]

# The most points a TrainResult's query timeline keeps (see TrainResult): past it, neighbours merge.
TIMELINE_POINTS = 1024
# The timeline's per-point lists, in the order of a point's values.
_TIMELINE_KEYS = ("frames", "batches", "labels", "expert_labels", "score_rows", "score_mean", "score_min", "score_max", "threshold")


def empty_timeline(max_points: int = TIMELINE_POINTS) -> dict[str, Any]:
    """A query timeline without points (the format is in :class:`TrainResult`), keeping at most ``max_points`` (>= 1)."""
    if int(max_points) < 1:
        raise ValueError(f"max_points={max_points!r}: a query timeline keeps at least one point.")
    return {"batches_per_point": 1, "max_points": int(max_points), "start_frames": None, **{key: [] for key in _TIMELINE_KEYS}}


def _nan_min(a: float, b: float) -> float:
    return b if math.isnan(a) else a if math.isnan(b) else min(a, b)


def _nan_max(a: float, b: float) -> float:
    return b if math.isnan(a) else a if math.isnan(b) else max(a, b)


def _merge_points(a: tuple, b: tuple) -> tuple:
    """Two consecutive timeline points as one (``b`` the later): sums, a row-weighted mean, extremes, the last threshold."""
    frames_a, batches_a, labels_a, _, rows_a, mean_a, min_a, max_a, threshold_a = a
    frames_b, batches_b, labels_b, total_b, rows_b, mean_b, min_b, max_b, threshold_b = b
    rows = rows_a + rows_b
    mean = (mean_a * rows_a + mean_b * rows_b) / rows if rows else math.nan
    if rows_a == 0:
        mean = mean_b
    elif rows_b == 0:
        mean = mean_a
    return (frames_b, batches_a + batches_b, labels_a + labels_b, total_b, rows, mean, _nan_min(min_a, min_b),
            _nan_max(max_a, max_b), threshold_a if math.isnan(threshold_b) else threshold_b)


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

    ``episode_returns`` are the finished training episodes' returns (the sum of ``("next",
    "reward")``), in the order of ``episode_lengths`` (by the step they ended at, env by env
    within a step). An episode runs across collector batches: ``partial_returns`` holds, per env,
    the sum of the episode in progress (checkpointed with the rest). A result loaded from a
    checkpoint written before returns were counted does not know those sums: they are ``nan``, so
    the episodes that were in progress then get a ``nan`` return (later ones are exact).

    ``query_timeline`` is a compact record of the gate for a figure
    (:func:`~torchrl_devdagger.evaluation.plot_query_timeline`): a dict of equally long lists,
    one value per point, a point covering ``batches_per_point`` consecutive collector batches
    (``"start_frames"``: the collection step its first point starts at, ``None`` before one):

    - ``"frames"``: collection steps (over all envs) at the end of the point's batches;
    - ``"batches"``: how many batches the point covers (the last point may cover fewer);
    - ``"labels"``: expert labels taken in them; ``"expert_labels"``: labels so far, at the end;
    - ``"score_rows"``, ``"score_mean"``, ``"score_min"``, ``"score_max"``: the gate's score over
      the steps (the policy's std entry ``"scale"``, its max over the action dimensions): the
      count of steps with a finite score and its mean, min and max (``nan`` with none);
    - ``"threshold"``: the threshold in force at the end (the last finite ``("next",
      "query_threshold")`` of the point's batches; ``nan`` if the gate had none in them).

    ``refit_log`` has one dict per refit of the novice: ``frames`` (env steps at the refit),
    ``dataset_size``, ``fit_ok``, ``fit_seconds``, the learner's hyperparameters after it
    (:meth:`~torchrl_devdagger.dagger.learners.NoviceLearner.hyperparameters`: for a GP novice
    ``outputscale``, ``noise``, ``lengthscale`` and ``prior_std``, lists in the label's units;
    none for an MLP) and ``threshold``, the gate's threshold in force at the end of the first batch
    after the refit (``None`` until that batch, or for a gate without one).

    Memory is bounded: at most ``max_points`` (:data:`TIMELINE_POINTS`, 1024) points; past it,
    neighbouring points merge pairwise and ``batches_per_point`` doubles, so a run of any length
    keeps 513 to 1024 points once it has more batches than that (the per-batch lists ``thresholds``, ``query_rates`` and
    ``labels_per_batch`` still keep one value per batch, and the episode lists one per episode).
    A checkpoint without a timeline starts an empty one (its ``"expert_labels"`` stay absolute).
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
    episode_returns: list[float] = field(default_factory=list)
    partial_returns: list[float] = field(default_factory=list)
    query_timeline: dict[str, Any] = field(default_factory=empty_timeline)
    refit_log: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (a deep copy: recording on goes on without changing the dict)."""
        return copy.deepcopy(self.__dict__)

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> "TrainResult":
        """The inverse of :meth:`to_dict`; also loads the dicts of older checkpoints (see the class docstring)."""
        state = copy.deepcopy(dict(state))
        old_returns = "partial_returns" not in state
        result = cls(**state)
        if not result.labels_per_env:  # a checkpoint from before the per-env figures
            result.labels_per_env = [result.expert_labels]
            result.novice_steps_per_env = [result.frames - result.expert_steps]
            result.denied_per_env = [result.denied_queries]
        if old_returns and result.frames > 0:  # a checkpoint from before the returns: the sums in progress are unknown
            result.partial_returns = [math.nan] * result.num_envs
        return result

    def novice_share_per_env(self) -> list[float]:
        """Per env, the share of its steps that the novice drove (the expert did not)."""
        steps = self.frames / max(self.num_envs, 1)
        return [n / steps if steps else math.nan for n in self.novice_steps_per_env]

    def record(
        self, data: TensorDictBase, rows: TensorDictBase, previous_executed: torch.Tensor | None, *, score_key: NestedKey = "scale",
    ) -> tuple[torch.Tensor, float, list[int]]:
        """Counts a time-ordered batch (:func:`time_ordered`) and its stored ``rows``.

        ``previous_executed`` (``[num_envs]``, or None at the start) is whether the expert drove each
        env at the step before the batch, for the hand-over count. Returns the same for the batch's last
        step, the threshold in force at its end (``nan`` if the gate has none) and the lengths of the
        episodes that ended in it. ``score_key`` is the std entry the query timeline summarises
        (``"latent_scale"`` for a gate on the latent std); a batch without it has no score.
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
        if self.refit_log and self.refit_log[-1]["threshold"] is None and math.isfinite(threshold):
            self.refit_log[-1]["threshold"] = threshold  # the threshold the refitted novice met first
        self.episode_returns.extend(self._count_returns(data, done))
        self._extend_timeline(data, int(queried.sum()), threshold, score_key)
        return by_env[-1].clone(), threshold, lengths

    def record_refit(self, dataset_size: int, info: dict[str, Any], hyperparameters: dict[str, list[float]]) -> None:
        """Counts a refit of the novice on ``dataset_size`` rows: its figures ``info`` (``fit_ok``, ``fit_seconds``) and
        the learner's ``hyperparameters`` after it, as an entry of ``refit_log`` (its ``threshold``: the next batch's).
        A refit that fitted a state estimator adds its training RMSE per target (``estimator_rmse``) and, for an
        ensemble, the members' spread (``estimator_spread``)."""
        self.refits += 1
        self.refit_seconds += info.get("fit_seconds", 0.0)
        self.failed_fits += int(not info.get("fit_ok", 1.0))
        entry = {"frames": self.frames, "dataset_size": dataset_size, "fit_ok": float(info.get("fit_ok", 1.0)),
                 "fit_seconds": float(info.get("fit_seconds", 0.0)), **hyperparameters, "threshold": None}
        for name in ("estimator_rmse", "estimator_spread"):
            values, j = [], 0
            while f"{name}_{j}" in info:
                values.append(float(info[f"{name}_{j}"]))
                j += 1
            if values:
                entry[name] = values
        self.refit_log.append(entry)

    def _count_returns(self, data: TensorDictBase, done: torch.Tensor) -> list[float]:
        """The returns of the episodes that ended in the batch (in the order of their lengths); updates the sums in progress."""
        n_envs = self.num_envs
        steps = data.shape[0] // n_envs
        reward = data.get(("next", "reward"), None)
        if reward is None:
            reward = torch.full((steps, n_envs), math.nan, dtype=torch.float64)
        else:
            reward = reward.reshape(data.shape[0], -1).to(torch.float64).sum(-1).reshape(steps, n_envs)
        done = done.reshape(steps, n_envs)
        partial = torch.tensor(self.partial_returns if len(self.partial_returns) == n_envs else [0.0] * n_envs, dtype=torch.float64)
        partial[data.get("step_count").reshape(steps, n_envs)[0] == 0] = 0.0  # an episode starting with the batch
        # each step's episode within its env: the count of episode ends before it; the sums by (env, episode)
        ends = done.long()
        episode = torch.cumsum(ends, 0) - ends + torch.arange(n_envs) * (steps + 1)  # [T, N], unique over envs
        sums = torch.zeros(n_envs * (steps + 1), dtype=torch.float64).index_add_(0, episode.reshape(-1), reward.reshape(-1))
        sums[torch.arange(n_envs) * (steps + 1)] += partial  # the first episode of each env began before the batch
        at_step = sums[episode]  # [T, N]: the sum of each step's whole episode (within the batch, plus its part before)
        self.partial_returns = torch.where(done[-1], 0.0, at_step[-1]).tolist()
        return at_step.reshape(-1)[done.reshape(-1)].tolist()

    def _extend_timeline(self, data: TensorDictBase, labels: int, threshold: float, score_key: NestedKey) -> None:
        """Adds the batch to the query timeline (into its last point while that covers fewer than ``batches_per_point``)."""
        timeline = self.query_timeline
        if not isinstance(timeline, dict) or not all(key in timeline for key in _TIMELINE_KEYS):
            timeline = self.query_timeline = empty_timeline()
        score = data.get(score_key, None)
        rows, mean, low, high = 0, math.nan, math.nan, math.nan
        if score is not None and score.is_floating_point() and score.numel():
            score = score.detach().reshape(data.shape[0], -1).to("cpu", torch.float64).amax(-1)
            score = score[torch.isfinite(score)]
            if score.numel():
                rows, mean, low, high = int(score.numel()), float(score.mean()), float(score.min()), float(score.max())
        point = (self.frames, 1, labels, self.expert_labels, rows, mean, low, high, threshold)
        lists = [timeline[key] for key in _TIMELINE_KEYS]
        if not lists[0]:
            timeline["start_frames"] = self.frames - data.shape[0]
        if lists[0] and timeline["batches"][-1] < timeline["batches_per_point"]:
            point = _merge_points(tuple(values[-1] for values in lists), point)
            for values, value in zip(lists, point):
                values[-1] = value
        else:
            for values, value in zip(lists, point):
                values.append(value)
        if len(lists[0]) > timeline["max_points"]:  # halve the resolution: neighbours merge pairwise
            points = list(zip(*lists))
            merged = [_merge_points(points[i], points[i + 1]) if i + 1 < len(points) else points[i] for i in range(0, len(points), 2)]
            for key, values in zip(_TIMELINE_KEYS, zip(*merged)):
                timeline[key] = list(values)
            timeline["batches_per_point"] *= 2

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
