"""The gates by name (``gate.name``): :data:`GATES` and :func:`make_gate`."""
from __future__ import annotations

from typing import Any

from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.dagger.decision_gate import DecisionGate
from torchrl_devdagger.dagger.oracle_gate import OracleGate
from torchrl_devdagger.dagger.gates import AlwaysQuery, BetaMixtureGate, Gate, NeverQuery, QuantileGate, RandomGate, UncertaintyGate

__all__ = ["GATES", "make_gate"]

GATES: dict[str, type[Gate]] = {
    "uncertainty": UncertaintyGate,
    "always": AlwaysQuery,
    "never": NeverQuery,
    "beta_mixture": BetaMixtureGate,
    "random": RandomGate,
    "quantile": QuantileGate,
    "decision": DecisionGate,
    "oracle": OracleGate,
}


def make_gate(name: str, **kwargs: Any) -> Gate:
    """Builds a gate by name: ``uncertainty``, ``always``, ``never``, ``beta_mixture``, ``random``, ``quantile``,
    ``decision``, ``oracle``; ``kwargs`` are the gate class's."""
    cls = GATES[check_choice("gate.name", name, GATES)]
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ValueError(f"gate.name={name!r} does not take these options {sorted(kwargs)}: {err}") from None
