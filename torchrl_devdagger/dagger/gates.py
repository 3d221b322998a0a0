"""Gates: the decision rule of a DAgger variant, one small class each.

A gate looks at one step of data (the policy's outputs for a batch of envs) and returns a
:class:`GateDecision`: which envs query the expert for a label, which envs execute the expert's
action, and the threshold in force. :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` applies
it inside the env, so the rule runs in TorchRL's collector loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_choice, check_int, check_positive, check_probability
from torchrl_devdagger.config.gate import (
    GATE_STDS,
    HELDOUT_STD_KEYS,
    BetaMixtureGateConfig,
    QuantileGateConfig,
    UncertaintyGateConfig,
)

__all__ = [
    "AlwaysQuery",
    "BetaMixtureGate",
    "Gate",
    "GateDecision",
    "NeverQuery",
    "QuantileGate",
    "RandomGate",
    "UncertaintyGate",
    "WarmupGate",
]


@dataclass
class GateDecision:
    """What a gate decided for one step of a batch of envs (all tensors of shape ``batch``).

    Attributes:
        query: the expert labels this state.
        execute_expert: the env executes the expert's action instead of the novice's.
        threshold: the std threshold in force (``nan`` for gates that use none).
        forced: queries made regardless of the rule (a warm-up), reported apart; ``None`` for none.
        denied: queries the rule asked for that a budget refused (:class:`FleetGate`); ``None`` for none.
    """

    query: torch.Tensor
    execute_expert: torch.Tensor
    threshold: torch.Tensor
    forced: torch.Tensor | None = None
    denied: torch.Tensor | None = None


class Gate:
    """Base class: ``decide(tensordict) -> GateDecision``; stateful gates save their state."""

    #: Whether the gate decides the expert's takeover apart from its queries (vanilla DAgger),
    #: so that ``ExpertQueryTransform(execute_expert=False)`` still honours it.
    decides_takeover: bool = False
    #: Whether the gate reads the expert's label of the step before deciding
    #: (:class:`~torchrl_devdagger.dagger.OracleGate`): ``ExpertQueryTransform`` hands it over for the decision only.
    reads_expert_label: bool = False

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        raise NotImplementedError

    def decide_warmup(self, tensordict: TensorDictBase) -> GateDecision:
        """The decision of a warm-up step (:class:`WarmupGate`): every env queries and the expert acts.

        The gate still decides (its state advances as on any step); the queries its rule would
        not have made are flagged as forced. A gate that caps the queries (:class:`FleetGate`)
        overrides this so that a warm-up respects the cap.
        """
        decision = self.decide(tensordict)
        forced = ~decision.query
        query = self._constant(tensordict, True)
        return GateDecision(query, query, decision.threshold, forced)

    def state_dict(self) -> dict[str, Any]:
        """State to checkpoint (random generators, counters)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` returned."""

    @staticmethod
    def _constant(tensordict: TensorDictBase, value: bool) -> torch.Tensor:
        return torch.full(tensordict.batch_size, value, dtype=torch.bool, device=tensordict.device)

    @staticmethod
    def _no_threshold(tensordict: TensorDictBase) -> torch.Tensor:
        return torch.full(tensordict.batch_size, math.nan, device=tensordict.device)


class _RandomGate(Gate):
    """A gate with its own seeded generator, checkpointed with it."""

    def __init__(self, seed: int | None):
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _uniform(self, tensordict: TensorDictBase) -> torch.Tensor:
        return torch.rand(tensordict.batch_size, generator=self.generator).to(tensordict.device)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])


class UncertaintyGate(Gate):
    """DevDAgger's rule: query iff the novice's std exceeds ``alpha`` times a prior std.

    ``std`` picks the std compared, ``prior`` the reference it is compared with:

    - ``std="predictive"``, ``prior="total"`` (the paper's): ``scale > alpha * sqrt(outputscale +
      noise)``, with ``scale`` the predictive std of the likelihood.
    - ``std="latent"``, ``prior="latent"``: ``latent_scale > alpha * sqrt(outputscale)``, the
      noise-free std of f against its own prior. It measures only distance to the data.
    - ``std="latent"``, ``prior="total"``: ``latent_scale > alpha * sqrt(outputscale + noise)``.
      It queries where the GP is uncertain about f by more than a fraction of the total prior
      spread, so once a fit finds that the expert's labels are mostly explained by the mean and
      the rest is noise (the PID's unobservable integral term), it stops asking.
    - ``prior="heldout"`` (with either std): ``std > alpha * heldout_std``, a threshold calibrated on the
      novice's own held-out errors. After each refit the GP predicts each of its labels with that label
      left out; ``heldout_std`` is the std at which those held-out errors were made (error-weighted,
      :meth:`~torchrl_devdagger.modules.ExactGPPredictor.heldout_reference`), predictive or latent as
      ``std``. It follows the std's scale where the outputscale does not (a collapsed outputscale makes
      the ``total`` and ``latent`` thresholds unreachable): with ``alpha = 1`` the gate asks where the
      novice is as uncertain as where it made its held-out errors. The novice writes it only when asked
      (:class:`~torchrl_devdagger.modules.GPPolicy`'s ``heldout_std_key``, set by
      :func:`~torchrl_devdagger.factories.make_learner` for this gate).

    A GP whose fitted noise dominates its outputscale (a linear mean that explains the expert
    well) never goes below the predictive threshold once ``noise / (outputscale + noise) >
    alpha**2``: the paper's rule then queries on every step.

    The prior stds are read from the data (``"prior_std"`` = sqrt(outputscale + noise),
    ``"latent_prior_std"`` = sqrt(outputscale), ``"heldout_std"`` and ``"latent_heldout_std"``, written by
    :class:`~torchrl_devdagger.modules.GPPolicy` beside its outputs), so the threshold is
    recomputed after every refit and travels with the novice to any worker. A step whose std entry
    is missing (no novice ran) queries.

    Several outputs (a continuous action of ``m`` dims, or K outputs with ``action_mapping="argmax"``):
    the std and the prior std are ``[*batch, m]``, one per output (a novice must write them so,
    with a trailing output dim even for ``m = 1``; a std without it is refused), and output ``j``
    has its own threshold ``alpha * prior_std_j``. An env queries iff ANY output's std exceeds its
    own threshold: every output decides the action (all dims of a continuous action; with
    argmax, every output takes part in the argmax), so one uncertain output is enough. The
    threshold *reported* per env (:attr:`GateDecision.threshold`, ``"query_threshold"``) is the
    LARGEST of the outputs' thresholds, ``alpha * max_j prior_std_j`` (with one output: its
    threshold), the same reduction over outputs as :class:`QuantileGate` and :class:`FleetGate`
    apply to the std; so a largest std above the reported threshold always queries. A
    :class:`FleetGate` ranks the envs by :meth:`ratio`, ``max_j std_j / threshold_j``.

    Args:
        alpha (float): threshold multiplier, > 0 (the paper's is 0.7).
        std (str): ``"predictive"`` or ``"latent"``.
        prior (str, optional): ``"total"``, ``"latent"`` or ``"heldout"``; defaults to ``"total"`` for the
            predictive std and ``"latent"`` for the latent std.

    Examples:
        >>> from tensordict import TensorDict
        >>> gate = UncertaintyGate(alpha=0.7)
        >>> td = TensorDict(scale=torch.tensor([[0.1], [0.9]]), prior_std=torch.ones(2, 1), batch_size=[2])
        >>> gate.decide(td).query
        tensor([False,  True])
    """

    def __init__(
        self,
        alpha: float = UncertaintyGateConfig.alpha,
        std: str = UncertaintyGateConfig.std,
        prior: str | None = UncertaintyGateConfig.prior,
    ):
        self.alpha = check_positive("gate.alpha", alpha)
        self.std = check_choice("gate.std", std, GATE_STDS)
        if prior is None:
            prior = "total" if self.std == "predictive" else "latent"
        self.prior = check_choice("gate.prior", prior, ("total", "latent", "heldout"))
        self.std_key: NestedKey = "scale" if self.std == "predictive" else "latent_scale"
        self.prior_key: NestedKey = {"total": "prior_std", "latent": "latent_prior_std"}.get(
            self.prior, HELDOUT_STD_KEYS[self.std])

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        std = tensordict.get(self.std_key, None)
        prior = tensordict.get(self.prior_key, None)
        if std is None or prior is None:
            query = self._constant(tensordict, True)
            return GateDecision(query, query, self._no_threshold(tensordict))
        threshold = self._threshold(std, prior, tensordict)
        query = (std > threshold).any(-1)  # each output against its own threshold
        return GateDecision(query, query, self._reported(threshold))

    def _threshold(self, std: torch.Tensor, prior: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        if std.shape[:-1] != tensordict.batch_size:
            raise ValueError(_per_output_error(self.std_key, std, tensordict))
        return self.alpha * prior

    @staticmethod
    def _reported(threshold: torch.Tensor) -> torch.Tensor:
        """The threshold reported per env: the largest of the outputs' thresholds (the only one with one output)."""
        return threshold[..., 0] if threshold.shape[-1] == 1 else threshold.amax(-1)

    def log_ratio_and_threshold(self, tensordict: TensorDictBase) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """:meth:`log_ratio` and the threshold :meth:`decide` reports, from one read of the step (what a
        :class:`~torchrl_devdagger.dagger.PacedGate` needs); ``(None, None)`` when the std or the prior std is
        missing."""
        std = tensordict.get(self.std_key, None)
        prior = tensordict.get(self.prior_key, None)
        if std is None or prior is None:
            return None, None
        return self._ratio(std, prior).log(), self._reported(self._threshold(std, prior, tensordict))

    def ratio(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``max_j std_j / (alpha * prior_std_j)`` per env (float64 ``[*batch]``), how far the most uncertain
        output is over its own threshold (> 1: the env queries); ``inf`` where an output's ratio is
        undefined (a non-finite std or a threshold that is not finite and > 0). ``None`` when the std or
        the prior std is missing."""
        std = tensordict.get(self.std_key, None)
        prior = tensordict.get(self.prior_key, None)
        if std is None or prior is None:
            return None
        return self._ratio(std, prior)

    def _ratio(self, std: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        std = std.to(torch.float64)
        threshold = (self.alpha * prior.to(torch.float64)).expand_as(std)
        usable = torch.isfinite(threshold) & (threshold > 0) & torch.isfinite(std)
        ratio = torch.where(usable, std / torch.where(usable, threshold, 1.0), math.inf)
        return ratio.amax(-1)

    def log_ratio(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``log`` of :meth:`ratio` (``-inf`` for a zero std); ``None`` when the std or the prior std is missing."""
        ratio = self.ratio(tensordict)
        return None if ratio is None else ratio.log()


def _per_output_error(key: NestedKey, std: torch.Tensor, tensordict: TensorDictBase) -> str:
    batch = tuple(tensordict.batch_size)
    return (
        f"UncertaintyGate: the std entry {key!r} has shape {tuple(std.shape)} for a step of batch size {batch}; "
        f"it must be [*batch, m] = [{', '.join(map(str, batch + ('m',)))}], one std per output (m = 1 for one "
        "output): write it with a trailing output dim."
    )


class WarmupGate(Gate):
    """The expert drives and labels the first ``steps`` collection steps, then ``gate`` decides.

    A warm-up gives the novice a few labels along one expert trajectory before its own rule takes
    over (with a linear-mean GP, it pins the mean's weights down, which a gate on the GP's std
    cannot see: the mean's weights carry no uncertainty). Its labels are flagged as forced
    (``"expert_forced"``) and counted apart. Steps are counted per call, whatever the number
    of envs: a warm-up step forces every env of the call, except under a :class:`FleetGate`
    (``WarmupGate(FleetGate(gate, budget), steps)``), whose warm-up steps spend exactly the
    budget (see :meth:`FleetGate.decide_warmup`).

    Args:
        gate (Gate): the rule after the warm-up.
        steps (int): forced steps, >= 0.
    """

    def __init__(self, gate: Gate, steps: int):
        if not isinstance(gate, Gate):
            raise TypeError(f"WarmupGate wraps a Gate, got {type(gate).__name__}.")
        self.gate = gate
        self.steps = check_int("gate.warmup_steps", steps, minimum=0)
        self.step = 0
        self.decides_takeover = gate.decides_takeover
        self.reads_expert_label = gate.reads_expert_label

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        warm = self.step < self.steps
        self.step += 1
        return self.gate.decide_warmup(tensordict) if warm else self.gate.decide(tensordict)

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step, "gate": self.gate.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step = int(state["step"])
        self.gate.load_state_dict(state["gate"])


class AlwaysQuery(Gate):
    """The expert labels every step and acts: expert demonstrations, for behaviour cloning."""

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        query = self._constant(tensordict, True)
        return GateDecision(query, query, self._no_threshold(tensordict))


class NeverQuery(Gate):
    """The novice alone: no labels, no takeover."""

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        query = self._constant(tensordict, False)
        return GateDecision(query, query, self._no_threshold(tensordict))


class BetaMixtureGate(_RandomGate):
    """Vanilla DAgger: the expert labels every visited state and acts with probability ``gamma**i``.

    ``i`` counts collection steps (one per call, whatever the number of envs). ``beta_0 = 1``: the
    first steps are the expert's, then the novice takes over more and more.

    Args:
        gamma (float): decay in ``(0, 1]`` (the paper's Table 1 uses 0.995 and 0.999).
        seed (int, optional): seed of the gate's generator.
    """

    decides_takeover = True

    def __init__(self, gamma: float = BetaMixtureGateConfig.gamma, seed: int | None = None):
        super().__init__(seed)
        self.gamma = check_probability("gate.gamma", gamma)
        if self.gamma == 0:
            raise ValueError("gate.gamma=0 is not allowed: it must be in (0, 1].")
        self.step = 0

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        beta = self.gamma**self.step
        self.step += 1
        execute = self._uniform(tensordict) < beta
        return GateDecision(self._constant(tensordict, True), execute, self._no_threshold(tensordict))

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "step": self.step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.step = int(state["step"])


class RandomGate(_RandomGate):
    """Control: query (and let the expert act) at random with probability ``rate``.

    Set ``rate`` to DevDAgger's measured query rate to ask whether uncertainty beats chance. A Bernoulli count can
    end below a label budget (``rate * steps`` is its mean); wrapped in a
    :class:`~torchrl_devdagger.dagger.PacedGate` (``gate=random gate.pace=true``) the gate spends the budget on
    the schedule, at states chosen by its uniform draw alone: the control at exactly another gate's label count.
    Its score over its threshold is ``log(rate / u)``, ``u ~ U(0, 1)`` per step (:meth:`log_ratio_and_threshold`),
    so the plain rule is unchanged and the pacing moves the rate; ``rate`` must then be > 0.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.dagger import PacedGate
        >>> gate = PacedGate(RandomGate(rate=0.05, seed=0), budget=10, steps=1000)
        >>> td = TensorDict(batch_size=[1])
        >>> n = sum(int(gate.decide(td).query) for _ in range(1000))
        >>> 9 <= n <= 11  # the budget, on its schedule (the plain gate asks 50 +- 7)
        True
    """

    def __init__(self, rate: float, seed: int | None = None):
        super().__init__(seed)
        self.rate = check_probability("gate.rate", rate)

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        query = self._uniform(tensordict) < self.rate
        return GateDecision(query, query, self._no_threshold(tensordict))

    def log_ratio_and_threshold(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log(rate / u), nan)`` per env, ``u`` the draw :meth:`decide` would compare with ``rate`` (``> 0``:
        the plain rule queries): a score that reads nothing from the step, for
        :class:`~torchrl_devdagger.dagger.PacedGate`; the threshold reported is ``nan`` as :meth:`decide`'s."""
        u = self._uniform(tensordict).double()
        score = math.log(self.rate) - u.log() if self.rate > 0 else torch.full_like(u, -math.inf)
        return score, self._no_threshold(tensordict)

    def log_ratio(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:meth:`log_ratio_and_threshold`'s score (a fresh draw)."""
        return self.log_ratio_and_threshold(tensordict)[0]


class QuantileGate(Gate):
    """ThriftyDAgger-style budgeted gate: query iff the std is in the top ``rate`` of the recent stds.

    The threshold is the running ``1 - rate`` quantile of the novice's std over the last
    ``window`` gate calls (the values of all envs of each call, the current call included), so
    the query rate tracks the target ``rate`` whatever the std's units and however they drift
    as the novice learns (Hoque et al., 2021, ThriftyDAgger, calibrate their novelty threshold
    the same way). A step queries (and the expert acts) iff its std is ``>=`` the threshold: ties
    at the top (e.g. a novice still at its prior, with one std everywhere) query.

    The std entry is picked by ``std`` as in :class:`UncertaintyGate` (``"predictive"``: ``"scale"``;
    ``"latent"``: ``"latent_scale"``); with several action dims, an env's value is its largest
    std. Until ``min_history`` finite values have been seen, every step queries (and the reported
    threshold is ``nan``). A call whose std entry is missing (no novice ran) queries and adds
    nothing to the history; a non-finite std queries and is left out of the history. The history
    is a preallocated ``[window, num_envs]`` ring buffer; a change of the number of envs starts a
    new one. It and the call count are checkpointed by :meth:`state_dict`.

    Args:
        rate (float): target query rate, in ``(0, 1]`` (named as :class:`RandomGate`'s, so a table
            can copy DevDAgger's measured rate into either).
        std (str): ``"predictive"`` or ``"latent"``. Defaults to ``"predictive"``.
        window (int): gate calls in the history, >= 1. Defaults to ``200``.
        min_history (int): finite values needed before the quantile decides, in
            ``[1, window]``. Defaults to ``10``.

    Examples:
        >>> from tensordict import TensorDict
        >>> gate = QuantileGate(rate=0.1, window=100, min_history=10)
        >>> for value in torch.linspace(0.0, 1.0, 100):
        ...     decision = gate.decide(TensorDict(scale=value.reshape(1, 1), batch_size=[1]))
        >>> round(decision.threshold.item(), 2)  # the 0.9 quantile of the last 100 stds
        0.9
        >>> gate.decide(TensorDict(scale=torch.tensor([[0.5]]), batch_size=[1])).query
        tensor([False])
        >>> gate.decide(TensorDict(scale=torch.tensor([[0.99]]), batch_size=[1])).query
        tensor([True])
    """

    def __init__(
        self,
        rate: float,
        std: str = QuantileGateConfig.std,
        window: int = QuantileGateConfig.window,
        min_history: int = QuantileGateConfig.min_history,
    ):
        self.rate = check_probability("gate.rate", rate)
        if self.rate == 0:
            raise ValueError("gate.rate=0 is not allowed: it must be in (0, 1] (NeverQuery never asks).")
        self.std = check_choice("gate.std", std, GATE_STDS)
        self.std_key: NestedKey = "scale" if self.std == "predictive" else "latent_scale"
        self.window = check_int("gate.window", window, minimum=1)
        self.min_history = check_int("gate.min_history", min_history, minimum=1)
        if self.min_history > self.window:
            raise ValueError(
                f"gate.min_history={min_history!r} is not allowed: it must be <= gate.window={window!r} "
                "(the history holds at least one value per call)."
            )
        self.history: torch.Tensor | None = None  # [window, num_envs], nan where empty or non-finite
        self.count = 0  # calls written to the history
        self._last: tuple[torch.Tensor, torch.Tensor] | None = None  # the last decision's values and threshold

    def _history_for(self, values: torch.Tensor) -> torch.Tensor:
        history = self.history
        if history is None or history.shape[1] != values.numel() or history.device != values.device:
            history = torch.full((self.window, values.numel()), math.nan, dtype=torch.float64, device=values.device)
            self.history, self.count = history, 0
        return history

    def decide(self, tensordict: TensorDictBase) -> GateDecision:
        self._last = None  # log_ratio reads this call's values and threshold, or none
        std = tensordict.get(self.std_key, None)
        if std is None:
            query = self._constant(tensordict, True)
            return GateDecision(query, query, self._no_threshold(tensordict))
        # One value per env: any action dim over the threshold queries.
        values = std.reshape(*tensordict.batch_size, -1).amax(-1).to(torch.float64)
        finite = torch.isfinite(values)
        history = self._history_for(values)
        history[self.count % self.window] = torch.where(finite, values, math.nan).reshape(-1)
        self.count += 1
        if int(torch.isfinite(history).sum()) < self.min_history:
            query = self._constant(tensordict, True)
            return GateDecision(query, query, self._no_threshold(tensordict))
        threshold = torch.nanquantile(history, 1.0 - self.rate)
        self._last = (values, threshold)
        query = ~finite | (values >= threshold)
        return GateDecision(query, query, threshold.to(torch.get_default_dtype()).expand(tensordict.batch_size))

    def log_ratio(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``log(std / threshold)`` of the step :meth:`decide` has just seen (its largest std over action dims):
        ``>= 0`` where the plain rule queries, ``+inf`` for a non-finite std; ``None`` while no threshold is in force
        (the history still filling, or no std), where the plain rule queries whatever the std.

        For :class:`~torchrl_devdagger.dagger.PacedGate` (``gate.pace=true``), which calls it right after
        :meth:`decide` on the same step: the values and threshold are the ones that call computed, not recomputed.
        """
        last, self._last = self._last, None
        if last is None or tensordict.get(self.std_key, None) is None:
            return None
        values, threshold = last
        ratio = values.log() - threshold.log()
        ratio = torch.where(values >= threshold, ratio.clamp_min(0.0).nan_to_num(0.0), ratio.nan_to_num(-math.inf))
        return torch.where(torch.isfinite(values), ratio, math.inf).to(torch.get_default_dtype())

    def state_dict(self) -> dict[str, Any]:
        return {"history": None if self.history is None else self.history.clone(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        history = state["history"]
        self.history = None if history is None else history.clone().to(torch.float64)
        self.count = int(state["count"])
