"""The GP novice's training set: fixed-capacity buffers, the checks on what enters them, and their features.

The buffers themselves are registered on :class:`~torchrl_devdagger.modules.GPPolicy` (``train_inputs``
``[capacity, *obs_shape]``, ``train_targets`` ``[capacity, action_dim]`` float64 and ``num_data``),
so ``state_dict()`` carries the data with a fixed structure. The functions here take the policy.
"""
from __future__ import annotations

import torch
from torch import nn

from torchrl_devdagger.modules.features import FeatureScaling

__all__ = [
    "MAX_MAGNITUDE",
    "allocate",
    "allocate_observations",
    "append_data",
    "check_data",
    "features_of",
    "features_are_float64",
    "member_features_of",
    "register_buffers",
    "short_error",
    "training_features",
    "write_data",
]

# Largest magnitude of a target (or, without a feature module, of an input) the GP accepts: it squares
# them (variances, squared distances), and float64 overflows above ~1.3e154 squared.
MAX_MAGNITUDE = 1e150
_OBS_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)


def short_error(err: BaseException, limit: int = 200) -> str:
    """``"Type: message"``, cut to ``limit`` characters."""
    text = f"{type(err).__name__}: {err}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def allocate(shape: tuple[int, ...], dtype: torch.dtype, option: str, device=None) -> torch.Tensor:
    """``torch.zeros(shape)``, or a ``ValueError`` naming the constructor option that sized it when it cannot be allocated."""
    try:
        return torch.zeros(shape, dtype=dtype, device=device)
    except (RuntimeError, MemoryError, OverflowError, TypeError) as err:
        raise ValueError(
            f"GPPolicy({option}={shape[0]}): cannot allocate a buffer of shape {tuple(shape)} ({dtype}): {short_error(err)}. "
            f"The buffers are allocated in full at construction; lower {option}."
        ) from err


def register_buffers(policy, obs_shape, obs_dtype) -> None:
    """Registers the policy's buffers: the training set, the standardization statistics, the counters.

    ``train_inputs`` ``[capacity, *obs_shape]`` (allocated at the first data when ``obs_shape`` is None),
    ``train_targets`` ``[capacity, action_dim]`` float64, ``num_data``, ``input_mean``/``input_std``,
    ``target_mean``/``target_std``, ``num_fits``, ``data_version`` (bumped by every change of the data
    or the fit: a copy that receives the buffers by a weight sync, whose in-place writes bump no tensor
    version, compares it by value) and, with ``max_exact_points``, the sparse GP's inducing inputs
    (feature units; valid when ``num_inducing > 0``).
    """
    opts, f64 = policy.options, torch.float64
    capacity, input_dim, action_dim = opts.capacity, policy.input_dim, policy.action_dim
    policy._obs_dtype_arg = obs_dtype
    if obs_shape is not None:
        obs_shape = tuple(int(s) for s in obs_shape)
        policy.register_buffer("train_inputs", allocate((capacity, *obs_shape), obs_dtype or torch.get_default_dtype(), "capacity"))
    else:
        policy.register_buffer("train_inputs", torch.zeros((capacity, 0), dtype=obs_dtype or torch.get_default_dtype()))
    policy._obs_shape = obs_shape
    policy.register_buffer("train_targets", allocate((capacity, action_dim), f64, "capacity"))
    policy.register_buffer("num_data", torch.zeros((), dtype=torch.long))
    policy.register_buffer("input_mean", torch.zeros(input_dim, dtype=f64))
    policy.register_buffer("input_std", torch.ones(input_dim, dtype=f64))
    policy.register_buffer("target_mean", torch.zeros(action_dim, dtype=f64))
    policy.register_buffer("target_std", torch.full((action_dim,), opts.target_scale or 1.0, dtype=f64))
    policy.register_buffer("num_fits", torch.zeros((), dtype=torch.long))
    policy.register_buffer("data_version", torch.zeros((), dtype=torch.long))
    if opts.max_exact_points is not None:
        policy.register_buffer("inducing_inputs", allocate((opts.inducing_points, input_dim), f64, "inducing_points"))
        policy.register_buffer("num_inducing", torch.zeros((), dtype=torch.long))


def allocate_observations(policy, obs_shape: tuple[int, ...], dtype: torch.dtype) -> None:
    """Allocates ``policy.train_inputs`` for observations of ``obs_shape`` (the first data fixes it)."""
    dtype = policy._obs_dtype_arg or dtype
    if not (dtype.is_floating_point or dtype in _OBS_DTYPES):
        raise ValueError(f"GPPolicy: unsupported observation dtype {dtype}.")
    policy.train_inputs = allocate((policy.capacity, *obs_shape), dtype, "capacity", policy.device)
    policy._obs_shape = tuple(obs_shape)
    policy.invalidate_cache()


def features_are_float64(feature: nn.Module | None) -> bool:
    """Whether observations are cast to float64 before ``feature`` (no feature, or a fixed scaling)."""
    return feature is None or isinstance(feature, FeatureScaling)


def features_of(policy, x: torch.Tensor) -> torch.Tensor:
    """GP inputs (before standardization) of observations ``x`` ``[N, *obs_shape]``: ``[N, input_dim]`` float64.

    A feature module is applied in eval mode (its mode is restored after).
    """
    feat = policy.feature
    if policy._feature_in_float64:
        x = x.to(torch.float64)
        return x if feat is None else feat(x)
    return _in_eval_mode(feat, feat, x)


def member_features_of(policy, x: torch.Tensor) -> torch.Tensor:
    """Each member's GP inputs ``[K, N, input_dim]`` float64 of observations ``x`` ``[N, *obs_shape]``, for a feature
    module with ``forward_members`` (an :class:`~torchrl_devdagger.modules.EncoderEnsemble`), applied in eval mode."""
    return _in_eval_mode(policy.feature, policy.feature.forward_members, x)


def _in_eval_mode(module: torch.nn.Module, fn, x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` as float64 with ``module`` in eval mode (its mode restored after)."""
    was_training = module.training
    if was_training:
        module.eval()
    try:
        f = fn(x)
    finally:
        if was_training:
            module.train()
    return f.to(torch.float64)


def training_features(policy, start: int = 0) -> torch.Tensor:
    """Features ``[n - start, input_dim]`` float64 of the stored observations from row ``start`` on."""
    n = policy.n_data
    X = policy.train_inputs[start:n]
    n = X.shape[0]
    if policy.feature is None:
        return X.to(torch.float64)
    bs = max(1, policy.options.feature_batch_size)
    with torch.no_grad():
        if n:
            F = torch.cat([features_of(policy, X[i : i + bs]) for i in range(0, n, bs)], 0)
        else:
            F = torch.zeros(0, policy.input_dim, dtype=torch.float64, device=policy.device)
    if F.ndim != 2 or F.shape[1] != policy.input_dim:
        raise ValueError(
            f"GPPolicy: the feature module outputs features of shape {tuple(F.shape)} for the training set, "
            f"expected [{n}, input_dim={policy.input_dim}]. Set input_dim to the feature dimension."
        )
    return F


def check_data(policy, X, Y, where: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(X, Y)`` as tensors (``Y`` float64 ``[n, action_dim]``), or a ``ValueError`` saying what is wrong with them."""
    X = torch.as_tensor(X)
    Y = torch.as_tensor(Y)
    m = policy.action_dim
    if X.ndim < 1:
        raise ValueError(f"GPPolicy.{where}: X must have shape [n, *obs_shape], got a scalar.")
    n = X.shape[0]
    if Y.ndim == 1 and m == 1:
        Y = Y.unsqueeze(-1)
    if Y.ndim != 2 or Y.shape[1] != m:
        raise ValueError(
            f"GPPolicy.{where}: Y must have shape [n, action_dim] = [n, {m}]"
            + (" (or [n])" if m == 1 else "")
            + f", got Y of shape {tuple(Y.shape)}."
        )
    if Y.shape[0] != n:
        raise ValueError(
            f"GPPolicy.{where}: X and Y disagree on the number of points: X has shape {tuple(X.shape)} "
            f"({n} points), Y has shape {tuple(Y.shape)} ({Y.shape[0]} points). Pass one target row per observation."
        )
    if Y.is_complex():
        raise ValueError(f"GPPolicy.{where}: Y must be real, got dtype {Y.dtype}.")
    if X.is_complex():
        raise ValueError(f"GPPolicy.{where}: X must be real, got dtype {X.dtype}.")
    obs_shape = tuple(X.shape[1:])
    if policy._obs_shape is not None and obs_shape != policy._obs_shape:
        if policy.feature is None:
            raise ValueError(
                f"GPPolicy.{where}: X has shape {tuple(X.shape)}, i.e. observations of shape {obs_shape}, but this "
                f"policy has input_dim={policy.input_dim} and no feature module, so it expects X of shape "
                f"[n, {policy.input_dim}]. Pass feature=... or the right input_dim."
            )
        raise ValueError(
            f"GPPolicy.{where}: X has observations of shape {obs_shape}, but the policy stores observations of "
            f"shape {policy._obs_shape}. All data must share one observation shape."
        )
    if policy.options.check_finite:
        if X.is_floating_point() and not torch.isfinite(X).all():
            raise ValueError(f"GPPolicy.{where}: X contains non-finite values (nan/inf); remove those points.")
        if not torch.isfinite(Y).all():
            raise ValueError(f"GPPolicy.{where}: Y contains non-finite values (nan/inf); remove those points.")
    if n > 0:
        _check_magnitudes(policy, X, Y.to(torch.float64), where)
        _check_feature_output(policy, X[:1].to(policy.device), f"GPPolicy.{where}(X)")
    return X, Y.to(torch.float64)


def _check_magnitudes(policy, X: torch.Tensor, Y: torch.Tensor, where: str) -> None:
    """Refuses data the GP arithmetic cannot hold: values that overflow the stored observation dtype,
    and targets (inputs, without a feature module) whose squares overflow float64."""
    stored = policy._obs_dtype_arg or (policy.train_inputs.dtype if policy._obs_shape is not None else X.dtype)
    if X.numel() and X.is_floating_point() and stored.is_floating_point and X.dtype != stored:
        big = float(X.abs().amax())
        if big > torch.finfo(stored).max:
            raise ValueError(
                f"GPPolicy.{where}: X has values of magnitude up to {big:.3g}, which overflow the stored observation "
                f"dtype {stored} (largest finite value {torch.finfo(stored).max:.3g}): rescale the observations, or "
                "construct the policy with obs_dtype=torch.float64."
            )
    if policy.feature is None and X.numel() and X.is_floating_point():
        big = float(X.abs().amax())
        if big > MAX_MAGNITUDE:
            raise ValueError(
                f"GPPolicy.{where}: X has values of magnitude up to {big:.3g}; the GP accepts inputs up to "
                f"{MAX_MAGNITUDE:g} (it squares distances in float64): rescale the observations (e.g. with a "
                "FeatureScaling feature)."
            )
    big = float(Y.abs().amax()) if Y.numel() else 0.0
    if big > MAX_MAGNITUDE:
        raise ValueError(
            f"GPPolicy.{where}: Y has values of magnitude up to {big:.3g}; the GP accepts targets up to "
            f"{MAX_MAGNITUDE:g} (it squares the target scale for its variances, in float64): rescale the targets "
            "(divide them by a constant, and multiply the predictions back)."
        )


def _check_feature_output(policy, x: torch.Tensor, where: str) -> None:
    """Checks once that the feature module maps observations like ``x`` to ``[N, input_dim]``."""
    if policy.feature is None or policy._feature_checked:
        return
    if policy._obs_shape is None:
        allocate_observations(policy, tuple(x.shape[1:]), x.dtype)
        try:
            _check_feature_output(policy, x, where)
        except Exception:
            policy._obs_shape = None
            policy.train_inputs = torch.zeros((policy.capacity, 0), dtype=policy.train_inputs.dtype, device=policy.device)
            raise
        return
    with torch.no_grad():
        f = features_of(policy, x.to(policy.train_inputs.dtype))
    if f.ndim != 2 or f.shape[0] != x.shape[0] or f.shape[1] != policy.input_dim:
        raise ValueError(
            f"{where}: the feature module maps {x.shape[0]} observation(s) of shape {tuple(x.shape[1:])} to a "
            f"tensor of shape {tuple(f.shape)}, but the GP expects [{x.shape[0]}, input_dim={policy.input_dim}]. "
            "Set input_dim to the feature dimension."
        )
    policy._feature_checked = True


def write_data(policy, X, Y) -> None:
    """Replaces the policy's training set by ``(X, Y)`` (what :meth:`GPPolicy.set_data` does)."""
    X, Y = check_data(policy, X, Y, "set_data")
    n = X.shape[0]
    if n > policy.capacity:
        raise ValueError(
            f"GPPolicy.set_data: {n} points exceed capacity={policy.capacity}. Construct the policy with "
            f"GPPolicy(..., capacity={n}) or larger (buffers are fixed-size; the prediction cache costs "
            f"O(n^2) memory), or pass a subset of the data."
        )
    with torch.no_grad():
        if n > 0:
            policy.train_inputs[:n].copy_(X)
            policy.train_targets[:n].copy_(Y)
        policy.num_data.fill_(n)
        policy.data_version.add_(1)
    policy._data_version += 1


def append_data(policy, X, Y) -> None:
    """Appends ``(X, Y)`` to the policy's training set (what :meth:`GPPolicy.extend` does)."""
    X, Y = check_data(policy, X, Y, "extend")
    k, n = X.shape[0], policy.n_data
    if n + k > policy.capacity:
        raise ValueError(
            f"GPPolicy.extend: the policy holds {n} points and extend() adds {k}, which exceeds "
            f"capacity={policy.capacity}. Construct the policy with a larger capacity, e.g. "
            f"GPPolicy(..., capacity={max(2 * policy.capacity, n + k)}) (buffers are fixed-size; the prediction "
            "cache costs O(n^2) memory), or replace the data with set_data() on a subset."
        )
    if k == 0:
        return
    append_only = policy._cache.before_extend(policy)
    with torch.no_grad():
        policy.train_inputs[n : n + k].copy_(X)
        policy.train_targets[n : n + k].copy_(Y)
        policy.num_data.fill_(n + k)
        policy.data_version.add_(1)
    policy._data_version += 1
    policy._cache.after_extend(policy, append_only)
