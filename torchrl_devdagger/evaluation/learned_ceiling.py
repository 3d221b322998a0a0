"""How well could any score that reads the novice's inputs rank its errors? A learned estimate of the ceiling.

A gate's score (the GP's std, the probability that the action is wrong) is computed from what the
novice sees. :func:`score_ceiling` asks how far *any* such score could go: it trains a
gradient-boosted regressor (scikit-learn's ``HistGradientBoostingRegressor``) on ``n`` rows labelled
by the expert to predict, from the same information, the novice's ``|error|`` and, separately, its
mistake cost, and measures on held-out rows the two figures a gate's score is judged by: the Spearman
correlation with ``|error|`` and the share of the mistake cost in its top ``k`` (capture@k). With many
rows this estimates the ceiling of a score that reads those inputs; with ``n`` near a run's label
budget it says what a score could reach with the labels the run has. It is an estimate, not a proof:
a better regressor could do better, and the inputs must hold everything the score could read.

:func:`previous_rows` builds the usual inputs for a novice that sees two stacked frames of a task
integrated by explicit Euler steps (gymnasium's cart-pole): the frames at ``t`` and ``t - 1`` show the
positions at both steps, which is the state one step earlier.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.evaluation.calibration import capture_at, spearman

__all__ = ["plot_score_ceiling", "previous_rows", "score_ceiling"]

#: The two targets a regressor is trained on, and the figure each is judged by first.
CEILING_TARGETS = ("error", "cost")


def previous_rows(values: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """``values`` ``[N, d]`` moved one row later within each episode: row ``i`` gets row ``i - 1`` of its episode,
    the first row of an episode its own value (a reset shows the same frame twice).

    ``episode`` ``[N]`` numbers the rows' episodes; the rows of an episode must be contiguous and in step order
    (as :func:`~torchrl_devdagger.evaluation.collect_heldout_states` returns them).

    Examples:
        >>> previous_rows(torch.tensor([[1.0], [2.0], [3.0], [4.0]]), torch.tensor([0, 0, 1, 1])).flatten().tolist()
        [1.0, 1.0, 3.0, 3.0]
    """
    values, episode = torch.as_tensor(values), torch.as_tensor(episode).reshape(-1)
    if values.ndim != 2 or values.shape[0] != episode.shape[0]:
        raise ValueError(f"previous_rows: values {tuple(values.shape)} must be [N, d] with N = len(episode) = {episode.shape[0]}.")
    if episode.numel() == 0:
        return values.clone()
    starts = torch.ones_like(episode, dtype=torch.bool)
    starts[1:] = episode[1:] != episode[:-1]
    if int(starts.sum()) != int(torch.unique(episode).numel()):
        raise ValueError("previous_rows: the rows of an episode are not contiguous; pass them in episode and step order.")
    out = values.clone()
    out[1:] = values[:-1]
    out[starts] = values[starts]
    return out


def _check_rows(name: str, value: Any, n: int | None = None) -> torch.Tensor:
    x = torch.as_tensor(value).detach().to("cpu", torch.float64)
    if n is not None and x.shape[0] != n:
        raise ValueError(f"score_ceiling: {name} has {x.shape[0]} rows, the inputs {n}; pass one value per row.")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"score_ceiling: {name} holds non-finite values (nan/inf); refusing to fit on them.")
    return x


def score_ceiling(
    inputs: torch.Tensor,
    error: torch.Tensor,
    cost: torch.Tensor,
    test: torch.Tensor,
    *,
    sizes: Sequence[int | None] = (20, 100, 300, 1000, None),
    k: float = 0.2,
    seed: int = 0,
    max_iter: int = 300,
) -> list[dict[str, Any]]:
    """The Spearman and capture@k that a score learned from ``inputs`` reaches on the ``test`` rows.

    For each ``n`` in ``sizes`` (``None``: every training row), ``n`` rows of the training split
    (``~test``) are drawn without replacement (the same draw for both targets, seeded by ``seed`` and ``n``),
    and two ``HistGradientBoostingRegressor`` models are fitted on them: one to ``|error|``, one to ``cost``.
    On the test rows each model's prediction is the score; both figures are given for both.

    Args:
        inputs (Tensor): ``[N, d]`` what the score may read (e.g. :func:`previous_rows` of the states, and the
            novice's mean).
        error (Tensor): ``[N]`` the novice's ``|loc - label|``.
        cost (Tensor): ``[N]`` its mistake cost, non-negative (e.g.
            :func:`~torchrl_devdagger.dagger.mistake_costs`).
        test (Tensor): ``[N]`` bool, the rows the figures are measured on; split by episode so that no
            episode is on both sides.
        sizes: labelled training rows per point; each is capped at the training split's size.
        k (float): the capture fraction. Defaults to 0.2.
        seed (int): the row draw and the regressors' seed.
        max_iter (int): boosting iterations.

    Returns:
        one dict per (size, target): ``labelled`` (rows used), ``target`` (``"error"`` or ``"cost"``),
        ``spearman`` (with ``|error|`` on the test rows), ``capture`` (of ``cost`` in the top ``k``).

    Raises:
        ImportError: without scikit-learn (``pip install torchrl-devdagger[recipes]``).
        ValueError: on misshapen or non-finite inputs, negative costs, a split with an empty side, or bad sizes.

    Examples:
        >>> x = torch.rand(400, 1)
        >>> points = score_ceiling(x, x[:, 0], (x[:, 0] > 0.8).double(), torch.arange(400) >= 300, sizes=[None])
        >>> points[0]["spearman"] > 0.9
        True
    """
    try:
        from sklearn.ensemble import HistGradientBoostingRegressor
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("score_ceiling needs scikit-learn: pip install scikit-learn (or torchrl-devdagger[recipes]).") from err
    x = _check_rows("inputs", inputs)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"score_ceiling: inputs has shape {tuple(x.shape)}; pass a non-empty [N, d] tensor.")
    n_rows = x.shape[0]
    error = _check_rows("error", error, n_rows).reshape(-1)
    cost = _check_rows("cost", cost, n_rows).reshape(-1)
    if bool((error < 0).any()) or bool((cost < 0).any()):
        raise ValueError("score_ceiling: error and cost must be non-negative (pass |loc - label| and the mistake cost).")
    test = torch.as_tensor(test).reshape(-1)
    if test.dtype != torch.bool or test.shape[0] != n_rows:
        raise ValueError(f"score_ceiling: test must be a bool mask of {n_rows} rows, got {test.dtype} {tuple(test.shape)}.")
    train_rows = torch.nonzero(~test).reshape(-1)
    if train_rows.numel() < 2 or int(test.sum()) < 2:
        raise ValueError(f"score_ceiling: the split has {train_rows.numel()} training and {int(test.sum())} test rows; "
                         "each side needs at least 2.")
    if not 0 < float(k) <= 1:
        raise ValueError(f"score_ceiling: k={k!r} is not a fraction in (0, 1].")
    max_iter = check_int("score_ceiling(max_iter)", max_iter, minimum=1)
    x_np, x_test = x.numpy(), x[test].numpy()
    err_test, cost_test = error[test], cost[test]
    targets = {"error": error.numpy(), "cost": cost.numpy()}
    points = []
    for size in sizes:
        n = train_rows.numel() if size is None else min(check_int("score_ceiling(sizes)", size, minimum=2), train_rows.numel())
        generator = torch.Generator().manual_seed(int(seed) * 1_000_003 + n)
        pick = train_rows[torch.randperm(train_rows.numel(), generator=generator)[:n]].numpy()
        for target in CEILING_TARGETS:
            model = HistGradientBoostingRegressor(max_iter=max_iter, learning_rate=0.05, min_samples_leaf=min(20, max(2, n // 10)),
                                                  random_state=int(seed))
            score = torch.as_tensor(model.fit(x_np[pick], targets[target][pick]).predict(x_test), dtype=torch.float64)
            points.append({"labelled": n, "target": target, "spearman": spearman(score, err_test),
                           "capture": capture_at(score, cost_test, k)})
    return points


def plot_score_ceiling(runs: Mapping[str, Mapping[str, Any]], path: str | Path, *, target: float = 0.4, k: float = 0.2,
                       title: str = "") -> Path:
    """Spearman with ``|error|`` (left) and capture@k (right) against the labelled rows of the learned score.

    Each run is a faint line, their mean a bold one; the label-free scores are drawn at the runs' mean label
    count as their mean over runs with the range as an error bar.

    Args:
        runs: run name -> ``{"points": score_ceiling(...)'s list, "label_free": {score name: {"spearman": s,
            "capture": c}}, "labels": the run's expert labels (optional)}``. The learned score is drawn from the
            ``"error"`` target on the left and the ``"cost"`` target on the right (each figure's best), the other
            target's mean dashed: one score fitted to one target, judged by the other figure.
        path: the PNG to write.
        target: the line drawn at the targets (the visual issue's 0.4).
        k: the capture fraction (for the label and the chance line).
        title: the figure title.
    """
    from torchrl_devdagger.evaluation.plots import _figure, _save

    if not runs:
        raise ValueError("plot_score_ceiling: no runs to draw.")
    fig, axes = _figure(2, 1, (12, 4.6))
    panels = (("spearman", "error", "Spearman(score, |error|) on held-out rows"),
              ("capture", "cost", f"capture@{round(100 * k)}% of the mistake cost"))
    markers = ("o", "s", "^", "D", "v")
    labels = [float(r["labels"]) for r in runs.values() if r.get("labels")]
    at = sum(labels) / len(labels) if labels else 1.0
    for ax, (figure, trained_on, ylabel) in zip(axes[0], panels):
        for fit in (trained_on, *(t for t in CEILING_TARGETS if t != trained_on)):
            curves = []
            for run in runs.values():
                pts = [p for p in run["points"] if p["target"] == fit]
                curves.append(([p["labelled"] for p in pts], [p[figure] for p in pts]))
                if fit == trained_on:
                    ax.plot(*curves[-1], color="C0", alpha=0.25, linewidth=1)
            xs = [sum(c[0][i] for c in curves) / len(curves) for i in range(len(curves[0][0]))]
            ys = [_mean([c[1][i] for c in curves]) for i in range(len(curves[0][0]))]
            ax.plot(xs, ys, color="C0", marker="o", linewidth=2 if fit == trained_on else 1.2,
                    linestyle="-" if fit == trained_on else "--",
                    label=f"learned from labels, fit to {fit}: mean of {len(runs)}" + (" (runs faint)" if fit == trained_on else ""))
        names = list(next(iter(runs.values())).get("label_free", {}))
        for j, score in enumerate(names):
            values = [v for r in runs.values() if score in r.get("label_free", {})
                      if math.isfinite(v := r["label_free"][score][figure])]
            if values:
                mean = _mean(values)
                ax.errorbar([at * 1.1 ** j], [mean], yerr=[[max(mean - min(values), 0.0)], [max(max(values) - mean, 0.0)]], fmt=markers[j % len(markers)],
                            color=f"C{j + 1}", capsize=3, label=f"{score} (label-free), mean and range", zorder=3)
        ax.axhline(target, color="k", linestyle="--", linewidth=1, label=f"target {target}")
        if figure == "capture":
            ax.axhline(k, color="grey", linestyle=":", linewidth=1, label=f"chance {k}")
        ax.set_xscale("log")
        ax.set_xlabel("rows labelled by the expert that the learned score was fitted on")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan
