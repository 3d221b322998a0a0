"""The two figures of every run: its learning curve (``curves.png``) and its query timeline (``queries.png``).

Like :mod:`~torchrl_devdagger.evaluation.plots`: a :class:`matplotlib.figure.Figure` on the Agg
canvas (no display, no pyplot state, the global backend untouched), matplotlib imported only when a
function is called. Both take the run's plain values (``results.json``'s, or a
:class:`~torchrl_devdagger.dagger.TrainResult`'s) and draw what is there: missing points, ``nan``
thresholds or no score leave a panel with a note instead of failing.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_devdagger.evaluation.metrics import normalized_score
from torchrl_devdagger.evaluation.plots import _blank_figure, _save

__all__ = ["METRIC_LABELS", "plot_learning_curve", "plot_query_timeline"]

# metric -> (axis label, the key of its 95% half-width in an evaluation's dict, or None)
METRIC_LABELS: dict[str, tuple[str, str | None]] = {
    "mean_return": ("return (mean over evaluation episodes)", "return_ci95"),
    "mean_balanced_duration": ("balanced duration (steps)", "ci95"),
    "success_rate": ("success rate", None),
}

# reference policies drawn as horizontal lines: key in results -> label
_REFERENCES = (("expert", "expert"), ("random", "random policy"))


def _figure(nrows: int, size: tuple[float, float], **margins: float):
    """A figure of ``nrows`` stacked axes with fixed margins (no constrained layout: a third of the time)."""
    fig = _blank_figure(size)
    axes = fig.subplots(nrows, 1, squeeze=False)[:, 0]
    fig.subplots_adjust(**{"left": 0.11, "right": 0.97, "bottom": 0.09, "top": 0.93, "hspace": 0.35, **margins})
    return fig, axes


def _float(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _note(ax, text: str) -> None:
    ax.text(0.5, 0.75, text, transform=ax.transAxes, ha="center", va="center", color="grey", fontsize=10,
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})


def plot_learning_curve(
    results: Mapping[str, Any], path: str | Path, metric: str = "mean_return", *, title: str | None = None,
) -> Path:
    """The task metric against the expert labels used, from ``results["curve"]``, with the expert's and random levels.

    Every point of ``results["curve"]`` (dicts with ``"expert_labels"`` and ``metric``; the recipe's
    last point is the final evaluation) with a finite value is drawn, in order, with its 95% band
    where the point has one (``"return_ci95"`` for ``"mean_return"``, ``"ci95"`` for
    ``"mean_balanced_duration"``). ``results["expert"][metric]`` and ``results["random"][metric]``,
    where present and finite, are horizontal lines; with both and ``metric="mean_return"`` the
    title gives the last point's :func:`~torchrl_devdagger.evaluation.metrics.normalized_score`.
    The x axis is logarithmic when the labels span more than a decade (a point at 0 labels is
    drawn at 1 there).

    Args:
        results: the run's results (``results.json``'s dict); only ``"curve"``, ``"expert"`` and
            ``"random"`` are read, each optional.
        path: the PNG to write (parent folders are created), e.g. ``run_dir / "curves.png"``.
        metric: ``"mean_return"`` (default), ``"mean_balanced_duration"``, ``"success_rate"`` or any
            key the points hold.
        title: the figure title; default the task, protocol and seed where ``results`` has them.

    Returns:
        the path written.

    Examples:
        >>> plot_learning_curve(json.loads((run_dir / "results.json").read_text()), run_dir / "curves.png")  # doctest: +SKIP
    """
    label, ci_key = METRIC_LABELS.get(metric, (metric, None))
    xs, ys, cis = [], [], []
    for point in results.get("curve") or ():
        if not isinstance(point, Mapping):
            continue
        x, y = _float(point.get("expert_labels")), _float(point.get(metric))
        if math.isfinite(x) and math.isfinite(y):
            xs.append(x)
            ys.append(y)
            ci = _float(point.get(ci_key)) if ci_key else math.nan
            cis.append(ci if math.isfinite(ci) else 0.0)
    references = {}
    for key, name in _REFERENCES:
        entry = results.get(key)
        value = _float(entry.get(metric)) if isinstance(entry, Mapping) else math.nan
        if math.isfinite(value):
            references[name] = value

    fig, (ax,) = _figure(1, (7, 5), bottom=0.11)
    if xs:
        log = min(xs) >= 0 and max(xs) > 10 * max(min(xs), 1)
        shown = [max(x, 1.0) for x in xs] if log else xs
        ax.plot(shown, ys, marker="o", label="novice")
        if any(cis):
            ax.fill_between(shown, [y - c for y, c in zip(ys, cis)], [y + c for y, c in zip(ys, cis)], alpha=0.2,
                            label="95% interval")
        if log:
            ax.set_xscale("log")
        ax.set_xlabel("expert labels used" + (" (log scale)" if log else ""))
    else:
        _note(ax, f"no learning-curve points with {metric!r}")
        ax.set_xlabel("expert labels used")
    for (name, value), style in zip(references.items(), ("--", ":")):
        ax.axhline(value, linestyle=style, linewidth=1.2, color="grey", label=f"{name} ({value:.3g})")
    if metric == "success_rate":
        ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel(label)
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    if title is None:
        parts = [str(results[k]) for k in ("task",) if k in results]
        parts += [f"{results['protocol']} protocol"] if "protocol" in results else []
        if "seed" in results:
            parts.append(f"seed {results['seed']}")
        title = "learning curve" + (f" ({', '.join(parts)})" if parts else "")
        if xs and metric == "mean_return" and len(references) == 2:
            score = normalized_score(ys[-1], references["expert"], references["random policy"])
            if math.isfinite(score):
                title += f": final normalized score {score:.2f}"
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


def _column(timeline: Mapping[str, Any], key: str, n: int) -> list[float]:
    values = timeline.get(key)
    if not isinstance(values, Sequence) or len(values) != n:
        return [math.nan] * n
    return [_float(v) for v in values]


def plot_query_timeline(timeline: Mapping[str, Any] | None, path: str | Path, *, title: str | None = None) -> Path:
    """Cumulative expert labels against collection step (top) and the gate's score against its threshold (bottom).

    ``timeline`` is a :class:`~torchrl_devdagger.dagger.TrainResult`'s ``query_timeline`` (its
    format is documented there): one point per ``batches_per_point`` collector batches. The top
    panel draws ``"expert_labels"`` (or the running sum of ``"labels"``) at each point's end (from
    ``"start_frames"``); the bottom one the score's mean over the point's steps with its min-max
    band, and the threshold in force at each point's end as a step line over the point. The bottom panel's y axis is logarithmic when every value drawn is
    positive. Points without a score or a threshold (``nan``) are left out; a panel with nothing
    to draw says so.

    Args:
        timeline: the timeline dict (``None`` or empty: both panels say there are no points).
        path: the PNG to write (parent folders are created), e.g. ``run_dir / "queries.png"``.
        title: the figure title.

    Returns:
        the path written.

    Examples:
        >>> plot_query_timeline(trainer.result.query_timeline, run_dir / "queries.png")  # doctest: +SKIP
    """
    timeline = timeline if isinstance(timeline, Mapping) else {}
    frames = [_float(v) for v in (timeline.get("frames") or [])]
    n = len(frames)
    totals = _column(timeline, "expert_labels", n)
    if any(math.isnan(t) for t in totals):  # no totals: the running sum of the labels per point
        running, totals = 0.0, []
        for labels in _column(timeline, "labels", n):
            running += labels if math.isfinite(labels) else 0.0
            totals.append(running)
    mean, low, high = (_column(timeline, k, n) for k in ("score_mean", "score_min", "score_max"))
    threshold = _column(timeline, "threshold", n)

    fig, (top, bottom) = _figure(2, (8, 6.5), top=0.9 if title else 0.95)
    keep = [i for i in range(n) if math.isfinite(frames[i]) and math.isfinite(totals[i])]
    if keep:
        xs, ys = [frames[i] for i in keep], [totals[i] for i in keep]
        start, first = _float(timeline.get("start_frames")), _float(_column(timeline, "labels", n)[keep[0]])
        if keep[0] == 0 and math.isfinite(start) and start < xs[0] and math.isfinite(first):
            xs, ys = [start, *xs], [ys[0] - first, *ys]  # the labels before the first point
        top.plot(xs, ys, marker=".", markersize=3)
        per = _float(timeline.get("batches_per_point"))
        per = int(per) if math.isfinite(per) and per >= 1 else 1
        top.set_title(f"expert labels so far ({int(totals[keep[-1]])} at step {int(frames[keep[-1]])}; "
                      f"a point every {per} batch{'es' if per != 1 else ''})", fontsize=10)
    else:
        _note(top, "no timeline points")
    top.set_ylabel("cumulative expert labels")
    top.grid(alpha=0.3)

    drawn: list[float] = []
    scored = [i for i in range(n) if math.isfinite(frames[i]) and math.isfinite(mean[i])]
    if scored:
        xs = [frames[i] for i in scored]
        bottom.plot(xs, [mean[i] for i in scored], label="score (mean over the steps)", color="tab:blue")
        band = [i for i in scored if math.isfinite(low[i]) and math.isfinite(high[i])]
        if band:
            bottom.fill_between([frames[i] for i in band], [low[i] for i in band], [high[i] for i in band], alpha=0.2,
                                color="tab:blue", label="score min-max")
            drawn += [low[i] for i in band] + [high[i] for i in band]
        drawn += [mean[i] for i in scored]
    gated = [i for i in range(n) if math.isfinite(frames[i]) and math.isfinite(threshold[i])]
    if gated:
        bottom.step([frames[i] for i in gated], [threshold[i] for i in gated], where="pre", color="tab:red",
                    label="threshold in force")
        drawn += [threshold[i] for i in gated]
    if drawn:
        if all(v > 0 for v in drawn):
            bottom.set_yscale("log")
        bottom.legend(fontsize=8, loc="best")
    else:
        _note(bottom, "no gate score or threshold recorded")
    if not scored and gated:
        bottom.set_title("the gate's threshold (no score recorded)", fontsize=10)
    elif scored and not gated:
        bottom.set_title("the gate's score (the gate has no threshold)", fontsize=10)
    else:
        bottom.set_title("the gate's score (the policy's std) against its threshold", fontsize=10)
    bottom.set_xlabel("collection step (env steps, all envs)")
    bottom.set_ylabel("std (action units)")
    bottom.grid(alpha=0.3, which="both")
    if keep or scored or gated:
        bottom.sharex(top)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
