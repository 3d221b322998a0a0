"""A hard label budget: :class:`LabelBudgetGate` caps the expert labels of a run, warm-up included."""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.dagger.gates import Gate, GateDecision

__all__ = ["LabelBudgetGate", "split_budget"]


class LabelBudgetGate(Gate):
    """At most ``budget`` expert labels over the whole run: once they are spent, no env queries and the novice drives.

    Wrap the outermost gate (``LabelBudgetGate(WarmupGate(gate, steps), budget)``: the warm-up's labels count).
    Each call asks ``gate`` first (its state advances as on any step); while labels are left, its queries pass
    unchanged. In a step where the wrapped gate asks for more labels than are left (a fleet of envs), the envs of
    lowest index get them. A query refused for want of budget neither labels nor executes the expert: the env acts
    as the novice, and the query is reported as ``denied``. A gate that stops asking before the budget is spent
    simply uses fewer labels.

    :meth:`state_dict` holds the labels spent and the wrapped gate's state.

    Args:
        gate (Gate): the rule that decides where to query while labels are left.
        budget (int): expert labels of the run, >= 0 (``collector.label_budget``).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.dagger import AlwaysQuery
        >>> gate = LabelBudgetGate(AlwaysQuery(), budget=3)
        >>> td = TensorDict(batch_size=[2])
        >>> [gate.decide(td).query.tolist() for _ in range(3)]
        [[True, True], [True, False], [False, False]]
        >>> gate.spent, gate.remaining
        (3, 0)
    """

    def __init__(self, gate: Gate, budget: int):
        if not isinstance(gate, Gate):
            raise TypeError(f"LabelBudgetGate wraps a Gate, got {type(gate).__name__}.")
        self.gate = gate
        self.budget = check_int("collector.label_budget", budget, minimum=0)
        self.spent = 0
        self.decides_takeover = gate.decides_takeover
        self.reads_expert_label = gate.reads_expert_label

    @property
    def remaining(self) -> int:
        """Labels left."""
        return self.budget - self.spent

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        return self._cap(self.gate.decide(tensordict))

    def decide_warmup(self, tensordict: TensorDictBase) -> GateDecision:
        return self._cap(self.gate.decide_warmup(tensordict))

    def _cap(self, decision: GateDecision) -> GateDecision:
        query = decision.query
        asked = int(query.sum())
        if asked <= self.remaining:
            self.spent += asked
            return decision
        flat = query.reshape(-1)
        keep = torch.zeros_like(flat)
        if self.remaining > 0:
            keep[flat.nonzero().reshape(-1)[: self.remaining]] = True
        keep = keep.reshape(query.shape)
        denied = query & ~keep
        self.spent += int(keep.sum())
        previous = decision.denied
        return GateDecision(
            query=keep,
            execute_expert=decision.execute_expert & ~denied,
            threshold=decision.threshold,
            forced=None if decision.forced is None else decision.forced & keep,
            denied=denied if previous is None else previous | denied,
        )

    def state_dict(self) -> dict[str, Any]:
        return {"spent": self.spent, "gate": self.gate.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.spent = int(state["spent"])
        self.gate.load_state_dict(state["gate"])


def split_budget(budget: int, workers: int) -> list[int]:
    """A run's label budget over its collector workers: ``budget // workers`` each, the remainder to the first ones."""
    base, extra = divmod(int(budget), int(workers))
    return [base + (w < extra) for w in range(int(workers))]
