"""An oracle gate: query where the novice's action is most wrong, read from the expert's label. A bound, not a method."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_choice, check_positive
from torchrl_devdagger.dagger.decision_gate import DECISION_MAPPINGS
from torchrl_devdagger.dagger.gates import Gate, GateDecision

__all__ = ["EXPERT_LABEL_KEY", "OracleGate", "mistake_costs"]

#: Where :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` puts the expert's label for a gate that reads it
#: (``gate.reads_expert_label``), for the gate's decision only: the entry is removed before the env steps.
EXPERT_LABEL_KEY: NestedKey = "oracle_expert_label"


def mistake_costs(loc: torch.Tensor, target: torch.Tensor, mapping: str = "discrete",
                  tolerance: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """``(weighted, unweighted)`` cost of the novice's action on each row ``[N]``, from its mean ``loc`` and the
    expert's label ``target`` (``[N, m]``):

    - ``discrete`` (action = sign): a wrong sign costs ``|target|``, how strongly the expert preferred its action;
    - ``argmax``: a wrong argmax costs the expert's preference for its action over the novice's
      (``target[expert's] - target[novice's]``: 1 for one-hot labels);
    - ``identity`` (continuous): ``|loc - target|`` (mean over dims); unweighted: 1 where it exceeds ``tolerance``.

    ``unweighted`` is 1 for a mistake, 0 otherwise.

    Examples:
        >>> mistake_costs(torch.tensor([[0.2], [-0.1]]), torch.tensor([[-0.5], [-2.0]]))
        (tensor([0.5000, 0.0000], dtype=torch.float64), tensor([1., 0.], dtype=torch.float64))
    """
    mapping = check_choice("mapping", mapping, DECISION_MAPPINGS)
    loc, target = torch.as_tensor(loc, dtype=torch.float64), torch.as_tensor(target, dtype=torch.float64)
    if mapping == "discrete":
        wrong = (loc[:, 0] > 0) != (target[:, 0] > 0)
        return wrong * target[:, 0].abs(), wrong.to(torch.float64)
    if mapping == "argmax":
        mine, theirs = loc.argmax(-1, keepdim=True), target.argmax(-1, keepdim=True)
        wrong = (mine != theirs).reshape(-1)
        preference = (target.gather(-1, theirs) - target.gather(-1, mine)).reshape(-1)
        return wrong * preference, wrong.to(torch.float64)
    error = (loc - target).abs().mean(-1)
    return error, (error > tolerance).to(torch.float64)


class OracleGate(Gate):
    """Query where the novice's action costs the most against the expert's label: a perfect score.

    The score is :func:`mistake_costs` of the novice's mean ``"loc"`` against the expert's label of the same state
    (a wrong sign weighted by ``|label|`` for a two-action sign, the expert's preference for an argmax, ``|loc -
    label|`` for a continuous action), so it ranks the states as the capture@k metric weighs them: its capture@k is 1.
    It reads the expert's label at every step, which a real deployment does not have; only the states it queries
    count as labels. Use it as the bound of what any score that finds the novice's mistakes can do at a label
    budget (``gate=oracle gate.pace=true``): where it does not beat a random gate, no better calibrated uncertainty
    would. :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` hands it the label (``reads_expert_label``) under
    :data:`EXPERT_LABEL_KEY`. A step without the novice's mean or the label queries.

    The threshold: a fixed cost (``threshold``, in the label's units), or ``None`` (default): the largest cost seen so
    far, warm-up included. Then :meth:`log_ratio` is ``log(cost / largest) <= 0``, whatever the task's units, and a
    :class:`~torchrl_devdagger.dagger.PacedGate` lowers the threshold from the top: the costliest mistakes first,
    no faster than the budget's schedule. (A fixed threshold far below the costs makes the paced gate spend a burst
    right after the warm-up and then wait with a threshold thousands of times higher.) The plain rule with
    ``None`` asks only for a non-finite mean, so use it paced. :meth:`state_dict` holds the largest cost.

    Args:
        mapping (str): the task's action mapping (``discrete``, ``argmax``, ``identity``; the recipes take the task's).
        threshold (float, optional): query iff the cost exceeds it, > 0; ``None``: the largest cost seen so far.

    Examples:
        >>> from tensordict import TensorDict
        >>> gate = OracleGate(mapping="discrete", threshold=0.1)
        >>> td = TensorDict(loc=torch.tensor([[0.3], [0.3], [0.3]]), batch_size=[3])
        >>> td[EXPERT_LABEL_KEY] = torch.tensor([[1.0], [-0.05], [-2.0]])  # right; wrong but cheap; wrong and costly
        >>> gate.decide(td).query
        tensor([False, False,  True])
        >>> OracleGate(mapping="discrete").log_ratio(td)  # against the largest cost seen: 2.0
        tensor([   -inf, -3.6889,  0.0000], dtype=torch.float64)
    """

    #: ExpertQueryTransform writes the expert's label under EXPERT_LABEL_KEY before :meth:`decide`.
    reads_expert_label = True

    def __init__(self, mapping: str = "discrete", threshold: float | None = None):
        self.mapping = check_choice("gate.mapping", mapping, DECISION_MAPPINGS)
        self.threshold = None if threshold is None else check_positive("gate.threshold", threshold)
        self.loc_key: NestedKey = "loc"
        self.largest = 0.0  # the largest finite cost seen (threshold=None)

    def cost(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The novice's mistake cost per env (float64 ``[*batch]``; ``inf`` for a non-finite mean), or ``None``
        when the mean or the expert's label is missing."""
        loc, label = tensordict.get(self.loc_key, None), tensordict.get(EXPERT_LABEL_KEY, None)
        if loc is None or label is None:
            return None
        batch = tensordict.batch_size
        loc, label = loc.reshape(batch.numel(), -1), label.reshape(batch.numel(), -1)
        cost, _ = mistake_costs(torch.nan_to_num(loc), label, self.mapping)
        finite = torch.isfinite(loc).all(-1)
        return torch.where(finite, cost, math.inf).reshape(batch)

    def _scored(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, float] | None:
        """``(cost, log_ratio, threshold)`` of this step, the largest cost updated first; ``None`` without inputs."""
        cost = self.cost(tensordict)
        if cost is None:
            return None
        if self.threshold is None:
            finite = cost[torch.isfinite(cost)]
            if finite.numel():
                self.largest = max(self.largest, float(finite.max()))
            threshold = self.largest
        else:
            threshold = self.threshold
        if threshold > 0:
            log_ratio = torch.where(cost > 0, cost.log() - math.log(threshold), -math.inf)
        else:  # no finite mistake seen yet: a positive cost is a non-finite mean's
            log_ratio = torch.where(cost > 0, math.inf, -math.inf).to(cost.dtype)
        return cost, log_ratio, threshold

    def log_ratio(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``log(cost / threshold)`` per env (``-inf`` where the action is right, ``+inf`` for a non-finite mean, > 0
        where the plain rule asks), or ``None`` when the mean or the label is missing. Updates the largest cost."""
        scored = self._scored(tensordict)
        return None if scored is None else scored[1]

    def log_ratio_and_threshold(self, tensordict: TensorDictBase) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """:meth:`log_ratio` and the threshold :meth:`decide` reports, from one cost (what a
        :class:`~torchrl_devdagger.dagger.PacedGate` needs); ``(None, None)`` without the mean or the label."""
        scored = self._scored(tensordict)
        if scored is None:
            return None, None
        return scored[1], torch.full(tensordict.batch_size, scored[2], device=tensordict.device)

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        scored = self._scored(tensordict)
        if scored is None:
            query = self._constant(tensordict, True)
            return GateDecision(query, query, torch.full(tensordict.batch_size, math.nan, device=tensordict.device))
        cost, _, threshold = scored
        query = (cost > threshold).to(tensordict.device)
        return GateDecision(query, query, torch.full(tensordict.batch_size, threshold, device=tensordict.device))

    def state_dict(self) -> dict[str, float]:
        return {"largest": self.largest}

    def load_state_dict(self, state: dict) -> None:
        self.largest = float(state.get("largest", 0.0))
