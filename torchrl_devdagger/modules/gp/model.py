"""The GPyTorch exact GP of the novice: one batch-independent multi-output model.

The model is written in GPyTorch's own style (an :class:`~gpytorch.models.ExactGP`
subclass with ``mean_module``/``covar_module`` and a ``forward`` returning a
:class:`~gpytorch.distributions.MultivariateNormal`), so that its hyperparameters,
constraints and priors are GPyTorch's. It is used to *define* and *fit* the
hyperparameters; predictions in :class:`~torchrl_devdagger.modules.GPPolicy` go
through the plain-torch :class:`~torchrl_devdagger.modules.ExactGPPredictor`.

The ``m`` outputs (action dimensions) are independent GPs that share nothing but
the inputs: they are a batch of ``m`` GPs (``batch_shape=[m]``) evaluated in one
call, with targets of shape ``[m, n]``.
"""
from __future__ import annotations

import math

import gpytorch
import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.priors import LogNormalPrior
from linear_operator.utils.cholesky import psd_safe_cholesky

__all__ = [
    "BatchIndependentExactGP",
    "build_gp",
    "make_likelihood",
    "default_lengthscale_prior",
    "exact_marginal_log_likelihood",
    "sgpr_collapsed_bound",
]


def default_lengthscale_prior(input_dim: int) -> LogNormalPrior:
    """Log-normal lengthscale prior for standardized inputs, median ``sqrt(input_dim)``, log-std 1.

    Inputs of the novice are standardized (zero mean, unit std per feature), so a
    lengthscale around one (growing like ``sqrt(d)``, as the typical distance between
    points does) is a priori reasonable; the log-std of 1 keeps the prior weak
    (95% of its mass within a factor ~7 of the median).
    """
    return LogNormalPrior(loc=0.5 * math.log(max(input_dim, 1)), scale=1.0)


def make_likelihood(
    num_outputs: int,
    *,
    noise_lower_bound: float = 1e-4,
    initial_noise: float = 1e-2,
) -> gpytorch.likelihoods.GaussianLikelihood:
    """Batched Gaussian likelihood (``batch_shape=[num_outputs]``) with ``noise >= noise_lower_bound``.

    The noise is in standardized target units. A deterministic expert drives the
    noise to its lower bound, hence the bound (it keeps ``K + noise I`` well
    conditioned).
    """
    if not noise_lower_bound > 0:
        raise ValueError(f"noise_lower_bound must be > 0, got {noise_lower_bound}.")
    if not initial_noise > noise_lower_bound:
        raise ValueError(
            f"initial_noise ({initial_noise}) must be larger than noise_lower_bound ({noise_lower_bound})."
        )
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=torch.Size([num_outputs]),
        noise_constraint=GreaterThan(noise_lower_bound),
    )
    likelihood.noise = initial_noise
    return likelihood


class BatchIndependentExactGP(gpytorch.models.ExactGP):
    """Exact GP with ``m`` independent outputs as one batched model (``batch_shape=[m]``).

    ``mean_module`` is a :class:`~gpytorch.means.ConstantMean` or a
    :class:`~gpytorch.means.LinearMean`, ``covar_module`` is
    ``ScaleKernel(RBFKernel(ard_num_dims=d, batch_shape=[m]), batch_shape=[m])``.
    Training inputs are ``[n, d]`` (shared by all outputs), training targets ``[m, n]``.

    Args:
        input_dim (int): the GP input dimension ``d``.
        num_outputs (int): the number of outputs ``m``.
        likelihood (GaussianLikelihood): a likelihood with ``batch_shape=[m]``, see :func:`make_likelihood`.
        mean (str): ``"constant"`` or ``"linear"``.
        train_inputs (Tensor, optional): ``[n, d]`` training inputs.
        train_targets (Tensor, optional): ``[m, n]`` training targets.
        lengthscale_prior (Prior or None, optional): the lengthscale prior; ``"default"`` uses
            :func:`default_lengthscale_prior`.
        lengthscale_lower_bound (float): lower bound of every lengthscale.
        lengthscale_upper_bound (float, optional): upper bound of every lengthscale (an
            :class:`~gpytorch.constraints.Interval` constraint); None for no upper bound.
        initial_lengthscale (float, optional): initial lengthscale; defaults to the prior median
            (or 1 without prior).
        initial_outputscale (float): initial outputscale (signal variance).
        outputscale_lower_bound (float, optional): lower bound of the outputscale; None for any positive value.

    Examples:
        >>> import torch, gpytorch
        >>> from torchrl_devdagger.modules.gp.model import BatchIndependentExactGP, make_likelihood
        >>> lik = make_likelihood(2).double()
        >>> x, y = torch.randn(10, 3, dtype=torch.float64), torch.randn(2, 10, dtype=torch.float64)
        >>> model = BatchIndependentExactGP(3, 2, lik, train_inputs=x, train_targets=y).double()
        >>> mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
        >>> loss = -mll(model(x), y).sum()
        >>> model(x).mean.shape
        torch.Size([2, 10])
    """

    def __init__(
        self,
        input_dim: int,
        num_outputs: int,
        likelihood: gpytorch.likelihoods.GaussianLikelihood,
        *,
        mean: str = "constant",
        train_inputs: torch.Tensor | None = None,
        train_targets: torch.Tensor | None = None,
        lengthscale_prior="default",
        lengthscale_lower_bound: float = 1e-3,
        lengthscale_upper_bound: float | None = None,
        initial_lengthscale: float | None = None,
        initial_outputscale: float = 1.0,
        outputscale_lower_bound: float | None = None,
    ) -> None:
        super().__init__(train_inputs, train_targets, likelihood)
        batch_shape = torch.Size([num_outputs])
        self.input_dim = int(input_dim)
        self.num_outputs = int(num_outputs)
        self.mean_kind = mean
        if mean == "constant":
            self.mean_module = gpytorch.means.ConstantMean(batch_shape=batch_shape)
        elif mean == "linear":
            self.mean_module = gpytorch.means.LinearMean(input_size=input_dim, batch_shape=batch_shape)
            # gpytorch initializes the linear mean at random; start from the zero function instead so
            # that the cold-start prior mean is 0 and results do not depend on the global RNG.
            with torch.no_grad():
                self.mean_module.weights.zero_()
                self.mean_module.bias.zero_()
        else:
            raise ValueError(f"mean must be 'constant' or 'linear', got {mean!r}.")
        if isinstance(lengthscale_prior, str):
            if lengthscale_prior != "default":
                raise ValueError(f"lengthscale_prior must be 'default', None or a gpytorch Prior, got {lengthscale_prior!r}.")
            lengthscale_prior = default_lengthscale_prior(input_dim)
        base = gpytorch.kernels.RBFKernel(
            ard_num_dims=input_dim,
            batch_shape=batch_shape,
            lengthscale_prior=lengthscale_prior,
            lengthscale_constraint=(
                GreaterThan(lengthscale_lower_bound)
                if lengthscale_upper_bound is None
                else Interval(lengthscale_lower_bound, lengthscale_upper_bound)
            ),
        )
        if outputscale_lower_bound is not None and not 0 < outputscale_lower_bound < initial_outputscale:
            raise ValueError(
                f"outputscale_lower_bound ({outputscale_lower_bound}) must be > 0 and below initial_outputscale "
                f"({initial_outputscale})."
            )
        self.covar_module = gpytorch.kernels.ScaleKernel(
            base, batch_shape=batch_shape,
            outputscale_constraint=None if outputscale_lower_bound is None else GreaterThan(outputscale_lower_bound),
        )
        if initial_lengthscale is None:
            initial_lengthscale = math.exp(float(lengthscale_prior.loc)) if isinstance(lengthscale_prior, LogNormalPrior) else 1.0
        if lengthscale_upper_bound is not None:
            if not lengthscale_upper_bound > lengthscale_lower_bound:
                raise ValueError(
                    f"lengthscale_upper_bound ({lengthscale_upper_bound}) must exceed lengthscale_lower_bound "
                    f"({lengthscale_lower_bound})."
                )
            lo, hi = math.log(lengthscale_lower_bound), math.log(lengthscale_upper_bound)
            initial_lengthscale = min(max(float(initial_lengthscale), math.exp(lo + 0.01 * (hi - lo))), math.exp(hi - 0.01 * (hi - lo)))
        base.lengthscale = max(float(initial_lengthscale), 2 * lengthscale_lower_bound)
        self.covar_module.outputscale = float(initial_outputscale)

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        mean_x = self.mean_module(x)
        covar_x = self.covar_module(x)
        return gpytorch.distributions.MultivariateNormal(mean_x, covar_x)

    # ------------------------------------------------------------------ hyperparameters as tensors
    def hyperparameters(self) -> dict[str, torch.Tensor]:
        """The hyperparameters in the model's (standardized) units, as differentiable tensors.

        Returns a dict with ``lengthscale`` ``[m, d]``, ``outputscale`` ``[m]``, ``noise`` ``[m]``
        and either ``constant`` ``[m]`` (constant mean) or ``weights`` ``[m, d]`` and ``bias`` ``[m]``
        (linear mean).
        """
        m = self.num_outputs
        out = {
            "lengthscale": self.covar_module.base_kernel.lengthscale.reshape(m, self.input_dim),
            "outputscale": self.covar_module.outputscale.reshape(m),
            "noise": self.likelihood.noise.reshape(m),
        }
        if self.mean_kind == "constant":
            out["constant"] = self.mean_module.constant.reshape(m)
        else:
            out["weights"] = self.mean_module.weights.reshape(m, self.input_dim)
            out["bias"] = self.mean_module.bias.reshape(m)
        return out


def build_gp(options, input_dim: int, action_dim: int) -> BatchIndependentExactGP:
    """The float64 model of a :class:`~torchrl_devdagger.modules.GPPolicy` with ``options`` (a ``GPConfig``), before any fit.

    Its likelihood, mean, kernel, constraints and initial hyperparameters (``initial_noise``,
    ``initial_outputscale``, ``initial_lengthscale``: one value or one per input) are the options';
    a linear mean through the origin (``mean_bias=false``) has its offset frozen. A fit that starts
    afresh (``restart_collapsed``) copies its initial values from such a model.
    """
    likelihood = make_likelihood(action_dim, noise_lower_bound=options.noise_lower_bound, initial_noise=options.initial_noise)
    gp = BatchIndependentExactGP(
        input_dim, action_dim, likelihood, mean=options.mean, lengthscale_prior=options.lengthscale_prior,
        lengthscale_lower_bound=options.lengthscale_lower_bound, lengthscale_upper_bound=options.lengthscale_upper_bound,
        initial_outputscale=options.initial_outputscale, outputscale_lower_bound=options.outputscale_lower_bound,
    ).to(torch.float64)
    if options.initial_lengthscale is not None:
        kernel = gp.covar_module.base_kernel
        values = torch.as_tensor(options.initial_lengthscale, dtype=torch.float64).reshape(-1)
        kernel.lengthscale = values.expand(input_dim).expand_as(kernel.lengthscale).clone()
    if options.mean == "linear" and not options.mean_bias:
        # a frozen offset: fits optimize only parameters that require grad, and the rescaling for
        # new statistics keeps its output-unit value (0)
        gp.mean_module.bias.requires_grad_(False)
    return gp.eval()


# ---------------------------------------------------------------------------------------- objective
class _RBFGaussianNegLogLik(torch.autograd.Function):
    r"""Negative log evidence of ``m`` batched RBF-ARD GPs with analytic gradients.

    For ``K = s exp(-0.5 S) + noise I`` with ``S_ij = |(z_i - z_j) / l|^2`` and residual
    ``r = y - mean(Z)``, returns ``0.5 r^T K^{-1} r + 0.5 log|K| + 0.5 n log(2 pi)`` per output.
    With ``W = 0.5 (K^{-1} - alpha alpha^T)`` (``alpha = K^{-1} r``) the gradients are
    ``d/dnoise = tr W``, ``d/ds = <W, R>``, and with ``M = s W o R`` and ``A = Z / l``,
    ``d/dl_k = (2 / l_k) sum_i A_ik (A_ik (M 1)_i - (M A)_ik)``,
    ``d/dZ = -2 (A o (M 1) - M A) / l``: one ``cholesky_inverse`` and a few ``O(n^2)`` passes,
    instead of back-propagating through ``torch.linalg.cholesky`` and the kernel construction
    (what GPyTorch's exact MLL does when it uses a Cholesky factorization).
    """

    @staticmethod
    def forward(ctx, Z, lengthscale, outputscale, noise, r, jitter):  # noqa: D401
        m, n = r.shape
        A = Z.unsqueeze(0) / lengthscale.unsqueeze(-2)  # [m, n, d]
        A = A - A.mean(-2, keepdim=True)  # distances are translation invariant; centring helps rounding
        sqn = A.square().sum(-1)  # [m, n]
        S = torch.baddbmm(sqn.unsqueeze(-1), A, A.transpose(-1, -2), alpha=-2.0)
        S.add_(sqn.unsqueeze(-2)).clamp_min_(0.0)
        R = S.mul_(-0.5).exp_()  # [m, n, n], kernel / outputscale
        K = R * outputscale.view(m, 1, 1)
        K.diagonal(dim1=-2, dim2=-1).add_(noise.view(m, 1))
        L = psd_safe_cholesky(K, jitter=jitter)
        del K
        alpha = torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)  # [m, n]
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        nll = 0.5 * ((r * alpha).sum(-1) + logdet + n * _LOG_2PI)
        ctx.save_for_backward(L, alpha, R, A, lengthscale, outputscale)
        return nll

    @staticmethod
    def backward(ctx, grad):
        L, alpha, R, A, lengthscale, outputscale = ctx.saved_tensors
        m = alpha.shape[0]
        need_Z, need_ls, need_s, need_noise, need_r, _ = ctx.needs_input_grad
        g_Z = g_ls = g_s = g_noise = g_r = None
        if need_r:
            g_r = grad.unsqueeze(-1) * alpha
        if need_Z or need_ls or need_s or need_noise:
            W = torch.cholesky_inverse(L)
            W.sub_(alpha.unsqueeze(-1) * alpha.unsqueeze(-2)).mul_(0.5 * grad.view(m, 1, 1))
            if need_noise:
                g_noise = W.diagonal(dim1=-2, dim2=-1).sum(-1)
            M = W.mul_(R)  # W o R
            if need_s:
                g_s = M.sum((-2, -1))
            if need_Z or need_ls:
                M.mul_(outputscale.view(m, 1, 1))  # s W o R
                rows = M.sum(-1, keepdim=True)  # [m, n, 1]
                T = A * rows - M @ A  # [m, n, d]
                if need_ls:
                    g_ls = 2.0 * (A * T).sum(-2) / lengthscale
                if need_Z:
                    g_Z = (-2.0 * T / lengthscale.unsqueeze(-2)).sum(0)
        return g_Z, g_ls, g_s, g_noise, g_r, None


_LOG_2PI = math.log(2 * math.pi)


def exact_marginal_log_likelihood(
    model: BatchIndependentExactGP,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    *,
    jitter: float | None = None,
) -> torch.Tensor:
    """Exact marginal log-likelihood per output: the same value as GPyTorch's, with an analytic gradient.

    Returns ``ExactMarginalLogLikelihood(model.likelihood, model)(model(inputs), targets)``
    (log evidence plus the log densities of the model's priors, divided by ``n``), shape
    ``[m]``, differentiable w.r.t. the model's hyperparameters (and ``inputs``). The kernel
    matrix is built from the model's (constrained) hyperparameters and the gradient of the
    Gaussian log evidence is analytic (see :class:`_RBFGaussianNegLogLik`). The test suite checks
    value and gradients against GPyTorch's ``ExactMarginalLogLikelihood``.

    Args:
        model (BatchIndependentExactGP): the model (its likelihood is ``model.likelihood``).
        inputs (Tensor): ``[n, d]`` standardized training inputs.
        targets (Tensor): ``[m, n]`` standardized training targets.
        jitter (float, optional): initial jitter of :func:`psd_safe_cholesky`, used only if the
            plain factorization fails (raises :class:`~linear_operator.utils.errors.NotPSDError`
            after three escalating tries, like GPyTorch).

    Examples:
        >>> import torch, gpytorch
        >>> from torchrl_devdagger.modules.gp.model import BatchIndependentExactGP, make_likelihood
        >>> from torchrl_devdagger.modules.gp.model import exact_marginal_log_likelihood
        >>> lik = make_likelihood(1).double()
        >>> x, y = torch.randn(20, 2, dtype=torch.float64), torch.randn(1, 20, dtype=torch.float64)
        >>> model = BatchIndependentExactGP(2, 1, lik, train_inputs=x, train_targets=y).double().train()
        >>> ref = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)(model(x), y)
        >>> bool(torch.allclose(exact_marginal_log_likelihood(model, x, y), ref))
        True
    """
    hp = model.hyperparameters()
    r = targets - model.mean_module(inputs)
    res = -_RBFGaussianNegLogLik.apply(inputs, hp["lengthscale"], hp["outputscale"], hp["noise"], r, jitter)
    for added_loss_term in model.added_loss_terms():
        res = res + added_loss_term.loss(inputs)
    for _, module, prior, closure, _ in model.named_priors():
        prior_term = prior.log_prob(closure(module))
        res = res + prior_term.view(*prior_term.shape[: res.ndim], -1).sum(dim=-1)
    return res / targets.shape[-1]


def sgpr_collapsed_bound(
    model: BatchIndependentExactGP,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    inducing: torch.Tensor,
    *,
    jitter: float | None = None,
    inducing_jitter: float = 1e-6,
) -> torch.Tensor:
    r"""Titsias' collapsed SGPR evidence lower bound per output (plus the priors), divided by ``n``.

    The objective of GPyTorch's :class:`~gpytorch.kernels.InducingPointKernel` under an
    ``ExactMarginalLogLikelihood``: ``log N(y | m(X), Q + noise I) - tr(K - Q) / (2 noise)`` with
    ``Q = K_XZ K_ZZ^{-1} K_ZX`` on the inducing inputs ``Z``, plus the log densities of the model's
    priors, divided by ``n``, shape ``[m]``, differentiable (autograd) w.r.t. the hyperparameters
    and ``inducing``. ``O(n M^2)``: with ``R`` the kernel over the outputscale ``s``,
    ``Lm = chol(R_ZZ + inducing_jitter I)``, ``G = Lm^{-1} R_ZX`` and ``B = I + (s / noise) G G^T``.

    Args:
        model (BatchIndependentExactGP): supplies the kernel, mean, likelihood and priors.
        inputs (Tensor): ``[n, d]`` standardized training inputs.
        targets (Tensor): ``[m, n]`` standardized training targets.
        inducing (Tensor): ``[M, d]`` inducing inputs (standardized units), shared by the outputs.
        jitter (float, optional): initial jitter of :func:`psd_safe_cholesky` for ``R_ZZ``, used
            only if its factorization fails.
        inducing_jitter (float): jitter always added to ``R_ZZ`` (relative to the outputscale).
    """
    hp = model.hyperparameters()
    ls, s, noise = hp["lengthscale"], hp["outputscale"], hp["noise"]
    m, n = targets.shape
    M = inducing.shape[0]
    r = targets - model.mean_module(inputs)  # [m, n]
    A = inputs.unsqueeze(0) / ls.unsqueeze(-2)  # [m, n, d]
    Ai = inducing.unsqueeze(0) / ls.unsqueeze(-2)  # [m, M, d]
    center = A.mean(-2, keepdim=True).detach()  # translation invariance; centring helps rounding
    A, Ai = A - center, Ai - center
    sqA, sqI = A.square().sum(-1), Ai.square().sum(-1)
    Rmn = torch.baddbmm(sqI.unsqueeze(-1) + sqA.unsqueeze(-2), Ai, A.mT, alpha=-2.0).clamp_min(0.0).mul(-0.5).exp()
    Rmm = torch.baddbmm(sqI.unsqueeze(-1) + sqI.unsqueeze(-2), Ai, Ai.mT, alpha=-2.0).clamp_min(0.0).mul(-0.5).exp()
    eye = torch.eye(M, dtype=Rmm.dtype, device=Rmm.device)
    Lm = psd_safe_cholesky(Rmm + inducing_jitter * eye, jitter=jitter)
    G = torch.linalg.solve_triangular(Lm, Rmn, upper=False)  # [m, M, n]
    GGt = G @ G.mT
    beta = (s / noise).view(m, 1, 1)
    LB = torch.linalg.cholesky(eye + beta * GGt)
    c = torch.linalg.solve_triangular(LB, G @ r.unsqueeze(-1), upper=False).squeeze(-1)  # [m, M]
    c = c * (s.sqrt() / noise).view(m, 1)
    logdet_B = 2.0 * torch.log(torch.diagonal(LB, dim1=-2, dim2=-1)).sum(-1)
    trace_gap = n * s - s * torch.diagonal(GGt, dim1=-2, dim2=-1).sum(-1)  # tr(K - Q) >= 0
    res = -0.5 * (
        n * _LOG_2PI + logdet_B + n * torch.log(noise) + r.square().sum(-1) / noise - c.square().sum(-1) + trace_gap / noise
    )
    for _, module, prior, closure, _ in model.named_priors():
        prior_term = prior.log_prob(closure(module))
        res = res + prior_term.view(*prior_term.shape[: res.ndim], -1).sum(dim=-1)
    return res / n
