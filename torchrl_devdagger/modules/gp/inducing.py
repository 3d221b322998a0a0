"""The inducing inputs of the sparse GP: chosen among the training features by deterministic k-means++."""
from __future__ import annotations

import torch

from torchrl_devdagger.modules.gp.sparse_predictor import kmeanspp_indices

__all__ = ["choose_inducing_inputs"]

_INDUCING_SEED = 0x1_2D0C_5EED  # base seed of the k-means++ choice (combined with num_fits and n)


def choose_inducing_inputs(policy, F: torch.Tensor) -> None:
    """Sets ``policy.inducing_inputs`` to ``policy.options.inducing_points`` of the training features ``F`` ``[n, d]``.

    k-means++ seeding on the standardized features with a ``torch.Generator`` seeded from a fixed seed,
    ``num_fits`` and ``n``, so a resumed run chooses what the original would have. The inputs are
    stored in feature units (before standardization).
    """
    n = F.shape[0]
    Z = (F - policy.input_mean) / policy.input_std
    seed = _INDUCING_SEED + 1_000_003 * int(policy.num_fits) + n
    idx = kmeanspp_indices(Z, policy.options.inducing_points, seed).to(F.device)
    with torch.no_grad():
        policy.inducing_inputs.copy_(F[idx])
        policy.num_inducing.fill_(policy.options.inducing_points)
