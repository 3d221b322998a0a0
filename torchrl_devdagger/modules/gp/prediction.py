"""Prediction of a GP novice at observations: input checks, features, the cached posterior, output checks.

This is the per-step hot path of a novice policy: one call of :func:`predict_stacked` per env step.
"""
from __future__ import annotations

import math

import torch

from torchrl_devdagger.modules.gp.training_set import features_of, member_features_of

__all__ = ["predict_stacked", "mixture_moments"]


def predict_stacked(policy, x: torch.Tensor, name: str) -> torch.Tensor:
    """``[3, *batch, action_dim]`` (loc, scale, latent_scale) at observations ``x``, in the output dtype.

    The output dtype is ``x``'s float dtype (the default dtype for integer ``x``). ``name`` names the
    input in error messages. Call under ``torch.no_grad()``.
    """
    if x.ndim == 0:
        expected = policy._obs_shape if policy._obs_shape is not None else "the observation shape"
        raise ValueError(
            f"GPPolicy: the input {name} is a scalar (shape ()); it must have shape [..., *obs_shape], obs_shape = "
            f"{expected} (e.g. [{policy.input_dim}] for one observation)."
        )
    if x.is_complex():
        raise ValueError(f"GPPolicy: the input {name} must be real, got dtype {x.dtype}.")
    if policy.options.check_finite and x.is_floating_point():
        # one reduction: a non-finite entry makes the sum non-finite (an overflowing sum falls through)
        if not math.isfinite(x.sum().item()) and not bool(torch.isfinite(x).all()):
            raise ValueError(
                f"GPPolicy: the input {name} contains non-finite values (nan/inf). The GP cannot predict at "
                "non-finite inputs; check the environment/observation transforms."
            )
    cache = policy._cache
    predictor = cache.predictor if cache.valid(policy) else cache.rebuild(policy)
    if policy.feature is None:
        if x.shape[-1] != policy.input_dim:
            raise ValueError(
                f"GPPolicy: the input {name} has shape {tuple(x.shape)}, but the policy has input_dim="
                f"{policy.input_dim} and no feature module, so it expects shape [..., {policy.input_dim}]."
            )
        batch_shape = x.shape[:-1]
        f = x.reshape(-1, policy.input_dim) if x.ndim != 2 else x
        if not f.is_floating_point():
            f = f.to(torch.float64)
    else:
        obs_shape = policy._obs_shape
        if obs_shape is not None:
            k = len(obs_shape)
            if x.ndim < k or tuple(x.shape[x.ndim - k :]) != obs_shape:
                raise ValueError(
                    f"GPPolicy: the input {name} has shape {tuple(x.shape)}, which does not end with the "
                    f"observation shape {obs_shape} of the training data."
                )
            batch_shape = x.shape[: x.ndim - k]
            if policy._ensemble_feature:  # the GP at each member's features, as one mixture
                return _predict_mixture(policy, predictor, x.reshape(-1, *obs_shape), batch_shape, x.dtype, name)
            f = features_of(policy, x.reshape(-1, *obs_shape))
        else:  # feature module, no data yet: the feature module handles the batch dims
            f = features_of(policy, x)
            batch_shape = f.shape[:-1]
            f = f.reshape(-1, f.shape[-1])
        if f.ndim != 2 or f.shape[-1] != policy.input_dim:
            raise ValueError(
                f"GPPolicy: the feature module maps the input {name} of shape {tuple(x.shape)} to features of "
                f"shape {tuple(f.shape)}, but input_dim={policy.input_dim}: set input_dim to the feature dimension."
            )
    out = predictor.stacked_rows(f)  # [3, N, m] float64
    return _checked_output(policy, out, batch_shape, x.dtype, name)


def mixture_moments(out: torch.Tensor) -> torch.Tensor:
    """``[3, N, m]`` (loc, scale, latent_scale) of the equal-weight mixture of ``K`` Gaussians ``out`` ``[3, K, N, m]``.

    ``loc`` is the members' mean loc; each scale is ``sqrt(mean(scale_k ** 2) + var(loc_k))``, the variance of
    the members' locs (over ``K``, not ``K - 1``) added to both the predictive and the latent variance.

    Examples:
        >>> out = torch.tensor([[[[1.0]], [[3.0]]], [[[1.0]], [[1.0]]], [[[0.5]], [[0.5]]]])  # K=2, N=1, m=1
        >>> mixture_moments(out).flatten().tolist()
        [2.0, 1.4142135381698608, 1.1180340051651]
    """
    loc = out[0].mean(0)
    spread = out[0].var(0, unbiased=False)
    scale = (out[1].square().mean(0) + spread).sqrt()
    latent = (out[2].square().mean(0) + spread).sqrt()
    return torch.stack([loc, scale, latent])


def _predict_mixture(policy, predictor, x: torch.Tensor, batch_shape, in_dtype, name: str) -> torch.Tensor:
    f = member_features_of(policy, x)  # [K, N, d]
    if f.ndim != 3 or f.shape[-1] != policy.input_dim:
        raise ValueError(
            f"GPPolicy: the feature module's members map the input {name} to features of shape {tuple(f.shape)}, but "
            f"input_dim={policy.input_dim}: set input_dim to the feature dimension."
        )
    members, n = f.shape[0], f.shape[1]
    out = predictor.stacked_rows(f.reshape(members * n, -1)).reshape(3, members, n, -1)
    return _checked_output(policy, mixture_moments(out), batch_shape, in_dtype, name)


def _checked_output(policy, out: torch.Tensor, batch_shape, in_dtype, name: str) -> torch.Tensor:
    out_dtype = in_dtype if in_dtype.is_floating_point else torch.get_default_dtype()
    cast = out if out_dtype == torch.float64 else out.to(out_dtype)
    # never a silent nan/inf in loc/scale: one reduction of what is returned (a nan, an inf, or a value
    # that overflowed the output dtype makes the sum non-finite; an overflowing sum of finite values
    # falls through to the exact check)
    if not math.isfinite(cast.sum().item()) and out.numel():
        big = out.abs().amax().item()
        limit = torch.finfo(out_dtype).max
        if not big <= limit:
            _refuse_output(big, limit, out_dtype, name)
    if len(batch_shape) != 1:
        cast = cast.reshape(3, *batch_shape, policy.action_dim)
    return cast


def _refuse_output(big: float, limit: float, out_dtype: torch.dtype, name: str) -> None:
    if math.isfinite(big):
        raise ValueError(
            f"GPPolicy: the prediction at the input {name} has values of magnitude up to {big:.3g}, which do not fit "
            f"in {out_dtype} (the output dtype follows the observation dtype; largest finite value {limit:.3g}): "
            "pass float64 observations, or rescale the targets."
        )
    raise ValueError(
        f"GPPolicy: the prediction at the input {name} is not finite (nan/inf): the input, the training data or "
        "the hyperparameters are beyond what the GP's float64 arithmetic can hold. Rescale the observations and "
        "targets (then set_data() and fit() again)."
    )
