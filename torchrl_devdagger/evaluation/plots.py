"""Figures of a novice's representation and uncertainty (the paper's Figs. 5 and 7), written as PNGs.

Everything draws on a :class:`matplotlib.figure.Figure` with the Agg canvas: no display, no
pyplot state, and the global matplotlib backend is left alone. matplotlib is imported when a
function is called (it is an optional dependency: ``pip install torchrl-devdagger[recipes]``).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from torchrl_devdagger._validation import check_int

__all__ = [
    "pd_reference_command",
    "plot_calibration",
    "plot_latent_space",
    "plot_learning_curves",
    "plot_query_rates",
    "plot_uncertainty_map",
    "project_2d",
]

# Names of the ground-truth state [x, x_dot, theta, theta_dot].
_STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")


def _blank_figure(size: tuple[float, float], **options: Any):
    """A matplotlib ``Figure`` on an Agg canvas (matplotlib imported here, so the package imports without it)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            "the evaluation figures need matplotlib: pip install matplotlib (or pip install torchrl-devdagger[recipes])."
        ) from err
    fig = Figure(figsize=size, **options)
    FigureCanvasAgg(fig)
    return fig


def _figure(ncols: int, nrows: int, size: tuple[float, float]):
    fig = _blank_figure(size, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _finite(name: str, value: Any, ndim: int | None = None) -> torch.Tensor:
    x = torch.as_tensor(value).detach().to("cpu", torch.float64)
    if ndim is not None and x.ndim != ndim:
        raise ValueError(f"{name} has shape {tuple(x.shape)}: expected a {ndim}-d tensor.")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains non-finite values (nan/inf): only finite values can be plotted.")
    return x


def project_2d(latents: torch.Tensor) -> tuple[torch.Tensor, list[str]]:
    """Latents ``[N, d]`` in 2-d, with axis labels: as they are for ``d <= 2``, else the first two principal components.

    The PCA centres the latents and takes the top two right singular vectors (``torch.linalg.svd``);
    the labels give the share of the variance each component explains. A 1-d latent is drawn
    against a zero second axis.

    Examples:
        >>> xy, labels = project_2d(torch.randn(100, 4))
        >>> xy.shape, labels[0].startswith("PC1")
        (torch.Size([100, 2]), True)
    """
    z = _finite("latents", latents, ndim=2)
    n, d = z.shape
    if n == 0 or d == 0:
        raise ValueError(f"latents has shape {tuple(z.shape)}: pass a non-empty [N, d] tensor.")
    if d == 1:
        return torch.cat([z, torch.zeros_like(z)], 1), ["latent 1", "(1-d latent)"]
    if d == 2:
        return z, ["latent 1", "latent 2"]
    centred = z - z.mean(0)
    _, s, vh = torch.linalg.svd(centred, full_matrices=False)
    share = (s**2) / (s**2).sum().clamp_min(1e-300)
    xy = centred @ vh[:2].T
    return xy, [f"PC{i + 1} of the {d}-d latent ({100 * float(share[i]):.3g}% var.)" for i in range(2)]


def plot_latent_space(
    latents: torch.Tensor,
    states: torch.Tensor,
    path: str | Path,
    *,
    title: str | None = None,
    theta_index: int = 2,
    theta_dot_index: int = 3,
    point_size: float = 8.0,
) -> Path:
    """The paper's Fig. 7: the ground-truth ``(theta, theta_dot)`` plane beside the novice's latent space.

    Four panels: left the ground-truth plane, right the latents (2-d as they are, larger ones
    projected on their first two principal components, see :func:`project_2d`); the top row
    colours every point by theta, the bottom row by theta_dot, with colourbars. A latent that
    has learnt the pole's state shows the same smooth colour gradients as the ground truth.

    Args:
        latents: ``[N, d]`` encoder outputs (e.g. ``policy.feature(pixels)`` of a visual novice).
        states: ``[N, 4]`` ground-truth states of the same rows.
        path: the PNG to write (parent folders are created).
        title: figure title.
        theta_index, theta_dot_index: where theta and theta_dot are in a state.
        point_size: marker size.

    Returns:
        the path written.

    Raises:
        ValueError: for mismatched row counts or non-finite values.

    Examples:
        >>> plot_latent_space(torch.randn(50, 4), torch.randn(50, 4), "/tmp/latent.png")  # doctest: +SKIP
        PosixPath('/tmp/latent.png')
    """
    xy, labels = project_2d(latents)
    s = _finite("states", states, ndim=2)
    if s.shape[0] != xy.shape[0]:
        raise ValueError(f"latents has {xy.shape[0]} rows and states {s.shape[0]}: pass one state per latent.")
    for name, index in (("theta_index", theta_index), ("theta_dot_index", theta_dot_index)):
        if not 0 <= index < s.shape[1]:
            raise ValueError(f"{name}={index!r} is out of range for states with {s.shape[1]} columns.")
    theta, theta_dot = s[:, theta_index].numpy(), s[:, theta_dot_index].numpy()
    fig, axes = _figure(2, 2, (10, 8.5))
    for row, (values, name) in enumerate(((theta, "theta (rad)"), (theta_dot, "theta_dot (rad/s)"))):
        for col in range(2):
            ax = axes[row, col]
            if col == 0:
                sc = ax.scatter(theta, theta_dot, c=values, s=point_size, cmap="coolwarm")
                ax.set_xlabel("theta (rad)")
                ax.set_ylabel("theta_dot (rad/s)")
                ax.set_title(f"ground-truth state, coloured by {name.split()[0]}")
            else:
                sc = ax.scatter(xy[:, 0].numpy(), xy[:, 1].numpy(), c=values, s=point_size, cmap="coolwarm")
                ax.set_xlabel(labels[0])
                ax.set_ylabel(labels[1])
                ax.set_title(f"latent space, coloured by {name.split()[0]}")
            fig.colorbar(sc, ax=ax, label=name)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def pd_reference_command(states: torch.Tensor, kp: float = 0.1, kd: float = 0.5, dt: float = 0.02) -> torch.Tensor:
    """The PID expert's command without its integral term, as a function of the state: ``kp * theta + kd * dt * theta_dot``.

    The PID's derivative term is the change of theta over one step, ``D ~= dt * theta_dot`` (gymnasium's
    cart-pole steps 0.02 s); the integral term depends on the episode's history and has no value
    at a bare state, so this is the reference for the expert on a grid of states.
    """
    s = torch.as_tensor(states, dtype=torch.float64)
    return kp * s[..., 2] + kd * dt * s[..., 3]


def _range(values: torch.Tensor, given, pad: float = 0.25) -> tuple[float, float]:
    if given is not None:
        lo, hi = float(given[0]), float(given[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"range {given!r} is not allowed: pass (low, high) with finite low < high.")
        return lo, hi
    lo, hi = float(values.min()), float(values.max())
    span = max(hi - lo, 1e-3)
    return lo - pad * span, hi + pad * span


def plot_uncertainty_map(
    policy,
    path: str | Path,
    *,
    train_states: torch.Tensor | None = None,
    train_labels: torch.Tensor | None = None,
    expert_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
    std: str = "scale",
    theta_range: tuple[float, float] | None = None,
    theta_dot_range: tuple[float, float] | None = None,
    grid_size: int = 60,
    title: str | None = None,
) -> Path:
    """The paper's Fig. 5 for a state-based novice: its data, its std and its error over the (theta, theta_dot) plane.

    Three panels: the training states coloured by their labels (the expert's command); the
    novice's std over a ``grid_size x grid_size`` grid of states ``[0, 0, theta, theta_dot]``
    (training states overlaid); and ``|novice mean - expert|`` over the same grid. The expert on
    the grid is ``expert_fn(states [G, 4]) -> [G]`` (default :func:`pd_reference_command`: the
    PID without its history-dependent integral term), so the error map shows where the novice
    departs from the expert's state-dependent part.

    Args:
        policy: a state-based :class:`~torchrl_devdagger.modules.GPPolicy` (``predict`` on ``[G, 4]`` states).
        path: the PNG to write.
        train_states: ``[M, 4]`` training states; ``None`` takes ``policy.get_data()[0]``.
        train_labels: ``[M]`` or ``[M, 1]`` labels; ``None`` takes ``policy.get_data()[1]``.
        expert_fn: the expert's command on a batch of states.
        std: ``"scale"`` (predictive std) or ``"latent_scale"`` (std of f).
        theta_range, theta_dot_range: grid extent; default the training states' span padded by 25% each side.
        grid_size: grid points per axis, at least 2.
        title: figure title.

    Returns:
        the path written.

    Raises:
        ValueError: for non-finite or mismatched data, a bad range, grid size or ``std``.

    Examples:
        >>> plot_uncertainty_map(policy, "/tmp/uncertainty.png")  # doctest: +SKIP
        PosixPath('/tmp/uncertainty.png')
    """
    if std not in ("scale", "latent_scale"):
        raise ValueError(f"std={std!r} is not allowed: choose one of 'scale', 'latent_scale'.")
    grid_size = check_int("grid_size", grid_size, minimum=2)
    if train_states is None or train_labels is None:
        X, Y = policy.get_data()
        train_states = X if train_states is None else train_states
        train_labels = Y if train_labels is None else train_labels
    s = _finite("train_states", train_states, ndim=2)
    y = _finite("train_labels", train_labels).reshape(-1)
    if s.shape[0] == 0 or s.shape[1] < 4 or y.shape[0] != s.shape[0]:
        raise ValueError(
            f"train_states {tuple(s.shape)} and train_labels {tuple(y.shape)}: pass [M, 4] states with M >= 1 and one label each."
        )
    expert_fn = pd_reference_command if expert_fn is None else expert_fn
    t_lo, t_hi = _range(s[:, 2], theta_range)
    d_lo, d_hi = _range(s[:, 3], theta_dot_range)
    theta = torch.linspace(t_lo, t_hi, grid_size, dtype=torch.float64)
    theta_dot = torch.linspace(d_lo, d_hi, grid_size, dtype=torch.float64)
    tt, dd = torch.meshgrid(theta, theta_dot, indexing="xy")  # [len(theta_dot), len(theta)]
    grid = torch.zeros(tt.numel(), 4, dtype=torch.float64)
    grid[:, 2], grid[:, 3] = tt.reshape(-1), dd.reshape(-1)
    dtype = policy.get_data()[0].dtype if callable(getattr(policy, "get_data", None)) else torch.float32
    with torch.no_grad():
        loc, scale, latent_scale = policy.predict(grid.to(dtype if dtype.is_floating_point else torch.float32))
    sd = (scale if std == "scale" else latent_scale)[..., 0].to(torch.float64).reshape(tt.shape)
    reference = _finite("expert_fn(grid)", expert_fn(grid)).reshape(-1)
    error = (loc[..., 0].to(torch.float64).reshape(-1) - reference).abs().reshape(tt.shape)
    _finite(f"the policy's {std!r} on the grid", sd)
    _finite("the policy's mean on the grid", error)

    fig, axes = _figure(3, 1, (16, 4.8))
    extent = (t_lo, t_hi, d_lo, d_hi)
    ax = axes[0, 0]
    bound = float(y.abs().max()) or 1.0
    sc = ax.scatter(s[:, 2].numpy(), s[:, 3].numpy(), c=y.numpy(), s=10, cmap="coolwarm", vmin=-bound, vmax=bound)
    fig.colorbar(sc, ax=ax, label="expert command")
    ax.set_title(f"training data ({s.shape[0]} labels)")
    ax.set_xlim(t_lo, t_hi)
    ax.set_ylim(d_lo, d_hi)
    for ax, values, label in (
        (axes[0, 1], sd, f"novice std ({std})"),
        (axes[0, 2], error, "|novice mean - expert|"),
    ):
        im = ax.imshow(values.numpy(), origin="lower", extent=extent, aspect="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label=label, format="%.3g")  # no offset text over the title
        lo, hi = float(values.min()), float(values.max())
        if hi - lo <= 1e-3 * max(abs(hi), 1e-300):  # flat: say so, the colours only show rounding
            ax.text(0.5, 0.92, f"flat: {hi:.3g} (relative spread {(hi - lo) / max(abs(hi), 1e-300):.1g})",
                    transform=ax.transAxes, ha="center", color="black", fontsize=10,
                    bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
        ax.scatter(s[:, 2].numpy(), s[:, 3].numpy(), s=3, c="white", alpha=0.6)
        ax.set_title(label + " on states [0, 0, theta, theta_dot]")
    for ax in axes[0]:
        ax.set_xlabel("theta (rad)")
        ax.set_ylabel("theta_dot (rad/s)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_calibration(
    std: torch.Tensor,
    error: torch.Tensor,
    path: str | Path,
    *,
    title: str | None = None,
    log: bool = True,
) -> Path:
    """Scatter of the novice's std against ``|error|``, with the lines ``|error| = std`` and ``= 2 std``.

    Points under the lines are covered at one / two sigma; the legend gives the observed coverage
    beside a calibrated Gaussian's (0.683, 0.954). With ``log=True`` both axes are logarithmic
    (zero errors are drawn at a tenth of the smallest positive one; the std axis stays linear when
    the stds span less than a decade).

    Args:
        std: ``[N]`` stds (> 0 for log axes).
        error: ``[N]`` errors (signed or absolute).
        path: the PNG to write.
        title: figure title.
        log: logarithmic axes.

    Returns:
        the path written.

    Raises:
        ValueError: for mismatched lengths, non-finite values, negative stds, or a zero std on log axes.

    Examples:
        >>> plot_calibration(torch.rand(100) + 0.1, torch.randn(100), "/tmp/calibration.png")  # doctest: +SKIP
        PosixPath('/tmp/calibration.png')
    """
    sd = _finite("std", std).reshape(-1)
    err = _finite("error", error).reshape(-1).abs()
    if sd.shape != err.shape or sd.numel() == 0:
        raise ValueError(f"std has {sd.numel()} values and error {err.numel()}: pass equally long, non-empty inputs.")
    if bool((sd < 0).any()) or (log and bool((sd <= 0).any())):
        raise ValueError("std must be > 0 (>= 0 without log axes).")
    cover1 = float((err <= sd).to(torch.float64).mean())
    cover2 = float((err <= 2 * sd).to(torch.float64).mean())
    shown = err.clone()
    if log:
        positive = err[err > 0]
        floor = float(positive.min()) / 10 if positive.numel() else float(sd.min()) / 10
        shown = shown.clamp_min(floor)
    fig, axes = _figure(1, 1, (6, 5.5))
    ax = axes[0, 0]
    ax.scatter(sd.numpy(), shown.numpy(), s=6, alpha=0.5, label="held-out states")
    lo, hi = float(sd.min()), float(sd.max())
    if hi <= lo:
        hi = lo * 1.1 + 1e-12
    line = torch.linspace(lo, hi, 50) if not log else torch.logspace(math.log10(lo), math.log10(hi), 50)
    ax.plot(line.numpy(), line.numpy(), "k-", label=f"|error| = std (covered {cover1:.2f}, Gaussian 0.683)")
    ax.plot(line.numpy(), 2 * line.numpy(), "k--", label=f"|error| = 2 std (covered {cover2:.2f}, Gaussian 0.954)")
    if log:
        # a std range under a decade reads better on a linear axis (log ticks would crowd)
        if hi / lo > 10:
            ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel("novice std")
    ax.set_ylabel("|novice mean - expert|")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title or f"calibration on {sd.numel()} held-out states")
    return _save(fig, path)


def _split_visual(items: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """``[("state", ...), ("pixels", ...)]``: titles starting with "Visual" go to the pixels group (empty groups dropped)."""
    groups = {"state": {k: v for k, v in items.items() if not k.lower().startswith("visual")},
              "pixels": {k: v for k, v in items.items() if k.lower().startswith("visual")}}
    return [(name, group) for name, group in groups.items() if group]


def plot_learning_curves(
    curves: Mapping[str, Sequence[tuple[float, float]]], path: str | Path, *, title: str = "", reference: Mapping[str, float] | None = None,
) -> Path:
    """Balanced duration against expert labels used, one line per method (state and visual panels).

    Args:
        curves: method title -> points ``(expert labels, balanced duration)`` in training order; a
            one-point curve (behaviour cloning) is drawn as a marker. Titles starting with
            ``"Visual"`` go to the right panel.
        path: the PNG to write.
        title: the figure title.
        reference: horizontal lines, e.g. ``{"PID expert": 97.0, "random policy": 20.1}``.

    Examples:
        >>> plot_learning_curves({"State-based DevDAgger": [(20, 95.0), (21, 98.0)]}, "curves.png")  # doctest: +SKIP
    """
    panels = _split_visual(curves)
    if not panels:
        raise ValueError("plot_learning_curves: no curves to draw.")
    fig, axes = _figure(len(panels), 1, (7 * len(panels), 5.5))
    for ax, (name, group) in zip(axes[0], panels):
        for label, points in group.items():
            pts = _finite(f"curve {label!r}", [list(p) for p in points], ndim=2)
            ax.plot(pts[:, 0].clamp_min(1).numpy(), pts[:, 1].numpy(), marker="o", label=label)
        for label, value in (reference or {}).items():
            ax.axhline(float(value), linestyle="--", linewidth=1, color="grey")
            ax.annotate(label, (0.01, float(value)), xycoords=("axes fraction", "data"), fontsize=8, color="grey",
                        va="bottom")
        ax.set_xscale("log")
        ax.set_xlabel("expert labels used (log scale)")
        ax.set_ylabel("balanced duration (steps)")
        ax.set_title(f"{name} novices")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=1)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_query_rates(series: Mapping[str, Mapping[str, Sequence[float]]], path: str | Path, *, title: str = "") -> Path:
    """Query rate against collection step (left) and the gate's threshold after each refit (right).

    One row of panels for state novices and one for visual ones (titles starting with "Visual").

    Args:
        series: method title -> ``{"steps": [...], "rate": [...], "threshold": [...]}`` (one value
            per collector batch; thresholds may be ``nan`` for gates without one).
        path: the PNG to write.
        title: the figure title.
    """
    rows = _split_visual(series)
    if not rows:
        raise ValueError("plot_query_rates: no series to draw.")
    window = 5  # batches
    fig, axes = _figure(2, len(rows), (14, 4.8 * len(rows)))
    for (name, group), (rate_ax, threshold_ax) in zip(rows, axes):
        for label, s in group.items():
            steps = _finite(f"{label!r} steps", s["steps"], ndim=1)
            rate = _finite(f"{label!r} rate", s["rate"], ndim=1)
            kernel = torch.ones(1, 1, window, dtype=rate.dtype) / window
            padded = torch.nn.functional.pad(rate.reshape(1, 1, -1), (window - 1, 0), mode="replicate")
            smooth = torch.nn.functional.conv1d(padded, kernel).reshape(-1)  # trailing mean
            (line,) = rate_ax.plot(steps.numpy(), smooth.numpy(), label=label)
            threshold = torch.as_tensor(list(s["threshold"]), dtype=torch.float64)
            keep = torch.isfinite(threshold) & (threshold > 0)
            if bool(keep.any()):
                threshold_ax.plot(steps[keep].numpy(), threshold[keep].numpy(), label=label, color=line.get_color())
        rate_ax.set_xlabel("collection step")
        rate_ax.set_ylabel(f"query rate (mean over seeds, last {window} batches)")
        rate_ax.set_ylim(-0.02, 1.02)
        rate_ax.set_title(f"{name} novices: query rate")
        rate_ax.grid(alpha=0.3)
        rate_ax.legend(fontsize=7, loc="upper right")
        threshold_ax.set_xlabel("collection step")
        threshold_ax.set_ylabel("threshold in force (std, command units)")
        threshold_ax.set_title(f"{name} novices: the gate's threshold (gates with one)")
        threshold_ax.grid(alpha=0.3, which="both")
        if threshold_ax.lines:
            threshold_ax.set_yscale("log")
            threshold_ax.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    return _save(fig, path)
