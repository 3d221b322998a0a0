"""Fitting a GP novice's hyperparameters: exact marginal likelihood (or SGPR bound), L-BFGS with Adam as fallback.

:func:`fit_hyperparameters` is what :meth:`GPPolicy.fit <torchrl_devdagger.modules.GPPolicy.fit>` runs.
A numerical failure never raises: the previous hyperparameters and statistics stay, a
:class:`GPFitWarning` says why and the :class:`FitResult` has ``success=False``.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Any, Callable

import gpytorch
import torch
from linear_operator.utils.errors import NotPSDError
from torch import nn

from torchrl_devdagger.modules.gp.inducing import choose_inducing_inputs
from torchrl_devdagger.modules.gp.model import build_gp, exact_marginal_log_likelihood, sgpr_collapsed_bound
from torchrl_devdagger.modules.gp.sparse_predictor import INDUCING_JITTER
from torchrl_devdagger.modules.gp.standardization import (
    STATISTICS,
    input_statistics,
    rescale_hyperparameters,
    target_statistics,
)
from torchrl_devdagger.modules.gp.training_set import short_error, training_features

__all__ = [
    "FitResult",
    "GPFitWarning",
    "OptimizerFailed",
    "collapsed_outputs",
    "fit_hyperparameters",
    "fit_subset_indices",
    "mll_loss",
    "optimize",
    "restore_parameters",
]

_SUBSET_SEED = 0x5EED_5B5E7  # base seed of the fit_subset draws (combined with num_fits and n)
_OPTIMIZERS = ("lbfgs", "adam")
_OBJECTIVES = ("fast", "gpytorch")


class GPFitWarning(UserWarning):
    """Warned when an optimizer attempt of a GP fit fails (the fit never raises for that)."""


class OptimizerFailed(RuntimeError):
    """An optimizer attempt failed in a way that a larger jitter would not fix."""


@dataclass
class FitResult:
    """Outcome of :meth:`GPPolicy.fit <torchrl_devdagger.modules.GPPolicy.fit>`.

    Attributes:
        success (bool): whether new hyperparameters were accepted (on failure the previous ones stay).
        loss (float): final negative MLL per data point (summed over outputs, prior terms included; for a
            sparse GP the negative SGPR bound); ``nan`` on failure.
        iterations (int): optimizer iterations of the accepted attempt (0 on failure).
        evaluations (int): objective evaluations over all attempts.
        seconds (float): wall-clock time of the whole call.
        message (str): what happened, including every failed attempt.
        optimizer (str or None): ``"lbfgs"`` or ``"adam"`` for the accepted attempt.
        jitter (float or None): Cholesky jitter of the accepted attempt.
        n_data (int): number of training points.
        converged (bool): whether L-BFGS stopped on its tolerances before its iteration limit.
        subset_size (int or None): points whose MLL was maximized (``fit_subset``), None for all.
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


def fit_subset_indices(policy, n: int | None = None) -> torch.Tensor | None:
    """The training rows the next fit maximizes the MLL of (``fit_subset``), or None for all.

    Sorted ``[fit_subset]`` indices into the first ``n`` (default ``n_data``) rows, drawn without
    replacement by a generator seeded from a fixed seed, ``num_fits`` and ``n``: a function of the
    ``state_dict``, so a resumed run draws what the original would have.
    """
    n = policy.n_data if n is None else int(n)
    size = policy.options.fit_subset
    if size is None or n <= size:
        return None
    seed = (_SUBSET_SEED + 1_000_003 * int(policy.num_fits) + n) % (2**63)
    gen = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=gen)[:size].sort().values.to(policy.device)


def collapsed_outputs(gp) -> torch.Tensor:
    """``[m]`` bool: the outputs of ``gp`` that explain everything as noise or have a constant kernel.

    An output has collapsed when its outputscale is below 1e-3 of its noise variance, or when its
    shortest lengthscale exceeds ``100 * sqrt(d)`` standardized units (the kernel is then flat over
    the data). Both are optima of the marginal likelihood with an almost zero gradient, which a
    warm-started fit does not leave.
    """
    hp = gp.hyperparameters()
    with torch.no_grad():
        d = hp["lengthscale"].shape[-1]
        return (hp["outputscale"] < 1e-3 * hp["noise"]) | (hp["lengthscale"].min(-1).values > 100.0 * math.sqrt(d))


def _restart_collapsed(policy, params, Z, Yt, jitter: float, objective: str, warm_loss: float) -> tuple[float, str] | None:
    """Re-fits the collapsed outputs of a warm-started fit from the initial hyperparameters (``restart_collapsed``).

    Each collapsed output keeps the fresh fit if its marginal likelihood (on the same points) is
    higher, else the warm one; the other outputs keep the warm fit. Returns ``(loss, message)`` of
    the outcome (``warm_loss`` if the restart failed), or None when no output had collapsed.
    """
    gp = policy.gp
    # an output whose targets are all equal has nothing but noise to explain (mountain car's idle action): a fresh
    # fit would collapse again, so it is left as it is
    which = collapsed_outputs(gp) & (Yt.amax(-1) > Yt.amin(-1)).to(Yt.device)
    if not bool(which.any()) or any(p.dim() == 0 or p.shape[0] != which.numel() for p in params):
        return None
    warm = [p.detach().clone() for p in params]
    outputs = which.nonzero().flatten().tolist()
    try:  # a numerical failure keeps the warm fit: fit() never raises for one
        with torch.no_grad():
            warm_mll = exact_marginal_log_likelihood(gp, Z, Yt, jitter=jitter)
            fresh = build_gp(policy.options, policy.input_dim, policy.action_dim).to(Z.device)
            for p, q in zip(params, (q for q in fresh.parameters() if q.requires_grad)):
                p.copy_(q)
        optimize(
            lambda: mll_loss(gp, Z, Yt, jitter, objective), params, method="lbfgs",
            iterations=policy.options.fit_iterations, tolerance_grad=policy.options.fit_tolerance_grad,
            tolerance_change=policy.options.fit_tolerance_change,
        )
        with torch.no_grad():
            fresh_mll = exact_marginal_log_likelihood(gp, Z, Yt, jitter=jitter)
    except (NotPSDError, OptimizerFailed, RuntimeError, ValueError, ArithmeticError) as err:
        restore_parameters(params, warm)
        return warm_loss, f"restart of collapsed output(s) {outputs} failed ({short_error(err)}), kept the warm fit"
    keep = which & torch.isfinite(fresh_mll) & (fresh_mll > warm_mll)
    with torch.no_grad():
        for p, w in zip(params, warm):
            p.copy_(torch.where(keep.view(-1, *([1] * (p.dim() - 1))), p, w))
        final = torch.where(keep, fresh_mll, warm_mll)
    kept = keep.nonzero().flatten().tolist()
    return -float(final.sum()), (
        f"collapsed output(s) {outputs} re-fitted from the initial hyperparameters: "
        + (f"the fresh fit kept for {kept} (MLL per point {warm_mll[keep].tolist()} -> {fresh_mll[keep].tolist()})"
           if kept else "the warm fit was better")
    )


def _prior_parameters(policy) -> dict[str, torch.Tensor]:
    """The initial values of the per-output kernel and noise parameters of ``policy``'s GP, by name (not the mean's)."""
    fresh = build_gp(policy.options, policy.input_dim, policy.action_dim)
    m = policy.action_dim
    return {name: p.detach().to(policy.train_targets) for name, p in fresh.named_parameters()
            if not name.startswith("mean_module") and p.dim() > 0 and p.shape[0] == m}


def _set_prior(gp, prior: dict[str, torch.Tensor], which: torch.Tensor) -> None:
    """Copies the ``prior`` values into the outputs ``which`` (``[m]`` bool) of ``gp`` (no grad)."""
    with torch.no_grad():
        for name, p in gp.named_parameters():
            if name in prior:
                p.copy_(torch.where(which.view(-1, *([1] * (p.dim() - 1))), prior[name], p))


def _at_prior(gp, prior: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[m]`` bool: the outputs of ``gp`` whose kernel and noise parameters are exactly the ``prior`` values."""
    same = None
    for name, p in gp.named_parameters():
        if name in prior:
            eq = (p.detach() == prior[name]).reshape(p.shape[0], -1).all(-1)
            same = eq if same is None else same & eq
    return same


def keep_prior_for_constant_outputs(policy, Y: torch.Tensor, prior: dict[str, torch.Tensor] | None = None) -> list[int]:
    """Gives each output of ``policy`` whose targets ``Y`` ``[n, m]`` are all equal (to rounding) the initial
    outputscale, lengthscales and noise (``constant_outputs="prior"``); its mean keeps the fit. Returns those outputs.

    The marginal likelihood of labels that never vary is highest with no signal at all (outputscale ~0), which makes
    the output's std ~0 everywhere. With the prior's hyperparameters the std is small only near the labelled states.
    ``prior``: the initial values, if already built.
    """
    constant = Y.amax(0) - Y.amin(0) <= 1e-12 * Y.abs().amax(0).clamp_min(1.0)
    outputs = constant.nonzero().flatten().tolist()
    if outputs:
        _set_prior(policy.gp, _prior_parameters(policy) if prior is None else prior, constant)
    return outputs


def restore_parameters(params: list[torch.Tensor], values: list[torch.Tensor]) -> None:
    """Copies ``values`` into ``params`` (no grad)."""
    with torch.no_grad():
        for p, v in zip(params, values):
            p.copy_(v)


def mll_loss(gp, Z: torch.Tensor, Yt: torch.Tensor, jitter: float, objective: str, inducing: torch.Tensor | None = None) -> torch.Tensor:
    """Negative exact MLL (``"fast"``, ``"gpytorch"``) or SGPR bound (``"sparse"``) per point, summed over outputs.

    ``Z`` ``[n, d]`` are standardized inputs, ``Yt`` ``[m, n]`` standardized targets.
    """
    if objective == "sparse":
        return -sgpr_collapsed_bound(gp, Z, Yt, inducing, jitter=jitter, inducing_jitter=INDUCING_JITTER).sum()
    if objective == "fast":
        return -exact_marginal_log_likelihood(gp, Z, Yt, jitter=jitter).sum()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(gp.likelihood, gp)
    with gpytorch.settings.cholesky_jitter(float_value=jitter, double_value=jitter), gpytorch.settings.max_cholesky_size(10**9):
        return -mll(gp(Z), Yt).sum()


def optimize(
    loss_fn: Callable[[], torch.Tensor],
    params: list[torch.Tensor],
    *,
    method: str,
    iterations: int,
    tolerance_grad: float,
    tolerance_change: float,
    adam_iterations: int = 150,
    adam_lr: float = 0.05,
    evaluations: list[int] | None = None,
) -> tuple[float, int]:
    """Minimizes ``loss_fn()`` over ``params`` with L-BFGS (strong Wolfe) or Adam; returns ``(loss, iterations)``.

    Raises :class:`OptimizerFailed` on a non-finite loss, gradient or result, or an L-BFGS line search that
    increased the loss or made no progress; ``NotPSDError`` propagates (a larger jitter may help).
    ``evaluations[0]`` counts the objective evaluations.
    """
    evaluations = [0] if evaluations is None else evaluations
    state = {"first": None, "first_grad": None}
    records: list[tuple[float, list[torch.Tensor]]] = []  # (loss, parameters) of every evaluation

    def closure():
        opt.zero_grad(set_to_none=False)
        loss = loss_fn()
        evaluations[0] += 1
        if not torch.isfinite(loss):
            raise OptimizerFailed(f"non-finite loss ({loss.item()})")
        loss.backward()
        for p in params:
            if p.grad is not None and not torch.isfinite(p.grad).all():
                raise OptimizerFailed("non-finite gradient")
        if state["first"] is None:
            state["first"] = loss.item()
            state["first_grad"] = max(float(p.grad.abs().max()) for p in params if p.grad is not None)
        records.append((loss.item(), [p.detach().clone() for p in params]))
        return loss

    if method == "lbfgs":
        opt = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=max(1, iterations),
            max_eval=int(1.5 * iterations) + 2,
            tolerance_grad=tolerance_grad,
            tolerance_change=tolerance_change,
            history_size=20,
            line_search_fn="strong_wolfe",
        )
        opt.step(closure)
        iters = int(opt.state[opt._params[0]].get("n_iter", 0))
    else:
        opt = torch.optim.Adam(params, lr=adam_lr)
        best, best_vals = math.inf, None
        iters = 0
        for _ in range(max(1, adam_iterations)):
            try:
                loss = closure().item()
            except (OptimizerFailed, NotPSDError):
                if best_vals is None:
                    raise
                break  # keep the best point seen so far
            if loss < best:
                best, best_vals = loss, [p.detach().clone() for p in params]
            opt.step()
            iters += 1
        try:
            with torch.no_grad():
                final = loss_fn().item()
        except NotPSDError:
            final = math.nan
        evaluations[0] += 1
        if best_vals is not None and not (math.isfinite(final) and final <= best):
            restore_parameters(params, best_vals)
    for p in params:
        if not torch.isfinite(p).all():
            raise OptimizerFailed("non-finite hyperparameters after the optimizer step")
    final = None
    for loss_value, values in reversed(records[-4:]):  # L-BFGS ends at an evaluated point
        if all(torch.equal(p, v) for p, v in zip(params, values)):
            final = loss_value
            break
    if final is None:
        with torch.no_grad():
            final = loss_fn().item()
        evaluations[0] += 1
    if not math.isfinite(final):
        raise OptimizerFailed(f"non-finite final loss ({final})")
    first = state["first"]
    if first is not None:
        tol = 1e-9 * max(1.0, abs(first))
        if final > first + tol:
            raise OptimizerFailed(f"{method} increased the loss from {first:.6g} to {final:.6g} (line search failed)")
        if method == "lbfgs" and final >= first - tol and state["first_grad"] > 100 * tolerance_grad and iterations > 0:
            raise OptimizerFailed(
                f"line search failed: no progress from loss {first:.6g} with gradient max-abs {state['first_grad']:.3g}"
            )
    return final, iters


def fit_hyperparameters(
    policy,
    iterations: int | None = None,
    *,
    optimizer: str = "lbfgs",
    objective: str | None = None,
    features: torch.Tensor | None = None,
) -> FitResult:
    """Maximizes the marginal likelihood of ``policy``'s training set over its GP hyperparameters (warm start).

    The standardization statistics are recomputed from the data first (the previous hyperparameters
    re-expressed in the new units). L-BFGS runs from the current hyperparameters; a Cholesky failure
    is retried with the next jitter level, any other failure falls back to Adam. With ``fit_subset``
    and more points, the objective is the exact MLL of :func:`fit_subset_indices`; above
    ``max_exact_points``, the SGPR bound over all points, jointly with the inducing inputs. With
    ``restart_collapsed``, a warm fit's collapsed outputs (:func:`collapsed_outputs`) are fitted again
    from the initial hyperparameters and each keeps the fit with the higher marginal likelihood
    (exact GPs only; the message says which); outputs whose targets are all equal are not.

    Args:
        policy (GPPolicy): the novice.
        iterations (int, optional): L-BFGS iterations (default: ``fit_iterations`` for the first fit,
            ``warm_fit_iterations`` afterwards).
        optimizer (str): ``"lbfgs"`` (Adam as fallback) or ``"adam"``.
        objective (str, optional): ``"fast"`` or ``"gpytorch"`` (default: the policy's).
        features (Tensor, optional): the training set's features ``[n, input_dim]``, if already computed.

    Raises:
        RuntimeError: if the policy has no data.
        ValueError: for an unknown optimizer or objective.
    """
    t0 = time.perf_counter()
    n = policy.n_data
    options = policy.options
    if n == 0:
        raise RuntimeError(
            "GPPolicy.fit() called with no training data (n_data == 0). Add data with "
            "policy.set_data(X, Y) or policy.extend(X, Y) first; without data the policy predicts the prior."
        )
    if optimizer not in _OPTIMIZERS:
        raise ValueError(f"GPPolicy.fit(optimizer={optimizer!r}): expected 'lbfgs' or 'adam'.")
    objective = objective or options.objective
    if objective not in _OBJECTIVES:
        raise ValueError(f"GPPolicy.fit(objective={objective!r}): expected one of {_OBJECTIVES}.")
    if iterations is None:
        iterations = options.fit_iterations if int(policy.num_fits) == 0 else options.warm_fit_iterations
    iterations = int(iterations)
    gp = policy.gp

    params = [p for p in gp.parameters() if p.requires_grad]
    snapshot = [p.detach().clone() for p in params]
    old_stats = [getattr(policy, k).clone() for k in STATISTICS]
    inducing = None
    with torch.no_grad():
        F = training_features(policy) if features is None else features.detach().to(torch.float64)
        Y = policy.train_targets[:n]
        new_stats = (*input_statistics(F, options), *target_statistics(Y, options))
        prior = _prior_parameters(policy) if options.constant_outputs == "prior" else None
        if int(policy.num_fits) > 0:
            # outputs that kept the prior at the last fit (constant_outputs="prior"): the prior is in standardized
            # units, so they start from it again rather than from it re-expressed in the new units
            at_prior = None if prior is None else _at_prior(gp, prior)
            # warm start from the previous hyperparameters in output units: the new statistics
            # re-express the previous optimum instead of silently changing it
            rescale_hyperparameters(gp, options, old_stats, new_stats)
            if at_prior is not None and bool(at_prior.any()):
                _set_prior(gp, prior, at_prior)
        for name, val in zip(STATISTICS, new_stats):
            getattr(policy, name).copy_(val)
        x_mean, x_std, y_mean, y_std = new_stats
        Z = (F - x_mean) / x_std
        Yt = ((Y - y_mean) / y_std).T.contiguous()
        sparse = policy.sparse
        subset = None
        if sparse:
            # SGPR: the bound on all n points, jointly over the hyperparameters and the inducing inputs
            old_inducing = (policy.inducing_inputs.clone(), policy.num_inducing.clone())
            if features is not None or int(policy.num_inducing) == 0:
                choose_inducing_inputs(policy, F)  # first sparse fit, or new features (deep kernel)
            inducing = nn.Parameter(((policy.inducing_inputs - x_mean) / x_std).clone())
            params = params + [inducing]
            snapshot = snapshot + [inducing.detach().clone()]
            objective = "sparse"
        else:
            subset = fit_subset_indices(policy, n)
            if subset is not None:
                Z, Yt = Z[subset], Yt[:, subset].contiguous()
    start = [p.detach().clone() for p in params]
    gp.set_train_data(Z, Yt, strict=False)

    messages: list[str] = []
    evaluations = [0]
    accepted = None
    restart_note = None
    optimizers = ["lbfgs", "adam"] if optimizer == "lbfgs" else ["adam"]
    gp.train()
    try:
        for method in optimizers:
            for jitter in options.jitter_levels:
                restore_parameters(params, start)
                try:
                    loss, iters = optimize(
                        lambda: mll_loss(gp, Z, Yt, jitter, objective, inducing), params, method=method,
                        iterations=iterations, tolerance_grad=options.fit_tolerance_grad,
                        tolerance_change=options.fit_tolerance_change, adam_iterations=options.adam_iterations,
                        adam_lr=options.adam_lr, evaluations=evaluations,
                    )
                    accepted = (method, jitter, loss, iters)
                    break
                except NotPSDError as err:
                    messages.append(f"{method} (jitter {jitter:g}): kernel matrix not positive definite ({short_error(err)})")
                    continue
                except (OptimizerFailed, RuntimeError, ValueError, ArithmeticError) as err:
                    messages.append(f"{method} (jitter {jitter:g}): {short_error(err)}")
                    break
            if accepted is not None:
                break
        if accepted is not None and options.restart_collapsed and int(policy.num_fits) > 0 and not sparse:
            restart = _restart_collapsed(policy, params, Z, Yt, accepted[1], objective, accepted[2])
            if restart is not None:
                accepted = (accepted[0], accepted[1], restart[0], accepted[3])
                restart_note = restart[1]
        if accepted is not None and options.constant_outputs == "prior":
            constant = keep_prior_for_constant_outputs(policy, Y, prior)
            if constant:
                note = f"output(s) {constant} with all-equal labels keep the prior's outputscale, lengthscales and noise"
                restart_note = note if restart_note is None else f"{restart_note}; {note}"
    finally:
        gp.eval()

    seconds = time.perf_counter() - t0
    if accepted is None:
        restore_parameters(params, snapshot)
        with torch.no_grad():
            for name, val in zip(STATISTICS, old_stats):
                getattr(policy, name).copy_(val)
            if sparse:
                policy.inducing_inputs.copy_(old_inducing[0])
                policy.num_inducing.copy_(old_inducing[1])
        msg = (
            "GPPolicy.fit() failed: " + "; ".join(messages) + ". The previous hyperparameters and normalization "
            "statistics were restored (predictions use them with the current data); the next fit() tries again."
        )
        warnings.warn(msg, GPFitWarning, stacklevel=3)
        result = FitResult(False, float("nan"), 0, evaluations[0], seconds, msg, None, None, n)
    else:
        method, jitter, loss, iters = accepted
        if sparse:
            with torch.no_grad():
                policy.inducing_inputs.copy_(inducing.detach() * x_std + x_mean)
        converged = method == "lbfgs" and iters < iterations
        msg = (
            f"{method}: {iters} iterations ({evaluations[0]} evaluations), loss {loss:.6g}"
            + (f" (MLL of a random subset of {Z.shape[0]} of {n} points)" if subset is not None else "")
            + (f" (sparse GP: SGPR bound, {options.inducing_points} inducing inputs, {n} points)" if sparse else "")
            + (", converged" if converged else ", iteration limit reached")
        )
        if messages:
            msg = "; ".join(messages) + f"; then {msg}"
            warnings.warn("GPPolicy.fit(): " + msg, GPFitWarning, stacklevel=3)
        if restart_note is not None:
            msg += f"; {restart_note}"
        result = FitResult(
            True, loss, iters, evaluations[0], seconds, msg, method, jitter, n, converged,
            None if subset is None else int(subset.numel()),
        )
        with torch.no_grad():
            policy.num_fits.add_(1)
    policy.data_version.add_(1)
    policy._data_version += 1
    policy.last_fit = result
    return result
