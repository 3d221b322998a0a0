"""A decision-aware gate: query where the novice's ACTION is likely wrong, not merely where its output is uncertain."""
from __future__ import annotations

import math
from statistics import NormalDist

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_choice, check_positive, check_probability
from torchrl_devdagger.dagger.gates import Gate, GateDecision

__all__ = [
    "DECISION_MAPPINGS", "DECISION_UNITS", "DecisionGate", "log_std_over_margin", "log_wrong_action_probability",
    "wrong_action_probability",
]

#: How the novice's outputs become its action (a task's ``action_mapping``).
DECISION_MAPPINGS = ("discrete", "argmax", "identity")
#: The units of :meth:`DecisionGate.log_ratio`, the score a :class:`~torchrl_devdagger.dagger.PacedGate` moves its
#: threshold on: ``probability`` (``log P(wrong)``) or ``margin`` (``log(sigma / margin)``).
DECISION_UNITS = ("probability", "margin")

_SQRT2 = math.sqrt(2.0)


def _normal_cdf(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * torch.erfc(-x / _SQRT2)


def _margin_and_spread(loc: torch.Tensor, std: torch.Tensor, mapping: str, tolerance: float):
    """How far f is from changing the action and the std of that distance, per env (float64; ``[*batch, m]`` for
    ``identity``), and which envs have a non-finite mean or std; ``None`` for the margin and spread where the action
    cannot change (``argmax`` over one output)."""
    mapping = check_choice("gate.mapping", mapping, DECISION_MAPPINGS)
    loc, std = loc.to(torch.float64), std.to(torch.float64)
    bad = ~torch.isfinite(std).all(-1) | ~torch.isfinite(loc).all(-1)
    std, loc = torch.nan_to_num(std, nan=1.0, posinf=1.0), torch.nan_to_num(loc)
    if mapping == "discrete":
        return loc[..., 0].abs(), std[..., 0], bad
    if mapping == "argmax":
        if loc.shape[-1] < 2:
            return None, None, bad
        top = loc.topk(2, dim=-1)
        sigma = std.gather(-1, top.indices)
        return top.values[..., 0] - top.values[..., 1], sigma.pow(2).sum(-1).sqrt(), bad
    return torch.full_like(std, float(tolerance)), std, bad


def wrong_action_probability(loc: torch.Tensor, std: torch.Tensor, mapping: str, tolerance: float = 0.1) -> torch.Tensor:
    """The posterior probability that the novice's action differs from the one its latent function f would give,
    per env (float64 ``[*batch]``), from the mean ``loc`` and std ``std`` of f (``[*batch, m]``):

    - ``discrete`` (one output, ``action = f > 0``): ``Phi(-|mu| / sigma)``, that f has the other sign;
    - ``argmax`` (K outputs): the probability that the runner-up output beats the top one,
      ``Phi(-(mu_1 - mu_2) / sqrt(sigma_1^2 + sigma_2^2))`` (outputs taken as independent);
    - ``identity`` (a continuous action): the largest over dims of ``P(|f - mu| > tolerance) = 2 Phi(-tolerance / sigma)``.

    A zero std gives 0 (the action is certain), a non-finite one 1.
    """
    margin, spread, bad = _margin_and_spread(loc, std, mapping, tolerance)
    if margin is None:
        return torch.where(bad, 1.0, torch.zeros(bad.shape, dtype=torch.float64, device=bad.device))
    probability = _normal_cdf(-margin / spread.clamp_min(torch.finfo(torch.float64).tiny))
    if mapping == "identity":
        probability = (2.0 * probability).amax(-1)
    return torch.where(bad, 1.0, probability)


def log_wrong_action_probability(loc: torch.Tensor, std: torch.Tensor, mapping: str, tolerance: float = 0.1) -> torch.Tensor:
    """``log`` of :func:`wrong_action_probability`, computed with ``log Phi`` (``torch.special.log_ndtr``): finite
    however far the action is from flipping (``-inf`` only for a zero std)."""
    margin, spread, bad = _margin_and_spread(loc, std, mapping, tolerance)
    if margin is None:
        return torch.where(bad, 0.0, torch.full(bad.shape, -math.inf, dtype=torch.float64, device=bad.device))
    z = torch.where(spread > 0, -margin / torch.where(spread > 0, spread, 1.0), -math.inf)
    log_probability = torch.special.log_ndtr(z)
    if mapping == "identity":
        log_probability = (math.log(2.0) + log_probability).amax(-1)
    return torch.where(bad, 0.0, log_probability)


def log_std_over_margin(loc: torch.Tensor, std: torch.Tensor, mapping: str, tolerance: float = 0.1) -> torch.Tensor:
    """``log(sigma / margin)`` per env (float64 ``[*batch]``): the std of f over its distance from changing the
    action (the margins of :func:`wrong_action_probability`; the largest over dims for ``identity``), a monotone
    function of the wrong-action probability that stays in a small range however far the action is from flipping
    (``log P`` goes as ``-margin^2 / (2 sigma^2)``). ``+inf`` on the boundary (a zero margin) and for a non-finite
    mean or std, ``-inf`` for a zero std or where the action cannot change.
    """
    margin, spread, bad = _margin_and_spread(loc, std, mapping, tolerance)
    if margin is None:
        return torch.where(bad, math.inf, torch.full(bad.shape, -math.inf, dtype=torch.float64, device=bad.device))
    value = torch.where(margin > 0, spread.log() - margin.log(), torch.where(spread > 0, math.inf, -math.inf))
    if mapping == "identity":
        value = value.amax(-1)
    return torch.where(bad, math.inf, value)


def _margin_threshold(p: float, mapping: str) -> float:
    """``log`` of the margin-to-std ratio ``z_p`` below which the wrong-action probability exceeds ``p``:
    ``Phi(-z) > p`` (``2 Phi(-z) > p`` for ``identity``); ``inf`` for ``p = 0``."""
    if p == 0:
        return math.inf
    z = -NormalDist().inv_cdf(p / 2 if mapping == "identity" else p)
    return math.log(z) if z > 0 else -math.inf


class DecisionGate(Gate):
    """Query iff the posterior probability that the novice's action is wrong exceeds ``p``.

    An uncertainty gate asks wherever the std is large, also where the mean is so far from the decision boundary that
    no plausible f would act otherwise (cart-pole: a pole falling fast, with a large command). This gate reads the
    novice's mean ``"loc"`` beside its latent std and asks only where the ACTION could flip:
    :func:`wrong_action_probability` (``Phi(-|mu| / sigma)`` for a two-action sign, the top-two margin for an argmax,
    ``P(|f - mu| > tolerance)`` for continuous actions). The reported threshold is ``p``. A step without the
    novice's entries queries.

    Args:
        p (float): query iff the probability exceeds it, in [0, 1).
        mapping (str): the task's action mapping (``discrete``, ``argmax``, ``identity``; the recipes take the task's).
        std (str): ``latent`` (the noise-free std of f, default: the action is f's) or ``predictive``.
        tolerance (float): ``identity`` only: the action error that counts as wrong, in the label's units.
        units (str): what :meth:`log_ratio` measures, for ``gate.pace=true``: ``probability`` (default:
            ``log(P(wrong) / p)``) or ``margin`` (``log(sigma / margin) + log z_p``, with ``Phi(-z_p) = p``). Both
            rank states alike and are > 0 exactly where the plain rule asks; they differ in how far a pacing
            multiplier moves the rule. Far from the boundary ``log P`` falls as ``-(margin / sigma)^2 / 2`` (about
            -5e9 at a margin of 1 and a std of 1e-5, beyond the pacing's e^-50), where ``margin`` is -11.5.

    Examples:
        >>> from tensordict import TensorDict
        >>> gate = DecisionGate(p=0.1, mapping="discrete")
        >>> td = TensorDict(loc=torch.tensor([[2.0], [0.1], [-0.1]]), latent_scale=torch.tensor([[1.0], [1.0], [0.01]]),
        ...                 batch_size=[3])
        >>> gate.decide(td).query  # far from the boundary; near it and uncertain; near it but certain
        tensor([False,  True, False])
    """

    def __init__(self, p: float = 0.1, mapping: str = "discrete", std: str = "latent", tolerance: float = 0.1,
                 units: str = "probability"):
        self.p = check_probability("gate.p", p)
        if self.p >= 1:
            raise ValueError("gate.p=1 is not allowed: it must be in [0, 1) (gate=never never asks).")
        self.mapping = check_choice("gate.mapping", mapping, DECISION_MAPPINGS)
        self.std = check_choice("gate.std", std, ("predictive", "latent"))
        self.tolerance = check_positive("gate.tolerance", tolerance)
        self.units = check_choice("gate.units", units, DECISION_UNITS)
        self._log_z = _margin_threshold(self.p, self.mapping)
        if self.units == "margin" and self._log_z == -math.inf:
            raise ValueError(
                f"gate.units=margin with gate.p={self.p} is not allowed for the {self.mapping!r} mapping: a "
                f"wrong-action probability over {self.p} needs a negative margin, so no state would ever rank above "
                "the threshold. Use gate.p < 0.5, or gate.units=probability."
            )
        self.std_key: NestedKey = "latent_scale" if self.std == "latent" else "scale"
        self.loc_key: NestedKey = "loc"

    def score(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The wrong-action probability per env, or ``None`` when the novice's mean or std is missing."""
        loc, std = tensordict.get(self.loc_key, None), tensordict.get(self.std_key, None)
        if loc is None or std is None:
            return None
        return wrong_action_probability(loc, std, self.mapping, self.tolerance)

    def ratio(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The wrong-action probability over ``p`` per env (> 1: the env queries; ``inf`` for a positive probability
        when ``p = 0``), or ``None`` when the novice's mean or std is missing."""
        log_ratio = self.log_ratio(tensordict)
        return None if log_ratio is None else log_ratio.exp()

    def log_ratio(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``log(P(wrong action) / p)`` per env (float64), computed in log space, so that probabilities far below
        float64's range still rank (a :class:`PacedGate` lowers its threshold to them); with ``units="margin"``,
        ``log(sigma / margin) + log z_p``; ``None`` when the novice's mean or std is missing."""
        loc, std = tensordict.get(self.loc_key, None), tensordict.get(self.std_key, None)
        if loc is None or std is None:
            return None
        if self.units == "margin":
            value = log_std_over_margin(loc, std, self.mapping, self.tolerance)
            if self.p == 0:  # the plain rule asks wherever the action can change at all
                return torch.where(value > -math.inf, math.inf, -math.inf).to(torch.float64)
            return value + self._log_z
        log_p = -math.inf if self.p == 0 else math.log(self.p)
        return log_wrong_action_probability(loc, std, self.mapping, self.tolerance) - log_p

    def log_ratio_and_threshold(self, tensordict: TensorDictBase) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """:meth:`log_ratio` and the threshold :meth:`decide` reports (``p``), without :meth:`decide`'s probability
        (what a :class:`~torchrl_devdagger.dagger.PacedGate` needs); ``(None, None)`` without the mean or std."""
        log_ratio = self.log_ratio(tensordict)
        if log_ratio is None:
            return None, None
        return log_ratio, torch.full(tensordict.batch_size, self.p, device=tensordict.device)

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        threshold = torch.full(tensordict.batch_size, self.p, device=tensordict.device)
        score = self.score(tensordict)
        if score is None:
            query = self._constant(tensordict, True)
            return GateDecision(query, query, threshold)
        query = (score > self.p).to(tensordict.device)
        return GateDecision(query, query, threshold)
