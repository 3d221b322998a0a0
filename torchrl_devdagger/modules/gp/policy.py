"""The exact-GP novice as a TensorDict module: observation (features) to a continuous command, with its std."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gpytorch
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl_devdagger.config.deep_kernel import DeepKernelFit
from torchrl_devdagger.config.gp import GPConfig, check_action_mapping
from torchrl_devdagger.modules.features import FeatureScaling
from torchrl_devdagger.modules.gp.cache import PredictionCache
from torchrl_devdagger.modules.gp.fitting import FitResult, fit_hyperparameters, fit_subset_indices
from torchrl_devdagger.modules.gp.model import build_gp
from torchrl_devdagger.modules.gp.prediction import predict_stacked
from torchrl_devdagger.modules.gp.serialization import (
    dtype_to_str,
    key_to_plain,
    pad_data_buffers,
    read_policy_file,
    save_policy,
    str_to_dtype,
    upgrade_state_dict,
)
from torchrl_devdagger.modules.gp.standardization import input_statistics, target_statistics
from torchrl_devdagger.modules.gp.training_set import (
    append_data,
    features_are_float64,
    features_of,
    register_buffers,
    write_data,
)

__all__ = ["GPPolicy"]

_WIRING = ("in_keys", "loc_key", "scale_key", "latent_scale_key", "action_key", "prior_std_key", "latent_prior_std_key",
           "heldout_std_key", "latent_heldout_std_key")


class GPPolicy(TensorDictModuleBase):
    """Exact-GP novice: regresses (features of) observations onto an expert's command, with uncertainty.

    One GPyTorch :class:`~torchrl_devdagger.modules.gp.BatchIndependentExactGP` (independent outputs,
    RBF-ARD kernels, constant or linear mean, float64) is fitted by maximizing the exact marginal
    likelihood (:meth:`fit`); predictions come from a cached plain-torch posterior, rebuilt once after
    any change of the data, hyperparameters or feature weights. A call reads ``in_keys`` (concatenated
    along the last dim) and writes ``loc`` (predictive mean ``[*batch, action_dim]``), ``scale``
    (predictive std of the targets, ``sqrt(var_f + noise)``), ``latent_scale`` (std of f), ``action``
    and, unless their keys are None, ``prior_std`` ``= sqrt(outputscale + noise)`` and
    ``latent_prior_std`` (all but ``action`` ``[*batch, action_dim]``, one value per output): the
    thresholds an uncertainty gate multiplies, travelling with the data of the step. With
    ``heldout_std_key`` / ``latent_heldout_std_key`` set it also writes the stds at which the GP makes its
    held-out errors (the error-weighted leave-one-out stds of its training points,
    :meth:`~torchrl_devdagger.modules.ExactGPPredictor.heldout_reference`; exact GP only), the
    reference of ``gate.prior=heldout``. Without data it predicts the prior.

    ``action`` follows ``action_mapping`` (:class:`~torchrl_devdagger.config.GPConfig`):

    - ``"identity"`` (default): ``loc`` itself, float ``[*batch, action_dim]``: a continuous action of
      any dimension (e.g. LunarLander's 2-d one; the env clips it to its bounds);
    - ``"discrete"``: ``loc > 0``, int64 ``[*batch]``: two actions from one output (``action_dim=1``,
      cart-pole's sign of the expert's command);
    - ``"argmax"``: ``loc.argmax(-1)``, int64 ``[*batch]`` (TorchRL's categorical encoding): K actions
      from ``action_dim=K >= 2`` independent GPs, each regressing one entry of the expert's one-hot
      label (float ``[n, K]``); ties go to the lowest index.

    Args:
        input_dim (int): the GP input dimension (the feature dimension; the observation's last
            dimension without ``feature``).
        action_dim (int): number of outputs (one independent GP each). Defaults to 1. It must be 1
            with ``action_mapping="discrete"`` and the number of actions K >= 2 with ``"argmax"``.

    Keyword Args:
        in_keys (sequence of NestedKey): observation key(s). Defaults to ``("observation",)``.
        loc_key, scale_key, latent_scale_key, action_key, prior_std_key, latent_prior_std_key (NestedKey):
            output keys (the last two may be None: not written).
        heldout_std_key, latent_heldout_std_key (NestedKey, optional): where to write the held-out reference
            stds (predictive and latent). Defaults to None: not computed, not written.
        feature (nn.Module, optional): applied to observations before the GP (e.g. :class:`FeatureScaling`
            or a :class:`~torchrl_devdagger.modules.PixelEncoder`), in eval mode for predictions. A feature with
            members (:class:`~torchrl_devdagger.modules.EncoderEnsemble`) gives the GP's training inputs by its
            mean, and a prediction is the mixture of the GP at each member's features: ``loc`` the members'
            mean, the variance of their locs added to ``scale**2`` and ``latent_scale**2``.
        obs_shape (sequence of int, optional): observation shape, when ``feature`` is given (else
            ``(input_dim,)``); otherwise taken from the first data.
        obs_dtype (torch.dtype, optional): dtype of the stored observations (default: the first data's).
        device (torch.device, optional): device of the buffers and parameters.
        config (GPConfig, optional): the options (see :class:`~torchrl_devdagger.config.GPConfig`).
        **options: :class:`~torchrl_devdagger.config.GPConfig` fields, overriding ``config``'s.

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
        heldout_std_key: NestedKey | None = None,
        latent_heldout_std_key: NestedKey | None = None,
        feature: nn.Module | None = None,
        obs_shape: Sequence[int] | None = None,
        obs_dtype: torch.dtype | str | None = None,
        device: torch.device | str | None = None,
        config: GPConfig | None = None,
        **options: Any,
    ) -> None:
        super().__init__()
        self.options = _options(config, options)
        opts = self.options
        if isinstance(input_dim, bool) or not isinstance(input_dim, int) or input_dim < 1:
            raise ValueError(f"GPPolicy(input_dim={input_dim!r}): input_dim must be a positive int (the GP input/feature dimension).")
        if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"GPPolicy(action_dim={action_dim!r}): action_dim must be a positive int (the number of outputs).")
        check_action_mapping("GPPolicy", opts.action_mapping, action_dim)
        if feature is not None and not isinstance(feature, nn.Module):
            raise TypeError(f"GPPolicy(feature=...) must be an nn.Module or None, got {type(feature).__name__}.")
        if isinstance(feature, FeatureScaling) and feature.out_features != input_dim:
            raise ValueError(
                f"GPPolicy(input_dim={input_dim}) but the FeatureScaling feature outputs {feature.out_features} "
                f"features (indices={feature.indices.tolist()}): set input_dim={feature.out_features}."
            )
        initial_ls = opts.initial_lengthscale
        if initial_ls is not None and len(initial_ls) not in (1, input_dim):
            raise ValueError(f"GPPolicy(initial_lengthscale={initial_ls!r}): pass one positive float or {input_dim} of them.")
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        if not in_keys:
            raise ValueError("GPPolicy(in_keys=[]): give at least one observation key.")
        if feature is None:
            if obs_shape is not None and tuple(obs_shape) != (input_dim,):
                raise ValueError(
                    f"GPPolicy(obs_shape={tuple(obs_shape)}) without a feature module needs obs_shape == (input_dim,) "
                    f"== ({input_dim},): the observations are the GP inputs."
                )
            obs_shape = (input_dim,)
        self.input_dim, self.action_dim = input_dim, action_dim
        self.in_keys = in_keys
        self.loc_key, self.scale_key = unravel_key(loc_key), unravel_key(scale_key)
        self.latent_scale_key, self.action_key = unravel_key(latent_scale_key), unravel_key(action_key)
        self.prior_std_key = None if prior_std_key is None else unravel_key(prior_std_key)
        self.latent_prior_std_key = None if latent_prior_std_key is None else unravel_key(latent_prior_std_key)
        self.heldout_std_key = None if heldout_std_key is None else unravel_key(heldout_std_key)
        self.latent_heldout_std_key = None if latent_heldout_std_key is None else unravel_key(latent_heldout_std_key)
        self._heldout = self.heldout_std_key is not None or self.latent_heldout_std_key is not None
        self.out_keys = [self.loc_key, self.scale_key, self.latent_scale_key, self.action_key] + [
            k for k in (self.prior_std_key, self.latent_prior_std_key, self.heldout_std_key,
                        self.latent_heldout_std_key) if k is not None
        ]
        self._in_key_names = ", ".join(repr(k) for k in self.in_keys)

        self.feature = feature
        self._feature_in_float64 = features_are_float64(feature)
        self._trainable_feature = feature is not None and any(p.requires_grad for p in feature.parameters())
        # a feature with members (EncoderEnsemble): predictions are the mixture of the GP at each member's features
        self._ensemble_feature = callable(getattr(feature, "forward_members", None))
        self._discrete = opts.action_mapping == "discrete"
        self._argmax = opts.action_mapping == "argmax"
        self.gp = build_gp(opts, input_dim, action_dim)

        register_buffers(self, obs_shape, str_to_dtype(obs_dtype) if isinstance(obs_dtype, str) else obs_dtype)
        self._data_version = 0
        self._device = self.train_targets.device
        self._cache = PredictionCache()
        self._feature_checked = False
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
    def capacity(self) -> int:
        return self.options.capacity

    @property
    def mean(self) -> str:
        return self.options.mean

    @property
    def action_mapping(self) -> str:
        return self.options.action_mapping

    @property
    def fit_subset(self) -> int | None:
        return self.options.fit_subset

    @property
    def sparse(self) -> bool:
        """Whether the GP is the sparse SGPR approximation (``n_data > max_exact_points``)."""
        return self.options.max_exact_points is not None and int(self.num_data) > self.options.max_exact_points

    @property
    def obs_shape(self) -> tuple[int, ...] | None:
        """Shape of one observation (None until known)."""
        return self._obs_shape

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def predictor(self):
        """The cached posterior the next call predicts from (built if anything changed)."""
        return self._cache.get(self)

    @property
    def cache_rebuilds(self) -> int:
        """How many times the prediction cache was built."""
        return self._cache.rebuilds

    @property
    def cache_appends(self) -> int:
        """How many of those builds extended the previous cache after :meth:`extend`."""
        return self._cache.appends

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
        """``sqrt(outputscale + noise)`` per output, output units: the limit of ``scale`` far from the data."""
        if self._cache.valid(self):
            return self._cache.predictor.prior_std.clone()
        return (self.outputscale + self.noise).sqrt()

    @property
    def latent_prior_std(self) -> torch.Tensor:
        """``sqrt(outputscale)`` per output, output units: the limit of ``latent_scale`` far from the data."""
        if self._cache.valid(self):
            return self._cache.predictor.latent_prior_std.clone()
        return self.outputscale.sqrt()

    @property
    def lengthscale(self) -> torch.Tensor:
        """Lengthscales in feature units (before standardization), ``[action_dim, input_dim]`` float64."""
        with torch.no_grad():
            ls = self.gp.covar_module.base_kernel.lengthscale.detach().reshape(self.action_dim, self.input_dim)
            return ls * self.input_std.unsqueeze(0)

    # ================================================================== data
    def set_data(self, X, Y) -> None:
        """Replaces the training set by ``X`` ``[n, *obs_shape]`` and ``Y`` ``[n, action_dim]`` (``n`` may be 0).

        The hyperparameters and statistics stay until the next :meth:`fit`.

        Raises:
            ValueError: on shape disagreement, non-finite values, values the GP cannot hold, or ``n > capacity``.
        """
        write_data(self, X, Y)

    def extend(self, X, Y) -> None:
        """Appends ``X`` ``[k, *obs_shape]`` and ``Y`` ``[k, action_dim]`` (or ``[k]``); the cache is extended, not rebuilt.

        Raises:
            ValueError: as :meth:`set_data`, or when the capacity would be exceeded.
        """
        append_data(self, X, Y)

    def get_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Views of the stored ``(X, Y)``: ``[n, *obs_shape]`` and ``[n, action_dim]``."""
        n = self.n_data
        return self.train_inputs[:n], self.train_targets[:n]

    def transform_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """Standardized GP inputs ``(feature(x) - input_mean) / input_std`` of observations ``[N, *obs_shape]``."""
        with torch.no_grad():
            return (features_of(self, x) - self.input_mean) / self.input_std

    def input_statistics(self, F: torch.Tensor, differentiable: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, std)`` that standardize features ``F`` ``[n, input_dim]`` by this policy's options."""
        return input_statistics(F, self.options, differentiable)

    def target_statistics(self, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, std)`` that standardize targets ``Y`` ``[n, action_dim]`` by this policy's options."""
        return target_statistics(Y, self.options)

    def fit_subset_indices(self, n: int | None = None) -> torch.Tensor | None:
        """The rows whose MLL the next :meth:`fit` maximizes (``fit_subset``), or None for all; see :func:`fit_subset_indices`."""
        return fit_subset_indices(self, n)

    def invalidate_cache(self) -> None:
        """Forces a rebuild of the prediction cache on the next call (changes are otherwise detected)."""
        self._cache.invalidate()

    def rebuild_cache(self, features: torch.Tensor | None = None) -> None:
        """Builds the prediction cache now; ``features`` (the training set's current features) skips recomputing them."""
        self._cache.rebuild(self, features)

    # ================================================================== prediction
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loc, scale, latent_scale)`` at observations ``x`` ``[*batch, *obs_shape]``, each ``[*batch, action_dim]``.

        Raises:
            ValueError: for non-finite or misshapen inputs, or predictions that do not fit in the output dtype.
        """
        x = torch.as_tensor(x, device=self.device)
        with torch.no_grad():
            loc, scale, latent = predict_stacked(self, x, "'x'").unbind(0)
        return loc, scale, latent

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reads ``in_keys`` and writes ``loc``, ``scale``, ``latent_scale``, ``action`` (and the prior stds).

        ``action`` is ``loc`` (``"identity"``), ``loc > 0`` squeezed to ``[*batch]`` (``"discrete"``) or
        ``loc.argmax(-1)`` (``"argmax"``), int64 for the last two.
        """
        in_keys = self.in_keys
        x = tensordict.get(in_keys[0]) if len(in_keys) == 1 else torch.cat([tensordict.get(k) for k in in_keys], -1)
        out_device = x.device
        if out_device != self._device:  # e.g. a CPU env driving a CUDA novice outside a collector
            x = x.to(self._device)
        if x.requires_grad or self._trainable_feature:
            with torch.no_grad():
                out = predict_stacked(self, x, self._in_key_names)
        else:  # nothing to record a graph of: no grad mode to enter
            out = predict_stacked(self, x, self._in_key_names)
        if out_device != out.device:
            out = out.to(out_device)
        loc, scale, latent = out.unbind(0)
        tensordict.set(self.loc_key, loc)
        tensordict.set(self.scale_key, scale)
        tensordict.set(self.latent_scale_key, latent)
        if self._discrete:  # one output (checked at construction): int64 [*batch]
            tensordict.set(self.action_key, (loc > 0).long().squeeze(-1))
        elif self._argmax:  # K outputs: the categorical index, int64 [*batch]
            tensordict.set(self.action_key, loc.argmax(-1))
        else:
            tensordict.set(self.action_key, loc.clone())
        # the thresholds of the posterior the call above used, in the output dtype (views of a cache)
        prior, latent_prior = self._cache.predictor.prior_stds(loc)
        if prior.shape != loc.shape:
            prior, latent_prior = prior.expand(loc.shape), latent_prior.expand(loc.shape)
        if self.prior_std_key is not None:
            tensordict.set(self.prior_std_key, prior)
        if self.latent_prior_std_key is not None:
            tensordict.set(self.latent_prior_std_key, latent_prior)
        if self._heldout:  # views expanded to loc's shape, as the prior stds
            for key, std in zip((self.heldout_std_key, self.latent_heldout_std_key), self._cache.predictor.heldout_stds(loc)):
                if key is not None:
                    tensordict.set(key, std)
        return tensordict

    # ================================================================== fit, save, load
    def fit(self, iterations: int | None = None, *, optimizer: str = "lbfgs", objective: str | None = None, **kwargs: Any) -> FitResult:
        """Maximizes the marginal likelihood over the GP hyperparameters, warm-started; see :func:`fit_hyperparameters`.

        Never raises for a numerical failure: the previous hyperparameters stay, a ``GPFitWarning``
        says why and the result has ``success=False``. To train a feature module with the GP, call
        :func:`~torchrl_devdagger.modules.fit_deep_kernel`.
        """
        if kwargs:
            deep = {"train_feature", "aux_targets", "unlabelled_pairs", "options", *DeepKernelFit.fit_fields()}
            hint = ("deep kernel learning (training the feature module with the GP) is fit_deep_kernel(policy, ...)"
                    if deep & set(kwargs) else "fit() takes iterations, optimizer and objective")
            raise ValueError(f"GPPolicy.fit() got unexpected argument(s) {sorted(kwargs)}: {hint}.")
        return fit_hyperparameters(self, iterations, optimizer=optimizer, objective=objective)

    def config(self) -> dict[str, Any]:
        """The constructor's arguments (except ``feature``, ``device`` and ``config``) as plain Python values."""
        wiring = {"input_dim": self.input_dim, "action_dim": self.action_dim, "in_keys": [key_to_plain(k) for k in self.in_keys]}
        for name in _WIRING[1:]:
            key = getattr(self, name)
            wiring[name] = None if key is None else key_to_plain(key)
        return {
            **wiring,
            **self.options.to_dict(),
            "obs_shape": list(self._obs_shape) if self._obs_shape is not None else None,
            "obs_dtype": dtype_to_str(self.train_inputs.dtype),
        }

    def save(self, path: str | Path) -> None:
        """Writes the policy to ``path`` (tensors and plain values only; :meth:`load` reads it back)."""
        save_policy(self, path)

    @classmethod
    def load(cls, path: str | Path, feature: nn.Module | None = None, *, device: torch.device | str | None = None) -> "GPPolicy":
        """Loads a policy written by :meth:`save` (``torch.load(weights_only=True)``: no code from the file runs).

        A registered feature module (:class:`FeatureScaling`, :class:`~torchrl_devdagger.modules.PixelEncoder`)
        is rebuilt from the file; any other must be passed as ``feature`` (its weights come from the file).

        Raises:
            ValueError: if the file is not a GPPolicy file, contains pickled objects, or needs ``feature=``.
        """
        kwargs, feature, payload = read_policy_file(path, feature)
        policy = cls(feature=feature, **kwargs)
        state = dict(payload["state_dict"])
        if "data_rows" in payload:  # pad the filled rows back to the buffers' capacity
            state = pad_data_buffers(state, int(payload["data_rows"]), policy.capacity)
        policy.load_state_dict(state)
        if device is not None:
            policy.to(device)
        return policy

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        upgrade_state_dict(self, state_dict, prefix, error_msgs)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        self._data_version += 1
        self._cache.invalidate()

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self._device = self.train_targets.device
        self._cache.invalidate()
        return out

    def extra_repr(self) -> str:
        return (
            f"input_dim={self.input_dim}, action_dim={self.action_dim}, mean={self.mean!r}, "
            f"action_mapping={self.action_mapping!r}, n_data={self.n_data}, capacity={self.capacity}"
        )


def _options(config: GPConfig | None, options: dict[str, Any]) -> GPConfig:
    """The policy's :class:`GPConfig`: ``config`` (default: all defaults) with ``options`` applied."""
    if config is not None and not isinstance(config, GPConfig):
        raise TypeError(f"GPPolicy(config=...) takes a GPConfig, got {type(config).__name__}.")
    if "num_threads" in options:
        raise ValueError(
            "GPPolicy(num_threads=...) is not an option any more: the library never changes torch's thread count. "
            "Call torch.set_num_threads(n) in your script."
        )
    unknown = sorted(set(options) - set(GPConfig.field_names()))
    if unknown:
        raise ValueError(f"GPPolicy: unknown option(s) {unknown}; the options are GPConfig's fields: {', '.join(GPConfig.field_names())}.")
    return (config or GPConfig()).replace(**options) if options else (config or GPConfig())
