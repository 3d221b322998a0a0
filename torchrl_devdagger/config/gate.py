"""The ``gate`` group: the decision rule that says where the expert labels (and drives), one config per gate."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Optional

from torchrl_devdagger._validation import check_choice, check_int, check_positive, check_probability
from torchrl_devdagger.config._base import ConfigBase, as_group

__all__ = [
    "GATE_NAMES",
    "GATE_STDS",
    "GATE_PRIORS",
    "HELDOUT_STD_KEYS",
    "FLEET_GATES",
    "PACED_GATES",
    "GateConfig",
    "UncertaintyGateConfig",
    "QuantileGateConfig",
    "RandomGateConfig",
    "BetaMixtureGateConfig",
    "AlwaysGateConfig",
    "NeverGateConfig",
    "DecisionGateConfig",
    "OracleGateConfig",
    "gate_config",
]

GATE_STDS = ("predictive", "latent")
GATE_PRIORS = ("total", "latent", "heldout", None)
#: Where a GP novice writes the held-out reference std that ``prior=heldout`` compares each std with.
HELDOUT_STD_KEYS = {"predictive": "heldout_std", "latent": "latent_heldout_std"}
#: Gates with a std and a threshold, which a fleet budget can rank by.
FLEET_GATES = ("uncertainty", "quantile")
#: Gates whose threshold a label budget can pace (``gate.pace``).
PACED_GATES = ("uncertainty", "decision", "quantile", "oracle", "random")
MAX_GATE_WINDOW = 1_000_000  # the quantile gate's history is allocated in full


@dataclasses.dataclass
class GateConfig(ConfigBase):
    """Fields every gate has.

    Attributes:
        name: the gate (see ``GATE_NAMES``).
        warmup_steps: the expert drives and labels the first steps (counted apart as forced labels).
        fleet_budget: with several envs, at most this many queries per collection step (highest std /
            threshold first; ``uncertainty`` and ``quantile`` only); ``null``: no budget.
        pace: spend ``collector.label_budget`` over the run: the gate's threshold is scaled up while it is ahead
            of the schedule and down while behind (:class:`~torchrl_devdagger.dagger.PacedGate`; ``uncertainty``,
            ``decision``, ``quantile`` and ``oracle`` only; needs a label budget).
        pace_slack: how far off the schedule (a share of the budget after the warm-up) scales the threshold by e.
        pace_integral: the pacing's integral time constant, a share of the steps after the warm-up (0: none).
    """

    _group: ClassVar[str] = "gate"

    name: str = "uncertainty"
    warmup_steps: int = 0
    fleet_budget: Optional[int] = None
    pace: bool = False
    pace_slack: float = 0.05
    pace_integral: float = 0.05

    def validate(self) -> None:
        self.name = check_choice(self.label("name"), self.name, GATE_NAMES)
        self.warmup_steps = check_int(self.label("warmup_steps"), self.warmup_steps, minimum=0)
        if self.fleet_budget is not None:
            if self.name not in FLEET_GATES:
                raise ValueError(
                    f"gate.fleet_budget={self.fleet_budget!r} is not allowed with gate.name={self.name!r}: a fleet budget "
                    f"ranks the uncertain envs by std / threshold, which only the {' and '.join(FLEET_GATES)} gates "
                    "have; set gate.fleet_budget=null."
                )
            self.fleet_budget = check_int(self.label("fleet_budget"), self.fleet_budget, minimum=1)
        if not isinstance(self.pace, bool):
            raise ValueError(f"gate.pace={self.pace!r} is not allowed: true or false.")
        if self.pace and self.name not in PACED_GATES:
            raise ValueError(
                f"gate.pace=true is not allowed with gate.name={self.name!r}: pacing scales a gate's threshold, which "
                f"only the {', '.join(PACED_GATES)} gates have; set gate.pace=false."
            )
        if self.pace and self.fleet_budget is not None:
            raise ValueError("gate.pace=true with gate.fleet_budget is not supported: set one of them (gate.pace=false "
                             "or gate.fleet_budget=null).")
        self.pace_slack = check_positive(self.label("pace_slack"), self.pace_slack)
        if isinstance(self.pace_integral, bool) or not isinstance(self.pace_integral, (int, float)) or not (
                math.isfinite(self.pace_integral) and self.pace_integral >= 0):
            raise ValueError(f"gate.pace_integral={self.pace_integral!r} is not allowed: a share of the run's steps, "
                             ">= 0 (0: no integral term).")
        self.pace_integral = float(self.pace_integral)

    def novice_keys(self) -> dict[str, Any]:
        """The output keys a :class:`~torchrl_devdagger.modules.GPPolicy` must write beyond its defaults for this gate
        (its keyword arguments): ``{}`` but for ``prior=heldout``."""
        return {}

    def gate_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of the gate class (the shared fields excluded)."""
        shared = {f.name for f in dataclasses.fields(GateConfig)}
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in shared}


@dataclasses.dataclass
class UncertaintyGateConfig(GateConfig):
    """DevDAgger's rule: query iff the std exceeds ``alpha`` times a prior std.

    Attributes:
        alpha: threshold multiplier, > 0 (the paper's: 0.7).
        std: ``predictive`` (the paper's: std of the likelihood) or ``latent`` (noise-free std of f).
        prior: ``total`` (``sqrt(outputscale + noise)``), ``latent`` (``sqrt(outputscale)``) or ``heldout``
            (the std at which the novice makes its held-out errors, from the leave-one-out predictions of its
            labels after each refit, in the units of ``std``; an exact GP novice only); ``null``: total for
            the predictive std, latent for the latent one.
    """

    name: str = "uncertainty"
    alpha: float = 0.7
    std: str = "predictive"
    prior: Optional[str] = None

    def validate(self) -> None:
        super().validate()
        self.alpha = check_positive(self.label("alpha"), self.alpha)
        self.std = check_choice(self.label("std"), self.std, GATE_STDS)
        self.prior = check_choice(self.label("prior"), self.prior, GATE_PRIORS)

    @property
    def reads_heldout(self) -> bool:
        """Whether the gate compares the std with the novice's held-out reference (``prior=heldout``)."""
        return self.prior == "heldout"

    def novice_keys(self) -> dict[str, Any]:
        if not self.reads_heldout:
            return {}
        return {"heldout_std_key": HELDOUT_STD_KEYS["predictive"], "latent_heldout_std_key": HELDOUT_STD_KEYS["latent"]}


@dataclasses.dataclass
class QuantileGateConfig(GateConfig):
    """ThriftyDAgger-style budget: query iff the std is in the top ``rate`` of the last ``window`` steps' stds.

    Attributes:
        rate: target query rate in (0, 1].
        std: ``predictive`` (``"scale"``) or ``latent`` (``"latent_scale"``).
        window: gate calls in the running quantile's history.
        min_history: query every step until this many stds have been seen (at most ``window``).
    """

    name: str = "quantile"
    rate: float = 0.03
    std: str = "predictive"
    window: int = 200
    min_history: int = 10

    def validate(self) -> None:
        super().validate()
        self.rate = check_probability(self.label("rate"), self.rate)
        if self.rate == 0:
            raise ValueError("gate.rate=0 is not allowed: it must be in (0, 1] (gate=never never asks).")
        self.std = check_choice(self.label("std"), self.std, GATE_STDS)
        self.window = check_int(self.label("window"), self.window, minimum=1, maximum=MAX_GATE_WINDOW)
        self.min_history = check_int(self.label("min_history"), self.min_history, minimum=1)
        if self.min_history > self.window:
            raise ValueError(
                f"gate.min_history={self.min_history!r} is not allowed: it must be <= gate.window={self.window!r} "
                "(the history holds at least one value per call)."
            )


@dataclasses.dataclass
class RandomGateConfig(GateConfig):
    """Control: query (and let the expert act) at random.

    Attributes:
        rate: query probability per step, in [0, 1] (set it to another gate's measured rate to compare); with
            ``pace=true`` the pacing's starting rate, in (0, 1], and the label budget is spent on its schedule.
    """

    name: str = "random"
    rate: float = 0.03

    def validate(self) -> None:
        super().validate()
        self.rate = check_probability(self.label("rate"), self.rate)
        if self.pace and self.rate == 0:
            raise ValueError("gate.rate=0 with gate.pace=true is not allowed: the paced random gate moves its rate "
                             "to the budget's schedule from a start > 0; set gate.rate in (0, 1] (e.g. the budget "
                             "over the steps).")


@dataclasses.dataclass
class BetaMixtureGateConfig(GateConfig):
    """Vanilla DAgger: the expert labels every visited state and acts with probability ``gamma**i``.

    Attributes:
        gamma: decay in (0, 1] (the paper's Table 1: 0.995 and 0.999).
    """

    name: str = "beta_mixture"
    gamma: float = 0.995

    def validate(self) -> None:
        super().validate()
        self.gamma = check_probability(self.label("gamma"), self.gamma)
        if self.gamma == 0:
            raise ValueError("gate.gamma=0 is not allowed: it must be in (0, 1].")


@dataclasses.dataclass
class AlwaysGateConfig(GateConfig):
    """Expert demonstrations (behaviour cloning): the expert labels and acts at every step."""

    name: str = "always"


@dataclasses.dataclass
class NeverGateConfig(GateConfig):
    """The novice alone: no labels, no takeover."""

    name: str = "never"


@dataclasses.dataclass
class DecisionGateConfig(GateConfig):
    """Decision-aware: query iff the posterior probability that the novice's action is wrong exceeds ``p``
    (:class:`~torchrl_devdagger.dagger.DecisionGate`).

    Attributes:
        p: probability threshold in [0, 1).
        mapping: how the outputs become the action (``discrete``, ``argmax``, ``identity``); ``null``: the task's.
        std: ``latent`` (f's std, default) or ``predictive``.
        tolerance: continuous actions: the action error that counts as wrong, in the label's units, > 0.
        units: the score the pacing (``pace=true``) moves its threshold on: ``probability`` (``log P(wrong)``,
            default) or ``margin`` (``log(sigma / margin)``: the same ranking and plain rule, but within the
            pacing's reach where the action is far from flipping; needs ``p < 0.5``).
    """

    name: str = "decision"
    p: float = 0.1
    mapping: Optional[str] = None
    std: str = "latent"
    tolerance: float = 0.1
    units: str = "probability"

    def validate(self) -> None:
        super().validate()
        self.p = check_probability(self.label("p"), self.p)
        if self.p >= 1:
            raise ValueError("gate.p=1 is not allowed: it must be in [0, 1) (gate=never never asks).")
        self.mapping = check_choice(self.label("mapping"), self.mapping, ("discrete", "argmax", "identity", None))
        self.std = check_choice(self.label("std"), self.std, GATE_STDS)
        self.tolerance = check_positive(self.label("tolerance"), self.tolerance)
        self.units = check_choice(self.label("units"), self.units, ("probability", "margin"))
        if self.units == "margin" and self.p >= 0.5:
            raise ValueError(f"gate.units=margin with gate.p={self.p} is not allowed: a wrong-action probability "
                             "over 0.5 needs a negative margin, so nothing would rank above the threshold. Use "
                             "gate.p < 0.5, or gate.units=probability.")


@dataclasses.dataclass
class OracleGateConfig(GateConfig):
    """A bound, not a method: query iff the novice's action costs more than ``threshold`` against the expert's label,
    read at every step (:class:`~torchrl_devdagger.dagger.OracleGate`; only the queried states count as labels).

    Attributes:
        mapping: how the outputs become the action (``discrete``, ``argmax``, ``identity``); ``null``: the task's.
        threshold: the cost over which the plain rule asks, in the label's units, > 0; ``null`` (default): the
            largest cost seen so far, which ``pace=true`` lowers from the top whatever the task's units (needs
            ``pace=true``: unpaced it would never ask).
    """

    name: str = "oracle"
    mapping: Optional[str] = None
    threshold: Optional[float] = None

    def validate(self) -> None:
        super().validate()
        self.mapping = check_choice(self.label("mapping"), self.mapping, ("discrete", "argmax", "identity", None))
        if self.threshold is None:
            if not self.pace:
                raise ValueError("gate=oracle with gate.threshold=null needs gate.pace=true: its threshold is the "
                                 "largest cost seen so far, which no step exceeds unless a label budget's pacing "
                                 "lowers it. Set gate.pace=true (and collector.label_budget), or a fixed "
                                 "gate.threshold > 0.")
        else:
            self.threshold = check_positive(self.label("threshold"), self.threshold)


_GATES: dict[str, type[GateConfig]] = {
    "uncertainty": UncertaintyGateConfig,
    "always": AlwaysGateConfig,
    "never": NeverGateConfig,
    "beta_mixture": BetaMixtureGateConfig,
    "random": RandomGateConfig,
    "quantile": QuantileGateConfig,
    "decision": DecisionGateConfig,
    "oracle": OracleGateConfig,
}
#: The gates a recipe takes (``gate.name``).
GATE_NAMES = tuple(_GATES)


def gate_config(cfg: Any = None) -> GateConfig:
    """The typed config of the gate ``cfg["name"]`` names (default ``uncertainty``), from a mapping."""
    if isinstance(cfg, GateConfig):
        return cfg
    data = as_group("gate", cfg)
    name = check_choice("gate.name", data.get("name", "uncertainty"), GATE_NAMES)
    return _GATES[name].from_dict(data)
