"""Typed configs: one dataclass per config group, each field with its default, allowed values and check.

Every config validates itself on construction (a bad value raises a ``ValueError`` naming the
field, the value and what is allowed) and is built from a plain mapping with ``from_dict``.
:class:`RecipeConfig` is a whole recipe run; :func:`~torchrl_devdagger.config.store.register_configs`
registers the schemas in hydra's ConfigStore for the recipes' yaml files.
"""
from torchrl_devdagger.config._base import ConfigBase
from torchrl_devdagger.config.deep_kernel import DeepKernelFit
from torchrl_devdagger.config.env import PROTOCOLS, EnvConfig, ExpertConfig, ProtocolConfig
from torchrl_devdagger.config.gate import (
    AlwaysGateConfig,
    BetaMixtureGateConfig,
    GateConfig,
    NeverGateConfig,
    DecisionGateConfig,
    OracleGateConfig,
    QuantileGateConfig,
    RandomGateConfig,
    UncertaintyGateConfig,
    gate_config,
)
from torchrl_devdagger.config.gp import GPConfig
from torchrl_devdagger.config.novice import (
    EncoderConfig,
    EnsembleNoviceConfig,
    GPNoviceConfig,
    MLPNoviceConfig,
    novice_config,
)
from torchrl_devdagger.config.recipe import RecipeConfig, collection_batch, required_gp_capacity
from torchrl_devdagger.config.run import (
    CollectorConfig,
    DatasetConfig,
    DiagnosticsConfig,
    EvaluationConfig,
    LoggerConfig,
)

__all__ = [
    "AlwaysGateConfig",
    "BetaMixtureGateConfig",
    "CollectorConfig",
    "ConfigBase",
    "DatasetConfig",
    "DeepKernelFit",
    "DiagnosticsConfig",
    "EncoderConfig",
    "EnsembleNoviceConfig",
    "EnvConfig",
    "EvaluationConfig",
    "ExpertConfig",
    "GPConfig",
    "GPNoviceConfig",
    "GateConfig",
    "LoggerConfig",
    "MLPNoviceConfig",
    "NeverGateConfig",
    "DecisionGateConfig",
    "OracleGateConfig",
    "PROTOCOLS",
    "ProtocolConfig",
    "QuantileGateConfig",
    "RandomGateConfig",
    "RecipeConfig",
    "UncertaintyGateConfig",
    "collection_batch",
    "gate_config",
    "novice_config",
    "required_gp_capacity",
]
