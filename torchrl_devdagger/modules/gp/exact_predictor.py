"""Plain-torch exact GP posterior with everything that does not depend on the test input precomputed.

GPyTorch's prediction caches are not used on the hot path: they go stale silently when
hyperparameters or a feature extractor change in eval mode (GPyTorch issue #1556) and
above ``max_cholesky_size`` (800 points by default) its ``fast_pred_var`` variance is
LOVE, an approximation. :class:`ExactGPPredictor` instead takes the *fitted*
hyperparameters and the training set once, and answers queries with

* the mean ``m(x) + k(x)^T alpha`` with ``alpha = (K + s2 I)^{-1} (y - m(X))``, ``O(n d)``;
* the exact latent variance ``k(x, x) - ||L^{-1} k(x)||^2`` with ``L`` the Cholesky
  factor of ``K + s2 I`` (one triangular solve, ``O(n^2)``, reading half of ``L``);
* optionally (``weight_prior_std``), the variance of a linear mean's weights: with a Gaussian prior
  on the weights around their fitted values, integrating them out adds ``R^T C R`` to the latent
  variance, ``R = h(x) - G^T L^{-1} k(x)``, ``G = L^{-1} H^T``, ``C = (B^{-1} + G^T G)^{-1}``
  (Rasmussen and Williams 2006, section 2.7: explicit basis functions), ``O(n p)`` more per query.

Input standardization, lengthscales, target standardization and the outputscale are
folded into the cached tensors so that a query is a handful of fused kernels.
"""
from __future__ import annotations

import math

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky

from torchrl_devdagger.modules.gp.predictor_base import PredictorBase

__all__ = ["ExactGPPredictor"]
#: spare rows of the per-point caches when append() reallocates them: max(_MIN_SPARE, n // _SPARE_FRACTION)
_MIN_SPARE = 16
_SPARE_FRACTION = 32
_GROW_BLOCK = 256  # rows per block when the factor is copied into a larger buffer


class ExactGPPredictor(PredictorBase):
    """Cached exact posterior of ``m`` independent GPs with RBF-ARD kernels, in output units.

    All arguments are float64 tensors. ``train_features`` are the GP inputs *before*
    standardization (the output of the feature step), ``train_targets`` the targets in
    output units; the standardization statistics are those fixed at fit time.
    :meth:`append` adds points with the same hyperparameters; the per-point caches then hold
    ``capacity >= n`` rows (the extra rows are padding that does not change any result) and
    :meth:`factor` returns the Cholesky factor of the ``n`` points.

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
        weight_prior_std (float, optional): with a linear mean (``weights``), the prior std of each weight
            (and of the bias if ``basis_bias``) in standardized units, around the fitted value. The weights'
            posterior variance under that prior and the data is then added to the latent variance, so the std
            stays up along the input directions the labels do not pin down (a linear mean that explains every
            label otherwise leaves a std of ~0 everywhere). ``None``: the fitted weights are taken as exact.
        basis_bias (bool): with ``weight_prior_std``, whether the bias is a basis function too (``mean_bias``).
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
        weight_prior_std: float | None = None,
        basis_bias: bool = False,
        jitter: float | None = None,
        chunk_size: int = 2048,
    ) -> None:
        dt = torch.float64
        F = train_features.to(dt)
        n, d = F.shape
        m = lengthscale.shape[0]
        self.n, self.d, self.m = n, d, m
        self.chunk_size = int(chunk_size)
        inv_scale, shift = self._fold(
            F.device, input_mean=input_mean, input_std=input_std, target_mean=target_mean, target_std=target_std,
            lengthscale=lengthscale, outputscale=outputscale, noise=noise, constant=constant, weights=weights, bias=bias,
        )
        outputscale, noise, target_std = self.outputscale, self.noise, self._stats[3]
        self._set_weight_prior(weight_prior_std, basis_bias)

        if n == 0:
            self.A = None
            self.capacity = 0
            return

        A = F.unsqueeze(0) * inv_scale.unsqueeze(1) - shift.unsqueeze(1)  # [m, n, d]
        center = A.mean(1, keepdim=True)  # [m, 1, d]; centring keeps the quadratic expansion accurate
        A = A - center
        # batch queries use points scaled by 1/sqrt(2), so that the kernel is exp(-|a - A|^2)
        h = math.sqrt(0.5)
        self.A = (A * h).contiguous()
        self.neg_shift = -(shift.unsqueeze(1) + center) * h  # [m, 1, d]
        self.inv_scale = inv_scale.unsqueeze(1) * h  # [m, 1, d]
        sqn = A.square().sum(-1)  # [m, n]
        self.neg_sqn = (-0.5 * sqn).unsqueeze(-1).contiguous()  # -|A / sqrt(2)|^2, [m, n, 1]
        # small queries use the raw features: kernel / outputscale = exp((F - f)^2 @ w + mask),
        # w = -inv_scale^2 / 2, mask = -inf on the padding rows (0 otherwise)
        self.F = F.clone()  # [n, d]
        self.kernel_weight = (-0.5 * inv_scale.square()).T.contiguous()  # [d, m]
        self.kernel_mask = F.new_zeros(n, 1)

        sq = (sqn.unsqueeze(-1) + sqn.unsqueeze(-2) - 2.0 * A @ A.transpose(-1, -2)).clamp_min_(0.0)
        sq.diagonal(dim1=-2, dim2=-1).fill_(0.0)
        K = sq.mul_(-0.5).exp_().mul_(outputscale.view(m, 1, 1))
        K.diagonal(dim1=-2, dim2=-1).add_(noise.view(m, 1))
        L = psd_safe_cholesky(K, jitter=jitter)
        del K, sq

        self.scale_out = target_std * outputscale  # [m]
        # the factor is kept divided by c = ysd * s: L_scaled^{-1} u = c L^{-1} u, whose squared norm
        # is subtracted from ysd^2 s
        self.L = L.div_(self.scale_out.view(m, 1, 1)).contiguous()
        del L
        self.capacity = n
        r = self._residual(F, train_targets)  # [m, n], standardized residual from the mean function
        self.z = torch.linalg.solve_triangular(self.L, r.unsqueeze(-1), upper=False).squeeze(-1)  # L^{-1} r, [m, n]
        self._set_weights()

    # ------------------------------------------------------------------ factor
    # The per-point caches have ``capacity >= n`` rows: the lower triangle of ``L`` [m, capacity,
    # capacity] is the scaled factor of the n points padded with the identity (the strictly upper
    # triangle is not referenced and may be uninitialized), ``z`` and ``alpha`` are zero on the padding,
    # and the kernel of a query against a padding row is exactly 0 (``kernel_mask``, ``neg_sqn``
    # = -inf there). Solves therefore run on the whole contiguous buffer (torch copies a strided
    # view of a larger buffer before a triangular solve) and give the unpadded result; appends write
    # rows in place and reallocate only when the padding is used up.

    def _set_weight_prior(self, weight_prior_std: float | None, basis_bias: bool) -> None:
        """The prior precision ``B^{-1}`` ``[m, p]`` (diagonal, output units) of the linear mean's basis ``h(f)``."""
        self.weight_cov = self.weight_GT = self._weight_G = None
        self.basis_bias = bool(basis_bias)
        self.weight_prior_precision = None
        if weight_prior_std is None or self.mean_weight is None:
            return
        _, input_std, _, target_std = self._stats
        b = float(weight_prior_std)
        w_std = b * target_std.unsqueeze(-1) / input_std.unsqueeze(0)  # [m, d]: raw-feature weights, output units
        if self.basis_bias:
            w_std = torch.cat((w_std, (b * target_std).unsqueeze(-1)), -1)  # [m, d + 1]
        self.weight_prior_precision = w_std.square().reciprocal()
        # without data C = B: the prior variance of the mean function at f is h(f)^T B h(f)
        self.weight_cov = torch.diag_embed(w_std.square())  # [m, p, p]

    def _basis(self, f: torch.Tensor) -> torch.Tensor:
        """The linear mean's basis ``h(f)`` ``[N, p]``: the raw features, and a 1 if ``basis_bias``."""
        if f.dtype != torch.float64:
            f = f.to(torch.float64)
        return torch.cat((f, f.new_ones(f.shape[0], 1)), -1) if self.basis_bias else f

    def _weight_variance(self, f: torch.Tensor, v: torch.Tensor | None) -> torch.Tensor:
        """``R^T C R`` ``[m, N]`` at features ``f`` ``[N, d]``, ``v = L_scaled^{-1} u`` ``[m, cap, N]`` (None: no data)."""
        h = self._basis(f).T  # [p, N]
        R = h.expand(self.m, *h.shape) if v is None else h - torch.bmm(self.weight_GT, v)  # [m, p, N]
        return torch.linalg.vecdot(R, torch.bmm(self.weight_cov, R), dim=1)

    def _set_weights(self) -> None:
        """Caches ``alpha = L^{-T} z / c`` (output units) and the single-output views."""
        m = self.m
        alpha = torch.linalg.solve_triangular(self.L.mT, self.z.unsqueeze(-1), upper=True)  # [m, cap, 1]
        self.alpha = (alpha.squeeze(-1) / self.scale_out.unsqueeze(-1)).unsqueeze(1).contiguous()  # [m, 1, cap]
        if self.weight_prior_precision is not None:
            if self._weight_G is None:  # append() extends it by rows
                H = self._basis(self.F) * (self.kernel_mask == 0)  # [cap, p], 0 on the padding rows
                self._weight_G = torch.linalg.solve_triangular(self.L, self._scaled_basis(H), upper=False)
            G = self._weight_G  # [m, cap, p]
            precision = torch.diag_embed(self.weight_prior_precision) + G.mT @ G  # [m, p, p]
            self.weight_cov = torch.cholesky_inverse(torch.linalg.cholesky(precision))
            self.weight_GT = G.mT  # [m, p, cap]
            self._weight_GT1, self._weight_cov1 = self.weight_GT[0], self.weight_cov[0]  # single-output views
        if m == 1:
            self.L2 = self.L[0]
            self._alpha_row = self.alpha[0]  # [1, cap]
            self._prior_var2_1, self._min_var2_1 = self.prior_var2.view(2, 1), self.min_var2.view(2, 1)
        else:
            self.L2 = None

    def _scaled_basis(self, H: torch.Tensor) -> torch.Tensor:
        """``H / (ysd^2 s)`` ``[m, k, p]``: then ``G = L_scaled^{-1} (H / (ysd^2 s)) = L_out^{-1} H^T`` in output units
        (``L_out = ysd L = c L_scaled / s``, ``c = ysd s``)."""
        return H.expand(self.m, *H.shape) / (self.scale_out * self._stats[3]).view(self.m, 1, 1)

    def _grow(self, size: int) -> None:
        """Reallocates the per-point caches with room for ``size`` points and some spare rows."""
        m, n = self.m, self.n
        cap = size + max(_MIN_SPARE, size // _SPARE_FRACTION)
        old = self.L
        L = old.new_empty(m, cap, cap)
        # only the lower triangle is written (triangular solves never read the upper one), in blocks
        # of rows, so that most of the memory above the diagonal is never touched
        for i in range(0, cap, _GROW_BLOCK):
            j = min(i + _GROW_BLOCK, cap)
            e = min(max(i, n), j)  # rows i..e of the block hold the factor, e..j are padding
            if e > i:
                L[:, i:e, :e] = old[:, i:e, :e]
                L[:, i:e, e:j] = 0.0
            L[:, e:j, :j] = 0.0
        L.diagonal(dim1=-2, dim2=-1)[:, n:] = 1.0
        self.L = L

        def padded(t: torch.Tensor, dim: int, fill: float) -> torch.Tensor:
            shape = list(t.shape)
            shape[dim] = cap
            out = t.new_full(shape, fill)
            out.narrow(dim, 0, n).copy_(t.narrow(dim, 0, n))
            return out

        self.A = padded(self.A, 1, 0.0)
        self.neg_sqn = padded(self.neg_sqn, 1, -math.inf)
        self.F = padded(self.F, 0, 0.0)
        self.kernel_mask = padded(self.kernel_mask, 0, -math.inf)
        self.z = padded(self.z, 1, 0.0)
        if self._weight_G is not None:
            self._weight_G = padded(self._weight_G, 1, 0.0)
        self.capacity = cap

    def factor(self) -> torch.Tensor:
        """The scaled Cholesky factor ``L / (ysd * s)`` of the ``n`` points, ``[m, n, n]`` (a copy)."""
        return self.L[:, : self.n, : self.n].tril()

    def append(self, train_features: torch.Tensor, train_targets: torch.Tensor) -> bool:
        """Conditions on ``k`` more training points with the same hyperparameters, in ``O(n^2 k)``.

        The Cholesky factor is extended block-wise (``L21 = K21 L11^{-T}``,
        ``L22 = chol(K22 - L21 L21^T)``) instead of being recomputed in ``O(n^3)``, the
        forward-substitution vector ``z = L^{-1} r`` by ``z2 = L22^{-1} (r2 - L21 z1)`` and the
        weights ``alpha = L^{-T} z`` by one back substitution; the result equals a rebuild up to
        rounding. The new rows are written in place into spare rows of the caches, which are
        reallocated with ``n / 32`` (at least 16) spare rows when full. Returns False, leaving the
        predictor unchanged, when the block update is not possible (no previous data, or a non
        positive-definite Schur complement): rebuild then.
        """
        if self.A is None or train_features.shape[0] == 0:
            return self.A is not None
        F = train_features.to(torch.float64)
        k, m, n = F.shape[0], self.m, self.n
        A_new = torch.addcmul(self.neg_shift, F, self.inv_scale)  # [m, k, d], same centring and 1/sqrt(2)
        # work with the scaled factor L / c, c = ysd * s: it factors K / c^2
        c2 = self.scale_out.view(m, 1, 1).square()
        s = self.outputscale.view(m, 1, 1) / c2
        diff = A_new.unsqueeze(2) - self.A.unsqueeze(1)
        K21 = diff.square_().sum(-1).neg_().add_(self.kernel_mask.view(1, 1, -1)).exp_().mul_(s)  # [m, k, cap], 0 on padding
        K22 = (A_new.unsqueeze(2) - A_new.unsqueeze(1)).square_().sum(-1).neg_().exp_().mul_(s)  # [m, k, k]
        K22.diagonal(dim1=-2, dim2=-1).add_(self.noise.view(m, 1) / c2.view(m, 1))
        L21 = torch.linalg.solve_triangular(self.L, K21.mT, upper=False).mT  # [m, k, cap], 0 on padding
        L22, info = torch.linalg.cholesky_ex(K22.baddbmm_(L21, L21.mT, alpha=-1.0))
        if bool((info != 0).any()):
            return False
        r2 = self._residual(F, train_targets).unsqueeze(-1)  # [m, k, 1]
        z2 = torch.linalg.solve_triangular(L22, r2.baddbmm_(L21, self.z.unsqueeze(-1), alpha=-1.0), upper=False)
        if n + k > self.capacity:
            self._grow(n + k)
        new = slice(n, n + k)
        self.L[:, new, :n] = L21[..., :n]
        self.L[:, new, new] = L22
        self.A[:, new] = A_new
        self.neg_sqn[:, new] = A_new.square().sum(-1, keepdim=True).neg_()
        self.F[new] = F
        self.kernel_mask[new] = 0.0
        self.z[:, new] = z2.squeeze(-1)
        if self.weight_prior_precision is not None:  # the new rows of G = L^{-1} H^T, as for z
            H2 = self._scaled_basis(self._basis(F))
            self._weight_G[:, new] = torch.linalg.solve_triangular(
                L22, H2.baddbmm(L21[..., :n], self._weight_G[:, :n], alpha=-1.0), upper=False)
        self.n = n + k
        self._set_weights()
        return True

    # ------------------------------------------------------------------ held-out reference
    def heldout_reference(self) -> torch.Tensor:
        """The stds at which the GP makes its held-out errors: ``[2, m]`` float64 in output units (predictive, latent).

        From the leave-one-out predictions of the training points with the hyperparameters and the mean function
        fixed (Rasmussen and Williams 2006, eq. 5.12): residual ``r_i = [K^{-1} y~]_i / [K^{-1}]_ii`` and predictive
        variance ``v_i = 1 / [K^{-1}]_ii``. The reference is the error-weighted std
        ``sqrt(sum_i r_i^2 / sum_i (r_i^2 / v_i))``: the std a query needs to be as uncertain as the points where
        the held-out errors are, whatever the outputscale. The latent one uses ``v_i - noise``. Points that all
        fit exactly (every ``r_i = 0``) give ``sqrt(mean v_i)``; no data gives the prior stds. It is never below
        the floor a query's std is clamped to (``sqrt(noise)``, and GPyTorch's minimum variance for the latent
        std), so a GP whose stds all sit on the floor (a collapsed outputscale) never crosses it. Computed once per
        predictor, at its first use (``O(n^3)``; a policy uses it on its first call after a refit), and kept
        through :meth:`append`. With ``weight_prior_std`` the held-out variances include the weights' variance, as
        the queries' do (the covariance ``K + H B H^T``), and the held-out means stay the plain ones, as theirs do.
        """
        cached = self.__dict__.get("_heldout")
        if cached is not None:
            return cached
        if self.A is None or self.n == 0:
            out = torch.stack((self.prior_std, self.latent_prior_std))
        else:
            n = self.n
            L = self.factor()  # [m, n, n]: L_out / (ysd * c), L_out the factor of the kernel matrix in output units
            scale = (self._stats[3] * self.scale_out).view(self.m, 1, 1)  # ysd * c, c = ysd * s
            eye = torch.eye(n, dtype=L.dtype, device=L.device).expand_as(L)
            Li = torch.linalg.solve_triangular(L, eye, upper=False).div_(scale)  # L_out^{-1}
            z = self.z[:, :n] / self.scale_out.unsqueeze(-1)  # L_out^{-1} r, r the residuals in output units
            diag = Li.square().sum(-2)  # diag(K^{-1}), [m, n]
            a = (Li.mT @ z.unsqueeze(-1)).squeeze(-1)  # K^{-1} r
            r2 = (a / diag).square()  # held-out residuals of the mean (which the weight variance leaves as it is)
            if self.weight_GT is not None:  # the variance's covariance K + H B H^T: K^{-1} - L^{-T} G C G^T L^{-1}
                GT, C = self.weight_GT[:, :, :n], self.weight_cov  # [m, p, n], [m, p, p]
                M = GT @ Li  # [m, p, n]
                diag = diag - torch.linalg.vecdot(M, C @ M, dim=1)
            v = diag.reciprocal()  # held-out predictive variances
            floor = self.min_var2.squeeze(-1)  # [2, m]: the predictive and latent variances' clamps
            v_latent = (v - self.noise_var.unsqueeze(-1)).clamp_min(floor[1].unsqueeze(-1))
            total = r2.sum(-1)
            fits = total > 0
            tiny = torch.finfo(torch.float64).tiny
            out = torch.stack([
                torch.where(fits, (total / (r2 / var).sum(-1).clamp_min(tiny)).sqrt(), var.mean(-1).sqrt())
                for var in (v, v_latent)
            ])
            # never below the floor a query's std is clamped to: where every std sits on it (a collapsed
            # outputscale) the gate must not ask on a rounding error of the reference
            out = torch.maximum(out, floor.sqrt())
        self._heldout = out
        return out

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
        m = self.m
        if self.A is None:
            mean = self.mean_bias3.expand(m, 1, N).transpose(0, 1)
            var2 = self.prior_var2.expand(2, m, N)
            if self.weight_GT is None and self.weight_cov is not None:
                var2 = var2 + self._weight_variance(f, None)
        elif m == 1:
            return self._single_output(f).unsqueeze(1)
        else:
            u = self._kernel(f)  # [m, cap, N]
            mean = torch.baddbmm(self.mean_bias3, self.alpha, u).transpose(0, 1)  # [1, m, N]
            v = torch.linalg.solve_triangular(self.L, u, upper=False)  # [m, cap, N]
            var2 = torch.sub(self.prior_var2, torch.linalg.vecdot(v, v, dim=1))  # [2, m, N]
            if self.weight_GT is not None:
                var2 = var2 + self._weight_variance(f, v)
        if self.mean_weight is not None:
            mean = mean + (f.to(torch.float64) @ self.mean_weight).T.unsqueeze(0)
        std2 = var2.clamp_min(self.min_var2).sqrt_()
        return torch.cat((mean, std2), 0)

    def stacked_rows(self, f: torch.Tensor) -> torch.Tensor:
        """:meth:`stacked` as ``[3, N, m]``: one row per query point (the layout a policy returns)."""
        if self.m == 1 and self.A is not None and f.shape[0] <= self.chunk_size:
            return self._single_output(f).unsqueeze(-1)
        return super().stacked_rows(f)

    def _single_output(self, f: torch.Tensor) -> torch.Tensor:
        """``[3, N]`` for one output: 2-D tensors throughout, the fewest kernels for the per-step query."""
        if f.shape[0] == 1:  # the per-step query: one kernel row, one dot product, one triangular solve
            u = torch.addmm(self.kernel_mask, (self.F - f).square_(), self.kernel_weight).exp_()  # [cap, 1]
            v = torch.linalg.solve_triangular(self.L2, u, upper=False)  # [cap, 1]
            q = torch.mm(v.mT, v)  # [1, 1]
        else:
            u = self._kernel(f)[0]  # [cap, N]
            v = torch.linalg.solve_triangular(self.L2, u, upper=False)
            q = torch.linalg.vecdot(v, v, dim=0)  # [N]
        if self.weight_GT is not None:  # R = h - G^T v, [p, N]; q -= R^T C R
            R = torch.addmm(self._basis(f).T, self._weight_GT1, v, alpha=-1.0)
            q = q - torch.linalg.vecdot(R, torch.mm(self._weight_cov1, R), dim=0)
        mean = torch.addmm(self.mean_bias, self._alpha_row, u)  # [1, N]
        if self.mean_weight is not None:
            mean = mean + (f.to(torch.float64) @ self.mean_weight).T
        std2 = torch.sub(self._prior_var2_1, q).clamp_min_(self._min_var2_1).sqrt_()  # [2, N]
        return torch.cat((mean, std2), 0)

    def _kernel(self, f: torch.Tensor) -> torch.Tensor:
        """Kernel values / outputscale between the cached rows and ``f`` ``[N, d]``: ``[m, cap, N]`` (0 on padding)."""
        if f.shape[0] <= 4:  # direct differences: no cancellation, no large temporary
            t = torch.matmul((self.F.unsqueeze(1) - f).square_(), self.kernel_weight)  # [cap, N, m]
            return t.add_(self.kernel_mask.unsqueeze(-1)).exp_().permute(2, 0, 1)
        # quadratic expansion, no [cap, N, d] temporary
        a = torch.addcmul(self.neg_shift, f, self.inv_scale)  # [m, N, d] / sqrt(2), promoted to float64
        t = torch.baddbmm(self.neg_sqn, self.A, a.mT, alpha=2.0)  # 2 a.A - |A|^2
        return t.sub_(torch.linalg.vecdot(a, a).unsqueeze(1)).clamp_max_(0.0).exp_()
