"""The base of the typed configs: a dataclass that validates itself and is built from plain mappings."""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

from torchrl_devdagger._validation import check_positive

__all__ = ["ConfigBase", "as_group", "check_device", "check_non_negative", "check_numbers"]

C = TypeVar("C", bound="ConfigBase")


def as_group(group: str, cfg: Any) -> dict[str, Any]:
    """A config group as a plain dict (``None`` is empty), or a ``ValueError`` naming the group."""
    if cfg is None:
        return {}
    if isinstance(cfg, ConfigBase):
        return cfg.to_dict()
    if not isinstance(cfg, Mapping):
        raise ValueError(
            f"{group}={cfg!r} is not allowed: the {group} group is a mapping of options (e.g. {group}.<field>=<value> "
            f"overrides), not a {type(cfg).__name__}."
        )
    return dict(cfg)


@dataclasses.dataclass
class ConfigBase:
    """A typed config: each field has its default; :meth:`validate` checks (and normalizes) every field.

    Construction validates, so an instance is always valid; :meth:`from_dict` builds one from a plain
    mapping (a hydra/omegaconf group or a dict) and refuses unknown fields. Error messages name the
    field as ``<group>.<field>`` (:meth:`label`).
    """

    _group: ClassVar[str] = ""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Checks every field; raises a ``ValueError`` naming the field, the value and what is allowed."""

    @classmethod
    def label(cls, name: str) -> str:
        """How error messages name the field ``name``."""
        return f"{cls._group}.{name}" if cls._group else name

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls) if f.init]

    @classmethod
    def from_dict(cls: type[C], cfg: Any = None, **overrides: Any) -> C:
        """Builds the config from a mapping (``None``: all defaults), refusing unknown fields."""
        data = as_group(cls._group, cfg)
        data.update(overrides)
        allowed = cls.field_names()
        unknown = sorted(set(data) - set(allowed), key=str)
        if unknown:
            raise ValueError(f"{cls._group}: unknown field(s) {unknown}; the {cls._group} group takes {', '.join(allowed)}.")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        """The config as plain Python values (nested configs as dicts)."""
        return dataclasses.asdict(self)

    def replace(self: C, **changes: Any) -> C:
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)


def check_non_negative(name: str, value: Any, meaning: str = "") -> float:
    """``value`` as a finite float >= 0 (a ``ValueError`` naming ``name`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}={value!r} is not allowed: it must be a finite number >= 0" + (f" ({meaning})." if meaning else "."))
    return float(value)


def check_numbers(name: str, value: Any, *, positive: bool = True) -> list[float]:
    """One finite number (> 0 with ``positive``) or a non-empty list of them, as a list of floats."""
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    if not values:
        raise ValueError(f"{name}={value!r} is not allowed: pass a number > 0 or a non-empty list of them.")
    labels = [f"{name}[{i}]" if isinstance(value, (list, tuple)) else name for i in range(len(values))]
    if positive:
        return [check_positive(label, v) for label, v in zip(labels, values)]
    out = []
    for label, v in zip(labels, values):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{label}={v!r} is not allowed: it must be a finite number.")
        out.append(float(v))
    return out


def check_device(name: str, value: Any) -> str:
    """``value`` as a device string torch knows and this machine has (``cpu``, ``cuda``, ``cuda:<i>``, ``mps``)."""
    import torch

    try:
        device = torch.device(value) if isinstance(value, str) and value else None
    except (RuntimeError, ValueError):
        device = None
    if device is None:
        raise ValueError(f"{name}={value!r} is not allowed: a device such as cpu, cuda or cuda:0.")
    if device.type == "cuda" and not (torch.cuda.is_available() and (device.index or 0) < torch.cuda.device_count()):
        raise ValueError(f"{name}={value!r} is not allowed: this machine has {torch.cuda.device_count()} CUDA device(s); use cpu.")
    if device.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{name}={value!r} is not allowed: cpu, cuda, cuda:<index> or mps.")
    return str(value)
