"""Exact Gaussian-process novice policy as a TensorDict module.

:class:`GPPolicy` regresses (features of) observations onto an expert's continuous
command with one batch-independent multi-output exact GP, and writes the predictive
mean, the predictive std and the action into a tensordict. It knows nothing about the
environment: an uncertainty gate (DevDAgger queries the expert when
``scale > alpha * prior_std``) and the data collection loop live elsewhere.
"""
from __future__ import annotations

import math
import os
import pickle
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import gpytorch
import torch
from linear_operator.utils.errors import NanError, NotPSDError
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl_devdagger.modules._exact_predictor import ExactGPPredictor
from torchrl_devdagger.modules._sparse_predictor import INDUCING_JITTER, SparseGPPredictor, kmeanspp_indices
from torchrl_devdagger.modules.features import FeatureScaling
from torchrl_devdagger.modules.gp_model import (
    BatchIndependentExactGP,
    exact_marginal_log_likelihood,
    make_likelihood,
    sgpr_collapsed_bound,
)

__all__ = ["GPPolicy", "FitResult", "GPFitWarning"]

_FORMAT = "torchrl_devdagger.GPPolicy"
_FORMAT_VERSION = 1
_DATA_BUFFERS = ("train_inputs", "train_targets")  # [capacity, ...]: filled up to num_data
_ACTION_MAPPINGS = ("identity", "discrete")
_OBJECTIVES = ("fast", "gpytorch")
_SUBSET_SEED = 0x5EED_5B5E7  # base seed of the fit_subset draws (combined with num_fits and n)
_INDUCING_SEED = 0x1_2D0C_5EED  # base seed of the k-means++ choice of the inducing inputs (combined with num_fits and n)
# Largest magnitude of a target (or, without a feature module, of an input) the GP accepts: it squares
# them (variances, squared distances), and float64 overflows above ~1.3e154 squared.
_MAX_MAGNITUDE = 1e150
_TINY_TARGET_STD = 1e-150  # below it a target std counts as zero (its square, a variance, would underflow)


class GPFitWarning(UserWarning):
    """Warned by :meth:`GPPolicy.fit` when an optimizer attempt fails (the fit never raises for that)."""


@dataclass
class FitResult:
    """Outcome of :meth:`GPPolicy.fit`.

    Attributes:
        success (bool): whether new hyperparameters were accepted. On failure the previous
            hyperparameters and normalization statistics are in place.
        loss (float): final negative exact marginal log-likelihood per data point (summed over
            outputs, prior terms included; for a sparse GP, the negative SGPR bound); ``nan`` on failure.
        iterations (int): optimizer iterations of the accepted attempt (0 on failure).
        evaluations (int): objective evaluations over all attempts.
        seconds (float): wall-clock time of the whole call.
        message (str): what happened, including every failed attempt.
        optimizer (str or None): ``"lbfgs"`` or ``"adam"`` for the accepted attempt.
        jitter (float or None): Cholesky jitter level of the accepted attempt.
        n_data (int): number of training points.
        converged (bool): whether L-BFGS stopped on its tolerances before ``iterations``
            (False for Adam and on failure).
        subset_size (int or None): number of training points whose exact MLL the hyperparameters
            maximized (``loss`` is per point of that subset), None when all ``n_data`` were used
            (see ``GPPolicy(fit_subset=...)``).
    """

    success: bool
    loss: float
    iterations: int
    evaluations: int
    seconds: float
    message: str
    optimizer: str | None
    jitter: float | None
    n_data: int
    converged: bool = False
    subset_size: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The result as a plain dict."""
        return asdict(self)


class _AttemptFailed(RuntimeError):
    """An optimizer attempt failed in a way that a larger jitter would not fix."""


def _dtype_to_str(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _str_to_dtype(name: str) -> torch.dtype:
    dtype = getattr(torch, str(name).replace("torch.", ""), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"Unknown dtype {name!r} in a GPPolicy file/config.")
    return dtype


def _key_to_plain(key: NestedKey):
    key = unravel_key(key)
    return key if isinstance(key, str) else list(key)


def _plain_to_key(key) -> NestedKey:
    return key if isinstance(key, str) else tuple(key)


class GPPolicy(TensorDictModuleBase):
    """Exact-GP novice policy: observation (features) to the expert's command, with uncertainty.

    One GPyTorch :class:`~torchrl_devdagger.modules.gp_model.BatchIndependentExactGP` with
    ``batch_shape=[action_dim]`` (independent outputs, RBF-ARD kernels, constant or linear
    mean) is fitted by maximizing the exact marginal log-likelihood (:meth:`fit`).
    Predictions go through a plain-torch cached exact posterior
    (:class:`~torchrl_devdagger.modules.ExactGPPredictor`), rebuilt exactly once, on the next
    call, after any change of the data, the hyperparameters, the statistics or the feature module
    (detected from tensor versions/storages and GP hyperparameter values; ``cache_rebuilds``
    counts the rebuilds). When only :meth:`extend` happened since the last build, the rebuild is
    an exact ``O(n^2 k)`` block update of the Cholesky factor instead of an ``O(n^3)``
    factorization (``cache_appends`` counts those). A query then costs ``O(n d)`` for the mean
    and ``O(n^2)`` (one triangular solve) for the exact variance.

    A call reads ``in_keys`` and writes

    * ``loc_key`` (``"loc"``): the predictive mean, ``[*batch, action_dim]``;
    * ``scale_key`` (``"scale"``): the predictive std of the *targets*,
      ``sqrt(var_f + noise)``, in output units;
    * ``latent_scale_key`` (``"latent_scale"``): the std of the latent function,
      ``sqrt(var_f)``;
    * ``action_key`` (``"action"``): ``loc`` (``action_mapping="identity"``) or
      ``(loc > 0).long()`` (``"discrete"``; squeezed over the last dim when ``action_dim == 1``).

    Outputs have the float dtype of the observation (the default dtype for integer
    observations); the GP arithmetic is float64. Far from the data ``scale`` tends to
    :attr:`prior_std` ``= sqrt(outputscale + noise)``, the quantity an uncertainty gate
    multiplies; without data the module returns the prior (``loc = 0`` for the constant mean).

    The training set lives in fixed-capacity buffers (``train_inputs``
    ``[capacity, *obs_shape]`` in the observation dtype, ``train_targets``
    ``[capacity, action_dim]`` float64, ``num_data``) next to the standardization statistics
    (``input_mean``/``input_std`` of the features, ``target_mean``/``target_std``, fixed at fit
    time), so ``state_dict()`` carries the data and has a fixed structure.

    Args:
        input_dim (int): GP input dimension: the feature dimension (the observation's last
            dimension when ``feature`` is None).
        action_dim (int): number of outputs ``m``. Defaults to 1.

    Keyword Args:
        in_keys (sequence of NestedKey): the observation key(s). Several keys are
            concatenated along the last dimension. Defaults to ``("observation",)``.
        loc_key, scale_key, latent_scale_key, action_key (NestedKey): output keys.
        prior_std_key, latent_prior_std_key (NestedKey, optional): where ``prior_std`` and
            ``latent_prior_std`` are written (expanded to the batch, from the prediction cache, so
            an uncertainty gate downstream reads the threshold of the novice that acted: it
            follows every refit and travels with the data). ``None`` writes nothing. Defaults to
            ``"prior_std"`` and ``"latent_prior_std"``.
        action_mapping (str): ``"identity"`` (continuous, ``action = loc``) or ``"discrete"``.
        feature (nn.Module, optional): applied to the observations before the GP (e.g.
            :class:`FeatureScaling`, or a CNN for pixels); its output ``[N, input_dim]`` is
            the GP input. It is put in eval mode for predictions. Defaults to None (identity).
        mean (str): ``"constant"`` (default) or ``"linear"`` GP prior mean.
        capacity (int): maximum number of training points. Defaults to 5000.
        obs_shape (sequence of int, optional): observation shape (without batch dims). Known
            when ``feature`` is None (``(input_dim,)``); otherwise taken from the first data.
        obs_dtype (torch.dtype, optional): dtype of the stored observations. Defaults to the
            dtype of the first data (float32 when ``feature`` is None and nothing is given).
        device (torch.device, optional): device of all buffers and parameters.
        fit_iterations (int): maximum L-BFGS iterations of the first fit. Defaults to 100.
        warm_fit_iterations (int): maximum L-BFGS iterations of later (warm-started) fits; the
            optimization continues over successive refits. Defaults to 5.
        fit_tolerance_grad (float): L-BFGS gradient tolerance. Defaults to 1e-5.
        fit_tolerance_change (float): L-BFGS tolerance on loss/parameter changes. Defaults to 1e-7.
        adam_iterations (int): Adam steps of the fallback optimizer. Defaults to 150.
        adam_lr (float): Adam learning rate. Defaults to 0.05.
        noise_lower_bound (float): lower bound of the noise variance, standardized units.
            Defaults to 1e-4.
        initial_noise (float): noise variance before the first fit (standardized units, which
            are output units before the first fit). Defaults to 1e-2.
        initial_outputscale (float): outputscale before the first fit. Defaults to 1.0.
        initial_lengthscale (float or sequence of float, optional): lengthscales before the
            first fit (GP input units), one for all dims or one per dim. Defaults to the
            prior's median (or 1).
        input_normalization (str): ``"data"`` (default): GP inputs are the features standardized
            by their mean and std at fit time; ``"none"``: the features as they are (use with a
            fixed, meaningful feature scaling: with a handful of points data statistics are
            unstable, and a new point would move every lengthscale in feature units).
        target_scale (float, optional): ``None`` (default) standardizes the targets by their
            mean and std at fit time; a number fixes the target unit instead (targets are
            divided by it, mean 0), so the prior before and after the first fits is on the
            expert's own scale.
        mean_bias (bool): with ``mean="linear"``, whether the linear mean has a learned offset.
            ``False`` keeps it at 0 in output units (a mean function through the origin, as for
            an expert that is odd in its inputs; inputs and targets are then scaled but not
            centred). Defaults to ``True``.
        lengthscale_prior (str or None): ``"default"`` (log-normal, median ``sqrt(input_dim)``
            in standardized input units) or None. Defaults to ``"default"``.
        lengthscale_upper_bound (float, optional): upper bound of the lengthscales (standardized
            input units), None for none. Defaults to None.
        lengthscale_lower_bound (float): lower bound of the lengthscales (standardized input
            units). Defaults to 1e-3.
        jitter_levels (sequence of float): escalating Cholesky jitters (each used only if the
            plain factorization fails). Defaults to ``(1e-8, 1e-6, 1e-4)``.
        objective (str): ``"fast"`` (default): the exact MLL with an analytic gradient,
            numerically identical to GPyTorch's ``ExactMarginalLogLikelihood`` and ~2-3x faster;
            ``"gpytorch"``: GPyTorch's ``ExactMarginalLogLikelihood`` itself.
        check_finite (bool): raise a ``ValueError`` on non-finite inputs. Defaults to True.
        feature_batch_size (int): batch size used to encode the training set with ``feature``.
        num_threads (int, "auto" or None): torch intra-op threads for the GP computations (set
            temporarily with ``torch.set_num_threads`` and restored). ``"auto"`` (default): one thread
            for queries of at most 64 points and for fits/cache builds with at most 512 points (a fit
            counts the points of its ``fit_subset``; small kernels gain nothing from threads, and lose
            a lot when the cores are oversubscribed), torch's setting otherwise. An int applies to all
            GP computations; None never changes torch's setting.
        fit_subset (int, optional): subset-of-data hyperparameter estimation. When set and
            ``n_data > fit_subset``, :meth:`fit` (L-BFGS/Adam; also the GP-only fits inside a
            deep-kernel fit) maximizes the exact MLL of ``fit_subset`` training points drawn at
            random without replacement, instead of all ``n_data``: an ``O(fit_subset^3)`` instead of
            ``O(n^3)`` objective. The standardization statistics, the posterior and every prediction
            still use all ``n_data`` points (exact). The draw is deterministic: a
            ``torch.Generator`` seeded from a fixed seed, ``num_fits`` and ``n_data`` (both in the
            ``state_dict``), so runs are reproducible and a resumed run draws the subsets the original
            would have; successive warm refits see different subsets. The subset's optimum is biased
            (fewer neighbours per point favour smoother functions: longer lengthscales or more noise,
            and the hyperprior weighs ``n / fit_subset`` times more per point); with a few hundred
            points it is typically close to the full-data optimum. None (default): all points.
            Exact GP only: a sparse fit (``max_exact_points``) uses every point.
        max_exact_points (int, optional): the largest ``n_data`` handled by the exact GP. With more
            points (``n_data > max_exact_points``, see :attr:`sparse`) the GP is the sparse SGPR
            approximation of Titsias (2009) (GPyTorch's :class:`~gpytorch.kernels.InducingPointKernel`
            model) on ``inducing_points`` inducing inputs ``Z``: :meth:`fit` maximizes the collapsed
            evidence lower bound (:func:`~torchrl_devdagger.modules.gp_model.sgpr_collapsed_bound`,
            ``O(n M^2)`` per evaluation, all points, jointly over the same hyperparameters and ``Z``;
            ``objective`` is ignored), and predictions come from the plain-torch SGPR posterior
            (:class:`~torchrl_devdagger.modules._sparse_predictor.SparseGPPredictor`: ``O(n M^2)`` cache
            build, ``O(M^2)`` per predictive variance, whatever ``n``). Keys and std semantics are
            unchanged (``scale = sqrt(var_f + noise)``, ``latent_scale = sqrt(var_f)``, ``prior_std =
            sqrt(outputscale + noise)`` of the fitted hyperparameters). ``Z`` is chosen by deterministic
            k-means++ seeding among the (standardized) training features (seeded from ``num_fits`` and
            ``n``) at the first sparse fit or cache build, then warm-started by later fits (chosen afresh
            after a deep-kernel fit, whose features moved); it is stored in feature units in the buffer
            ``inducing_inputs`` ``[inducing_points, input_dim]`` (``num_inducing`` > 0 once chosen), so
            ``state_dict()``/:meth:`save` carry it (:meth:`set_data` keeps it: ``policy.num_inducing.zero_()``
            makes the next fit or cache build choose afresh). :meth:`extend` above the switch updates the sparse
            cache in ``O(k M^2 + M^3)``; crossing the switch rebuilds it. None (default): always exact
            (and no inducing buffers: the ``state_dict`` is unchanged). At and below the switch the
            behaviour is that of ``None``, bit for bit.
        inducing_points (int): ``M``, the number of inducing inputs of the sparse GP; at most
            ``max_exact_points``. Defaults to 512.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.modules import GPPolicy
        >>> policy = GPPolicy(input_dim=2, action_dim=1)
        >>> X = torch.rand(50, 2)
        >>> policy.set_data(X, torch.sin(3 * X[:, :1]))
        >>> result = policy.fit()
        >>> td = policy(TensorDict(observation=torch.rand(8, 2), batch_size=[8]))
        >>> td["loc"].shape, td["scale"].shape, td["action"].shape
        (torch.Size([8, 1]), torch.Size([8, 1]), torch.Size([8, 1]))
        >>> query_expert = td["scale"] > 0.5 * policy.prior_std   # DevDAgger's gate, alpha = 0.5
    """

    def __init__(
        self,
        input_dim: int,
        action_dim: int = 1,
        *,
        in_keys: Sequence[NestedKey] = ("observation",),
        loc_key: NestedKey = "loc",
        scale_key: NestedKey = "scale",
        latent_scale_key: NestedKey = "latent_scale",
        action_key: NestedKey = "action",
        prior_std_key: NestedKey | None = "prior_std",
        latent_prior_std_key: NestedKey | None = "latent_prior_std",
        action_mapping: str = "identity",
        feature: nn.Module | None = None,
        mean: str = "constant",
        capacity: int = 5000,
        obs_shape: Sequence[int] | None = None,
        obs_dtype: torch.dtype | str | None = None,
        device: torch.device | str | None = None,
        fit_iterations: int = 100,
        warm_fit_iterations: int = 5,
        fit_tolerance_grad: float = 1e-5,
        fit_tolerance_change: float = 1e-7,
        adam_iterations: int = 150,
        adam_lr: float = 0.05,
        noise_lower_bound: float = 1e-4,
        initial_noise: float = 1e-2,
        initial_outputscale: float = 1.0,
        initial_lengthscale: float | Sequence[float] | None = None,
        input_normalization: str = "data",
        target_scale: float | None = None,
        mean_bias: bool = True,
        lengthscale_prior: str | None = "default",
        lengthscale_lower_bound: float = 1e-3,
        lengthscale_upper_bound: float | None = None,
        jitter_levels: Sequence[float] = (1e-8, 1e-6, 1e-4),
        objective: str = "fast",
        check_finite: bool = True,
        feature_batch_size: int = 1024,
        num_threads: int | str | None = "auto",
        fit_subset: int | None = None,
        max_exact_points: int | None = None,
        inducing_points: int = 512,
    ) -> None:
        super().__init__()
        # ---------------------------------------------------------------- argument checks
        if not isinstance(input_dim, int) or input_dim < 1:
            raise ValueError(f"GPPolicy(input_dim={input_dim!r}): input_dim must be a positive int (the GP input/feature dimension).")
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"GPPolicy(action_dim={action_dim!r}): action_dim must be a positive int (the number of outputs).")
        if action_mapping not in _ACTION_MAPPINGS:
            raise ValueError(f"GPPolicy(action_mapping={action_mapping!r}): expected one of {_ACTION_MAPPINGS}.")
        if mean not in ("constant", "linear"):
            raise ValueError(f"GPPolicy(mean={mean!r}): expected 'constant' or 'linear'.")
        if objective not in _OBJECTIVES:
            raise ValueError(f"GPPolicy(objective={objective!r}): expected one of {_OBJECTIVES}.")
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"GPPolicy(capacity={capacity!r}): capacity must be a positive int (maximum number of training points).")
        if not (num_threads is None or num_threads == "auto" or (isinstance(num_threads, int) and num_threads >= 1)):
            raise ValueError(f"GPPolicy(num_threads={num_threads!r}): expected 'auto', None or a positive int.")
        if fit_subset is not None and (isinstance(fit_subset, bool) or not isinstance(fit_subset, int) or fit_subset < 2):
            raise ValueError(
                f"GPPolicy(fit_subset={fit_subset!r}): expected None (fit on all points) or an int >= 2 (the number "
                "of training points whose exact MLL the hyperparameter fits maximize)."
            )
        if max_exact_points is not None and (
            isinstance(max_exact_points, bool) or not isinstance(max_exact_points, int) or max_exact_points < 1
        ):
            raise ValueError(
                f"GPPolicy(max_exact_points={max_exact_points!r}): expected None (always exact) or a positive int "
                "(the largest number of training points handled by the exact GP; above it, a sparse SGPR GP)."
            )
        if isinstance(inducing_points, bool) or not isinstance(inducing_points, int) or inducing_points < 1:
            raise ValueError(
                f"GPPolicy(inducing_points={inducing_points!r}): expected a positive int (the number of inducing "
                "inputs of the sparse GP used above max_exact_points)."
            )
        if max_exact_points is not None and inducing_points > max_exact_points:
            raise ValueError(
                f"GPPolicy(inducing_points={inducing_points}, max_exact_points={max_exact_points}): inducing_points "
                "must not exceed max_exact_points (the sparse GP is used only for more points than max_exact_points, "
                "and its inducing inputs are chosen among the training inputs)."
            )
        if input_normalization not in ("data", "none"):
            raise ValueError(f"GPPolicy(input_normalization={input_normalization!r}): expected 'data' or 'none'.")
        if target_scale is not None and not (math.isfinite(float(target_scale)) and float(target_scale) > 0):
            raise ValueError(f"GPPolicy(target_scale={target_scale!r}): expected None or a finite number > 0.")
        if lengthscale_prior not in ("default", None):
            raise ValueError(f"GPPolicy(lengthscale_prior={lengthscale_prior!r}): expected 'default' or None.")
        if feature is not None and not isinstance(feature, nn.Module):
            raise TypeError(f"GPPolicy(feature=...) must be an nn.Module or None, got {type(feature).__name__}.")
        if isinstance(feature, FeatureScaling) and feature.out_features != input_dim:
            raise ValueError(
                f"GPPolicy(input_dim={input_dim}) but the FeatureScaling feature outputs {feature.out_features} "
                f"features (indices={feature.indices.tolist()}): set input_dim={feature.out_features}."
            )
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        if len(in_keys) == 0:
            raise ValueError("GPPolicy(in_keys=[]): give at least one observation key.")
        if feature is None:
            if obs_shape is not None and tuple(obs_shape) != (input_dim,):
                raise ValueError(
                    f"GPPolicy(obs_shape={tuple(obs_shape)}) without a feature module needs obs_shape == (input_dim,) "
                    f"== ({input_dim},): the observations are the GP inputs."
                )
            obs_shape = (input_dim,)
        self.input_dim = input_dim
        self.action_dim = action_dim
        self.action_mapping = action_mapping
        self.mean = mean
        self.capacity = capacity
        self.fit_iterations = int(fit_iterations)
        self.warm_fit_iterations = int(warm_fit_iterations)
        self.fit_tolerance_grad = float(fit_tolerance_grad)
        self.fit_tolerance_change = float(fit_tolerance_change)
        self.adam_iterations = int(adam_iterations)
        self.adam_lr = float(adam_lr)
        self.jitter_levels = tuple(float(j) for j in jitter_levels)
        if not self.jitter_levels:
            raise ValueError("GPPolicy(jitter_levels=()): give at least one jitter level, e.g. (1e-8, 1e-6, 1e-4).")
        self.objective = objective
        self.check_finite = bool(check_finite)
        self.feature_batch_size = int(feature_batch_size)
        self.num_threads = num_threads
        self.fit_subset = None if fit_subset is None else int(fit_subset)
        self.max_exact_points = None if max_exact_points is None else int(max_exact_points)
        self.inducing_points = int(inducing_points)

        self.in_keys = in_keys
        self.loc_key = unravel_key(loc_key)
        self.scale_key = unravel_key(scale_key)
        self.latent_scale_key = unravel_key(latent_scale_key)
        self.action_key = unravel_key(action_key)
        self.prior_std_key = None if prior_std_key is None else unravel_key(prior_std_key)
        self.latent_prior_std_key = None if latent_prior_std_key is None else unravel_key(latent_prior_std_key)
        self.out_keys = [self.loc_key, self.scale_key, self.latent_scale_key, self.action_key] + [
            k for k in (self.prior_std_key, self.latent_prior_std_key) if k is not None
        ]
        self._in_key_names = ", ".join(repr(k) for k in self.in_keys)

        self._config = {
            "input_dim": input_dim,
            "action_dim": action_dim,
            "in_keys": [_key_to_plain(k) for k in self.in_keys],
            "loc_key": _key_to_plain(loc_key),
            "scale_key": _key_to_plain(scale_key),
            "latent_scale_key": _key_to_plain(latent_scale_key),
            "action_key": _key_to_plain(action_key),
            "prior_std_key": None if prior_std_key is None else _key_to_plain(prior_std_key),
            "latent_prior_std_key": None if latent_prior_std_key is None else _key_to_plain(latent_prior_std_key),
            "action_mapping": action_mapping,
            "mean": mean,
            "capacity": capacity,
            "fit_iterations": self.fit_iterations,
            "warm_fit_iterations": self.warm_fit_iterations,
            "fit_tolerance_grad": self.fit_tolerance_grad,
            "fit_tolerance_change": self.fit_tolerance_change,
            "adam_iterations": self.adam_iterations,
            "adam_lr": self.adam_lr,
            "noise_lower_bound": float(noise_lower_bound),
            "initial_noise": float(initial_noise),
            "initial_outputscale": float(initial_outputscale),
            "initial_lengthscale": (
                None if initial_lengthscale is None
                else [float(v) for v in (initial_lengthscale if isinstance(initial_lengthscale, (list, tuple)) else [initial_lengthscale])]
            ),
            "input_normalization": input_normalization,
            "target_scale": None if target_scale is None else float(target_scale),
            "mean_bias": bool(mean_bias),
            "lengthscale_prior": lengthscale_prior,
            "lengthscale_lower_bound": float(lengthscale_lower_bound),
            "lengthscale_upper_bound": None if lengthscale_upper_bound is None else float(lengthscale_upper_bound),
            "jitter_levels": list(self.jitter_levels),
            "objective": objective,
            "check_finite": self.check_finite,
            "feature_batch_size": self.feature_batch_size,
            "num_threads": num_threads,
            "fit_subset": self.fit_subset,
            "max_exact_points": self.max_exact_points,
            "inducing_points": self.inducing_points,
        }

        # ---------------------------------------------------------------- submodules
        self.feature = feature
        self._feature_in_float64 = feature is None or isinstance(feature, FeatureScaling)
        likelihood = make_likelihood(action_dim, noise_lower_bound=noise_lower_bound, initial_noise=initial_noise)
        self.gp = BatchIndependentExactGP(
            input_dim,
            action_dim,
            likelihood,
            mean=mean,
            lengthscale_prior=lengthscale_prior,
            lengthscale_lower_bound=lengthscale_lower_bound,
            lengthscale_upper_bound=lengthscale_upper_bound,
            initial_outputscale=initial_outputscale,
        ).to(torch.float64)
        if initial_lengthscale is not None:
            values = torch.as_tensor(initial_lengthscale, dtype=torch.float64).reshape(-1)
            if values.numel() not in (1, input_dim) or not (values > 0).all():
                raise ValueError(
                    f"GPPolicy(initial_lengthscale={initial_lengthscale!r}): pass one positive float or {input_dim} of them."
                )
            kernel = self.gp.covar_module.base_kernel
            upper = math.inf if lengthscale_upper_bound is None else float(lengthscale_upper_bound)
            if not bool(((values >= float(lengthscale_lower_bound)) & (values <= upper)).all()):
                raise ValueError(
                    f"GPPolicy(initial_lengthscale={initial_lengthscale!r}): the initial lengthscales must lie "
                    f"between lengthscale_lower_bound={lengthscale_lower_bound!r} and lengthscale_upper_bound="
                    f"{lengthscale_upper_bound!r} (novice.lengthscale_bounds): move them inside, or widen the bounds."
                )
            kernel.lengthscale = values.expand(input_dim).expand_as(kernel.lengthscale).clone()
        self.gp.eval()
        self.input_normalization = input_normalization
        self.target_scale = None if target_scale is None else float(target_scale)
        self.mean_bias = bool(mean_bias)
        if mean == "linear" and not self.mean_bias:
            # A frozen offset: fit() optimizes only parameters that require grad, and the
            # standardization rescaling keeps its output-unit value (0) when statistics move.
            self.gp.mean_module.bias.requires_grad_(False)

        # ---------------------------------------------------------------- buffers
        f64 = torch.float64
        if isinstance(obs_dtype, str):
            obs_dtype = _str_to_dtype(obs_dtype)
        self._obs_dtype_arg = obs_dtype
        if obs_shape is not None:
            obs_shape = tuple(int(s) for s in obs_shape)
            self.register_buffer("train_inputs", _zeros((capacity, *obs_shape), obs_dtype or torch.get_default_dtype(), "capacity"))
        else:  # allocated on the first data (or load_state_dict)
            self.register_buffer("train_inputs", torch.zeros((capacity, 0), dtype=obs_dtype or torch.get_default_dtype()))
        self._obs_shape = obs_shape
        self.register_buffer("train_targets", _zeros((capacity, action_dim), f64, "capacity"))
        self.register_buffer("num_data", torch.zeros((), dtype=torch.long))
        self.register_buffer("input_mean", torch.zeros(input_dim, dtype=f64))
        self.register_buffer("input_std", torch.ones(input_dim, dtype=f64))
        self.register_buffer("target_mean", torch.zeros(action_dim, dtype=f64))
        self.register_buffer(
            "target_std", torch.full((action_dim,), 1.0 if target_scale is None else float(target_scale), dtype=f64)
        )
        self.register_buffer("num_fits", torch.zeros((), dtype=torch.long))
        # bumped by every change of the data or the fit: a copy that receives the buffers by a
        # weight sync (whose in-place writes bump no tensor version) compares it by value
        self.register_buffer("data_version", torch.zeros((), dtype=torch.long))
        if self.max_exact_points is not None:
            # sparse mode (n_data > max_exact_points): the inducing inputs in feature units (before
            # standardization, so refits with new statistics keep them), valid when num_inducing > 0
            self.register_buffer("inducing_inputs", _zeros((self.inducing_points, input_dim), f64, "inducing_points"))
            self.register_buffer("num_inducing", torch.zeros((), dtype=torch.long))

        # ---------------------------------------------------------------- caches
        self._data_version = 0
        self._predictor: ExactGPPredictor | SparseGPPredictor | None = None
        self._cache_key: tuple | None = None
        self._cache_values: list[torch.Tensor] = []
        self._watched = False
        self._feature_modules: list[nn.Module] = []
        self._gp_slots: list[tuple[nn.Module, str]] = []
        self.cache_rebuilds = 0  # number of times the prediction cache was built (for tests/diagnostics)
        self.cache_appends = 0  # how many of those were O(n^2) appends after extend()
        self._feature_checked = False
        self._append_key: tuple | None = None
        self._sparse_inducing: nn.Parameter | None = None  # the inducing inputs being optimized by a sparse fit
        self.last_fit: FitResult | None = None
        if device is not None:
            self.to(device)

    # ================================================================== properties
    @property
    def likelihood(self) -> gpytorch.likelihoods.GaussianLikelihood:
        """The GPyTorch Gaussian likelihood (``batch_shape=[action_dim]``, standardized units)."""
        return self.gp.likelihood

    @property
    def n_data(self) -> int:
        """Number of stored training points."""
        return int(self.num_data)

    @property
    def sparse(self) -> bool:
        """Whether the GP is the sparse SGPR approximation: ``max_exact_points`` is set and ``n_data > max_exact_points``."""
        return self.max_exact_points is not None and int(self.num_data) > self.max_exact_points

    @property
    def obs_shape(self) -> tuple[int, ...] | None:
        """Shape of one observation (None until known)."""
        return self._obs_shape

    @property
    def device(self) -> torch.device:
        return self.train_targets.device

    @property
    def outputscale(self) -> torch.Tensor:
        """Signal variance per output, output units, ``[action_dim]`` float64."""
        with torch.no_grad():
            return self.gp.covar_module.outputscale.detach().reshape(self.action_dim) * self.target_std.square()

    @property
    def noise(self) -> torch.Tensor:
        """Likelihood noise variance per output, output units, ``[action_dim]`` float64."""
        with torch.no_grad():
            return self.gp.likelihood.noise.detach().reshape(self.action_dim) * self.target_std.square()

    @property
    def prior_std(self) -> torch.Tensor:
        """``sqrt(outputscale + noise)`` per output, output units, ``[action_dim]`` float64.

        The limit of ``scale`` far from the data, and what DevDAgger's query threshold multiplies.
        Always reflects the current hyperparameters (cheap when the prediction cache is valid).
        """
        predictor = self._predictor
        if predictor is not None and self._cache_is_valid():
            return predictor.prior_std.clone()
        return (self.outputscale + self.noise).sqrt()

    @property
    def latent_prior_std(self) -> torch.Tensor:
        """``sqrt(outputscale)`` per output, output units, ``[action_dim]``: the limit of ``latent_scale`` far from data."""
        predictor = self._predictor
        if predictor is not None and self._cache_is_valid():
            return predictor.latent_prior_std.clone()
        return self.outputscale.sqrt()

    @property
    def lengthscale(self) -> torch.Tensor:
        """Lengthscales in feature units (before standardization), ``[action_dim, input_dim]`` float64."""
        with torch.no_grad():
            ls = self.gp.covar_module.base_kernel.lengthscale.detach().reshape(self.action_dim, self.input_dim)
            return ls * self.input_std.unsqueeze(0)

    # ================================================================== data
    def _as_data(self, X, Y, where: str) -> tuple[torch.Tensor, torch.Tensor]:
        X = torch.as_tensor(X)
        Y = torch.as_tensor(Y)
        m = self.action_dim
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
        if self._obs_shape is not None and obs_shape != self._obs_shape:
            if self.feature is None:
                raise ValueError(
                    f"GPPolicy.{where}: X has shape {tuple(X.shape)}, i.e. observations of shape {obs_shape}, but this "
                    f"policy has input_dim={self.input_dim} and no feature module, so it expects X of shape "
                    f"[n, {self.input_dim}]. Pass feature=... or the right input_dim."
                )
            raise ValueError(
                f"GPPolicy.{where}: X has observations of shape {obs_shape}, but the policy stores observations of "
                f"shape {self._obs_shape}. All data must share one observation shape."
            )
        if self.check_finite:
            if X.is_floating_point() and not torch.isfinite(X).all():
                raise ValueError(f"GPPolicy.{where}: X contains non-finite values (nan/inf); remove those points.")
            if not torch.isfinite(Y).all():
                raise ValueError(f"GPPolicy.{where}: Y contains non-finite values (nan/inf); remove those points.")
        if n > 0:
            self._check_magnitudes(X, Y.to(torch.float64), where)
            self._check_feature_output(X[:1].to(self.device), f"GPPolicy.{where}(X)")
        return X, Y.to(torch.float64)

    def _check_magnitudes(self, X: torch.Tensor, Y: torch.Tensor, where: str) -> None:
        """Refuses data the GP arithmetic cannot hold: values that overflow the stored observation dtype,
        and targets (inputs, without a feature module) whose squares overflow float64."""
        stored = self._obs_dtype_arg or (self.train_inputs.dtype if self._obs_shape is not None else X.dtype)
        if X.numel() and X.is_floating_point() and stored.is_floating_point and X.dtype != stored:
            big = float(X.abs().amax())
            if big > torch.finfo(stored).max:
                raise ValueError(
                    f"GPPolicy.{where}: X has values of magnitude up to {big:.3g}, which overflow the stored observation "
                    f"dtype {stored} (largest finite value {torch.finfo(stored).max:.3g}): rescale the observations, or "
                    "construct the policy with obs_dtype=torch.float64."
                )
        if self.feature is None and X.numel() and X.is_floating_point():
            big = float(X.abs().amax())
            if big > _MAX_MAGNITUDE:
                raise ValueError(
                    f"GPPolicy.{where}: X has values of magnitude up to {big:.3g}; the GP accepts inputs up to "
                    f"{_MAX_MAGNITUDE:g} (it squares distances in float64): rescale the observations (e.g. with a "
                    "FeatureScaling feature)."
                )
        big = float(Y.abs().amax()) if Y.numel() else 0.0
        if big > _MAX_MAGNITUDE:
            raise ValueError(
                f"GPPolicy.{where}: Y has values of magnitude up to {big:.3g}; the GP accepts targets up to "
                f"{_MAX_MAGNITUDE:g} (it squares the target scale for its variances, in float64): rescale the targets "
                "(divide them by a constant, and multiply the predictions back)."
            )

    def _check_feature_output(self, x: torch.Tensor, where: str) -> None:
        if self.feature is None or self._feature_checked:
            return
        if self._obs_shape is None:
            self._allocate_obs(tuple(x.shape[1:]), x.dtype)
            try:
                self._check_feature_output(x, where)
            except Exception:
                self._obs_shape = None
                self.train_inputs = torch.zeros((self.capacity, 0), dtype=self.train_inputs.dtype, device=self.device)
                raise
            return
        with torch.no_grad():
            f = self._features(x.to(self.train_inputs.dtype))
        if f.ndim != 2 or f.shape[0] != x.shape[0] or f.shape[1] != self.input_dim:
            raise ValueError(
                f"{where}: the feature module maps {x.shape[0]} observation(s) of shape {tuple(x.shape[1:])} to a "
                f"tensor of shape {tuple(f.shape)}, but the GP expects [{x.shape[0]}, input_dim={self.input_dim}]. "
                "Set input_dim to the feature dimension."
            )
        self._feature_checked = True  # checked once; predictions and cache builds check again cheaply

    def _allocate_obs(self, obs_shape: tuple[int, ...], dtype: torch.dtype) -> None:
        dtype = self._obs_dtype_arg or dtype
        if not (dtype.is_floating_point or dtype in (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)):
            raise ValueError(f"GPPolicy: unsupported observation dtype {dtype}.")
        self.train_inputs = _zeros((self.capacity, *obs_shape), dtype, "capacity", self.device)
        self._obs_shape = tuple(obs_shape)
        self._watched = False

    def set_data(self, X, Y) -> None:
        """Replaces the training set by ``X`` ``[n, *obs_shape]`` (raw observations) and ``Y`` ``[n, action_dim]``.

        ``n`` may be 0 (clears the data). The hyperparameters and standardization statistics
        are kept until the next :meth:`fit`.

        Raises:
            ValueError: on shape disagreement, non-finite values, values the GP cannot hold (targets, and
                inputs without a feature module, above ``1e150`` in magnitude; inputs beyond the range of the
                stored observation dtype) or ``n > capacity``.
        """
        X, Y = self._as_data(X, Y, "set_data")
        n = X.shape[0]
        if n > self.capacity:
            raise ValueError(
                f"GPPolicy.set_data: {n} points exceed capacity={self.capacity}. Construct the policy with "
                f"GPPolicy(..., capacity={n}) or larger (buffers are fixed-size; the prediction cache costs "
                f"O(n^2) memory), or pass a subset of the data."
            )
        with torch.no_grad():
            if n > 0:
                self.train_inputs[:n].copy_(X)
                self.train_targets[:n].copy_(Y)
            self.num_data.fill_(n)
            self.data_version.add_(1)
        self._data_version += 1

    def extend(self, X, Y) -> None:
        """Appends ``X`` ``[k, *obs_shape]`` and ``Y`` ``[k, action_dim]`` (or ``[k]`` when ``action_dim == 1``).

        Raises:
            ValueError: on shape disagreement, non-finite values, values the GP cannot hold (see
                :meth:`set_data`) or when the capacity would be exceeded.
        """
        X, Y = self._as_data(X, Y, "extend")
        k = X.shape[0]
        n = self.n_data
        if n + k > self.capacity:
            raise ValueError(
                f"GPPolicy.extend: the policy holds {n} points and extend() adds {k}, which exceeds "
                f"capacity={self.capacity}. Construct the policy with a larger capacity, e.g. "
                f"GPPolicy(..., capacity={max(2 * self.capacity, n + k)}) (buffers are fixed-size; the prediction "
                "cache costs O(n^2) memory), or replace the data with set_data() on a subset."
            )
        if k == 0:
            return
        # if nothing but appends happened since the cache was built, the next call extends the
        # cached Cholesky factor in O(n^2 k) instead of refactorizing in O(n^3)
        append_only = self._predictor is not None and self._predictor.A is not None and self._gp_values_unchanged()
        if append_only:
            key = self._state_key()
            append_only = key == self._cache_key or key == self._append_key
        with torch.no_grad():
            self.train_inputs[n : n + k].copy_(X)
            self.train_targets[n : n + k].copy_(Y)
            self.num_data.fill_(n + k)
            self.data_version.add_(1)
        self._data_version += 1
        self._append_key = self._state_key() if append_only else None

    def get_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Views of the stored ``(X, Y)``: ``[n, *obs_shape]`` and ``[n, action_dim]``."""
        n = self.n_data
        return self.train_inputs[:n], self.train_targets[:n]

    # ================================================================== features
    def _features(self, x: torch.Tensor) -> torch.Tensor:
        """GP inputs (before standardization) of observations ``x`` ``[N, *obs_shape]``: ``[N, input_dim]`` float64."""
        feat = self.feature
        if self._feature_in_float64:
            x = x.to(torch.float64)
            return x if feat is None else feat(x)
        was_training = feat.training
        if was_training:
            feat.eval()
        try:
            f = feat(x)
        finally:
            if was_training:
                feat.train()
        return f.to(torch.float64)

    def _train_features(self, start: int = 0) -> torch.Tensor:
        n = self.n_data
        X = self.train_inputs[start:n]
        n = X.shape[0]
        if self.feature is None:
            return X.to(torch.float64)
        bs = max(1, self.feature_batch_size)
        with torch.no_grad():
            F = torch.cat([self._features(X[i : i + bs]) for i in range(0, n, bs)], 0) if n else torch.zeros(0, self.input_dim, dtype=torch.float64, device=self.device)
        if F.ndim != 2 or F.shape[1] != self.input_dim:
            raise ValueError(
                f"GPPolicy: the feature module outputs features of shape {tuple(F.shape)} for the training set, "
                f"expected [{n}, input_dim={self.input_dim}]. Set input_dim to the feature dimension."
            )
        return F

    def transform_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """Standardized GP inputs ``(feature(x) - input_mean) / input_std`` of observations ``[N, *obs_shape]``.

        These are the inputs of :attr:`gp` (useful to query the GPyTorch model directly).
        """
        with torch.no_grad():
            return (self._features(x) - self.input_mean) / self.input_std

    # ================================================================== cache
    def _watch(self) -> None:
        """Collects what the cache depends on (modules, not tensors: tensors may be swapped in by weight syncs)."""
        self._feature_modules = list(self.feature.modules()) if self.feature is not None else []
        self._gp_slots = [
            (mod, name)
            for mod in self.gp.modules()
            for name, p in mod._parameters.items()
            if p is not None
        ]
        self._watched = True

    def _state_key(self) -> tuple:
        """Versions and storages of the data/statistics buffers and of the feature module's tensors."""
        key = [self._data_version, int(self.data_version)]
        for t in self._buffers.values():
            key.append(t._version)
            key.append(t.data_ptr())
        for mod in self._feature_modules:
            for t in mod._parameters.values():
                if t is not None:
                    key.append(t._version)
                    key.append(t.data_ptr())
            for t in mod._buffers.values():
                if t is not None:
                    key.append(t._version)
                    key.append(t.data_ptr())
        return tuple(key)

    def _cache_is_valid(self) -> bool:
        return self._state_key() == self._cache_key and self._gp_values_unchanged()

    def _gp_values_unchanged(self) -> bool:
        # GP hyperparameters are compared by value: GPyTorch's setters (e.g. ``kernel.lengthscale = 2``)
        # write through ``.data`` and bump no version counter.
        for (mod, name), cached in zip(self._gp_slots, self._cache_values):
            if not torch.equal(mod._parameters[name], cached):
                return False
        return True

    def invalidate_cache(self) -> None:
        """Forces a rebuild of the prediction cache on the next call.

        Changes are detected automatically (tensor versions, storage pointers and GP
        hyperparameter values); call this only after modifying a large feature-module
        parameter through ``.data`` (which bypasses version counters).
        """
        self._cache_key = None
        self._predictor = None
        self._watched = False

    def _init_inducing(self, F: torch.Tensor) -> None:
        """Chooses ``inducing_points`` of the training features ``F`` ``[n, d]`` (feature units) as inducing inputs.

        k-means++ seeding on the standardized features, deterministic: a ``torch.Generator`` seeded from a
        fixed seed, ``num_fits`` and ``n`` (so a resumed run chooses what the original would have).
        """
        n = F.shape[0]
        Z = (F - self.input_mean) / self.input_std
        seed = _INDUCING_SEED + 1_000_003 * int(self.num_fits) + n
        idx = kmeanspp_indices(Z, self.inducing_points, seed).to(F.device)
        with torch.no_grad():
            self.inducing_inputs.copy_(F[idx])
            self.num_inducing.fill_(self.inducing_points)

    def _get_predictor(self) -> ExactGPPredictor | SparseGPPredictor:
        if self._predictor is not None and self._cache_is_valid():
            return self._predictor
        return self._rebuild_cache()

    def _threads_for(self, size: int, small: int) -> int | None:
        threads = self.num_threads
        if threads == "auto":
            return 1 if size <= small else None
        return threads

    def _rebuild_cache(self, features: torch.Tensor | None = None) -> ExactGPPredictor | SparseGPPredictor:
        return _call_with_threads(self._threads_for(int(self.num_data), 512), self._rebuild_cache_impl, features)

    def _rebuild_cache_impl(self, features: torch.Tensor | None = None) -> ExactGPPredictor | SparseGPPredictor:
        """Builds the prediction cache; ``features`` (``[n_data, input_dim]``, the current eval-mode
        features of the training set, e.g. just computed by a deep-kernel fit) skips their recomputation."""
        if not self._watched:
            self._watch()
        predictor = self._predictor
        if (
            features is None
            and predictor is not None
            and self._append_key is not None
            and self._state_key() == self._append_key
            and self._gp_values_unchanged()
            and isinstance(predictor, SparseGPPredictor) == self.sparse  # never across max_exact_points
        ):
            n0, n1 = predictor.n, int(self.num_data)
            with torch.no_grad():
                if n1 > n0 and predictor.append(self._train_features(n0), self.train_targets[n0:n1]):
                    self._append_key = None
                    self._cache_key = self._state_key()
                    self.cache_rebuilds += 1
                    self.cache_appends += 1
                    return predictor
        self._append_key = None
        with torch.no_grad():
            # a load_state_dict/weight-sync may have changed num_data
            n_data = int(self.num_data)
            F = self._train_features() if features is None else features.detach().to(torch.float64)
            hp = {k: v.detach() for k, v in self.gp.hyperparameters().items()}
            jitter = self.jitter_levels[0]
            last_error = None
            sparse = self.sparse
            if sparse and int(self.num_inducing) == 0:  # past the switch without a sparse fit yet
                self._init_inducing(F)
            for jitter in self.jitter_levels:
                try:
                    # the sparse predictor takes the inducing inputs after the data
                    predictor_cls, extra = (SparseGPPredictor, (self.inducing_inputs,)) if sparse else (ExactGPPredictor, ())
                    predictor = predictor_cls(
                        F,
                        self.train_targets[:n_data],
                        *extra,
                        input_mean=self.input_mean,
                        input_std=self.input_std,
                        target_mean=self.target_mean,
                        target_std=self.target_std,
                        jitter=jitter,
                        **hp,
                    )
                    break
                except NanError as err:  # no jitter helps: the data or hyperparameters are out of range
                    raise ValueError(
                        f"GPPolicy: the kernel matrix of the {n_data} training points contains NaN ({err}): the training "
                        "inputs or the hyperparameters are out of the range float64 can handle. Rescale the "
                        "observations and targets, then set_data() and fit() again."
                    ) from err
                except NotPSDError as err:  # pragma: no cover - needs pathological hyperparameters
                    last_error = err
            else:  # pragma: no cover
                raise RuntimeError(
                    f"GPPolicy: the kernel matrix of the {n_data} training points"
                    + (f" ({self.inducing_points} inducing inputs, sparse GP)" if sparse else "")
                    + " is not positive definite even "
                    f"with jitter {self.jitter_levels[-1]:g} ({last_error}). Increase noise_lower_bound or remove "
                    "duplicated points."
                )
        self._predictor = predictor
        self._cache_key = self._state_key()
        self._cache_values = [mod._parameters[name].detach().clone() for mod, name in self._gp_slots]
        self.cache_rebuilds += 1
        return predictor

    # ================================================================== prediction
    def _check_finite(self, x: torch.Tensor, name: str) -> None:
        # one reduction instead of isfinite().all(): a non-finite entry makes the float64 sum non-finite
        # (an overflowing sum of finite values falls through to the exact check)
        if not math.isfinite(x.sum().item()) and not bool(torch.isfinite(x).all()):
            raise ValueError(
                f"GPPolicy: the input {name} contains non-finite values (nan/inf). The GP cannot predict at "
                "non-finite inputs; check the environment/observation transforms."
            )

    def _predict_stacked(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """``[3, *batch, m]`` (loc, scale, latent_scale) in the output dtype. Call under no_grad."""
        if x.ndim == 0:
            expected = self._obs_shape if self._obs_shape is not None else "the observation shape"
            raise ValueError(
                f"GPPolicy: the input {name} is a scalar (shape ()); it must have shape [..., *obs_shape], obs_shape = "
                f"{expected} (e.g. [{self.input_dim}] for one observation)."
            )
        if x.is_complex():
            raise ValueError(f"GPPolicy: the input {name} must be real, got dtype {x.dtype}.")
        if self.check_finite and x.is_floating_point():
            self._check_finite(x, name)
        predictor = self._predictor
        if predictor is None or not self._cache_is_valid():
            predictor = self._rebuild_cache()
        feature = self.feature
        if feature is None:
            if x.shape[-1] != self.input_dim:
                raise ValueError(
                    f"GPPolicy: the input {name} has shape {tuple(x.shape)}, but the policy has input_dim="
                    f"{self.input_dim} and no feature module, so it expects shape [..., {self.input_dim}]."
                )
            batch_shape = x.shape[:-1]
            f = x.reshape(-1, self.input_dim) if x.ndim != 2 else x
            if not f.is_floating_point():
                f = f.to(torch.float64)
        else:
            obs_shape = self._obs_shape
            if obs_shape is not None:
                k = len(obs_shape)
                if x.ndim < k or tuple(x.shape[x.ndim - k :]) != obs_shape:
                    raise ValueError(
                        f"GPPolicy: the input {name} has shape {tuple(x.shape)}, which does not end with the "
                        f"observation shape {obs_shape} of the training data."
                    )
                batch_shape = x.shape[: x.ndim - k]
                x = x.reshape(-1, *obs_shape)
                if self._feature_in_float64:
                    f = self._features(x)
                else:  # a CNN on one observation: one thread (tiny ops are slow across busy cores)
                    f = _call_with_threads(self._threads_for(x.shape[0], 64), self._features, x)
            else:  # feature module, no data yet: let the feature module handle the batch dims
                f = self._features(x)
                batch_shape = f.shape[:-1]
                f = f.reshape(-1, f.shape[-1])
            if f.ndim != 2 or f.shape[-1] != self.input_dim:
                raise ValueError(
                    f"GPPolicy: the feature module maps the input {name} of shape {tuple(x.shape)} to features of "
                    f"shape {tuple(f.shape)}, but input_dim={self.input_dim}: set input_dim to the feature dimension."
                )
        out = _call_with_threads(self._threads_for(f.shape[0], 64), predictor.stacked, f)  # [3, m, N] float64
        out_dtype = x.dtype if x.is_floating_point() else torch.get_default_dtype()
        if out.numel():
            # never a silent nan/inf in loc/scale: one reduction (nan propagates through amax)
            big = out.abs().amax().item()
            limit = torch.finfo(out_dtype).max
            if not big <= limit:
                self._refuse_output(big, limit, out_dtype, name)
        if out_dtype != torch.float64:
            out = out.to(out_dtype)
        out = out.transpose(1, 2)  # [3, N, m]
        if self.action_dim > 1:
            out = out.contiguous()
        if len(batch_shape) != 1:
            out = out.reshape(3, *batch_shape, self.action_dim)
        return out

    def _refuse_output(self, big: float, limit: float, out_dtype: torch.dtype, name: str) -> None:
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

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Predictive ``(loc, scale, latent_scale)`` at observations ``x`` ``[*batch, *obs_shape]``.

        Each output is ``[*batch, action_dim]`` in the float dtype of ``x`` (the default dtype for
        integer ``x``), in output units: the mean, ``sqrt(var_f + noise)`` and ``sqrt(var_f)``.

        Raises:
            ValueError: for non-finite inputs, inputs of the wrong shape, or predictions that are not finite or
                do not fit in the output dtype (e.g. commands of 1e5 for float16 observations): never a silent
                nan/inf in ``loc``/``scale``. :meth:`forward` raises the same.
        """
        x = torch.as_tensor(x, device=self.device)
        with torch.no_grad():
            loc, scale, latent = self._predict_stacked(x, "'x'").unbind(0)
        return loc, scale, latent

    def _action(self, loc: torch.Tensor) -> torch.Tensor:
        if self.action_mapping == "identity":
            return loc.clone()
        action = (loc > 0).long()
        return action.squeeze(-1) if self.action_dim == 1 else action

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reads ``in_keys`` and writes ``loc``, ``scale``, ``latent_scale`` and ``action``."""
        in_keys = self.in_keys
        if len(in_keys) == 1:
            x = tensordict.get(in_keys[0])
        else:
            x = torch.cat([tensordict.get(k) for k in in_keys], -1)
        out_device = x.device
        if out_device != self.device:  # e.g. a CPU env driving a CUDA novice outside a collector
            x = x.to(self.device)
        with torch.no_grad():
            loc, scale, latent = self._predict_stacked(x, self._in_key_names).unbind(0)
            if out_device != loc.device:
                loc, scale, latent = loc.to(out_device), scale.to(out_device), latent.to(out_device)
            tensordict.set(self.loc_key, loc)
            tensordict.set(self.scale_key, scale)
            tensordict.set(self.latent_scale_key, latent)
            tensordict.set(self.action_key, self._action(loc))
            if self.prior_std_key is not None or self.latent_prior_std_key is not None:
                predictor = self._predictor  # the cache the call above used
                if self.prior_std_key is not None:
                    tensordict.set(self.prior_std_key, predictor.prior_std.to(loc).expand(loc.shape))
                if self.latent_prior_std_key is not None:
                    tensordict.set(self.latent_prior_std_key, predictor.latent_prior_std.to(loc).expand(loc.shape))
        return tensordict

    # ================================================================== fit
    def fit(
        self,
        iterations: int | None = None,
        *,
        train_feature: bool = False,
        optimizer: str = "lbfgs",
        objective: str | None = None,
        **deep_kernel_kwargs: Any,
    ) -> FitResult:
        """Maximizes the exact marginal log-likelihood over the GP hyperparameters (warm start).

        The feature standardization (``input_mean``/``input_std``) and target standardization
        (``target_mean``/``target_std``) are recomputed from the current data first (a constant
        feature or target gets std 1). Then ``torch.optim.LBFGS`` with a strong-Wolfe line search
        runs from the current hyperparameters; a Cholesky failure is retried with the next jitter
        level; any other failure (non-finite loss or gradient, a line search that makes no
        progress, an optimizer exception) falls back to Adam. If everything fails the previous
        hyperparameters and statistics are restored, a :class:`GPFitWarning` is emitted and the
        result has ``success=False``: this method does not raise for numerical failures.

        With ``fit_subset`` set and ``n_data > fit_subset`` the objective is the exact MLL of the
        ``fit_subset`` rows of :meth:`fit_subset_indices` (subset-of-data estimation; ``loss`` is per
        point of the subset); the statistics and the posterior use every point.

        With ``train_feature=True`` the feature module (e.g. a
        :class:`~torchrl_devdagger.modules.PixelEncoder`) and the GP hyperparameters are trained
        jointly on the exact marginal log-likelihood (deep kernel learning), see
        :func:`~torchrl_devdagger.modules.fit_deep_kernel`, to which this call delegates; it ends
        with the L-BFGS fit above on the eval-mode features. On failure the previous feature
        weights, hyperparameters and statistics are restored (with a :class:`GPFitWarning`).

        Args:
            iterations (int, optional): maximum L-BFGS iterations (default ``fit_iterations`` for the
                first fit, ``warm_fit_iterations`` afterwards). With ``train_feature=True``: the
                maximum number of joint Adam steps (``DeepKernelFit.max_iterations``).
            train_feature (bool): joint (deep-kernel) training of the feature module. Defaults to False.
            optimizer (str): ``"lbfgs"`` (default, Adam as fallback) or ``"adam"`` (with
                ``train_feature=True``: the optimizer of the final GP-only fit).
            objective (str, optional): ``"fast"`` or ``"gpytorch"`` (default: the constructor's).
            **deep_kernel_kwargs: only with ``train_feature=True``: ``options``
                (:class:`~torchrl_devdagger.modules.DeepKernelFit`), ``aux_targets``,
                ``unlabelled_pairs`` and any :class:`~torchrl_devdagger.modules.DeepKernelFit` field
                (e.g. ``feature_lr=3e-3``), passed to :func:`~torchrl_devdagger.modules.fit_deep_kernel`.

        Returns:
            FitResult: success flag, final loss, iterations, evaluations, seconds, message (a
            :class:`~torchrl_devdagger.modules.DeepKernelFitResult` with ``train_feature=True``).

        Raises:
            RuntimeError: if there is no data.
            NotImplementedError: for ``train_feature=True`` without a trainable feature module.
            ValueError: for invalid options (and deep-kernel keywords without ``train_feature=True``).
        """
        if train_feature:
            from torchrl_devdagger.modules.deep_kernel import fit_deep_kernel

            return fit_deep_kernel(self, iterations=iterations, optimizer=optimizer, objective=objective, **deep_kernel_kwargs)
        if deep_kernel_kwargs:
            raise ValueError(
                f"GPPolicy.fit() got the deep-kernel option(s) {sorted(deep_kernel_kwargs)} without train_feature=True; "
                "pass train_feature=True to train the feature module jointly, or drop them."
            )
        return _call_with_threads(
            self._threads_for(self._fit_size(self.n_data), 512), self._fit, iterations, train_feature, optimizer, objective
        )

    def _fit_size(self, n: int) -> int:
        """Number of points whose MLL a hyperparameter fit on ``n`` points maximizes (``fit_subset`` or ``n``; ``n`` for a sparse GP)."""
        if self.max_exact_points is not None and n > self.max_exact_points:
            return n  # the SGPR bound uses every point
        return n if self.fit_subset is None else min(n, self.fit_subset)

    def fit_subset_indices(self, n: int | None = None) -> torch.Tensor | None:
        """The training rows the next :meth:`fit` maximizes the MLL of (``fit_subset``), or None for all.

        Sorted ``[fit_subset]`` long indices into the first ``n`` (default ``n_data``) rows, drawn
        without replacement by a ``torch.Generator`` seeded from a fixed seed, ``num_fits`` and ``n``:
        the same state gives the same subset (it is a function of the ``state_dict``), and the next
        successful fit, which increments ``num_fits``, draws another. None when ``fit_subset`` is None
        or ``n <= fit_subset``.
        """
        n = self.n_data if n is None else int(n)
        size = self.fit_subset
        if size is None or n <= size:
            return None
        seed = (_SUBSET_SEED + 1_000_003 * int(self.num_fits) + n) % (2**63)
        gen = torch.Generator().manual_seed(seed)
        return torch.randperm(n, generator=gen)[:size].sort().values.to(self.device)

    def _input_statistics(self, F: torch.Tensor, differentiable: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, std)`` standardizing the features ``F`` ``[n, d]``, by the policy's rules.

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
        if self.input_normalization == "none":
            x_mean, x_std = torch.zeros_like(x_mean), torch.ones_like(x_std)
        if self.mean == "linear" and not self.mean_bias:
            x_mean = torch.zeros_like(x_mean)
        return x_mean, x_std

    def _target_statistics(self, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, std)`` standardizing the targets ``Y`` ``[n, m]``, by the policy's rules.

        A target constant to rounding (std at most ``1e-12 |mean|``) gets std 1; targets in tiny units
        (e.g. std ``1e-30``) are standardized like any others, so the predictive std stays in their units.
        """
        y_mean, y_std = Y.mean(0), Y.std(0, correction=0)
        y_std = torch.where(y_std > (1e-12 * y_mean.abs()).clamp_min(_TINY_TARGET_STD), y_std, torch.ones_like(y_std))
        if self.target_scale is not None:
            y_mean, y_std = torch.zeros_like(y_mean), torch.full_like(y_std, self.target_scale)
        if self.mean == "linear" and not self.mean_bias:
            y_mean = torch.zeros_like(y_mean)
        return y_mean, y_std

    def _fit(self, iterations, train_feature, optimizer, objective, features: torch.Tensor | None = None) -> FitResult:
        t0 = time.perf_counter()
        n = self.n_data
        if n == 0:
            raise RuntimeError(
                "GPPolicy.fit() called with no training data (n_data == 0). Add data with "
                "policy.set_data(X, Y) or policy.extend(X, Y) first; without data the policy predicts the prior."
            )
        if train_feature:
            raise RuntimeError("GPPolicy._fit(train_feature=True): call fit(train_feature=True), which delegates to fit_deep_kernel.")
        if optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"GPPolicy.fit(optimizer={optimizer!r}): expected 'lbfgs' or 'adam'.")
        objective = objective or self.objective
        if objective not in _OBJECTIVES:
            raise ValueError(f"GPPolicy.fit(objective={objective!r}): expected one of {_OBJECTIVES}.")
        if iterations is None:
            iterations = self.fit_iterations if int(self.num_fits) == 0 else self.warm_fit_iterations
        iterations = int(iterations)

        params = [p for p in self.gp.parameters() if p.requires_grad]
        snapshot = [p.detach().clone() for p in params]
        stats_names = ("input_mean", "input_std", "target_mean", "target_std")
        old_stats = [getattr(self, k).clone() for k in stats_names]

        with torch.no_grad():
            F = self._train_features() if features is None else features.detach().to(torch.float64)
            Y = self.train_targets[:n]
            # (a linear mean without bias scales without centering, so that a zero offset in
            # standardized units is a zero offset in output units, whatever the weights become)
            x_mean, x_std = self._input_statistics(F)
            y_mean, y_std = self._target_statistics(Y)
            if int(self.num_fits) > 0:
                # warm start from the previous hyperparameters *in output units*: the new statistics
                # re-express the previous optimum instead of silently changing it
                self._rescale_hyperparameters(old_stats, (x_mean, x_std, y_mean, y_std))
            for name, val in zip(stats_names, (x_mean, x_std, y_mean, y_std)):
                getattr(self, name).copy_(val)
            Z = (F - x_mean) / x_std
            Yt = ((Y - y_mean) / y_std).T.contiguous()
            sparse = self.sparse
            if sparse:
                # SGPR: the collapsed bound on all n points (fit_subset is not used), jointly over the
                # hyperparameters and the inducing inputs (standardized units while optimizing)
                subset = None
                old_inducing = (self.inducing_inputs.clone(), self.num_inducing.clone())
                if features is not None or int(self.num_inducing) == 0:
                    # first sparse fit, or new features (deep kernel): choose the inducing inputs afresh
                    self._init_inducing(F)
                inducing = nn.Parameter(((self.inducing_inputs - x_mean) / x_std).clone())
                self._sparse_inducing = inducing
                params = params + [inducing]
                snapshot = snapshot + [inducing.detach().clone()]
                objective = "sparse"
            else:
                # subset of data: the statistics above (and the posterior) use all n points, the MLL only these
                subset = self.fit_subset_indices(n)
                if subset is not None:
                    Z, Yt = Z[subset], Yt[:, subset].contiguous()
        start = [p.detach().clone() for p in params]
        self.gp.set_train_data(Z, Yt, strict=False)

        messages: list[str] = []
        evaluations = [0]
        accepted = None
        optimizers = ["lbfgs", "adam"] if optimizer == "lbfgs" else ["adam"]
        self.gp.train()
        try:
            for opt_name in optimizers:
                for jitter in self.jitter_levels:
                    self._restore(params, start)
                    try:
                        loss, iters = self._run_optimizer(opt_name, params, Z, Yt, jitter, iterations, objective, evaluations)
                        accepted = (opt_name, jitter, loss, iters)
                        break
                    except NotPSDError as err:
                        messages.append(f"{opt_name} (jitter {jitter:g}): kernel matrix not positive definite ({_short(err)})")
                        continue
                    except (_AttemptFailed, RuntimeError, ValueError, ArithmeticError) as err:
                        messages.append(f"{opt_name} (jitter {jitter:g}): {_short(err)}")
                        break
                if accepted is not None:
                    break
        finally:
            self.gp.eval()
            self._sparse_inducing = None

        seconds = time.perf_counter() - t0
        if accepted is None:
            self._restore(params, snapshot)
            with torch.no_grad():
                for name, val in zip(stats_names, old_stats):
                    getattr(self, name).copy_(val)
                if sparse:
                    self.inducing_inputs.copy_(old_inducing[0])
                    self.num_inducing.copy_(old_inducing[1])
            msg = (
                "GPPolicy.fit() failed: " + "; ".join(messages) + ". The previous hyperparameters and normalization "
                "statistics were restored (predictions use them with the current data); the next fit() tries again."
            )
            warnings.warn(msg, GPFitWarning, stacklevel=4)
            result = FitResult(False, float("nan"), 0, evaluations[0], seconds, msg, None, None, n)
        else:
            opt_name, jitter, loss, iters = accepted
            if sparse:
                with torch.no_grad():
                    self.inducing_inputs.copy_(inducing.detach() * x_std + x_mean)
            msg = (
                f"{opt_name}: {iters} iterations ({evaluations[0]} evaluations), loss {loss:.6g}"
                + (f" (MLL of a random subset of {Z.shape[0]} of {n} points)" if subset is not None else "")
                + (f" (sparse GP: SGPR bound, {self.inducing_points} inducing inputs, {n} points)" if sparse else "")
                + (", converged" if (opt_name == "lbfgs" and iters < iterations) else ", iteration limit reached")
            )
            if messages:
                msg = "; ".join(messages) + f"; then {msg}"
                warnings.warn("GPPolicy.fit(): " + msg, GPFitWarning, stacklevel=4)
            converged = opt_name == "lbfgs" and iters < iterations
            result = FitResult(
                True, loss, iters, evaluations[0], seconds, msg, opt_name, jitter, n, converged,
                None if subset is None else int(subset.numel()),
            )
            with torch.no_grad():
                self.num_fits.add_(1)
        self.data_version.add_(1)
        self._data_version += 1
        self.last_fit = result
        return result

    def _rescale_hyperparameters(self, old_stats, new_stats) -> None:
        """Re-expresses the GP hyperparameters for new standardization statistics (same function in output units)."""
        ox_mean, ox_std, oy_mean, oy_std = old_stats
        nx_mean, nx_std, ny_mean, ny_std = new_stats
        gp, m, d = self.gp, self.action_dim, self.input_dim
        kernel = gp.covar_module.base_kernel
        constraint = kernel.raw_lengthscale_constraint
        lb, ub = constraint.lower_bound, constraint.upper_bound
        ls = kernel.lengthscale * (ox_std / nx_std).view(1, 1, d)
        ls = torch.maximum(ls, lb * (1 + 1e-6) + 1e-12)
        if torch.isfinite(ub).all():
            ls = torch.minimum(ls, ub * (1 - 1e-6))
        kernel.lengthscale = ls
        var_ratio = (oy_std / ny_std).square()
        gp.covar_module.outputscale = gp.covar_module.outputscale * var_ratio
        lik = gp.likelihood
        nlb = lik.noise_covar.raw_noise_constraint.lower_bound
        lik.noise = torch.maximum(lik.noise * var_ratio.view(m, 1), nlb * (1 + 1e-6) + 1e-12)
        if self.mean == "constant":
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

    @staticmethod
    def _restore(params: list[torch.Tensor], values: list[torch.Tensor]) -> None:
        with torch.no_grad():
            for p, v in zip(params, values):
                p.copy_(v)

    def _loss(self, Z: torch.Tensor, Yt: torch.Tensor, jitter: float, objective: str) -> torch.Tensor:
        """Negative exact MLL (or, ``objective="sparse"``, SGPR bound) per data point, summed over outputs."""
        if objective == "sparse":
            bound = sgpr_collapsed_bound(
                self.gp, Z, Yt, self._sparse_inducing, jitter=jitter, inducing_jitter=INDUCING_JITTER
            )
            return -bound.sum()
        if objective == "fast":
            return -exact_marginal_log_likelihood(self.gp, Z, Yt, jitter=jitter).sum()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self.gp.likelihood, self.gp)
        with gpytorch.settings.cholesky_jitter(float_value=jitter, double_value=jitter), gpytorch.settings.max_cholesky_size(10**9):
            return -mll(self.gp(Z), Yt).sum()

    def _run_optimizer(self, opt_name, params, Z, Yt, jitter, iterations, objective, evaluations):
        state = {"first": None, "first_grad": None}
        records: list[tuple[float, list[torch.Tensor]]] = []  # (loss, parameters) of every evaluation

        def closure():
            opt.zero_grad(set_to_none=False)
            loss = self._loss(Z, Yt, jitter, objective)
            evaluations[0] += 1
            if not torch.isfinite(loss):
                raise _AttemptFailed(f"non-finite loss ({loss.item()})")
            loss.backward()
            for p in params:
                if p.grad is not None and not torch.isfinite(p.grad).all():
                    raise _AttemptFailed("non-finite gradient")
            if state["first"] is None:
                state["first"] = loss.item()
                state["first_grad"] = max(float(p.grad.abs().max()) for p in params if p.grad is not None)
            records.append((loss.item(), [p.detach().clone() for p in params]))
            return loss

        if opt_name == "lbfgs":
            opt = torch.optim.LBFGS(
                params,
                lr=1.0,
                max_iter=max(1, iterations),
                max_eval=int(1.5 * iterations) + 2,
                tolerance_grad=self.fit_tolerance_grad,
                tolerance_change=self.fit_tolerance_change,
                history_size=20,
                line_search_fn="strong_wolfe",
            )
            opt.step(closure)
            iters = int(opt.state[opt._params[0]].get("n_iter", 0))
        else:
            opt = torch.optim.Adam(params, lr=self.adam_lr)
            best, best_vals = math.inf, None
            iters = 0
            for _ in range(max(1, self.adam_iterations)):
                try:
                    loss = closure().item()
                except (_AttemptFailed, NotPSDError):
                    if best_vals is None:
                        raise
                    break  # keep the best point seen so far
                if loss < best:
                    best, best_vals = loss, [p.detach().clone() for p in params]
                opt.step()
                iters += 1
            try:
                with torch.no_grad():
                    final = self._loss(Z, Yt, jitter, objective).item()
            except NotPSDError:
                final = math.nan
            evaluations[0] += 1
            if best_vals is not None and not (math.isfinite(final) and final <= best):
                self._restore(params, best_vals)
        for p in params:
            if not torch.isfinite(p).all():
                raise _AttemptFailed("non-finite hyperparameters after the optimizer step")
        final = None
        for loss_value, values in reversed(records[-4:]):  # L-BFGS ends at an evaluated point
            if all(torch.equal(p, v) for p, v in zip(params, values)):
                final = loss_value
                break
        if final is None:
            with torch.no_grad():
                final = self._loss(Z, Yt, jitter, objective).item()
            evaluations[0] += 1
        if not math.isfinite(final):
            raise _AttemptFailed(f"non-finite final loss ({final})")
        first = state["first"]
        if first is not None:
            tol = 1e-9 * max(1.0, abs(first))
            if final > first + tol:
                raise _AttemptFailed(f"{opt_name} increased the loss from {first:.6g} to {final:.6g} (line search failed)")
            if opt_name == "lbfgs" and final >= first - tol and state["first_grad"] > 100 * self.fit_tolerance_grad and iterations > 0:
                raise _AttemptFailed(
                    f"line search failed: no progress from loss {first:.6g} with gradient max-abs {state['first_grad']:.3g}"
                )
        return final, iters

    # ================================================================== state dict / save / load
    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        key = prefix + "train_inputs"
        incoming = state_dict.get(key)
        if isinstance(incoming, torch.Tensor) and tuple(incoming.shape) != tuple(self.train_inputs.shape):
            if incoming.shape[:1] == self.train_inputs.shape[:1]:
                if self._obs_shape is None and incoming.ndim >= 2 and incoming.shape[1:] != (0,):
                    self._allocate_obs(tuple(incoming.shape[1:]), incoming.dtype)
                elif incoming.ndim == 2 and incoming.shape[1] == 0:
                    # the source had no observation shape yet (no data): keep ours, zeroed
                    state_dict[key] = torch.zeros_like(self.train_inputs)
            else:
                error_msgs.append(
                    f"GPPolicy: {key} has shape {tuple(incoming.shape)} in the state_dict but {tuple(self.train_inputs.shape)} "
                    f"in this module: construct the module with the same capacity (state_dict capacity "
                    f"{incoming.shape[0]}, this module {self.capacity}) and observation shape."
                )
        if prefix + "data_version" not in state_dict:  # written before data_version existed
            state_dict[prefix + "data_version"] = self.data_version.clone()
        if self.max_exact_points is not None:
            for name in ("inducing_inputs", "num_inducing"):
                if prefix + name not in state_dict:  # written without max_exact_points: nothing chosen yet
                    state_dict[prefix + name] = torch.zeros_like(getattr(self, name))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        self._data_version += 1
        self._watched = False

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self._predictor = None
        self._cache_key = None
        return out

    def config(self) -> dict[str, Any]:
        """The constructor arguments (except ``feature`` and ``device``) as plain Python values."""
        cfg = dict(self._config)
        cfg["obs_shape"] = list(self._obs_shape) if self._obs_shape is not None else None
        cfg["obs_dtype"] = _dtype_to_str(self.train_inputs.dtype)
        return cfg

    def save(self, path: str | Path) -> None:
        """Writes the policy (config, data, statistics, hyperparameters, feature weights) to ``path``.

        The file is ``torch.save`` of a dict of tensors and plain Python values (no pickled
        classes), readable with ``torch.load(path, weights_only=True)``; see :meth:`load`.
        """
        feature = self.feature
        if feature is None:
            feature_cfg = None
        elif isinstance(feature, FeatureScaling):
            feature_cfg = feature.to_config()
        elif type(feature).__name__ == "PixelEncoder" and hasattr(feature, "config"):
            feature_cfg = {"type": "PixelEncoder", **feature.config()}  # rebuilt by load(), no code in the file
        else:
            feature_cfg = {"type": "module", "class": f"{type(feature).__module__}.{type(feature).__qualname__}"}
        payload = {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "config": self.config(),
            "feature": feature_cfg,
            # the training buffers have a fixed capacity; only their filled rows are written
            "state_dict": {k: (v[: self.n_data] if k in _DATA_BUFFERS else v).detach().cpu().clone()
                           for k, v in self.state_dict().items()},
            "data_rows": self.n_data,
        }
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")  # a kill leaves the old file or the new one, never half of one
        torch.save(payload, str(tmp))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path, feature: nn.Module | None = None, *, device: torch.device | str | None = None) -> "GPPolicy":
        """Loads a policy written by :meth:`save` (``torch.load(..., weights_only=True)``: no code from the file runs).

        Args:
            path: the file.
            feature (nn.Module, optional): the feature module instance, required when the policy was
                saved with an arbitrary ``nn.Module`` feature (its weights are restored from the file).
                A :class:`FeatureScaling` is rebuilt from its config when ``feature`` is None.
            device: where to put the policy.

        Raises:
            ValueError: if the file is not a GPPolicy file, contains pickled objects, or needs ``feature=``.
        """
        try:
            payload = torch.load(str(path), map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as err:
            raise ValueError(
                f"GPPolicy.load({str(path)!r}): refusing to load: the file contains objects other than tensors and "
                "plain Python values (torch.load(weights_only=True) rejected it). Files written by GPPolicy.save() "
                f"never do; this one was written by something else or was tampered with. ({_short(err)})"
            ) from err
        except FileNotFoundError:
            raise
        except (RuntimeError, OSError, EOFError, ValueError) as err:
            raise ValueError(
                f"GPPolicy.load({str(path)!r}): the file is truncated or corrupted ({type(err).__name__}: "
                f"{_short(err)}); write it again with GPPolicy.save()."
            ) from err
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            raise ValueError(f"GPPolicy.load({str(path)!r}): not a GPPolicy file (written by GPPolicy.save()).")
        if payload.get("format_version", 0) > _FORMAT_VERSION:
            raise ValueError(
                f"GPPolicy.load({str(path)!r}): file format version {payload.get('format_version')} is newer than this "
                f"library's ({_FORMAT_VERSION}); upgrade torchrl-devdagger."
            )
        cfg = dict(payload["config"])
        feature_cfg = payload.get("feature")
        if feature is None and feature_cfg is not None:
            if feature_cfg.get("type") == "FeatureScaling":
                feature = FeatureScaling.from_config(feature_cfg)
            elif feature_cfg.get("type") == "PixelEncoder":
                from torchrl_devdagger.modules.encoders import make_encoder

                feature = make_encoder(feature_cfg)
            else:
                raise ValueError(
                    f"GPPolicy.load({str(path)!r}): the policy was saved with a feature module of class "
                    f"{feature_cfg.get('class')!r}; construct one and pass it: GPPolicy.load(path, feature=MyFeature(...)). "
                    "Its weights are restored from the file."
                )
        if feature is not None and feature_cfg is None:
            raise ValueError(
                f"GPPolicy.load({str(path)!r}): the policy was saved without a feature module, but feature= was given."
            )
        cfg["in_keys"] = [_plain_to_key(k) for k in cfg["in_keys"]]
        for k in ("prior_std_key", "latent_prior_std_key"):
            if cfg.get(k) is not None:
                cfg[k] = _plain_to_key(cfg[k])
        for k in ("loc_key", "scale_key", "latent_scale_key", "action_key"):
            cfg[k] = _plain_to_key(cfg[k])
        cfg["obs_dtype"] = _str_to_dtype(cfg["obs_dtype"]) if cfg.get("obs_dtype") else None
        if feature is None:
            cfg["obs_shape"] = None
        cfg["jitter_levels"] = tuple(cfg["jitter_levels"])
        policy = cls(feature=feature, device=None, **cfg)
        state = dict(payload["state_dict"])
        if "data_rows" in payload:  # pad the filled rows back to the buffers' capacity
            rows = int(payload["data_rows"])
            for key in _DATA_BUFFERS:
                filled = state[key]
                full = torch.zeros((policy.capacity, *filled.shape[1:]), dtype=filled.dtype)
                full[:rows] = filled[:rows]
                state[key] = full
        policy.load_state_dict(state)
        if device is not None:
            policy.to(device)
        return policy

    def extra_repr(self) -> str:
        return (
            f"input_dim={self.input_dim}, action_dim={self.action_dim}, mean={self.mean!r}, "
            f"action_mapping={self.action_mapping!r}, n_data={self.n_data}, capacity={self.capacity}"
        )


def _zeros(shape: tuple[int, ...], dtype: torch.dtype, option: str, device=None) -> torch.Tensor:
    """``torch.zeros(shape)``, or a ``ValueError`` naming the constructor option that sized it when it cannot be allocated."""
    try:
        return torch.zeros(shape, dtype=dtype, device=device)
    except (RuntimeError, MemoryError, OverflowError, TypeError) as err:
        raise ValueError(
            f"GPPolicy({option}={shape[0]}): cannot allocate a buffer of shape {tuple(shape)} ({dtype}): {_short(err)}. The buffers "
            f"are allocated in full at construction; lower {option}."
        ) from err


def _call_with_threads(threads: int | None, fn, *args):
    """``fn(*args)`` with ``torch.set_num_threads(threads)`` (restored); ``threads=None`` leaves torch alone."""
    if threads is None:
        return fn(*args)
    prev = torch.get_num_threads()
    if prev == threads:
        return fn(*args)
    torch.set_num_threads(threads)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(prev)


def _short(err: BaseException, limit: int = 200) -> str:
    text = f"{type(err).__name__}: {err}"
    return text if len(text) <= limit else text[: limit - 3] + "..."
