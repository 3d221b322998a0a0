"""Registers the typed configs in hydra's ConfigStore: the recipes' yaml files use them as schemas.

After :func:`register_configs`, ``recipes/conf`` composes against these nodes: ``recipe_schema``
(the whole run), one schema per option of the ``novice``, ``gate``, ``encoder`` and ``logger``
groups (``<option>_schema``, e.g. ``gp_schema``), ``task_schema``, and the ``protocol`` presets themselves
(``protocol=paper``, ``protocol=standard``, one per shipped task). A misspelt field or a value of the wrong type is
refused when hydra composes the config, before any work.

Examples:
    >>> from torchrl_devdagger.config.store import register_configs
    >>> register_configs()  # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses

from torchrl_devdagger.config.env import PROTOCOLS
from torchrl_devdagger.config.gate import (
    AlwaysGateConfig,
    BetaMixtureGateConfig,
    NeverGateConfig,
    DecisionGateConfig,
    OracleGateConfig,
    QuantileGateConfig,
    RandomGateConfig,
    UncertaintyGateConfig,
)
from torchrl_devdagger.config.novice import EncoderConfig, EnsembleNoviceConfig, GPNoviceConfig, MLPNoviceConfig
from torchrl_devdagger.config.recipe import RecipeConfig
from torchrl_devdagger.config.run import LoggerConfig
from torchrl_devdagger.config.task import TaskConfig

__all__ = ["register_configs", "SCHEMAS"]

#: ``(group, name) -> dataclass`` of every schema registered (group ``None``: the primary config).
SCHEMAS = {
    (None, "recipe_schema"): RecipeConfig,
    ("task", "task_schema"): TaskConfig,
    ("novice", "gp_schema"): GPNoviceConfig,
    ("novice", "mlp_schema"): MLPNoviceConfig,
    ("novice", "ensemble_schema"): EnsembleNoviceConfig,
    ("gate", "uncertainty_schema"): UncertaintyGateConfig,
    ("gate", "quantile_schema"): QuantileGateConfig,
    ("gate", "random_schema"): RandomGateConfig,
    ("gate", "beta_mixture_schema"): BetaMixtureGateConfig,
    ("gate", "always_schema"): AlwaysGateConfig,
    ("gate", "never_schema"): NeverGateConfig,
    ("gate", "decision_schema"): DecisionGateConfig,
    ("gate", "oracle_schema"): OracleGateConfig,
    ("encoder", "encoder_schema"): EncoderConfig,
    ("logger", "logger_schema"): LoggerConfig,
}


def register_configs() -> None:
    """Stores the schemas and the protocol presets in hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore  # hydra is the recipes' extra, not a library dependency

    cs = ConfigStore.instance()
    for (group, name), node in SCHEMAS.items():
        cs.store(group=group, name=name, node=node)
    for name, protocol in PROTOCOLS.items():
        cs.store(group="protocol", name=name, node=dataclasses.replace(protocol))
