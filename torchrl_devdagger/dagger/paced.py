"""A budget-paced gate: the wrapped gate's own rule, with a threshold that follows the label budget's schedule."""
from __future__ import annotations

import math
from typing import Any

from tensordict import TensorDictBase

from torchrl_devdagger._validation import check_int, check_positive
from torchrl_devdagger.dagger.gates import Gate, GateDecision

__all__ = ["PacedGate"]

_MAX_EXPONENT = 50.0  # the multiplier stays in [e^-50, e^50]: finite whatever the deficit


class PacedGate(Gate):
    """Spends a label budget over a run: ``gate``'s rule with its threshold scaled to keep to the schedule.

    An absolute threshold (DevDAgger's ``alpha * prior std``) spreads a few labels well, as each label lowers the
    std around it; but its scale is the GP's prior, so on one task it stops asking with most of the budget left
    and on another it never asks after the warm-up. This gate keeps the wrapped gate's score over its own
    threshold (``gate.log_ratio(td)``, the log of the score over the threshold: > 0 queries under the plain rule)
    and queries iff ``log_ratio > log m``, with a proportional-integral controller on the schedule:

        log m = -(due - spent) / tau + I,    due = spent_0 + (budget - spent_0) * (t - t_0) / (steps - t_0),

    ``t`` the env-steps seen so far, ``spent`` the labels this gate gave (warm-up included), ``(t_0, spent_0)``
    the clock and labels at its first decision after the warm-up, and ``I`` the running sum of ``-(due - spent) /
    tau`` per env-step over ``integral * (steps - t_0)`` env-steps. On schedule and with ``I = 0``: the plain
    rule. ``tau`` labels behind, the threshold is ``e`` times lower at once; a deficit that lasts lowers it
    further through ``I`` until the scores cross it, whatever their scale, so the budget is spent. A burst of
    novel states spends a little ahead of the schedule and then waits. ``tau = max(1, slack * (budget -
    spent_0))``; ``log m`` stays within ``[-50, 50]``.

    Compose inside the warm-up and the cap: ``LabelBudgetGate(WarmupGate(PacedGate(gate, budget, steps), w),
    budget)`` (:func:`~torchrl_devdagger.factories.make_gate` with ``gate.pace=true``). The reported threshold is
    the wrapped gate's times ``m``. A step without the novice's outputs queries (the wrapped rule's choice).
    :meth:`state_dict` holds the clock, the labels, ``I`` and the wrapped gate's state.

    Args:
        gate (Gate): a gate with ``log_ratio(tensordict)`` (:class:`~torchrl_devdagger.dagger.UncertaintyGate`,
            :class:`~torchrl_devdagger.dagger.DecisionGate`, :class:`~torchrl_devdagger.dagger.QuantileGate`,
            :class:`~torchrl_devdagger.dagger.OracleGate`).
        budget (int): the labels to spread, warm-up included, >= 1 (``collector.label_budget``; a worker's share).
        steps (int): the env-steps the gate will see, >= 1 (``collector.total_frames``; a worker's share).
        slack (float): ``tau`` as a share of the budget left after the warm-up, > 0 (``gate.pace_slack``).
        integral (float): the integral's time constant as a share of the env-steps after the warm-up, >= 0
            (``gate.pace_integral``; 0: proportional only, which lags ``tau * log(1 / ratio)`` labels behind).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.dagger import UncertaintyGate
        >>> gate = PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=10, steps=100)
        >>> td = TensorDict(scale=torch.full((1, 1), 0.5), prior_std=torch.ones(1, 1), batch_size=[1])
        >>> sum(int(gate.decide(td).query) for _ in range(100))  # never over the plain threshold, yet it spends
        10
    """

    def __init__(self, gate: Gate, budget: int, steps: int, slack: float = 0.05, integral: float = 0.05):
        if not callable(getattr(gate, "log_ratio", None)):
            raise TypeError(
                f"gate.pace=true needs a gate with a score over its threshold (log_ratio), as the uncertainty, "
                f"decision, quantile and oracle gates have; got {type(gate).__name__}."
            )
        self.gate = gate
        self.budget = check_int("collector.label_budget", budget, minimum=1)
        self.steps = check_int("collector.total_frames", steps, minimum=1)
        self.slack = check_positive("gate.pace_slack", slack)
        self.integral = float(integral)
        if not (math.isfinite(self.integral) and self.integral >= 0):
            raise ValueError(f"gate.pace_integral={integral!r} is not allowed: a share of the run's steps, >= 0 (0: none).")
        self.decides_takeover = gate.decides_takeover
        self._one_pass = getattr(gate, "log_ratio_and_threshold", None)  # the score and threshold from one read
        self.reads_expert_label = gate.reads_expert_label
        self.t = 0  # env-steps seen
        self.spent = 0  # labels given, warm-up included
        self.start: tuple[int, int] | None = None  # (t_0, spent_0) at the first decision after the warm-up
        self.accumulated = 0.0  # I

    def _error(self) -> float:
        """``-(due - spent) / tau`` now (0 before the first decision)."""
        if self.start is None:
            return 0.0
        t0, spent0 = self.start
        left = max(self.budget - spent0, 0)
        due = spent0 + left * min(1.0, (self.t - t0) / max(self.steps - t0, 1))
        return -(due - self.spent) / max(1.0, self.slack * left)

    def log_multiplier(self) -> float:
        """``log m`` now: the log of the factor on the wrapped gate's threshold (0 before the first decision)."""
        return max(-_MAX_EXPONENT, min(_MAX_EXPONENT, self._error() + self.accumulated))

    def multiplier(self) -> float:
        """``m`` now: the factor on the wrapped gate's threshold."""
        return math.exp(self.log_multiplier())

    def decide_warmup(self, tensordict: TensorDictBase) -> GateDecision:
        decision = self.gate.decide_warmup(tensordict)
        self.t += tensordict.batch_size.numel()
        self.spent += int(decision.query.sum())
        return decision

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        if self.start is None:
            self.start = (self.t, self.spent)
        log_m = self.log_multiplier()
        log_ratio, threshold, decision = self._score(tensordict)
        if log_ratio is not None:
            query = log_ratio.reshape(tensordict.batch_size) > log_m
            decision = GateDecision(query, query, threshold * math.exp(log_m))
        n = tensordict.batch_size.numel()
        self.t += n
        self.spent += int(decision.query.sum())
        if self.integral > 0:
            span = max(1.0, self.integral * max(self.steps - self.start[0], 1))
            self.accumulated = max(-_MAX_EXPONENT, min(_MAX_EXPONENT, self.accumulated + self._error() * n / span))
        return decision

    def _score(self, tensordict: TensorDictBase):
        """``(log_ratio, threshold, None)``: the wrapped gate's score over its threshold and the threshold it reports;
        ``(None, None, decision)`` for a step it cannot score (its plain decision). One pass for a stateless gate with
        ``log_ratio_and_threshold`` (the uncertainty, decision and oracle gates); else ``decide`` then ``log_ratio``
        (the quantile gate's ``decide`` writes its history once and ``log_ratio`` reads what it computed)."""
        if self._one_pass is not None:
            log_ratio, threshold = self._one_pass(tensordict)
            if log_ratio is not None:
                return log_ratio, threshold, None
            return None, None, self.gate.decide(tensordict)
        decision = self.gate.decide(tensordict)
        log_ratio = self.gate.log_ratio(tensordict)
        return (None, None, decision) if log_ratio is None else (log_ratio, decision.threshold, None)

    def state_dict(self) -> dict[str, Any]:
        return {"t": self.t, "spent": self.spent, "start": None if self.start is None else list(self.start),
                "accumulated": self.accumulated, "gate": self.gate.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.t, self.spent = int(state["t"]), int(state["spent"])
        self.start = None if state["start"] is None else (int(state["start"][0]), int(state["start"][1]))
        self.accumulated = float(state.get("accumulated", 0.0))
        self.gate.load_state_dict(state["gate"])
