"""A fleet's expert budget: :class:`FleetGate` lets at most ``budget`` envs of one collection step query."""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.dagger.gates import Gate, GateDecision, WarmupGate

__all__ = ["FleetGate"]


class FleetGate(Gate):
    """A fleet's expert budget: over the envs of one call, at most ``budget`` query the expert.

    N envs share one expert that can label (and drive) at most ``budget`` of them per collection
    step. ``gate`` (an :class:`UncertaintyGate` or a :class:`QuantileGate`: any gate with a
    ``std_key`` whose decision reports a threshold) flags the uncertain envs; when more than
    ``budget`` are flagged, the ones whose std is largest relative to their own threshold
    (``std / threshold``, the largest std over action dims) win, ties broken by env index, lowest
    first, as Fleet-DAgger (Hoque et al., 2022) allocates its humans to the robots of highest
    priority. The other flagged envs neither query nor execute the expert: they act as the
    novice, and are reported as ``denied``. With ``budget`` or fewer flagged envs the decision
    is the wrapped gate's, unchanged. With several outputs, a gate with per-output thresholds
    (:class:`UncertaintyGate`, see its :meth:`~UncertaintyGate.ratio`) ranks by the largest
    per-output ratio ``max_j std_j / threshold_j``; for the others the ratio is the largest std
    over the reported threshold.

    An env whose ratio is undefined (no threshold in force, e.g. a :class:`QuantileGate` still
    filling its history, or a missing or non-finite std) ranks first, as its rule queries
    whatever the std; among those, the larger std first, then the lower index.

    Warm-up: compose as ``WarmupGate(FleetGate(gate, budget), steps)``. A warm-up step spends
    exactly the budget: the ``budget`` highest-ranked envs (the rule's flagged envs first, then
    by ratio) query and the expert drives them, the queries the rule would not have made are
    flagged as forced, and the other envs act as the novice. A warm-up thus gives ``budget *
    steps`` labels, the single-env warm-up's ``steps`` labels at ``budget=1``, never more than
    the budget in one step. (Wrapping the other way round, ``FleetGate(WarmupGate(...))``, is
    refused: the warm-up gate has no std of its own.)

    :meth:`state_dict` and :meth:`load_state_dict` are the wrapped gate's (the fleet gate keeps
    no state of its own).

    Args:
        gate (Gate): the rule that flags uncertain envs; it must have a ``std_key`` (the std entry
            it reads) and report a threshold per env.
        budget (int): expert queries per call over all envs, >= 1 (``gate.fleet_budget``).

    Raises:
        ValueError: for a budget that is not an integer >= 1, naming ``gate.fleet_budget``.
        TypeError: for a gate without a std and a threshold.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.dagger import UncertaintyGate
        >>> gate = FleetGate(UncertaintyGate(alpha=0.5), budget=1)
        >>> td = TensorDict(scale=torch.tensor([[0.6], [0.9], [0.8], [0.2]]),
        ...                 prior_std=torch.tensor([[1.0], [1.0], [0.5], [1.0]]), batch_size=[4])
        >>> decision = gate.decide(td)  # ratios 1.2, 1.8, 3.2, 0.4: envs 0, 1, 2 flagged
        >>> decision.query
        tensor([False, False,  True, False])
        >>> decision.denied
        tensor([ True,  True, False, False])
    """

    def __init__(self, gate: Gate, budget: int):
        if not isinstance(gate, Gate):
            raise TypeError(f"FleetGate wraps a Gate, got {type(gate).__name__}.")
        if isinstance(gate, WarmupGate):
            raise TypeError(
                "FleetGate(WarmupGate(...)) is not supported: compose the warm-up outside, "
                "WarmupGate(FleetGate(gate, budget), steps), so that warm-up queries respect the budget too."
            )
        if getattr(gate, "std_key", None) is None:
            raise TypeError(
                f"gate.fleet_budget needs a gate with a std and a threshold (uncertainty or quantile), "
                f"got {type(gate).__name__}: it ranks the flagged envs by std / threshold."
            )
        self.gate = gate
        self.budget = check_int("gate.fleet_budget", budget, minimum=1)
        self.std_key: NestedKey = gate.std_key
        self.decides_takeover = gate.decides_takeover
        self.reads_expert_label = gate.reads_expert_label

    def _ranks(self, tensordict: TensorDictBase, decision: GateDecision) -> torch.Tensor:
        """Each env's rank (0 first), flattened: flagged envs first, then by ratio, std, index."""
        n = tensordict.batch_size.numel()
        device = decision.query.device
        flagged = (decision.query | decision.execute_expert).reshape(n)
        std = tensordict.get(self.std_key, None)
        if std is None:
            values = torch.full((n,), math.inf, dtype=torch.float64, device=device)
        else:
            values = std.reshape(n, -1).amax(-1).to(torch.float64)
            values = torch.where(torch.isfinite(values), values, math.inf)
        ratio_of = getattr(self.gate, "ratio", None)
        ratio = ratio_of(tensordict) if callable(ratio_of) else None
        if ratio is not None:  # per output, each against its own threshold
            ratio = ratio.reshape(n).to(device)
        else:
            threshold = decision.threshold.reshape(n).to(torch.float64)
            usable = torch.isfinite(threshold) & (threshold > 0) & torch.isfinite(values)
            ratio = torch.where(usable, values / torch.where(usable, threshold, 1.0), math.inf)
        order = torch.arange(n, device=device)
        for key in (values, ratio, flagged.to(torch.float64)):  # least significant key first; stable
            order = order[torch.sort(key[order], descending=True, stable=True).indices]
        ranks = torch.empty_like(order)
        ranks[order] = torch.arange(n, device=device)
        return ranks

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        decision = self.gate.decide(tensordict)
        batch = tensordict.batch_size
        flagged = decision.query | decision.execute_expert
        if int(flagged.sum()) <= self.budget:
            return decision
        keep = (self._ranks(tensordict, decision) < self.budget).reshape(batch)
        return GateDecision(
            decision.query & keep,
            decision.execute_expert & keep,
            decision.threshold,
            None if decision.forced is None else decision.forced & keep,
            decision.query & ~keep,
        )

    def decide_warmup(self, tensordict: TensorDictBase) -> GateDecision:
        """A warm-up step: the ``budget`` highest-ranked envs query (forced where the rule would not)."""
        decision = self.gate.decide(tensordict)
        flagged = decision.query | decision.execute_expert
        query = (self._ranks(tensordict, decision) < self.budget).reshape(tensordict.batch_size)
        return GateDecision(query, query, decision.threshold, query & ~flagged, flagged & ~query)

    def state_dict(self) -> dict[str, Any]:
        return self.gate.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.gate.load_state_dict(state)
