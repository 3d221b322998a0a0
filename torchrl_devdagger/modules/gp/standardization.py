"""Standardization of the GP's inputs and targets, and the re-expression of hyperparameters when it changes.

The GP works in standardized units: inputs ``(feature(x) - input_mean) / input_std``, targets
``(y - target_mean) / target_std``. The statistics are fixed at fit time, by the rules of a
:class:`~torchrl_devdagger.config.GPConfig` (``input_normalization``, ``target_scale``, ``mean``,
``mean_bias``).
"""
from __future__ import annotations

import torch

from torchrl_devdagger.config.gp import GPConfig

__all__ = ["input_statistics", "target_statistics", "rescale_hyperparameters", "STATISTICS"]

#: The policy buffers holding the statistics, in the order the functions below return them.
STATISTICS = ("input_mean", "input_std", "target_mean", "target_std")

_TINY_TARGET_STD = 1e-150  # below it a target std counts as zero (its square, a variance, would underflow)


def input_statistics(F: torch.Tensor, options: GPConfig, differentiable: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, std)`` standardizing the features ``F`` ``[n, d]``.

    A constant feature gets std 1; ``input_normalization="none"`` gives ``(0, 1)``; a linear mean
    without bias is not centred. ``differentiable=True`` (deep kernel training) keeps the graph
    and avoids the NaN gradient of ``std`` at zero variance.
    """
    x_mean = F.mean(0)
    if differentiable:
        x_std = F.var(0, correction=0).clamp_min(1e-24).sqrt()
    else:
        x_std = F.std(0, correction=0)
    x_std = torch.where(x_std > 1e-12 * x_mean.detach().abs().clamp_min(1.0), x_std, torch.ones_like(x_std))
    if options.input_normalization == "none":
        x_mean, x_std = torch.zeros_like(x_mean), torch.ones_like(x_std)
    if options.mean == "linear" and not options.mean_bias:
        x_mean = torch.zeros_like(x_mean)
    return x_mean, x_std


def target_statistics(Y: torch.Tensor, options: GPConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, std)`` standardizing the targets ``Y`` ``[n, m]``.

    A target constant to rounding (std at most ``1e-12 |mean|``) gets std 1; targets in tiny units
    (e.g. std ``1e-30``) are standardized like any others, so the predictive std stays in their units.
    """
    y_mean, y_std = Y.mean(0), Y.std(0, correction=0)
    y_std = torch.where(y_std > (1e-12 * y_mean.abs()).clamp_min(_TINY_TARGET_STD), y_std, torch.ones_like(y_std))
    if options.target_scale is not None:
        y_mean, y_std = torch.zeros_like(y_mean), torch.full_like(y_std, options.target_scale)
    if options.mean == "linear" and not options.mean_bias:
        y_mean = torch.zeros_like(y_mean)
    return y_mean, y_std


def rescale_hyperparameters(gp, options: GPConfig, old_stats, new_stats) -> None:
    """Re-expresses the hyperparameters of ``gp`` for new statistics: the same function in output units.

    ``old_stats`` and ``new_stats`` are ``(input_mean, input_std, target_mean, target_std)``. Call
    under ``torch.no_grad()``.
    """
    ox_mean, ox_std, oy_mean, oy_std = old_stats
    nx_mean, nx_std, ny_mean, ny_std = new_stats
    m, d = gp.num_outputs, gp.input_dim
    kernel = gp.covar_module.base_kernel
    constraint = kernel.raw_lengthscale_constraint
    lb, ub = constraint.lower_bound, constraint.upper_bound
    ls = kernel.lengthscale * (ox_std / nx_std).view(1, 1, d)
    ls = torch.maximum(ls, lb * (1 + 1e-6) + 1e-12)
    if torch.isfinite(ub).all():
        ls = torch.minimum(ls, ub * (1 - 1e-6))
    kernel.lengthscale = ls
    var_ratio = (oy_std / ny_std).square()
    scale = gp.covar_module.outputscale * var_ratio
    slb = gp.covar_module.raw_outputscale_constraint.lower_bound  # 0 without outputscale_lower_bound
    gp.covar_module.outputscale = torch.maximum(scale, slb * (1 + 1e-6)) if bool((slb > 0).any()) else scale
    lik = gp.likelihood
    nlb = lik.noise_covar.raw_noise_constraint.lower_bound
    lik.noise = torch.maximum(lik.noise * var_ratio.view(m, 1), nlb * (1 + 1e-6) + 1e-12)
    if options.mean == "constant":
        c = gp.mean_module.constant
        gp.mean_module.constant.copy_((c * oy_std + oy_mean - ny_mean) / ny_std)
    else:
        w = gp.mean_module.weights.reshape(m, d)  # standardized units
        b = gp.mean_module.bias.reshape(m)
        w_raw = w * oy_std.unsqueeze(-1) / ox_std  # output units per feature unit
        b_raw = oy_mean + oy_std * b - (w_raw * ox_mean).sum(-1)
        w_new = w_raw * nx_std / ny_std.unsqueeze(-1)
        b_new = (b_raw - ny_mean + (w_raw * nx_mean).sum(-1)) / ny_std
        gp.mean_module.weights.copy_(w_new.view_as(gp.mean_module.weights))
        gp.mean_module.bias.copy_(b_new.view_as(gp.mean_module.bias))
