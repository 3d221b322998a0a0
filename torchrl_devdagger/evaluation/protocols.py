"""The evaluation protocols: how a run trains and is evaluated (the presets of :class:`ProtocolConfig`)."""
from __future__ import annotations

import dataclasses

from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.config.env import PROTOCOLS, ProtocolConfig

__all__ = ["Protocol", "PROTOCOLS", "get_protocol"]

#: A protocol is its typed config (``protocol`` group).
Protocol = ProtocolConfig


def get_protocol(name: str) -> ProtocolConfig:
    """A copy of the protocol called ``name`` (``"paper"`` or ``"standard"``)."""
    return dataclasses.replace(PROTOCOLS[check_choice("protocol.name", name, PROTOCOLS)])
