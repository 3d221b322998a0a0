"""The inputs of a deep-kernel fit: mini-batches, MLL subsets, auxiliary targets, and unlabelled pairs with their
temporal contrastive loss."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Batches", "subset_rows", "check_aux_targets", "check_pairs", "standardize_free", "temporal_infonce"]


def subset_rows(n: int, size: int, batch: torch.Tensor | None, generator: torch.Generator) -> torch.Tensor:
    """``size`` random rows of ``n`` (CPU, long): all of ``batch`` first, then others without replacement.

    ``batch=None`` (full batch): a random ``size`` of all ``n``. A batch of ``size`` or more rows is
    returned as it is.
    """
    perm = torch.randperm(n, generator=generator)
    if batch is None:
        return perm[:size]
    batch = batch.cpu()
    take = size - batch.numel()
    if take <= 0:
        return batch
    free = torch.ones(n, dtype=torch.bool)
    free[batch] = False
    return torch.cat([batch, perm[free[perm]][:take]])


class Batches:
    """Mini-batch indices walking through a fresh random permutation each epoch."""

    def __init__(self, n: int, size: int, generator: torch.Generator, device: torch.device):
        self.n, self.size, self.gen, self.device = n, size, generator, device
        self.perm = torch.randperm(n, generator=generator)
        self.pos = 0

    def next(self) -> torch.Tensor:
        if self.pos + self.size > self.n:
            rest = self.perm[self.pos :]
            self.perm = torch.randperm(self.n, generator=self.gen)
            take = self.size - rest.numel()
            # the new epoch starts after the indices already taken in this batch
            fresh = self.perm[~torch.isin(self.perm, rest)][:take]
            idx = torch.cat([rest, fresh])
            self.perm = torch.cat([fresh, self.perm[~torch.isin(self.perm, fresh)]])
            self.pos = take
        else:
            idx = self.perm[self.pos : self.pos + self.size]
            self.pos += self.size
        return idx.to(self.device)


def check_aux_targets(aux_targets, n: int, device, policy, head: nn.Module | None) -> torch.Tensor:
    T = torch.as_tensor(aux_targets)
    if T.is_complex():
        raise ValueError("fit_deep_kernel(aux_targets=...) must be real.")
    T = T.to(torch.float64)
    if T.ndim == 1:
        T = T.unsqueeze(-1)
    if T.ndim != 2 or T.shape[0] != n:
        raise ValueError(
            f"fit_deep_kernel(aux_targets=...) must have shape [n, k] with one row per training point "
            f"(n = {n}, in the policy's row order), got shape {tuple(T.shape)}."
        )
    if not torch.isfinite(T).all():
        raise ValueError("fit_deep_kernel(aux_targets=...) contains non-finite values (nan/inf).")
    k = T.shape[1]
    if head is None and k != policy.input_dim:
        raise ValueError(
            f"fit_deep_kernel(aux_targets=...) has {k} columns, but the feature module has no state_head, so the "
            f"latents themselves (input_dim={policy.input_dim}) regress the targets: pass {policy.input_dim} columns "
            f"or build the encoder with state_head_dim={k}."
        )
    if head is not None and getattr(head, "out_features", k) != k:
        raise ValueError(
            f"fit_deep_kernel(aux_targets=...) has {k} columns but feature.state_head outputs {head.out_features}."
        )
    T = T.to(device=device, dtype=torch.float64)
    mean, std = T.mean(0), T.std(0, correction=0)
    std = torch.where(std > 1e-12 * mean.abs().clamp_min(1.0), std, torch.ones_like(std))
    return (T - mean) / std


def check_pairs(pairs, obs_shape, device) -> torch.Tensor:
    P = torch.as_tensor(pairs)
    if P.ndim != 2 + len(obs_shape) or P.shape[1] != 2 or tuple(P.shape[2:]) != tuple(obs_shape):
        raise ValueError(
            f"fit_deep_kernel(unlabelled_pairs=...) must have shape [n_pairs, 2, *obs_shape] = "
            f"[n_pairs, 2, {', '.join(map(str, obs_shape))}] (consecutive observations (o_t, o_t+1)), got "
            f"shape {tuple(P.shape)}."
        )
    if P.shape[0] < 2:
        raise ValueError(
            f"fit_deep_kernel(unlabelled_pairs=...) needs at least 2 pairs (the others are the negatives), got {P.shape[0]}."
        )
    if P.is_floating_point() and not torch.isfinite(P).all():
        raise ValueError("fit_deep_kernel(unlabelled_pairs=...) contains non-finite values.")
    return P.to(device=device)  # the feature module takes them as they are (e.g. uint8 or float frames)


def standardize_free(Z: torch.Tensor) -> torch.Tensor:
    """``Z`` ``[n, d]`` standardized per column by its own mean and (population) std."""
    mean = Z.mean(0)
    std = Z.var(0, correction=0).clamp_min(1e-24).sqrt()
    return (Z - mean) / std


def temporal_infonce(za: torch.Tensor, zb: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE: each latent's positive is its pair's, the other pairs' are negatives."""
    z = standardize_free(torch.cat([za, zb], 0))
    za, zb = z[: za.shape[0]], z[za.shape[0] :]
    logits = -torch.cdist(za, zb).square() / temperature
    target = torch.arange(za.shape[0], device=za.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
