"""What the exact and the sparse cached posteriors share: the fitted hyperparameters folded to output units."""
from __future__ import annotations

import torch

__all__ = ["PredictorBase", "MIN_VARIANCE", "MIN_OUTPUTSCALE_TO_NOISE", "cached_tensor_bytes"]

#: GPyTorch's smallest variance for float64 (``gpytorch.settings.min_variance``), in standardized units.
MIN_VARIANCE = 1e-10
#: The smallest outputscale a predictor folds, as a share of the noise. A fit can drive the outputscale's raw
#: parameter so low that its softplus is exactly 0 (a mirror pair of labels that a linear mean explains), and the
#: predictors divide by it; at this floor they give the mean function and a latent std of about 0 instead of nan.
#: It is far below any collapsed outputscale measured (1e-12 to 5e-10 against a noise of 3e-6 to 6e-6).
MIN_OUTPUTSCALE_TO_NOISE = 1e-12


def cached_tensor_bytes(obj: object) -> int:
    """Bytes of the distinct tensor storages held as attributes of ``obj``."""
    seen, total = set(), 0
    for v in vars(obj).values():
        if isinstance(v, torch.Tensor) and v.untyped_storage().data_ptr() not in seen:
            seen.add(v.untyped_storage().data_ptr())
            total += v.untyped_storage().nbytes()
    return total


class PredictorBase:
    """A cached posterior of ``m`` independent RBF-ARD GPs: the prior, the mean function, the scales.

    :meth:`_fold` stores, in output units: ``prior_std`` (``sqrt(outputscale + noise)``) and
    ``latent_prior_std`` (``sqrt(outputscale)``), the mean function folded to raw features
    (``loc = f @ mean_weight + mean_bias`` before the data's contribution), and the stacked prior
    variances and lower clamps a query subtracts from. Subclasses add the data: ``stacked(f)`` returns
    ``[3, m, N]`` (mean, predictive std, latent std).
    """

    def _fold(self, device, *, input_mean, input_std, target_mean, target_std, lengthscale, outputscale, noise,
              constant=None, weights=None, bias=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Stores the folded hyperparameters; returns ``(inv_scale, shift)`` ``[m, d]`` of ``a = f * inv_scale - shift``."""
        dt = torch.float64
        m = lengthscale.shape[0]
        input_mean, input_std = input_mean.to(dt), input_std.to(dt)
        target_mean, target_std = target_mean.to(dt), target_std.to(dt)
        lengthscale, outputscale, noise = lengthscale.to(dt), outputscale.to(dt), noise.to(dt)
        outputscale = torch.maximum(outputscale, noise * MIN_OUTPUTSCALE_TO_NOISE)  # an underflowed 0: no division by 0
        # a = (f - mu_x) / (sd_x * ls) = f * inv_scale - shift, per output: [m, d]
        inv_scale = 1.0 / (input_std.unsqueeze(0) * lengthscale)
        shift = input_mean.unsqueeze(0) * inv_scale
        ysd2 = target_std.square()
        self.latent_prior_var = outputscale * ysd2  # [m], output units
        self.noise_var = noise * ysd2  # [m], output units
        self.prior_std = (self.latent_prior_var + self.noise_var).sqrt()  # sqrt(outputscale + noise), [m]
        self.latent_prior_std = self.latent_prior_var.sqrt()  # sqrt(outputscale), [m]
        # mean function, folded to raw features and output units: loc = f @ W + b (+ the data's part)
        if weights is not None:
            weights, bias = weights.to(dt), bias.to(dt)
            w_raw = weights / input_std.unsqueeze(0)  # [m, d]
            self.mean_weight = (w_raw * target_std.unsqueeze(-1)).T.contiguous()  # [d, m]
            b_std = bias - (w_raw * input_mean.unsqueeze(0)).sum(-1)  # [m]
        else:
            self.mean_weight = None
            b_std = constant.to(dt) if constant is not None else torch.zeros(m, dtype=dt, device=device)
        self.mean_bias = (target_mean + target_std * b_std).unsqueeze(-1)  # [m, 1]
        # [2, m, 1] rows: predictive variance (f + noise) and latent variance; their lower clamps
        self.prior_var2 = torch.stack((self.latent_prior_var + self.noise_var, self.latent_prior_var)).unsqueeze(-1)
        self.min_var2 = torch.stack((self.noise_var, MIN_VARIANCE * ysd2)).unsqueeze(-1)
        self.mean_bias3 = self.mean_bias.unsqueeze(-1)  # [m, 1, 1]
        self._stats = (input_mean, input_std, target_mean, target_std)
        self._mean_params = (weights, bias, b_std)
        self.outputscale, self.noise = outputscale, noise
        return inv_scale, shift

    def prior_stds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(prior_std, latent_prior_std)`` expanded to ``like``'s shape ``[*batch, m]``, in its dtype and on its
        device (cached views: do not modify)."""
        return self._expanded("_prior_stds", self.prior_std, self.latent_prior_std, like)

    def heldout_stds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(heldout_std, latent_heldout_std)`` expanded to ``like``'s shape ``[*batch, m]`` (cached views, as
        :meth:`prior_stds`): the error-weighted leave-one-out stds of :meth:`heldout_reference`."""
        cached = self.__dict__.get("_heldout_stds", {}).get((like.shape, like.dtype, like.device))
        if cached is not None:  # the per-step call: no reference lookup
            return cached
        reference = self.heldout_reference()
        return self._expanded("_heldout_stds", reference[0], reference[1], like)

    def _expanded(self, name: str, first: torch.Tensor, second: torch.Tensor,
                  like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(first, second)`` (``[m]`` each) in ``like``'s dtype and device, expanded to its shape, cached per query
        shape under ``name`` (a few shapes recur: one step, a batch)."""
        key = (like.shape, like.dtype, like.device)
        cached = self.__dict__.setdefault(name, {})
        out = cached.get(key)
        if out is None:
            if len(cached) >= 16:
                cached.clear()
            out = cached[key] = (first.to(like).expand(like.shape), second.to(like).expand(like.shape))
        return out

    def heldout_reference(self) -> torch.Tensor:  # pragma: no cover - the subclasses'
        """``[2, m]`` float64, output units: the predictive and latent stds at which the GP makes its held-out errors."""
        raise NotImplementedError

    def _residual(self, F: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
        """Standardized residuals ``[m, k]`` of targets ``Y`` ``[k, m]`` from the mean function at features ``F`` ``[k, d]``."""
        input_mean, input_std, target_mean, target_std = self._stats
        weights, bias, b_std = self._mean_params
        Ys = ((Y.to(torch.float64) - target_mean) / target_std).T  # [m, k]
        if weights is not None:
            Z = (F - input_mean) / input_std  # [k, d]
            return Ys - (Z @ weights.T + bias).T
        return Ys - b_std.unsqueeze(-1)

    def stacked(self, f: torch.Tensor) -> torch.Tensor:  # pragma: no cover - the subclasses'
        """``[3, m, N]`` float64 at features ``f`` ``[N, d]``: predictive mean, ``sqrt(var_f + noise)``, ``sqrt(var_f)``."""
        raise NotImplementedError

    def stacked_rows(self, f: torch.Tensor) -> torch.Tensor:
        """:meth:`stacked` as ``[3, N, m]`` (contiguous): one row per query point."""
        out = self.stacked(f).transpose(1, 2)
        return out if self.m == 1 else out.contiguous()

    def __call__(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loc, scale, latent_scale)`` at features ``f`` ``[N, d]``, each ``[N, m]`` float64 in output units:
        the predictive mean, ``sqrt(var_f + noise)`` and ``sqrt(var_f)``."""
        with torch.no_grad():
            out = self.stacked(f).transpose(1, 2)
        return out[0], out[1], out[2]

    def memory_bytes(self) -> int:
        """Bytes held by the cached tensors."""
        return cached_tensor_bytes(self)
