"""Fixed feature selection and scaling, the default feature step in front of a GP novice."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import nn

from torchrl_devdagger.modules.registry import register_feature

__all__ = ["FeatureScaling"]


@register_feature
class FeatureScaling(nn.Module):
    """Selects entries of the last dimension of an observation and multiplies each by a fixed scale.

    This is the (non-trainable) feature step of the DevDAgger paper: for cart-pole
    the GP novice only sees ``theta * 100`` and ``theta_dot * 10``, i.e.
    ``FeatureScaling(indices=[2, 3], scales=[100.0, 10.0])``. The output has
    ``len(indices)`` entries in its last dimension; leading dimensions are kept.

    The selection and the scales are stored as buffers (so they follow ``.to()``
    and appear in ``state_dict()``), and the module can be written to and rebuilt
    from a plain config dict with :meth:`to_config` / :meth:`from_config`, which is
    how :meth:`GPPolicy.save` stores it without pickling classes.

    Args:
        indices (sequence of int): the entries of the last input dimension to keep,
            in output order. Negative indices count from the end. Repeats are allowed.
        scales (sequence of float or float, optional): one multiplier per selected
            entry, or a single multiplier for all of them. Defaults to ``1.0``.

    Examples:
        >>> import torch
        >>> from torchrl_devdagger.modules import FeatureScaling
        >>> feat = FeatureScaling(indices=[2, 3], scales=[100.0, 10.0])
        >>> feat(torch.tensor([[0.0, 1.0, 0.02, -0.5]]))
        tensor([[ 2., -5.]])
        >>> FeatureScaling.from_config(feat.to_config()).out_features
        2
    """

    def __init__(self, indices: Sequence[int], scales: Sequence[float] | float = 1.0) -> None:
        super().__init__()
        if isinstance(indices, torch.Tensor):
            indices = indices.tolist()
        indices = [int(i) for i in indices]
        if len(indices) == 0:
            raise ValueError(
                "FeatureScaling(indices=[]) selects nothing: pass at least one index of the last "
                "observation dimension, e.g. FeatureScaling(indices=[2, 3], scales=[100.0, 10.0])."
            )
        if isinstance(scales, torch.Tensor):
            scales = scales.tolist()
        if isinstance(scales, (int, float)):
            scales = [float(scales)] * len(indices)
        scales = [float(s) for s in scales]
        if len(scales) != len(indices):
            raise ValueError(
                f"FeatureScaling got {len(indices)} indices {indices} but {len(scales)} scales {scales}: "
                "pass one scale per index, or a single float applied to all of them."
            )
        if not all(torch.isfinite(torch.tensor(scales, dtype=torch.float64))):
            raise ValueError(f"FeatureScaling scales must be finite, got {scales}.")
        self.register_buffer("indices", torch.tensor(indices, dtype=torch.long))
        self.register_buffer("scales", torch.tensor(scales, dtype=torch.float64))
        self._min_in_features = max(max(indices) + 1, max(-i for i in indices) if min(indices) < 0 else 0)

    @property
    def out_features(self) -> int:
        """Number of output features, ``len(indices)``."""
        return int(self.indices.numel())

    @property
    def min_in_features(self) -> int:
        """Smallest size of the last input dimension the selection is valid for."""
        return self._min_in_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Returns ``x[..., indices] * scales`` (in ``x``'s floating dtype, default dtype for integer ``x``)."""
        if x.shape[-1] < self._min_in_features:
            raise ValueError(
                f"FeatureScaling(indices={self.indices.tolist()}) needs inputs whose last dimension has at "
                f"least {self._min_in_features} entries, got an input of shape {tuple(x.shape)}. Check the "
                "observation key/shape or the indices."
            )
        if not x.is_floating_point():
            x = x.to(torch.get_default_dtype())
        scales = self.scales
        if scales.dtype != x.dtype:
            scales = scales.to(x.dtype)
        return x.index_select(-1, self.indices) * scales

    def to_config(self) -> dict[str, Any]:
        """A plain-Python description (``type``, ``indices``, ``scales``) that :meth:`from_config` rebuilds."""
        return {
            "type": "FeatureScaling",
            "indices": [int(i) for i in self.indices.tolist()],
            "scales": [float(s) for s in self.scales.tolist()],
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "FeatureScaling":
        """Rebuilds a :class:`FeatureScaling` from the dict returned by :meth:`to_config`."""
        if config.get("type", "FeatureScaling") != "FeatureScaling":
            raise ValueError(
                f"FeatureScaling.from_config got a config of type {config.get('type')!r}; expected "
                "'FeatureScaling' (a dict produced by FeatureScaling.to_config())."
            )
        if "indices" not in config:
            raise ValueError(f"FeatureScaling.from_config: the config {dict(config)} has no 'indices' entry.")
        return cls(indices=config["indices"], scales=config.get("scales", 1.0))

    def extra_repr(self) -> str:
        return f"indices={self.indices.tolist()}, scales={self.scales.tolist()}"
