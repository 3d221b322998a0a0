"""The registry of feature modules a saved GP novice can be rebuilt with, from plain config values.

A feature class registers with :func:`register_feature`; it implements ``to_config()`` (plain Python
values) and the classmethod ``from_config(cfg)``. :meth:`GPPolicy.save
<torchrl_devdagger.modules.GPPolicy.save>` stores ``{"type": <name>, **feature.to_config()}`` and
:meth:`GPPolicy.load <torchrl_devdagger.modules.GPPolicy.load>` rebuilds the module from it: no code
from the file runs.

Examples:
    >>> from torchrl_devdagger.modules import FeatureScaling
    >>> from torchrl_devdagger.modules.registry import build_feature, feature_config
    >>> cfg = feature_config(FeatureScaling([2, 3], [100.0, 10.0]))
    >>> cfg["type"], build_feature(cfg).out_features
    ('FeatureScaling', 2)
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import nn

__all__ = ["register_feature", "feature_config", "build_feature", "registered_features"]

_REGISTRY: dict[str, type[nn.Module]] = {}


def register_feature(cls: type[nn.Module]) -> type[nn.Module]:
    """Class decorator: makes ``cls`` (with ``to_config`` and ``from_config``) rebuildable from its config."""
    for method in ("to_config", "from_config"):
        if not callable(getattr(cls, method, None)):
            raise TypeError(f"register_feature({cls.__name__}): the class needs a {method}() method.")
    _REGISTRY[cls.__name__] = cls
    return cls


def registered_features() -> list[str]:
    """The names of the registered feature classes."""
    return sorted(_REGISTRY)


def feature_config(feature: nn.Module) -> dict[str, Any] | None:
    """``{"type": name, **feature.to_config()}`` for an instance of a registered class, else None."""
    for name, cls in _REGISTRY.items():
        if type(feature) is cls:
            return {**feature.to_config(), "type": name}
    return None


def build_feature(cfg: Mapping[str, Any]) -> nn.Module:
    """The feature module described by ``cfg`` (as :func:`feature_config` wrote it)."""
    name = cfg.get("type")
    if name not in _REGISTRY:
        raise ValueError(
            f"The feature config has type={name!r}, which is not a registered feature class "
            f"({', '.join(registered_features())}): construct the module yourself and pass it (feature=...)."
        )
    return _REGISTRY[name].from_config(cfg)
