"""Is the novice's uncertainty informative? Rank, distance and coverage figures on held-out states.

A DevDAgger novice asks the expert when its predictive std is high, so the std should rank
states by how wrong the novice's mean is (Spearman correlation with the error), be higher far
from the training data than near it (AUROC in ground-truth state space) and, for a Gaussian
predictive, cover the expert's command as often as a Gaussian would (about 68.3% within one
std, 95.4% within two).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_choice, check_int
from torchrl_devdagger.dagger.oracle_gate import mistake_costs  # the oracle gate's score: one definition

__all__ = [
    "auroc",
    "capture_at",
    "mistake_costs",
    "calibration_report",
    "coverage",
    "format_calibration",
    "nearest_neighbour_distance",
    "rankdata",
    "spearman",
    "scaled_state_features",
]

_STD_KEYS = ("scale", "latent_scale")
_GAUSSIAN_COVERAGE = {1: math.erf(1 / math.sqrt(2)), 2: math.erf(2 / math.sqrt(2))}


def _as_finite(name: str, value: Any, *, ndim: int | None = None) -> torch.Tensor:
    """``value`` as a float64 tensor, or a ``ValueError`` naming ``name`` for non-finite entries."""
    x = torch.as_tensor(value).detach().to("cpu", torch.float64)
    if ndim is not None and x.ndim != ndim:
        raise ValueError(f"{name} has shape {tuple(x.shape)}: expected a {ndim}-d tensor.")
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} contains {bad} non-finite value(s) (nan/inf): only finite values are allowed.")
    return x


def rankdata(x: torch.Tensor) -> torch.Tensor:
    """Ranks ``1..n`` of a 1-d tensor, tied values sharing their average rank (scipy's ``"average"``).

    Examples:
        >>> rankdata(torch.tensor([10.0, 20.0, 10.0, 5.0]))
        tensor([2.5000, 4.0000, 2.5000, 1.0000], dtype=torch.float64)
    """
    x = _as_finite("rankdata(x)", x, ndim=1)
    values, order = torch.sort(x, stable=True)
    _, inverse, counts = torch.unique_consecutive(values, return_inverse=True, return_counts=True)
    ends = torch.cumsum(counts, 0).to(torch.float64)  # 1-based rank of each group's last member
    average = ends - (counts.to(torch.float64) - 1) / 2
    ranks = torch.empty_like(x)
    ranks[order] = average[inverse]
    return ranks


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation: Pearson correlation of the average ranks of ``x`` and ``y``.

    Returns ``nan`` when either input is constant (the correlation is undefined), like scipy.

    Raises:
        ValueError: for inputs of different lengths, fewer than 2 values or non-finite values.

    Examples:
        >>> spearman(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 10.0, 100.0]))
        1.0
    """
    rx, ry = rankdata(torch.as_tensor(x).reshape(-1)), rankdata(torch.as_tensor(y).reshape(-1))
    if rx.shape != ry.shape or rx.numel() < 2:
        raise ValueError(
            f"spearman: x has {rx.numel()} values and y {ry.numel()}; pass two equally long inputs of at least 2 values."
        )
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denominator = math.sqrt(float((rx * rx).sum()) * float((ry * ry).sum()))
    if denominator == 0.0:
        return float("nan")
    return max(-1.0, min(1.0, float((rx * ry).sum()) / denominator))


def auroc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the ROC curve of ``scores`` for the positives of ``labels`` (Mann-Whitney U).

    The probability that a random positive scores higher than a random negative, ties counting
    one half; invariant to any strictly increasing transform of the scores.

    Args:
        scores: ``[n]`` finite scores (higher means "positive").
        labels: ``[n]`` booleans (or 0/1).

    Raises:
        ValueError: for non-finite scores, mismatched lengths, or a class with no member.

    Examples:
        >>> auroc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1]))
        0.75
    """
    s = _as_finite("auroc(scores)", torch.as_tensor(scores).reshape(-1), ndim=1)
    y = torch.as_tensor(labels).reshape(-1)
    if y.shape != s.shape:
        raise ValueError(f"auroc: scores have {s.numel()} values and labels {y.numel()}; pass equally long inputs.")
    if y.dtype != torch.bool:
        if not bool(((y == 0) | (y == 1)).all()):
            raise ValueError("auroc(labels): labels must be booleans or 0/1.")
        y = y.bool()
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(
            f"auroc: {n_pos} positive(s) and {n_neg} negative(s); the AUROC needs at least one of each."
        )
    ranks = rankdata(s)
    u = float(ranks[y].sum()) - n_pos * (n_pos + 1) / 2
    return u / (n_pos * n_neg)


def coverage(error: torch.Tensor, std: torch.Tensor, k: float = 1.0) -> float:
    """Fraction of entries with ``|error| <= k * std`` (0.683 for k=1 and 0.954 for k=2 if calibrated).

    Raises:
        ValueError: for non-finite values, negative stds or mismatched shapes.

    Examples:
        >>> coverage(torch.tensor([0.5, -1.5, 3.0]), torch.ones(3), k=2.0)
        0.6666666666666666
    """
    e = _as_finite("coverage(error)", error).reshape(-1)
    s = _as_finite("coverage(std)", std).reshape(-1)
    if e.shape != s.shape or e.numel() == 0:
        raise ValueError(f"coverage: error has {e.numel()} values and std {s.numel()}; pass equally long, non-empty inputs.")
    if bool((s < 0).any()):
        raise ValueError("coverage(std): stds must be >= 0.")
    return float((e.abs() <= k * s).to(torch.float64).mean())


def capture_at(score: torch.Tensor, cost: torch.Tensor, k: float) -> float:
    """The share of the total ``cost`` that falls in the top ``k`` fraction of ``score``: the ``ceil(k * n)`` rows of
    highest score (ties: the lower index first). A score that knows nothing captures about ``k``; ``nan`` when
    the total cost is 0 (no mistakes).

    Examples:
        >>> capture_at(torch.tensor([0.9, 0.1, 0.5, 0.2]), torch.tensor([3.0, 0.0, 1.0, 0.0]), 0.25)
        0.75
    """
    s = _as_finite("capture_at(score)", torch.as_tensor(score).reshape(-1), ndim=1)
    c = _as_finite("capture_at(cost)", torch.as_tensor(cost).reshape(-1), ndim=1)
    if s.shape != c.shape or s.numel() == 0:
        raise ValueError(f"capture_at: score has {s.numel()} values and cost {c.numel()}; pass equally long, non-empty inputs.")
    if not 0 < float(k) <= 1:
        raise ValueError(f"capture_at: k={k!r} is not a fraction in (0, 1].")
    total = float(c.sum())
    if total <= 0:
        return float("nan")
    top = torch.sort(-s, stable=True).indices[: math.ceil(float(k) * s.numel())]
    return float(c[top].sum()) / total


def scaled_state_features(states: torch.Tensor, indices: Sequence[int] = (2, 3), scales: Sequence[float] = (100.0, 10.0)) -> torch.Tensor:
    """``states[..., indices] * scales`` in float64: the ground-truth space distances are measured in.

    The default is the paper's feature space of the cart-pole: ``theta * 100, theta_dot * 10``.

    Raises:
        ValueError: for mismatched ``indices``/``scales``, an index out of range or non-finite states.
    """
    x = _as_finite("states", states)
    indices, scales = list(indices), [float(v) for v in scales]
    if len(indices) != len(scales) or not indices:
        raise ValueError(
            f"scaled_state_features: state_features={indices!r} and state_scales={scales!r} must be non-empty and equally long."
        )
    if x.ndim < 1 or any(not -x.shape[-1] <= i < x.shape[-1] for i in indices):
        raise ValueError(
            f"state_features={indices!r} indexes states of shape {tuple(x.shape)}: each index must be in "
            f"[0, {x.shape[-1] if x.ndim else 0})."
        )
    return x[..., indices] * torch.tensor(scales, dtype=torch.float64)


def nearest_neighbour_distance(query: torch.Tensor, reference: torch.Tensor, *, chunk: int = 4096) -> torch.Tensor:
    """Euclidean distance ``[N]`` from each row of ``query`` ``[N, d]`` to its nearest row of ``reference`` ``[M, d]``.

    Raises:
        ValueError: for an empty reference, mismatched dimensions or non-finite values.
    """
    q = _as_finite("query", query, ndim=2)
    r = _as_finite("reference", reference, ndim=2)
    if r.shape[0] == 0 or q.shape[1] != r.shape[1]:
        raise ValueError(
            f"nearest_neighbour_distance: query {tuple(q.shape)} and reference {tuple(r.shape)} need the same "
            "feature dimension and a non-empty reference."
        )
    out = [torch.cdist(q[i : i + chunk], r).min(dim=1).values for i in range(0, q.shape[0], chunk)]
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)


def _predict(policy, heldout: TensorDictBase, input_key, loc_key, std_key, batch_size):
    """(loc, std) ``[N, m]`` of the policy on the held-out rows, in batches."""
    locs, stds = [], []
    use_predict = input_key is not None and callable(getattr(policy, "predict", None))
    n = heldout.shape[0]
    with torch.no_grad():
        for i in range(0, n, batch_size):
            rows = heldout[i : i + batch_size]
            if use_predict:
                loc, scale, latent_scale = policy.predict(rows.get(input_key))
                std = scale if std_key == "scale" else latent_scale
            else:
                out = policy(rows.clone(False))
                loc, std = out.get(loc_key), out.get(std_key)
            locs.append(loc.reshape(loc.shape[0], -1))
            stds.append(std.reshape(std.shape[0], -1))
    return torch.cat(locs), torch.cat(stds)


def calibration_report(
    policy,
    heldout: TensorDictBase,
    *,
    train_states: torch.Tensor | None = None,
    input_key: NestedKey | None = "observation",
    state_key: NestedKey = "observation",
    target_key: NestedKey = "expert_action",
    std: str = "scale",
    loc_key: NestedKey = "loc",
    state_features: Sequence[int] = (2, 3),
    state_scales: Sequence[float] = (100.0, 10.0),
    far_fraction: float = 1 / 3,
    batch_size: int = 1024,
    action_mapping: str = "discrete",
) -> dict[str, Any]:
    """Calibration figures of a novice's uncertainty on held-out, expert-labelled states.

    For every held-out row the novice's mean ``loc`` and std (``std="scale"``: the predictive std
    of the targets, the paper's gate; ``"latent_scale"``: the std of f) are compared with the
    expert's command ``target_key``, ``error = loc - command``:

    * ``spearman_std_error``: Spearman rank correlation of std and ``|error|``;
    * ``auroc_far_near``: AUROC of the std for telling *far* rows from *near* ones. Distance is
      the nearest-neighbour Euclidean distance from the row's ground-truth state features
      (``states[:, state_features] * state_scales``, by default the paper's ``theta * 100,
      theta_dot * 10``) to the same features of ``train_states`` (the ground-truth states of the
      novice's labelled training rows). With ``q_lo`` and ``q_hi`` the ``far_fraction`` and
      ``1 - far_fraction`` quantiles of the held-out distances (torch's linear interpolation),
      *near* rows have distance ``<= q_lo`` and *far* rows ``>= q_hi`` (and ``> q_lo``); the
      rows between are left out. The default ``1/3`` compares the bottom and the top third (a
      clearer contrast than a median split, and stable: each class holds a third of the rows);
      ``far_fraction=0.5`` is a median split. ``nan`` when either class is empty;
    * ``spearman_std_distance``: Spearman correlation of std and nearest-neighbour distance;
    * ``coverage_1sigma``, ``coverage_2sigma``: fraction of rows with ``|error| <= k * std``;
      a calibrated Gaussian gives 0.683 and 0.954 (``ideal_coverage_1sigma`` and ``_2sigma``);
    * ``capture_at_10``, ``capture_at_20``: the share of the novice's mistake cost (:func:`mistake_costs` for
      ``action_mapping``) in the 10% and 20% of rows of largest std (:func:`capture_at`: a gate's score that
      knows nothing captures about 0.1 and 0.2); ``capture_unweighted_at_20``: the same for the count of
      mistakes; ``capture_decision_at_20``: the weighted capture of the decision gate's score (the probability
      that the action is wrong, :func:`~torchrl_devdagger.dagger.wrong_action_probability`, from ``loc`` and the
      std); ``mistakes``: the rows where the novice's action is wrong;
    * ``n``, ``mean_abs_error``, ``mean_std``, ``action_agreement`` (fraction of rows where the
      novice's mean has the sign of the expert's command, i.e. the same discrete action), the
      thresholds ``near_threshold`` / ``far_threshold``, the class sizes ``n_near`` / ``n_far``,
      and the settings used (``std``, ``state_features``, ``state_scales``, ``far_fraction``).

    With several outputs every output element is one sample (a row's far/near label is repeated).

    Args:
        policy: a :class:`~torchrl_devdagger.modules.GPPolicy` or any TensorDict module writing
            ``loc_key`` and the std entry.
        heldout: a TensorDict ``[N]`` with ``state_key``, ``target_key`` and the policy's input
            (e.g. from :func:`~torchrl_devdagger.evaluation.collect_heldout_states`).
        train_states: ``[M, *]`` ground-truth states of the training rows. ``None`` takes the
            policy's own training inputs (``policy.get_data()[0]``), which are the states for a
            state-based novice; a visual novice needs them passed.
        input_key: the held-out entry given to ``policy.predict`` (``"pixels"`` for a visual
            novice). ``None`` calls the policy as a TensorDict module on the held-out rows
            instead (it reads its own ``in_keys``).
        state_key: the ground-truth state entry of ``heldout``.
        target_key: the expert's command entry of ``heldout``.
        std: ``"scale"`` (default) or ``"latent_scale"``.
        loc_key: the mean entry written by the policy (TensorDict calls only).
        state_features: indices of the state used for distances.
        state_scales: their scales.
        far_fraction: fraction of rows in each of the near and far classes, in ``(0, 0.5]``.
        batch_size: rows per policy call.
        action_mapping: how the outputs become the action (``discrete``, ``argmax``, ``identity``), for the mistakes.

    Returns:
        a dict of the figures above (floats, ints, and the settings).

    Raises:
        ValueError: for an empty held-out set, non-finite states, labels or predictions,
            mismatched shapes, an unknown ``std`` or a ``far_fraction`` outside ``(0, 0.5]``.

    Examples:
        >>> report = calibration_report(policy, heldout)  # doctest: +SKIP
        >>> print(format_calibration(report))  # doctest: +SKIP
        n=600 std=scale spearman(std,|err|)=+0.52 AUROC(far/near)=0.94 cover1=0.71 (0.683) ...
    """
    std = check_choice("std", std, _STD_KEYS)
    batch_size = check_int("batch_size", batch_size, minimum=1)
    far_fraction = float(far_fraction)
    if not 0.0 < far_fraction <= 0.5:
        raise ValueError(f"far_fraction={far_fraction!r} is not allowed: it must be in (0, 0.5].")
    if heldout.ndim != 1 or heldout.shape[0] == 0:
        raise ValueError(f"heldout has batch size {tuple(heldout.shape)}: pass a non-empty TensorDict [N].")
    for key in (state_key, target_key) + ((input_key,) if input_key is not None else ()):
        if key not in heldout.keys(include_nested=True):
            raise ValueError(f"heldout has no entry {key!r}: it holds {sorted(map(str, heldout.keys()))}.")
    n = heldout.shape[0]
    if train_states is None:
        if not callable(getattr(policy, "get_data", None)):
            raise ValueError("calibration_report(train_states=None): the policy has no get_data(); pass train_states.")
        train_states = policy.get_data()[0]
        if train_states.ndim != 2:
            raise ValueError(
                f"calibration_report(train_states=None): the policy's training inputs have shape "
                f"{tuple(train_states.shape)}, not states [M, d]; pass the ground-truth train_states."
            )
    train_states = torch.as_tensor(train_states)
    if train_states.ndim != 2:
        raise ValueError(f"train_states has shape {tuple(train_states.shape)}: pass a [M, d] tensor of states.")

    states = _as_finite(f"heldout[{state_key!r}]", heldout.get(state_key)).reshape(n, -1)
    target = _as_finite(f"heldout[{target_key!r}]", heldout.get(target_key)).reshape(n, -1)
    loc, sd = _predict(policy, heldout, input_key, loc_key, std, batch_size)
    loc = _as_finite(f"the policy's {loc_key!r}", loc)
    sd = _as_finite(f"the policy's {std!r}", sd)
    if loc.shape != target.shape or sd.shape != target.shape:
        raise ValueError(
            f"calibration_report: the policy's mean {tuple(loc.shape)} / std {tuple(sd.shape)} do not match the "
            f"labels heldout[{target_key!r}] {tuple(target.shape)}."
        )
    m = target.shape[1]
    error = (loc - target).abs()

    if train_states.shape[0]:
        distance = nearest_neighbour_distance(
            scaled_state_features(states, state_features, state_scales),
            scaled_state_features(_as_finite("train_states", train_states), state_features, state_scales),
        )
        q_lo = float(torch.quantile(distance, far_fraction))
        q_hi = float(torch.quantile(distance, 1.0 - far_fraction))
    else:  # a novice without labels: every state is as far from its (no) data; no far/near figures
        distance = torch.full((n,), math.nan, dtype=torch.float64)
        q_lo = q_hi = math.nan
    near = distance <= q_lo
    far = (distance >= q_hi) & ~near
    n_near, n_far = int(near.sum()), int(far.sum())
    if n_near and n_far:
        keep = (near | far).repeat_interleave(m)
        auc = auroc(sd.reshape(-1)[keep], far.repeat_interleave(m)[keep])
    else:
        auc = float("nan")
    flat_sd, flat_err = sd.reshape(-1), error.reshape(-1)
    from torchrl_devdagger.dagger.decision_gate import wrong_action_probability  # the decision gate's own score

    weighted, unweighted = mistake_costs(loc, target, action_mapping)
    score = sd.amax(-1)
    decision = wrong_action_probability(loc, sd, action_mapping)
    captures = {
        "capture_at_10": capture_at(score, weighted, 0.1),
        "capture_at_20": capture_at(score, weighted, 0.2),
        "capture_unweighted_at_20": capture_at(score, unweighted, 0.2),
        "capture_decision_at_20": capture_at(decision, weighted, 0.2),
        "mistakes": int(unweighted.sum()),
    }
    return {
        **captures,
        "n": n,
        "std": std,
        "mean_abs_error": float(flat_err.mean()),
        "mean_std": float(flat_sd.mean()),
        "spearman_std_error": spearman(flat_sd, flat_err) if flat_sd.numel() > 1 else float("nan"),
        "auroc_far_near": auc,
        "spearman_std_distance": (
            spearman(flat_sd, distance.repeat_interleave(m))
            if flat_sd.numel() > 1 and train_states.shape[0] else float("nan")
        ),
        "coverage_1sigma": coverage(flat_err, flat_sd, 1.0),
        "coverage_2sigma": coverage(flat_err, flat_sd, 2.0),
        "ideal_coverage_1sigma": _GAUSSIAN_COVERAGE[1],
        "ideal_coverage_2sigma": _GAUSSIAN_COVERAGE[2],
        "action_agreement": float(((loc > 0) == (target > 0)).to(torch.float64).mean()),
        "near_threshold": q_lo,
        "far_threshold": q_hi,
        "n_near": n_near,
        "n_far": n_far,
        "far_fraction": far_fraction,
        "mean_nn_distance": float(distance.mean()),
        "state_features": list(state_features),
        "state_scales": [float(v) for v in state_scales],
        "n_train": int(train_states.shape[0]),
    }



def format_calibration(report: dict[str, Any]) -> str:
    """One line summarising :func:`calibration_report`'s dict, ideals in brackets.

    Examples:
        >>> format_calibration({"n": 3, "std": "scale", "spearman_std_error": 0.5, "auroc_far_near": 0.9,
        ...     "coverage_1sigma": 0.7, "coverage_2sigma": 0.95, "mean_abs_error": 0.01, "mean_std": 0.02,
        ...     "near_threshold": 0.1, "far_threshold": 0.5})
        'n=3 std=scale spearman(std,|err|)=+0.50 AUROC(far/near)=0.90 [near<=0.1, far>=0.5] cover1=0.70 [0.683] cover2=0.95 [0.954] MAE=0.01 mean_std=0.02'
    """
    def g(key, fmt):
        value = report.get(key, float("nan"))
        return format(value, fmt) if isinstance(value, (int, float)) else str(value)

    return (
        f"n={report.get('n')} std={report.get('std', 'scale')} "
        f"spearman(std,|err|)={g('spearman_std_error', '+.2f')} "
        f"AUROC(far/near)={g('auroc_far_near', '.2f')} "
        f"[near<={g('near_threshold', '.3g')}, far>={g('far_threshold', '.3g')}] "
        f"cover1={g('coverage_1sigma', '.2f')} [{_GAUSSIAN_COVERAGE[1]:.3f}] "
        f"cover2={g('coverage_2sigma', '.2f')} [{_GAUSSIAN_COVERAGE[2]:.3f}] "
        f"MAE={g('mean_abs_error', '.3g')} mean_std={g('mean_std', '.3g')}"
    )
