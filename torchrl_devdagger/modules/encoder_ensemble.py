"""K pixel encoders as one feature module: the epistemic spread of a visual novice's state estimate.

:class:`EncoderEnsemble` holds ``K`` :class:`~torchrl_devdagger.modules.PixelEncoder` members of the
same architecture (each trained on its own bootstrap resample of the frames by
:class:`~torchrl_devdagger.dagger.StateEstimateLearner`). As the ``feature`` of a
:class:`~torchrl_devdagger.modules.GPPolicy` its :meth:`~EncoderEnsemble.forward` (the members' mean)
gives the GP's training inputs, and at prediction the policy evaluates the GP at every member's
features (:meth:`~EncoderEnsemble.forward_members`) and returns the moments of that mixture:
``loc`` the mean of the members' means, ``scale**2`` the mean of their variances plus the variance
of their means. The gate then reads a std that grows where the members disagree.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import nn

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.config.novice import MAX_ENSEMBLE_MEMBERS
from torchrl_devdagger.modules.encoders import PixelEncoder, make_encoder
from torchrl_devdagger.modules.registry import register_feature

__all__ = ["EncoderEnsemble", "MAX_ENSEMBLE_MEMBERS"]


@register_feature
class EncoderEnsemble(nn.Module):
    """``K`` pixel encoders of one architecture: ``forward`` is their mean, ``forward_members`` each one's output.

    Args:
        members (sequence of PixelEncoder): at least two encoders with the same
            :meth:`~torchrl_devdagger.modules.PixelEncoder.config` (their weights differ).

    Raises:
        ValueError: for fewer than two members, more than ``MAX_ENSEMBLE_MEMBERS``, or members whose
            configs differ.

    Examples:
        >>> import torch
        >>> from torchrl_devdagger.modules import EncoderEnsemble, PixelEncoder
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> ensemble = EncoderEnsemble([PixelEncoder(2, image_size=16, blocks=2) for _ in range(3)]).eval()
        >>> x = torch.rand(5, 6, 16, 16)
        >>> ensemble.forward_members(x).shape  # [members, *batch, latent_dim]
        torch.Size([3, 5, 2])
        >>> torch.allclose(ensemble(x), ensemble.forward_members(x).mean(0))
        True
    """

    def __init__(self, members: Sequence[PixelEncoder]):
        super().__init__()
        members = list(members)
        check_int("EncoderEnsemble(members): the number of members", len(members), minimum=2, maximum=MAX_ENSEMBLE_MEMBERS)
        for i, member in enumerate(members):
            if not isinstance(member, PixelEncoder):
                raise ValueError(f"EncoderEnsemble: member {i} is a {type(member).__name__}; every member must be a PixelEncoder.")
        first = members[0].config()
        for i, member in enumerate(members[1:], start=1):
            if member.config() != first:
                raise ValueError(
                    f"EncoderEnsemble: member {i}'s config {member.config()} differs from member 0's {first}: the members "
                    "must share one architecture (build them with make_encoder(config) from one config)."
                )
        self.members = nn.ModuleList(members)

    @classmethod
    def build(cls, config: Mapping[str, Any] | PixelEncoder, members: int) -> "EncoderEnsemble":
        """``members`` freshly initialised encoders of ``config`` (a :meth:`PixelEncoder.config` dict or an encoder)."""
        config = config.config() if isinstance(config, PixelEncoder) else dict(config)
        check_int("EncoderEnsemble.build(members)", members, minimum=2, maximum=MAX_ENSEMBLE_MEMBERS)
        return cls([make_encoder(config) for _ in range(members)])

    @property
    def latent_dim(self) -> int:
        return self.members[0].latent_dim

    @property
    def input_shape(self) -> tuple[int, int, int]:
        return self.members[0].input_shape

    def __len__(self) -> int:
        return len(self.members)

    def forward_members(self, x: torch.Tensor) -> torch.Tensor:
        """Each member's latents ``[K, *batch, latent_dim]`` of images ``x`` ``[*batch, C, H, W]``."""
        return torch.stack([member(x) for member in self.members])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The members' mean latents ``[*batch, latent_dim]`` of images ``x`` ``[*batch, C, H, W]``."""
        return self.forward_members(x).mean(0)

    def to_config(self) -> dict[str, Any]:
        """``{"type": "EncoderEnsemble", "members": K, "member": <PixelEncoder config>}`` (the weights are in the state dict)."""
        return {"type": "EncoderEnsemble", "members": len(self.members), "member": self.members[0].config()}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "EncoderEnsemble":
        """Rebuilds an ensemble from :meth:`to_config`; its weights come from a state dict."""
        unknown = sorted(set(config) - {"type", "members", "member"})
        if unknown or not isinstance(config.get("member"), Mapping):
            raise ValueError(
                f"EncoderEnsemble.from_config: expected the keys 'members' and 'member' (a PixelEncoder config), got "
                f"{sorted(config)}."
            )
        return cls.build(config["member"], int(config["members"]))

    def extra_repr(self) -> str:
        return f"members={len(self.members)}"
