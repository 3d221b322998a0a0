"""Plain-torch SGPR (Titsias) posterior of the novice's batch-independent GP, in output units.

Above ``GPPolicy(max_exact_points=...)`` the novice replaces its exact posterior by the
collapsed variational (SGPR) posterior of Titsias (2009) on ``M`` inducing inputs ``Z``,
the one GPyTorch's :class:`~gpytorch.kernels.InducingPointKernel` defines. With ``R`` the
kernel divided by its outputscale ``s``, ``Lm = chol(R_ZZ + eps I)``, ``G = Lm^{-1} R_ZX``
(``[M, n]``), ``B = I + (s / noise) G G^T`` and ``LB = chol(B)``:

* mean ``m(x) + u^T w`` with ``u = R_Zx`` and ``w = (s / noise) Lm^{-T} B^{-1} G r``
  (``r = y - m(X)``), ``O(M d)`` per query;
* latent variance ``s (1 - |Lm^{-1} u|^2 + |LB^{-1} Lm^{-1} u|^2)``: two ``M x M``
  triangular solves per query, ``O(M^2)``, independent of ``n``.

The cache build is ``O(n M^2)`` (processed in chunks of the training set); :meth:`append`
adds ``k`` points in ``O(k M^2 + M^3)`` by accumulating ``G G^T`` and ``G r``.
"""
from __future__ import annotations

import math

import torch
from linear_operator.utils.cholesky import psd_safe_cholesky

from torchrl_devdagger.modules.gp.predictor_base import PredictorBase

__all__ = ["SparseGPPredictor", "INDUCING_JITTER", "kmeanspp_indices"]

#: Jitter always added to the diagonal of the inducing kernel matrix divided by the outputscale
#: (``R_ZZ + eps I``); the same value is used by the SGPR bound of the fit
#: (:func:`~torchrl_devdagger.modules.gp.model.sgpr_collapsed_bound`).
INDUCING_JITTER = 1e-6


def kmeanspp_indices(Z: torch.Tensor, num: int, seed: int) -> torch.Tensor:
    """``num`` row indices of ``Z`` ``[n, d]`` chosen by k-means++ seeding (a ``torch.Generator`` seeded by ``seed``).

    Each new index is drawn with probability proportional to the squared distance to the nearest
    index already chosen, so the choice covers the data and never repeats a point while distinct
    points remain (then the remaining picks are uniform among the unchosen rows).
    """
    n = Z.shape[0]
    if num > n:
        raise ValueError(f"kmeanspp_indices: cannot choose {num} of {n} points.")
    gen = torch.Generator().manual_seed(int(seed) % (2**63))
    Z = Z.detach().to(torch.float64).cpu()
    chosen = torch.empty(num, dtype=torch.long)
    first = int(torch.randint(n, (1,), generator=gen))
    chosen[0] = first
    d2 = (Z - Z[first]).square().sum(-1)
    taken = torch.zeros(n, dtype=torch.bool)
    taken[first] = True
    for i in range(1, num):
        w = d2.clone()
        w[taken] = 0.0
        if not bool((w > 0).any()):  # fewer distinct points than num: uniform among the rest
            w = (~taken).to(torch.float64)
        j = int(torch.multinomial(w, 1, generator=gen))
        chosen[i] = j
        taken[j] = True
        d2 = torch.minimum(d2, (Z - Z[j]).square().sum(-1))
    return chosen


class SparseGPPredictor(PredictorBase):
    """Cached SGPR posterior of ``m`` independent GPs with RBF-ARD kernels, in output units.

    Same interface as :class:`~torchrl_devdagger.modules.ExactGPPredictor` (``stacked``,
    ``__call__``, ``append``, ``prior_std``, ``latent_prior_std``, ``n``, ``memory_bytes``), with
    ``inducing_features`` ``[M, d]``: the inducing inputs in feature units (before standardization).
    All other arguments as for the exact predictor.
    """

    def __init__(
        self,
        train_features: torch.Tensor,
        train_targets: torch.Tensor,
        inducing_features: torch.Tensor,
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
        inducing_jitter: float = INDUCING_JITTER,
        chunk_size: int = 2048,
    ) -> None:
        dt = torch.float64
        F = train_features.to(dt)
        Fi = inducing_features.to(dt)
        d, M, m = F.shape[1], Fi.shape[0], lengthscale.shape[0]
        self.n, self.d, self.m, self.num_inducing = 0, d, m, M
        self.chunk_size = int(chunk_size)
        inv_scale, shift = self._fold(
            F.device, input_mean=input_mean, input_std=input_std, target_mean=target_mean, target_std=target_std,
            lengthscale=lengthscale, outputscale=outputscale, noise=noise, constant=constant, weights=weights, bias=bias,
        )

        # inducing inputs in scaled units (centred, times 1/sqrt(2): kernel / s = exp(-|a - A|^2))
        h = math.sqrt(0.5)
        Ai = Fi.unsqueeze(0) * inv_scale.unsqueeze(1) - shift.unsqueeze(1)  # [m, M, d]
        center = Ai.mean(1, keepdim=True)
        self.A = ((Ai - center) * h).contiguous()
        self.neg_shift = -(shift.unsqueeze(1) + center) * h
        self.inv_scale = inv_scale.unsqueeze(1) * h
        self.neg_sqn = -self.A.square().sum(-1, keepdim=True)  # [m, M, 1]
        Rmm = self._kernel(self.A)
        Rmm.diagonal(dim1=-2, dim2=-1).add_(inducing_jitter)
        self.Lm = psd_safe_cholesky(Rmm, jitter=jitter)  # [m, M, M], factor of R_ZZ + eps I
        self.GGt = torch.zeros(m, M, M, dtype=dt, device=F.device)
        self.Gr = torch.zeros(m, M, 1, dtype=dt, device=F.device)
        self._absorb(F, train_targets)
        self._finalize()

    # ------------------------------------------------------------------ build
    def _kernel(self, a: torch.Tensor) -> torch.Tensor:
        """``R_Za / s`` ``[m, M, N]`` for scaled points ``a`` ``[m, N, d]`` (quadratic expansion, clamped)."""
        t = torch.baddbmm(self.neg_sqn, self.A, a.mT, alpha=2.0)
        return t.sub_(torch.linalg.vecdot(a, a).unsqueeze(1)).clamp_max_(0.0).exp_()

    def _absorb(self, F: torch.Tensor, Y: torch.Tensor) -> None:
        """Adds ``G_k G_k^T`` and ``G_k r_k`` of the points ``F`` ``[k, d]`` (chunked over ``k``)."""
        k = F.shape[0]
        step = max(1, self.chunk_size)
        for i in range(0, k, step):
            f = F[i : i + step].to(torch.float64)
            a = torch.addcmul(self.neg_shift, f, self.inv_scale)  # [m, c, d]
            G = torch.linalg.solve_triangular(self.Lm, self._kernel(a), upper=False)  # [m, M, c]
            self.GGt.baddbmm_(G, G.mT)
            self.Gr.baddbmm_(G, self._residual(f, Y[i : i + step]).unsqueeze(-1))
        self.n += k

    def _finalize(self) -> None:
        m = self.m
        beta = (self.outputscale / self.noise).view(m, 1, 1)  # s / noise
        B = self.GGt * beta
        B.diagonal(dim1=-2, dim2=-1).add_(1.0)
        LB = torch.linalg.cholesky(B)  # B >= I: well conditioned
        target_std = self._stats[3]
        # mean: u^T w, w = (s / noise) Lm^{-T} B^{-1} G r, folded to output units
        w = torch.linalg.solve_triangular(self.Lm.mT, torch.cholesky_solve(self.Gr, LB), upper=True) * beta
        self.alpha = (w.squeeze(-1) * target_std.view(m, 1)).unsqueeze(1).contiguous()  # [m, 1, M]
        # variance: c^2 (1 - |Lm^{-1} u|^2 + |LB^{-1} Lm^{-1} u|^2), c^2 = s ysd^2, with the factors
        # scaled by 1/c: two triangular systems, stacked as [2, m, M, M]
        c = (self.outputscale.sqrt() * target_std).view(m, 1, 1)
        Lm_s = self.Lm / c
        self.L_pair = torch.stack((Lm_s, Lm_s @ LB)).contiguous()
        self.LB = LB

    def append(self, train_features: torch.Tensor, train_targets: torch.Tensor) -> bool:
        """Conditions on ``k`` more training points with the same hyperparameters and inducing inputs.

        ``O(k M^2 + M^3)``; equals a rebuild up to the summation order. Always returns True.
        """
        if train_features.shape[0] == 0:
            return True
        self._absorb(train_features.to(torch.float64), train_targets)
        self._finalize()
        return True

    # ------------------------------------------------------------------ queries
    def heldout_reference(self) -> torch.Tensor:
        """Not available: the leave-one-out reference needs the exact GP's factor (raises ``ValueError``)."""
        raise ValueError(
            "The held-out reference std (gate.prior=heldout, GPPolicy(heldout_std_key=...)) needs an exact GP: this "
            f"novice switched to a sparse GP past max_exact_points ({self.n} points). Set novice.max_exact_points=null "
            "or use gate.prior=total."
        )

    def stacked(self, f: torch.Tensor) -> torch.Tensor:
        """``[3, m, N]`` float64: predictive mean, ``sqrt(var_f + noise)`` and ``sqrt(var_f)`` at features ``f`` ``[N, d]``."""
        N = f.shape[0]
        if N > self.chunk_size:
            return torch.cat([self.stacked(f[i : i + self.chunk_size]) for i in range(0, N, self.chunk_size)], -1)
        a = torch.addcmul(self.neg_shift, f, self.inv_scale)  # [m, N, d]
        if N <= 4:
            u = (self.A.unsqueeze(2) - a.unsqueeze(1)).square_().sum(-1).neg_().exp_()  # [m, M, N]
        else:
            u = self._kernel(a)
        mean = torch.baddbmm(self.mean_bias3, self.alpha, u).transpose(0, 1)  # [1, m, N]
        v = torch.linalg.solve_triangular(self.L_pair, u.unsqueeze(0), upper=False)  # [2, m, M, N]
        q = torch.linalg.vecdot(v, v, dim=2)  # [2, m, N]: |Lm_s^{-1} u|^2, |(Lm_s LB)^{-1} u|^2
        var2 = self.prior_var2 - (q[0] - q[1]).unsqueeze(0)  # [2, m, N]
        if self.mean_weight is not None:
            mean = mean + (f.to(torch.float64) @ self.mean_weight).T.unsqueeze(0)
        std2 = var2.clamp_min(self.min_var2).sqrt_()
        return torch.cat((mean, std2), 0)
