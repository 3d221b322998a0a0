"""A batched ensemble of small MLPs, the novice of EnsembleDAgger-style baselines."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from torchrl_devdagger._validation import check_int

__all__ = ["MLPEnsemble"]


class _BatchedLinear(nn.Module):
    """``members`` linear layers: ``y[m] = x[m] @ weight[m] + bias[m]`` for inputs ``[members, N, in]``."""

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        self.weight.uniform_(-bound, bound, generator=generator)
        self.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        members, in_features, out_features = self.weight.shape
        return f"members={members}, in_features={in_features}, out_features={out_features}"


class MLPEnsemble(nn.Module):
    """``members`` independent tanh MLPs evaluated in one batched forward.

    The weights of layer ``l`` of all members are one ``[members, in, out]`` parameter
    (``layers[l].weight``), so a forward
    is one batched matmul per layer whatever the number of members (no Python loop over members),
    and the ensemble is a plain module for optimizers and ``state_dict``. Each member is
    initialised independently, as :class:`torch.nn.Linear` initialises a layer.

    :meth:`forward` runs every member on the same inputs; :meth:`forward_members` gives each
    member its own inputs (a bootstrap resample per member when training). Both return the
    members' outputs stacked on a leading dim; :meth:`mean_and_std` reduces them.

    Args:
        input_dim (int): input size of each MLP (the ``feature`` step's output size if there is one).
        action_dim (int): output size.
        members (int): number of MLPs, >= 2 (the std across members needs two). Defaults to ``5``.
        num_cells (sequence of int): hidden sizes. Defaults to ``(32, 32)``.
        feature (nn.Module, optional): fixed feature step applied to the inputs before every member
            (e.g. :class:`~torchrl_devdagger.modules.FeatureScaling`). Defaults to ``None``.
        generator (torch.Generator, optional): the generator of the initial weights. Defaults to
            the global one.

    Examples:
        >>> from torchrl_devdagger.modules import FeatureScaling, MLPEnsemble
        >>> ensemble = MLPEnsemble(2, 1, members=5, feature=FeatureScaling([2, 3], [100.0, 10.0]))
        >>> ensemble(torch.zeros(8, 4)).shape  # [members, *batch, action_dim]
        torch.Size([5, 8, 1])
        >>> mean, std = ensemble.mean_and_std(torch.zeros(8, 4))
        >>> mean.shape, std.shape
        (torch.Size([8, 1]), torch.Size([8, 1]))
    """

    def __init__(
        self,
        input_dim: int,
        action_dim: int = 1,
        members: int = 5,
        num_cells: Sequence[int] = (32, 32),
        feature: nn.Module | None = None,
        *,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.input_dim = check_int("novice.input_dim", input_dim, minimum=1)
        self.action_dim = check_int("novice.action_dim", action_dim, minimum=1)
        self.members = check_int("novice.members", members, minimum=2)
        self.num_cells = [check_int(f"novice.num_cells[{i}]", c, minimum=1) for i, c in enumerate(num_cells)]
        self.feature = feature
        sizes = [self.input_dim, *self.num_cells, self.action_dim]
        self.layers = nn.ModuleList(_BatchedLinear(self.members, i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.reset_parameters(generator)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Draws new weights, ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` as :class:`torch.nn.Linear`'s defaults."""
        for layer in self.layers:
            layer.reset_parameters(generator)

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        x = self.feature(x) if self.feature is not None else x
        if x.shape[-1] != self.input_dim:
            raise ValueError(
                f"MLPEnsemble(input_dim={self.input_dim}) got inputs with {x.shape[-1]} features "
                f"(shape {tuple(x.shape)}); check the observation entry or the feature step."
            )
        return x.to(self.layers[0].weight.dtype)

    def _layers(self, h: torch.Tensor) -> torch.Tensor:
        # h: [members or 1, N, input_dim]; a shared input is expanded over the members (no copy).
        h = h.expand(self.members, *h.shape[1:])
        *hidden, last = self.layers
        for layer in hidden:
            # The layers' forward called directly: a per-step call stays a few batched matmuls.
            h = torch.tanh(torch.baddbmm(layer.bias, h, layer.weight))
        return torch.baddbmm(last.bias, h, last.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Every member on ``x`` (``[*batch, in]``): ``[members, *batch, action_dim]``."""
        h = self._features(x)
        batch = h.shape[:-1]
        out = self._layers(h.reshape(1, -1, self.input_dim))
        return out.reshape(self.members, *batch, self.action_dim)

    def forward_members(self, x: torch.Tensor) -> torch.Tensor:
        """Member ``m`` on ``x[m]`` (``[members, N, in]``): ``[members, N, action_dim]``."""
        if x.ndim != 3 or x.shape[0] != self.members:
            raise ValueError(
                f"MLPEnsemble.forward_members takes one input batch per member, [members={self.members}, N, in]; "
                f"got shape {tuple(x.shape)}."
            )
        return self._layers(self._features(x))

    def mean_and_std(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and the (sample) std across members of their outputs on ``x``: ``[*batch, action_dim]`` each."""
        std, mean = torch.std_mean(self(x), 0)
        return mean, std

    def extra_repr(self) -> str:
        return f"members={self.members}, input_dim={self.input_dim}, num_cells={self.num_cells}, action_dim={self.action_dim}"
