"""Plain-torch exact GP posterior with everything that does not depend on the test input precomputed.

GPyTorch's prediction caches are not used on the hot path: they go stale silently when
hyperparameters or a feature extractor change in eval mode (GPyTorch issue #1556) and
above ``max_cholesky_size`` (800 points by default) its ``fast_pred_var`` variance is
LOVE, an approximation. :class:`ExactGPPredictor` instead takes the *fitted*
hyperparameters and the training set once, and answers queries with

* the mean ``m(x) + k(x)^T alpha`` with ``alpha = (K + s2 I)^{-1} (y - m(X))``, ``O(n d)``;
* the exact latent variance ``k(x, x) - ||L^{-1} k(x)||^2`` with ``L`` the Cholesky
  factor of ``K + s2 I`` (one triangular solve, ``O(n^2)``, reading half of ``L``).

Input standardization, lengthscales, target standardization and the outputscale are
folded into the cached tensors so that a query is a handful of fused kernels.
"""
from __future__ import annotations

import math

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky

__all__ = ["ExactGPPredictor", "cached_tensor_bytes"]

#: GPyTorch's smallest variance for float64 (``gpytorch.settings.min_variance``), in standardized units.
_MIN_VARIANCE = 1e-10


class ExactGPPredictor:
    """Cached exact posterior of ``m`` independent GPs with RBF-ARD kernels, in output units.

    All arguments are float64 tensors. ``train_features`` are the GP inputs *before*
    standardization (the output of the feature step), ``train_targets`` the targets in
    output units; the standardization statistics are those fixed at fit time.

    Args:
        train_features (Tensor): ``[n, d]`` (``n`` may be 0: the predictor then returns the prior).
        train_targets (Tensor): ``[n, m]``.
        input_mean, input_std (Tensor): ``[d]`` feature standardization statistics.
        target_mean, target_std (Tensor): ``[m]`` target standardization statistics.
        lengthscale (Tensor): ``[m, d]`` lengthscales in standardized input units.
        outputscale (Tensor): ``[m]`` signal variances in standardized target units.
        noise (Tensor): ``[m]`` likelihood noise variances in standardized target units.
        constant (Tensor, optional): ``[m]`` constant mean (standardized units).
        weights (Tensor, optional): ``[m, d]`` linear-mean weights (standardized units).
        bias (Tensor, optional): ``[m]`` linear-mean bias (standardized units).
        jitter (float, optional): initial jitter for :func:`psd_safe_cholesky` if the plain
            Cholesky factorization fails (it is not added otherwise, as in GPyTorch).
        chunk_size (int): number of test points processed at once (bounds memory to
            ``m * n * chunk_size``).

    Examples:
        >>> import torch
        >>> from torchrl_devdagger.modules import ExactGPPredictor
        >>> f64 = dict(dtype=torch.float64)
        >>> X, Y = torch.randn(20, 2, **f64), torch.randn(20, 1, **f64)
        >>> pred = ExactGPPredictor(X, Y, input_mean=torch.zeros(2, **f64), input_std=torch.ones(2, **f64),
        ...     target_mean=torch.zeros(1, **f64), target_std=torch.ones(1, **f64),
        ...     lengthscale=torch.ones(1, 2, **f64), outputscale=torch.ones(1, **f64),
        ...     noise=torch.full((1,), 1e-2, **f64), constant=torch.zeros(1, **f64))
        >>> loc, scale, latent_scale = pred(torch.zeros(5, 2, **f64))
        >>> loc.shape, bool((scale > latent_scale).all())
        (torch.Size([5, 1]), True)
    """

    def __init__(
        self,
        train_features: torch.Tensor,
        train_targets: torch.Tensor,
        *,
        input_mean: torch.Tensor,
        input_std: torch.Tensor,
        target_mean: torch.Tensor,
        target_std: torch.Tensor,
        lengthscale: torch.Tensor,
        outputscale: torch.Tensor,
        noise: torch.Tensor,
        constant: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
        jitter: float | None = None,
        chunk_size: int = 2048,
    ) -> None:
        dt = torch.float64
        F = train_features.to(dt)
        n, d = F.shape
        m = lengthscale.shape[0]
        self.n, self.d, self.m = n, d, m
        self.chunk_size = int(chunk_size)
        input_mean, input_std = input_mean.to(dt), input_std.to(dt)
        target_mean, target_std = target_mean.to(dt), target_std.to(dt)
        lengthscale, outputscale, noise = lengthscale.to(dt), outputscale.to(dt), noise.to(dt)

        # a = (f - mu_x) / (sd_x * ls) = f * inv_scale - shift, per output: [m, d]
        inv_scale = 1.0 / (input_std.unsqueeze(0) * lengthscale)
        shift = input_mean.unsqueeze(0) * inv_scale
        ysd2 = target_std.square()
        self.latent_prior_var = outputscale * ysd2  # [m], output units
        self.noise_var = noise * ysd2  # [m], output units
        self.prior_std = (self.latent_prior_var + self.noise_var).sqrt()  # sqrt(outputscale + noise), [m]
        self.latent_prior_std = self.latent_prior_var.sqrt()  # sqrt(outputscale), [m]

        # mean function, folded to raw features and output units: loc = f @ W + b (+ k^T alpha)
        if weights is not None:
            weights, bias = weights.to(dt), bias.to(dt)
            w_raw = weights / input_std.unsqueeze(0)  # [m, d]
            self.mean_weight = (w_raw * target_std.unsqueeze(-1)).T.contiguous()  # [d, m]
            b_std = bias - (w_raw * input_mean.unsqueeze(0)).sum(-1)  # [m]
        else:
            self.mean_weight = None
            b_std = constant.to(dt) if constant is not None else torch.zeros(m, dtype=dt, device=F.device)
        self.mean_bias = (target_mean + target_std * b_std).unsqueeze(-1)  # [m, 1]

        # [2, m, 1] rows: predictive variance (f + noise) and latent variance; their lower clamps
        self.prior_var2 = torch.stack((self.latent_prior_var + self.noise_var, self.latent_prior_var)).unsqueeze(-1)
        self.min_var2 = torch.stack((self.noise_var, _MIN_VARIANCE * ysd2)).unsqueeze(-1)
        self.mean_bias3 = self.mean_bias.unsqueeze(-1)  # [m, 1, 1]

        if n == 0:
            self.A = None
            return

        A = F.unsqueeze(0) * inv_scale.unsqueeze(1) - shift.unsqueeze(1)  # [m, n, d]
        center = A.mean(1, keepdim=True)  # [m, 1, d]; centring keeps the quadratic expansion accurate
        A = A - center
        # queries use the direct (cancellation-free) distance of points scaled by 1/sqrt(2), so that
        # the kernel is exp(-|a - A|^2) without a multiplication by -0.5
        h = math.sqrt(0.5)
        self.A = (A * h).contiguous()
        self.neg_shift = -(shift.unsqueeze(1) + center) * h  # [m, 1, d]
        self.inv_scale = inv_scale.unsqueeze(1) * h  # [m, 1, d]
        sqn = A.square().sum(-1)  # [m, n]
        self.neg_sqn = (-0.5 * sqn).unsqueeze(-1).contiguous()  # -|A / sqrt(2)|^2, [m, n, 1]

        sq = (sqn.unsqueeze(-1) + sqn.unsqueeze(-2) - 2.0 * A @ A.transpose(-1, -2)).clamp_min_(0.0)
        sq.diagonal(dim1=-2, dim2=-1).fill_(0.0)
        K = sq.mul_(-0.5).exp_().mul_(outputscale.view(m, 1, 1))
        K.diagonal(dim1=-2, dim2=-1).add_(noise.view(m, 1))
        L = psd_safe_cholesky(K, jitter=jitter)
        del K, sq

        # kept for append(): standardization, mean function and kernel scales
        self._stats = (input_mean, input_std, target_mean, target_std)
        self._mean_params = (weights, bias, b_std)
        self.outputscale, self.noise = outputscale, noise
        self.scale_out = target_std * outputscale  # [m]
        self.r = self._residual(F, train_targets)  # [m, n], standardized residual from the mean function
        self._set_factor(L)

    def _residual(self, F: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
        input_mean, input_std, target_mean, target_std = self._stats
        weights, bias, b_std = self._mean_params
        Ys = ((Y.to(torch.float64) - target_mean) / target_std).T  # [m, k]
        if weights is not None:
            Z = (F - input_mean) / input_std  # [k, d]
            return Ys - (Z @ weights.T + bias).T
        return Ys - b_std.unsqueeze(-1)

    def _set_factor(self, L: torch.Tensor, scaled: bool = False) -> None:
        """Caches alpha and the scaled Cholesky factor ``L / (ysd * s)``.

        ``L`` is the factor of ``K + noise I`` (standardized units), or already divided by
        ``ysd * s`` when ``scaled``.
        """
        m = self.m
        c = self.scale_out.view(m, 1, 1)
        if scaled:
            self.L = L
            alpha = torch.cholesky_solve(self.r.unsqueeze(-1), L).squeeze(-1) / c.view(m, 1).square()
        else:
            alpha = torch.cholesky_solve(self.r.unsqueeze(-1), L).squeeze(-1)  # [m, n]
            # L_scaled^{-1} u = (ysd * s) L^{-1} u, whose squared norm is subtracted from ysd^2 s
            self.L = (L / c).contiguous()
        self.alpha = (alpha * self.scale_out.unsqueeze(-1)).unsqueeze(1).contiguous()  # [m, 1, n]
        self.L2 = self.L[0] if m == 1 else None

    def append(self, train_features: torch.Tensor, train_targets: torch.Tensor) -> bool:
        """Conditions on ``k`` more training points with the same hyperparameters, in ``O(n^2 k)``.

        The Cholesky factor is extended block-wise (``L21 = K21 L11^{-T}``,
        ``L22 = chol(K22 - L21 L21^T)``) instead of being recomputed in ``O(n^3)``; the result
        equals a rebuild up to rounding. Returns False, leaving the predictor unchanged, when the
        block update is not possible (no previous data, or a non positive-definite Schur
        complement): rebuild then.
        """
        if self.A is None or train_features.shape[0] == 0:
            return self.A is not None
        F = train_features.to(torch.float64)
        k, m, n = F.shape[0], self.m, self.n
        A_new = torch.addcmul(self.neg_shift, F, self.inv_scale)  # [m, k, d], same centring and 1/sqrt(2)
        # work with the scaled factor L / c, c = ysd * s: it factors K / c^2
        c2 = self.scale_out.view(m, 1, 1).square()
        s = self.outputscale.view(m, 1, 1) / c2
        K21 = (A_new.unsqueeze(2) - self.A.unsqueeze(1)).square_().sum(-1).neg_().exp_().mul_(s)  # [m, k, n]
        K22 = (A_new.unsqueeze(2) - A_new.unsqueeze(1)).square_().sum(-1).neg_().exp_().mul_(s)  # [m, k, k]
        K22.diagonal(dim1=-2, dim2=-1).add_(self.noise.view(m, 1) / c2.view(m, 1))
        L21 = torch.linalg.solve_triangular(self.L, K21.mT, upper=False).mT  # [m, k, n]
        L22, info = torch.linalg.cholesky_ex(K22 - L21 @ L21.mT)
        if bool((info != 0).any()):
            return False
        L = torch.empty(m, n + k, n + k, dtype=self.L.dtype, device=self.L.device)
        L[:, :n, :n] = self.L
        L[:, :n, n:] = 0.0
        L[:, n:, :n] = L21
        L[:, n:, n:] = L22
        self.r = torch.cat([self.r, self._residual(F, train_targets)], -1)
        self.A = torch.cat([self.A, A_new], 1).contiguous()
        self.neg_sqn = torch.cat([self.neg_sqn, -A_new.square().sum(-1, keepdim=True)], 1).contiguous()
        self.n = n + k
        self._set_factor(L, scaled=True)
        return True

    # ------------------------------------------------------------------ queries
    def stacked(self, f: torch.Tensor) -> torch.Tensor:
        """Posterior at features ``f`` ``[N, d]`` (float32 or float64; computed in float64) as one tensor.

        Call under ``torch.no_grad()`` when ``f`` may require grad.

        Returns:
            ``[3, m, N]`` float64: predictive mean, predictive std ``sqrt(var_f + noise)`` and latent
            std ``sqrt(var_f)``, in output units.
        """
        N = f.shape[0]
        if N > self.chunk_size:
            return torch.cat([self.stacked(f[i : i + self.chunk_size]) for i in range(0, N, self.chunk_size)], -1)
        if self.A is None:
            mean = self.mean_bias3.expand(self.m, 1, N).transpose(0, 1)
            var2 = self.prior_var2.expand(2, self.m, N)
        else:
            a = torch.addcmul(self.neg_shift, f, self.inv_scale)  # [m, N, d] / sqrt(2), promoted to float64
            if N <= 4:  # direct differences: the fewest kernels for a single query, no cancellation
                u = (self.A.unsqueeze(2) - a.unsqueeze(1)).square_().sum(-1).neg_().exp_()  # [m, n, N]
            else:  # quadratic expansion, no [m, n, N, d] temporary
                t = torch.baddbmm(self.neg_sqn, self.A, a.mT, alpha=2.0)  # 2 a.A - |A|^2
                u = t.sub_(torch.linalg.vecdot(a, a).unsqueeze(1)).clamp_max_(0.0).exp_()
            # u: kernel values / outputscale, [m, n, N]
            mean = torch.baddbmm(self.mean_bias3, self.alpha, u).transpose(0, 1)  # [1, m, N]
            if self.L2 is not None:  # one output: the unbatched triangular solve is a bit faster
                v = torch.linalg.solve_triangular(self.L2, u[0], upper=False)  # [n, N]
                var2 = torch.sub(self.prior_var2, torch.linalg.vecdot(v, v, dim=0))  # [2, 1, N]
            else:
                v = torch.linalg.solve_triangular(self.L, u, upper=False)  # [m, n, N]
                var2 = torch.sub(self.prior_var2, torch.linalg.vecdot(v, v, dim=1))  # [2, m, N]
        if self.mean_weight is not None:
            mean = mean + (f.to(torch.float64) @ self.mean_weight).T.unsqueeze(0)
        std2 = var2.clamp_min(self.min_var2).sqrt_()
        return torch.cat((mean, std2), 0)

    def __call__(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Posterior at features ``f`` ``[N, d]``.

        Returns:
            ``(loc, scale, latent_scale)``, each ``[N, m]`` float64 in output units: the
            predictive mean, the std of the predictive distribution of the targets
            ``sqrt(var_f + noise)`` and the std of the latent function ``sqrt(var_f)``.
        """
        with torch.no_grad():
            out = self.stacked(f).transpose(1, 2)
        return out[0], out[1], out[2]


    def memory_bytes(self) -> int:
        """Bytes held by the cached tensors (dominated by the ``m * n^2`` Cholesky factor)."""
        return cached_tensor_bytes(self)


def cached_tensor_bytes(obj: object) -> int:
    """Bytes of the distinct tensor storages held as attributes of ``obj``."""
    seen, total = set(), 0
    for v in vars(obj).values():
        if isinstance(v, torch.Tensor) and v.untyped_storage().data_ptr() not in seen:
            seen.add(v.untyped_storage().data_ptr())
            total += v.untyped_storage().nbytes()
    return total
