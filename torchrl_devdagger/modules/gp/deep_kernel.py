"""Deep kernel learning for a GP novice: its feature module (e.g. a CNN) and the GP, trained jointly.

:func:`fit_deep_kernel` trains ``policy.feature`` and the GP hyperparameters by AdamW on the exact
negative marginal log-likelihood of the training set (optionally plus a state-regression and a
temporal contrastive loss), then recomputes the batch-norm statistics on the whole training set,
fixes the standardization from the eval-mode latents, runs a GP-only L-BFGS fit on them and builds
the prediction cache from the same latents. Any failure restores the feature weights, the GP
hyperparameters and the statistics of before the call, warns a
:class:`~torchrl_devdagger.modules.GPFitWarning` and returns ``success=False``. The procedure and its
choices are described in ``docs/visual.md``.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch
from linear_operator.utils.errors import NotPSDError
from torch import nn

from torchrl_devdagger.config.deep_kernel import DeepKernelFit
from torchrl_devdagger.modules.batchnorm import recompute_batchnorm_statistics
from torchrl_devdagger.modules.gp.fitting import (
    FitResult,
    GPFitWarning,
    collapsed_outputs,
    fit_hyperparameters,
    mll_loss,
    optimize,
    restore_parameters,
)
from torchrl_devdagger.modules.gp.deep_kernel_data import (
    Batches,
    check_aux_targets,
    check_pairs,
    subset_rows,
    temporal_infonce,
)
from torchrl_devdagger.modules.gp.model import exact_marginal_log_likelihood
from torchrl_devdagger.modules.gp.policy import GPPolicy
from torchrl_devdagger.modules.gp.training_set import short_error

__all__ = ["DeepKernelFit", "DeepKernelFitResult", "fit_deep_kernel"]


@dataclass
class DeepKernelFitResult(FitResult):
    """:class:`~torchrl_devdagger.modules.FitResult` of a deep-kernel fit, with the joint loop's record.

    ``loss`` is the final GP-only loss (negative exact MLL per point on the eval-mode latents, the
    model used for prediction), ``iterations`` the joint Adam steps, ``optimizer``
    ``"adam+<optimizer of the GP-only fit>"``, ``converged`` whether the joint loop stopped early.

    Attributes:
        initial_loss (float): joint loss at the first step (MLL term plus weighted auxiliary terms).
        best_loss (float): lowest joint loss, whose weights were kept.
        best_iteration (int): the step of ``best_loss`` (0-based).
        history (list of float): joint loss of every step.
        aux (dict): value of each term (``"nll"``, ``"state"``, ``"ssl"``) at the best step.
        term_history (dict): each term's value at every step.
        joint_seconds (float): seconds of the joint loop.
    """

    initial_loss: float = math.nan
    best_loss: float = math.nan
    best_iteration: int = -1
    history: list[float] = field(default_factory=list)
    aux: dict[str, float] = field(default_factory=dict)
    term_history: dict[str, list[float]] = field(default_factory=dict)
    joint_seconds: float = 0.0


class _DeepKernelFailed(RuntimeError):
    pass


# ---------------------------------------------------------------------------------------- helpers
def _encode(feature: nn.Module, x: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    return feature(x).to(dtype)


def _encode_chunks(feature: nn.Module, X: torch.Tensor, chunk: int) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([_encode(feature, X[i : i + chunk]) for i in range(0, X.shape[0], chunk)], 0)


def _standardize_like_policy(policy: GPPolicy, Z: torch.Tensor) -> torch.Tensor:
    mean, std = policy.input_statistics(Z, differentiable=True)
    return (Z - mean) / std


def _clone_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict(keep_vars=True).items()}


def _load_state(module: nn.Module, state: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        current = module.state_dict(keep_vars=True)
        for k, v in state.items():
            current[k].copy_(v)


def _revive_collapsed_gp(policy: GPPolicy) -> str | None:
    """Restarts GP hyperparameters stuck where the features get no gradient; returns what was done.

    A GP whose outputscale vanished next to its noise (everything explained as noise), or whose
    lengthscales are far beyond the spread of the standardized features (a constant kernel), has an
    (almost) zero gradient w.r.t. its inputs: the joint loop could not move the encoder. This happens
    when a previous fit met uninformative features (e.g. a random encoder). Those outputs restart from
    the constructor's initial outputscale and noise and the lengthscale prior's median.
    """
    gp = policy.gp
    cfg = policy.options
    m, d = policy.action_dim, policy.input_dim
    with torch.no_grad():
        s = gp.covar_module.outputscale.reshape(m)
        noise = gp.likelihood.noise.reshape(m)
        ls = gp.covar_module.base_kernel.lengthscale.reshape(m, d)
        collapsed = collapsed_outputs(policy.gp)
        if not bool(collapsed.any()):
            return None
        new_s = torch.where(collapsed, torch.full_like(s, cfg.initial_outputscale), s)
        new_noise = torch.where(collapsed, torch.full_like(noise, max(cfg.initial_noise, 2 * cfg.noise_lower_bound)), noise)
        ls0 = torch.full_like(ls, math.sqrt(d) if cfg.lengthscale_prior == "default" else 1.0)
        lo, hi = cfg.lengthscale_lower_bound, cfg.lengthscale_upper_bound
        ls0 = ls0.clamp(min=2 * lo, max=None if hi is None else 0.5 * (lo + hi) if hi < 2 * math.sqrt(d) else hi)
        new_ls = torch.where(collapsed.unsqueeze(-1), ls0, ls)
        gp.covar_module.outputscale = new_s.view_as(gp.covar_module.outputscale)
        gp.likelihood.noise = new_noise.view_as(gp.likelihood.noise)
        gp.covar_module.base_kernel.lengthscale = new_ls.view_as(gp.covar_module.base_kernel.lengthscale)
    return f"GP hyperparameters of output(s) {collapsed.nonzero().flatten().tolist()} restarted (collapsed onto noise or a constant kernel)"


def _prefit_gp(policy: GPPolicy, params, Z, Yt, jitter: float, iterations: int) -> str:
    """L-BFGS on the GP hyperparameters for fixed latents ``Z`` (standardized); keeps the start on failure."""
    if iterations <= 0:
        return "no GP pre-fit"
    start = [p.detach().clone() for p in params]
    try:
        opts = policy.options
        loss, iters = optimize(
            lambda: mll_loss(policy.gp, Z, Yt, jitter, "fast"), params, method="lbfgs", iterations=iterations,
            tolerance_grad=opts.fit_tolerance_grad, tolerance_change=opts.fit_tolerance_change,
        )
    except (NotPSDError, RuntimeError, ValueError, ArithmeticError) as err:
        restore_parameters(params, start)
        return f"GP pre-fit failed ({short_error(err)}), kept the previous hyperparameters"
    if collapsed_outputs(policy.gp).any():
        # uninformative latents (e.g. a random encoder): their GP optimum explains everything as
        # noise, where the encoder gets no gradient; start from the previous values instead
        restore_parameters(params, start)
        return "GP pre-fit collapsed onto noise, kept the previous hyperparameters"
    return f"GP pre-fit: {iters} L-BFGS iterations, loss {loss:.4g}"


# ---------------------------------------------------------------------------------------- the fit
def fit_deep_kernel(
    policy: GPPolicy,
    *,
    options: DeepKernelFit | None = None,
    aux_targets: torch.Tensor | None = None,
    unlabelled_pairs: torch.Tensor | None = None,
    iterations: int | None = None,
    optimizer: str = "lbfgs",
    objective: str | None = None,
    **overrides: Any,
) -> DeepKernelFitResult:
    """Trains ``policy.feature`` and the GP jointly on the exact marginal log-likelihood (deep kernel learning).

    The loss of a step is ``nll + state_weight * state_mse + ssl_weight * infonce``: the negative
    exact MLL per point of all training latents (or of a random ``mll_subset`` containing the batch),
    standardized as the policy standardizes them; with ``aux_targets`` ``[n, k]`` (e.g. the simulator's
    state, one row per training point), the mean squared error of ``feature.state_head(z)`` (or of the
    latent itself when there is no head) against the standardized targets; with ``unlabelled_pairs``
    ``[n_pairs, 2, *obs_shape]`` (consecutive observations), a temporal InfoNCE whose positives are the
    two latents of a pair. Rows may be in any order (e.g. mirrored frames appended as extra rows).
    Everything runs on the policy's device, with torch's current thread count.

    Args:
        policy (GPPolicy): a policy whose ``feature`` is a trainable ``nn.Module`` producing
            ``[N, input_dim]`` from observations.

    Keyword Args:
        options (DeepKernelFit, optional): the options (defaults: ``DeepKernelFit()``).
        aux_targets (Tensor, optional): ``[n, k]`` state-regression targets.
        unlabelled_pairs (Tensor, optional): ``[n_pairs, 2, *obs_shape]`` consecutive observations.
        iterations (int, optional): overrides ``options.max_iterations``.
        optimizer (str): optimizer of the final GP-only fit (``"lbfgs"`` or ``"adam"``).
        objective (str, optional): objective of the final GP-only fit (``"fast"`` or ``"gpytorch"``).
        **overrides: fields of :class:`DeepKernelFit` replacing those of ``options``.

    Returns:
        DeepKernelFitResult: the outcome; also stored in ``policy.last_fit``.

    Raises:
        RuntimeError: if the policy has no data.
        NotImplementedError: if the policy has no trainable feature module.
        ValueError: for invalid options or auxiliary inputs.

    Examples:
        >>> import torch
        >>> from torchrl_devdagger.modules import GPPolicy, PixelEncoder, fit_deep_kernel
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> enc = PixelEncoder(2, image_size=16, blocks=2)
        >>> policy = GPPolicy(2, feature=enc, capacity=64)
        >>> X = torch.rand(40, 6, 16, 16)
        >>> policy.set_data(X, X.mean((1, 2, 3)).unsqueeze(-1))
        >>> result = fit_deep_kernel(policy, max_iterations=20, batch_size=16)
        >>> result.success, result.iterations <= 20
        (True, True)
    """
    t0 = time.perf_counter()
    options = options if options is not None else DeepKernelFit()
    if not isinstance(options, DeepKernelFit):
        raise ValueError(f"fit_deep_kernel(options={options!r}) is not allowed: pass a DeepKernelFit or None.")
    if overrides:
        allowed = [f.name for f in fields(DeepKernelFit)]
        unknown = sorted(set(overrides) - set(allowed))
        if unknown:
            raise ValueError(
                f"fit_deep_kernel: unknown option(s) {unknown}; allowed: options, aux_targets, unlabelled_pairs, "
                f"{', '.join(allowed)}."
            )
        options = replace(options, **overrides)
    if iterations is not None:
        options = replace(options, max_iterations=iterations)
    feature = policy.feature
    params_f = [p for p in feature.parameters() if p.requires_grad] if feature is not None else []
    if feature is None or not params_f:
        what = "feature=None" if feature is None else f"a feature module ({type(feature).__name__}) without trainable parameters"
        raise NotImplementedError(
            f"fit_deep_kernel (deep kernel learning) needs a trainable feature module, e.g. "
            f"PixelEncoder; this policy has {what}, so there is nothing to train with the GP: use "
            "policy.fit()."
        )
    if optimizer not in ("lbfgs", "adam"):
        raise ValueError(f"fit_deep_kernel(optimizer={optimizer!r}): expected 'lbfgs' or 'adam'.")
    n = policy.n_data
    if n == 0:
        raise RuntimeError(
            "fit_deep_kernel called with no training data (n_data == 0). Add data with "
            "policy.set_data(X, Y) or policy.extend(X, Y) first."
        )
    device = policy.device
    X, Y = policy.get_data()
    head = getattr(feature, "state_head", None)
    if head is not None and not isinstance(head, nn.Module):
        head = None
    T = check_aux_targets(aux_targets, n, device, policy, head) if aux_targets is not None else None
    P = check_pairs(unlabelled_pairs, policy.obs_shape, device) if unlabelled_pairs is not None else None
    use_state = T is not None and options.state_weight > 0
    use_ssl = P is not None and options.ssl_weight > 0

    return _fit_impl(policy, options, X, Y, T if use_state else None, P if use_ssl else None, head, optimizer, objective, t0)


def _fit_impl(policy, options, X, Y, T, P, head, optimizer, objective, t0) -> DeepKernelFitResult:
    feature = policy.feature
    n = X.shape[0]
    device = policy.device
    stats_names = ("input_mean", "input_std", "target_mean", "target_std")
    snap_feature = _clone_state(feature)
    set_stats = getattr(feature, "set_input_statistics", None)
    if callable(set_stats) and not bool(getattr(feature, "input_statistics_set", True)):
        set_stats(X)  # the input standardization is fixed at the first deep-kernel fit
    snap_gp = _clone_state(policy.gp)
    snap_stats = [getattr(policy, k).detach().clone() for k in stats_names]
    snap_num_fits = policy.num_fits.detach().clone()
    flags = {m: m.training for m in feature.modules()}
    gp_params = [p for p in policy.gp.parameters() if p.requires_grad]
    head_params = {id(p) for p in head.parameters()} if head is not None else set()
    feat_params = [p for p in feature.parameters() if p.requires_grad and (T is not None or id(p) not in head_params)]
    head_dtype = next(head.parameters()).dtype if head is not None and any(True for _ in head.parameters()) else torch.float32
    if options.seed is not None:
        seed = options.seed
    else:
        seed = int(torch.randint(0, 2**62, (1,)).item())
    gen = torch.Generator().manual_seed(seed)
    b = n if options.batch_size is None else min(options.batch_size, n)
    full = b >= n
    # subset-of-data MLL in the joint loop (and the GP pre-fit): None, or the number of latents per step
    sub_size = options.mll_subset if options.mll_subset is not None else policy.fit_subset
    if sub_size is not None and n <= sub_size:
        sub_size = None
    history: list[float] = []
    term_history: dict[str, list[float]] = {}
    best = {"loss": math.inf, "it": -1, "feature": None, "gp": None, "aux": {}}
    stopped_early = False
    jitter = policy.options.jitter_levels[0]

    with torch.no_grad():
        y_mean, y_std = policy.target_statistics(Y)
        Yt = ((Y - y_mean) / y_std).T.contiguous()

    def fail(reason: str) -> DeepKernelFitResult:
        _load_state(feature, snap_feature)
        _load_state(policy.gp, snap_gp)
        with torch.no_grad():
            for name, val in zip(stats_names, snap_stats):
                getattr(policy, name).copy_(val)
            policy.num_fits.copy_(snap_num_fits)
        for m, flag in flags.items():
            m.train(flag)
        policy.gp.eval()
        policy.invalidate_cache()
        msg = (
            f"fit_deep_kernel failed: {reason}. The previous feature weights, GP hyperparameters "
            "and normalization statistics were restored; the next fit tries again."
        )
        warnings.warn(msg, GPFitWarning, stacklevel=3)
        result = DeepKernelFitResult(
            False, math.nan, 0, len(history), time.perf_counter() - t0, msg, None, None, n,
            initial_loss=history[0] if history else math.nan, history=history,
            joint_seconds=0.0,
        )
        policy.last_fit = result
        return result

    t_joint = time.perf_counter()
    revived = _revive_collapsed_gp(policy) if options.max_iterations > 0 else None
    prefit = "no joint steps"
    try:
        feature.train()
        groups = [
            {"params": feat_params, "lr": options.feature_lr, "weight_decay": options.weight_decay},
            {"params": gp_params, "lr": options.gp_lr, "weight_decay": 0.0},
        ]
        opt = torch.optim.AdamW([g for g in groups if g["params"]])
        base_lrs = [g["lr"] for g in opt.param_groups]
        warmup = options.warmup_iterations
        batches = None if full else Batches(n, b, gen, device)
        table = None
        if options.max_iterations > 0:
            # latents of every point in train mode, chunked like the training batches
            table = _encode_chunks(feature, X, b)
            # the GP hyperparameters start at their optimum for these latents: Adam at gp_lr would need
            # hundreds of steps to move e.g. the noise by a factor 30, while the encoder compensates
            with torch.no_grad():
                Z0 = _standardize_like_policy(policy, table)
            Y0 = Yt
            if sub_size is not None:
                rows = torch.randperm(n, generator=gen)[:sub_size].sort().values.to(device)
                Z0, Y0 = Z0[rows], Yt[:, rows].contiguous()
            prefit = _prefit_gp(policy, gp_params, Z0, Y0, jitter, options.gp_iterations)
            if full:
                table = None
        ssl_batches = Batches(P.shape[0], min(options.ssl_batch_size, P.shape[0]), gen, device) if P is not None else None
        bad = 0
        ref = math.inf
        for it in range(options.max_iterations):
            opt.zero_grad(set_to_none=True)
            if full:
                idx = None
                z = _encode(feature, X)
                Z = z
            else:
                idx = batches.next()
                z = _encode(feature, X[idx])
                Z = table.index_put((idx,), z)
            Zs = _standardize_like_policy(policy, Z)
            if sub_size is None:
                nll = -exact_marginal_log_likelihood(policy.gp, Zs, Yt, jitter=jitter).sum()
            else:
                rows = subset_rows(n, sub_size, idx, gen).to(device)
                nll = -exact_marginal_log_likelihood(policy.gp, Zs[rows], Yt[:, rows], jitter=jitter).sum()
            loss = nll
            terms = {"nll": float(nll.detach())}
            if T is not None:
                zb = Zs if idx is None else Zs[idx]
                if head is not None:
                    pred = head(zb.to(head_dtype)).to(torch.float64)
                else:
                    pred = zb
                tb = T if idx is None else T[idx]
                state = (pred - tb).square().mean()
                loss = loss + options.state_weight * state
                terms["state"] = float(state.detach())
            if P is not None:
                j = ssl_batches.next()
                pair = P[j]
                zz = _encode(feature, torch.cat([pair[:, 0], pair[:, 1]], 0))
                nce = temporal_infonce(zz[: j.numel()], zz[j.numel() :], options.ssl_temperature)
                loss = loss + options.ssl_weight * nce
                terms["ssl"] = float(nce.detach())
            value = float(loss.detach())
            if not math.isfinite(value):
                raise _DeepKernelFailed(f"non-finite loss ({value}) at joint step {it}")
            history.append(value)
            for key, val in terms.items():
                term_history.setdefault(key, []).append(val)
            # the best iterate and the patience count from the end of the warm-up on: the starting point
            # of a warm refit (latents all from one encoder, GP pre-fitted to exactly them) scores lower
            # than any state of the stochastic loop around the same encoder, and would always win
            if it >= warmup:
                if value < best["loss"]:
                    best.update(loss=value, it=it, feature=_clone_state(feature), gp=_clone_state(policy.gp), aux=terms)
                if value < ref - options.min_delta:
                    ref, bad = value, 0
                else:
                    bad += 1
                    if bad >= options.patience:
                        stopped_early = True
                        break
            if it < warmup:
                for g, lr in zip(opt.param_groups, base_lrs):
                    g["lr"] = lr * (it + 1) / (warmup + 1)
            elif it == warmup:
                for g, lr in zip(opt.param_groups, base_lrs):
                    g["lr"] = lr
            loss.backward()
            for p in feat_params + gp_params:
                if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
                    raise _DeepKernelFailed(f"non-finite gradient at joint step {it}")
            opt.step()
            if table is not None:
                table[idx] = z.detach()
        if best["feature"] is not None:
            _load_state(feature, best["feature"])
            _load_state(policy.gp, best["gp"])
        for p in gp_params + feat_params:
            if not bool(torch.isfinite(p).all()):
                raise _DeepKernelFailed("non-finite parameters after the joint loop")
    except _DeepKernelFailed as err:
        return fail(str(err))
    except (NotPSDError, RuntimeError, ValueError, ArithmeticError) as err:
        return fail(f"joint loop: {short_error(err)}")
    joint_seconds = time.perf_counter() - t_joint

    # ---- batch norm on the whole training set, eval-mode latents, normalization fixed, GP-only fit
    try:
        recompute_batchnorm_statistics(feature, X, batch_size=options.eval_batch_size)
        feature.eval()
        Feat = _encode_chunks(feature, X, options.eval_batch_size)
        if not bool(torch.isfinite(Feat).all()):
            raise _DeepKernelFailed("non-finite eval-mode features")
        with torch.no_grad():
            x_mean, x_std = policy.input_statistics(Feat)
            for name, val in zip(stats_names, (x_mean, x_std, y_mean, y_std)):
                getattr(policy, name).copy_(val)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", GPFitWarning)
            gp_result = fit_hyperparameters(policy, options.gp_iterations, optimizer=optimizer, objective=objective, features=Feat)
        if not gp_result.success:
            raise _DeepKernelFailed(f"the GP-only fit on the eval-mode features failed ({gp_result.message})")
        for m, flag in flags.items():
            m.train(flag)
        policy.rebuild_cache(Feat)
    except _DeepKernelFailed as err:
        return fail(str(err))
    except (NotPSDError, RuntimeError, ValueError, ArithmeticError) as err:
        return fail(f"final fit: {short_error(err)}")
    notes = [str(w.message) for w in caught if issubclass(w.category, GPFitWarning)]
    steps = len(history)
    how = "early stop (patience)" if stopped_early else "iteration limit"
    mode = "full batch" if full else f"batch {b} of {n}"
    if sub_size is not None:
        mode += f", MLL of {max(sub_size, b) if not full else sub_size} of {n} latents per step"
    msg = (
        f"deep kernel: {prefit}; {steps} joint Adam steps ({mode}, {how}), loss {history[0] if history else math.nan:.4g} -> "
        f"best {best['loss']:.4g} at step {best['it']}; batch-norm statistics recomputed on {n} points; then "
        f"{gp_result.message}"
    )
    if notes:
        msg += " (GP-only fit notes: " + "; ".join(notes) + ")"
    if revived:
        msg = revived + "; " + msg
    result = DeepKernelFitResult(
        True,
        gp_result.loss,
        steps,
        steps + gp_result.evaluations,
        time.perf_counter() - t0,
        msg,
        f"adam+{gp_result.optimizer}",
        gp_result.jitter,
        n,
        stopped_early,
        gp_result.subset_size,
        initial_loss=history[0] if history else math.nan,
        best_loss=best["loss"],
        best_iteration=best["it"],
        history=history,
        aux=dict(best["aux"]),
        term_history=term_history,
        joint_seconds=joint_seconds,
    )
    policy.last_fit = result
    return result
