"""Deep kernel learning for :class:`~torchrl_devdagger.modules.GPPolicy`: the feature module and the GP, jointly.

:func:`fit_deep_kernel` (what ``GPPolicy.fit(train_feature=True)`` calls) trains the policy's
``feature`` module (e.g. a :class:`~torchrl_devdagger.modules.PixelEncoder`) and the GP
hyperparameters together by Adam on the negative exact marginal log-likelihood (MLL) of the
policy's whole training set, optionally plus auxiliary losses, then fixes everything prediction
depends on so that the prediction cache is exactly consistent with the eval-mode encoder.

The procedure (one call):

0. **GP start**: GP outputs collapsed where the features get no gradient (outputscale below 1e-3
   of the noise, or a constant kernel) restart from the constructor's initial hyperparameters; the
   latents of all points are computed (train mode, in batches) and the GP hyperparameters are
   fitted to them by L-BFGS (``gp_iterations``; on a random subset of the joint loop's
   ``mll_subset`` points when that is below ``n``), unless that fit collapses onto noise (a random
   encoder's latents explain nothing), in which case the joint loop starts from the values before.
1. **Joint loop** (encoder in train mode, batch norm on batch statistics). Each step encodes a
   mini-batch of ``batch_size`` training observations *with graph* and puts their latents into a
   table of the latents of all ``n`` training points; the others keep the value from the last time
   they were encoded (at most one epoch old: batches walk through a fresh random permutation each
   epoch). The loss is the exact negative MLL per point of **all** ``n`` latents, standardized with
   their mean and std (with graph, so the loss cannot be lowered by rescaling the latents, and in
   the units the policy predicts in). Its gradient w.r.t. the GP hyperparameters is exact; w.r.t. the
   encoder it flows through the batch only, an estimate of the full gradient that is unbiased up to
   the staleness of the other latents. ``batch_size=None`` makes every step full-batch (exact
   gradient, every step encodes all ``n`` images). Mini-batching exists because a forward+backward
   through the paper's encoder costs ~1.8 ms per 6x64x64 image on one CPU core: 100 full-batch
   steps at ``n = 600`` would take about two minutes. With ``mll_subset`` (or the policy's
   ``fit_subset``) below ``n``, the MLL of each step is that of a random subset of the latents that
   always contains the step's batch (subset of data, ``O(s^3)`` instead of ``O(n^3)`` per step; see
   :class:`DeepKernelFit`); the standardization statistics stay those of all ``n`` latents.
   Auxiliary losses are added per step: the state regression on the batch, the contrastive loss on a
   batch of unlabelled pairs. AdamW has two parameter groups (``feature_lr`` with optional decoupled
   weight decay for the encoder, ``gp_lr`` for the GP's raw hyperparameters), with a linear
   learning-rate warm-up over ``warmup_iterations`` steps. Early stopping: ``patience`` steps
   (after the warm-up) without a decrease of the loss by more than ``min_delta``; the weights
   (encoder and GP) of the lowest loss seen after the warm-up are restored at the end.
2. **Batch-norm statistics**: reset and recomputed *exactly* on the whole training set (one pass,
   batch-norm layers in train mode with ``momentum=None`` over a single batch, every other module in
   eval mode; above ``eval_batch_size`` points an exact layer-by-layer pass over chunks). Prediction
   uses the encoder in eval mode, i.e. these statistics.
3. **Normalization fixed at refit time**: the eval-mode latents of the training set are computed
   once; the policy's input standardization statistics are set from them (respecting
   ``input_normalization``) and the target statistics from the targets.
4. **GP-only fit**: ``gp_iterations`` L-BFGS iterations of the exact MLL (the plain
   ``GPPolicy.fit()`` path, including its ``fit_subset``) on those cached eval-mode latents, so that the GP used for prediction is
   the optimum for the encoder as it is used for prediction (train-mode and eval-mode latents differ
   slightly, by the batch statistics).
5. The prediction cache is built from the same latents (they equal a recomputation in eval mode).

Any failure (non-finite loss or gradient, a kernel matrix that is not positive definite, a failed
GP-only fit) restores the encoder's weights and buffers, the GP hyperparameters and the statistics
of before the call, warns a :class:`~torchrl_devdagger.modules.GPFitWarning` and returns a result
with ``success=False``.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import torch
import torch.nn.functional as F
from linear_operator.utils.errors import NotPSDError
from torch import nn

from torchrl_devdagger._validation import check_int, check_positive
from torchrl_devdagger.modules.gp_model import exact_marginal_log_likelihood
from torchrl_devdagger.modules.gp_policy import FitResult, GPFitWarning, GPPolicy, _call_with_threads, _short

__all__ = ["DeepKernelFit", "DeepKernelFitResult", "fit_deep_kernel", "recompute_batchnorm_statistics"]


@dataclass
class DeepKernelFit:
    """Options of :func:`fit_deep_kernel` (``GPPolicy.fit(train_feature=True, ...)`` accepts every field as a keyword).

    Attributes:
        max_iterations (int): maximum joint Adam steps. Defaults to 100 (a refit of a few seconds
            on 2 CPU cores; refits in a DAgger loop warm-start from the previous weights, so the
            training accumulates over refits).
        batch_size (int or None): training observations encoded (with graph) per step; the MLL is
            over all ``n`` latents (or ``mll_subset`` of them), the others from the last epoch (see the
            module docstring).
            ``None``: full batch, every step encodes all ``n``. Defaults to 32: the encoder's share of a
            step is then ~50-60 ms on one CPU core for 6x64x64 stacks whatever ``n`` (plus the
            ``O(n^3)`` MLL, ~5 ms at n = 300, ~60-90 ms at n = 1000), so a refit takes seconds (see
            ``bench/visual_policy.py``); raise it (or use None) on a GPU.
        feature_lr (float): Adam learning rate of the feature module. Defaults to 3e-3 (with the short
            default budget, 1e-3 learned about half as much on synthetic images).
        gp_lr (float): Adam learning rate of the GP's raw hyperparameters. Defaults to 1e-2.
        weight_decay (float): decoupled (AdamW) weight decay of the feature module. Defaults to 0.
        warmup_iterations (int): steps of linear learning-rate warm-up (Adam's first steps from fresh
            moment estimates move every weight by about the learning rate, which knocked a warm-started
            encoder far off its optimum). The best iterate and the patience count from its end: the
            starting point of a warm refit (every latent from one encoder, GP pre-fitted to exactly
            them) scores lower than any state of the stochastic loop near it and would always be kept.
            Defaults to 10.
        patience (int): stop after this many steps (after the warm-up) without a loss decrease of more
            than ``min_delta``. Defaults to 30.
        min_delta (float): the decrease (loss per point) that counts as progress. Defaults to 1e-3.
        gp_iterations (int): L-BFGS iterations of the final GP-only fit on the eval-mode latents.
            Defaults to 30.
        state_weight (float): weight of the state-regression loss (used only with ``aux_targets``).
            Defaults to 1.0.
        ssl_weight (float): weight of the temporal contrastive loss (used only with
            ``unlabelled_pairs``). Defaults to 1.0.
        ssl_batch_size (int): pairs per step for the contrastive loss. Defaults to 32.
        ssl_temperature (float): temperature of the contrastive loss (logits are minus the squared
            distance of standardized latents divided by it). Defaults to 1.0.
        eval_batch_size (int): chunk size of the no-grad passes (initial latent table, batch-norm
            statistics, eval-mode latents). Up to this many points the batch-norm statistics take one
            pass; above, an exact layer-by-layer pass per batch-norm layer. Defaults to 2048 (a visual run holds up to 2000 frames with their mirrors).
        seed (int, optional): seed of the mini-batch order (and of the ``mll_subset`` draws); None
            draws it from torch's global RNG (reproducible under ``torch.manual_seed``). Defaults to None.
        mll_subset (int, optional): subset-of-data MLL for the joint loop. When set and
            ``n > mll_subset``, each joint step's ``nll`` is the exact negative MLL per point of
            ``mll_subset`` latents: the step's mini-batch (encoded with graph) plus points drawn
            afresh at every step, without replacement, from the others (their stale latents from the
            table); with ``batch_size=None`` (every step encodes all ``n``) a random ``mll_subset`` of
            all of them, and when the batch is larger than ``mll_subset`` the batch alone. The latents
            are standardized with the statistics of all ``n`` before the subset is taken, and the GP
            pre-fit (step 0) uses one random subset of the same size. None (default) uses the policy's
            ``fit_subset`` (one setting governs the joint loop and the GP-only fits); both None: all
            ``n``. Trade-off: a step's MLL costs ``O(mll_subset^3)`` instead of ``O(n^3)`` (at n = 2000
            the full MLL's backward dominates a step, seconds against ~60 ms for the encoder), but the
            objective is biased: the evidence of fewer points favours smoother GPs (longer lengthscales,
            more noise) and the hyperprior weighs ``n / mll_subset`` times more per point; the encoder
            learns only from the batch's place among the subset. The loss is also noisier from step to
            step (a new subset each step), which the best-iterate selection and early stopping
            (``patience``, ``min_delta``) see. The GP used for prediction is refitted at the end
            (step 4, subject to ``fit_subset``) and predictions use all ``n`` points.

    Examples:
        >>> from torchrl_devdagger.modules import DeepKernelFit
        >>> DeepKernelFit(max_iterations=50, feature_lr=3e-3).batch_size
        32
    """

    max_iterations: int = 100
    batch_size: int | None = 32
    feature_lr: float = 3e-3
    gp_lr: float = 1e-2
    weight_decay: float = 0.0
    warmup_iterations: int = 10
    patience: int = 30
    min_delta: float = 1e-3
    gp_iterations: int = 30
    state_weight: float = 1.0
    ssl_weight: float = 1.0
    ssl_batch_size: int = 32
    ssl_temperature: float = 1.0
    eval_batch_size: int = 2048
    seed: int | None = None
    mll_subset: int | None = None

    def __post_init__(self) -> None:
        self.max_iterations = check_int("DeepKernelFit(max_iterations)", self.max_iterations, minimum=0)
        if self.batch_size is not None:
            self.batch_size = check_int("DeepKernelFit(batch_size)", self.batch_size, minimum=2)
        self.feature_lr = check_positive("DeepKernelFit(feature_lr)", self.feature_lr)
        self.gp_lr = check_positive("DeepKernelFit(gp_lr)", self.gp_lr)
        for name in ("weight_decay", "state_weight", "ssl_weight", "min_delta"):
            value = getattr(self, name)
            try:
                value_f = float(value)
            except (TypeError, ValueError):
                value_f = math.nan
            if not (math.isfinite(value_f) and value_f >= 0):
                raise ValueError(f"DeepKernelFit({name})={value!r} is not allowed: it must be a finite number >= 0.")
            setattr(self, name, value_f)
        self.patience = check_int("DeepKernelFit(patience)", self.patience, minimum=1)
        self.warmup_iterations = check_int("DeepKernelFit(warmup_iterations)", self.warmup_iterations, minimum=0)
        self.gp_iterations = check_int("DeepKernelFit(gp_iterations)", self.gp_iterations, minimum=0)
        self.ssl_batch_size = check_int("DeepKernelFit(ssl_batch_size)", self.ssl_batch_size, minimum=2)
        self.ssl_temperature = check_positive("DeepKernelFit(ssl_temperature)", self.ssl_temperature)
        self.eval_batch_size = check_int("DeepKernelFit(eval_batch_size)", self.eval_batch_size, minimum=1)
        if self.seed is not None:
            self.seed = check_int("DeepKernelFit(seed)", self.seed)
        if self.mll_subset is not None:
            self.mll_subset = check_int("DeepKernelFit(mll_subset)", self.mll_subset, minimum=2)

    def to_dict(self) -> dict[str, Any]:
        """The options as a plain dict."""
        return asdict(self)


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


class _StopForward(Exception):
    pass


# ---------------------------------------------------------------------------------------- batch norm
def _batchnorms(module: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


def recompute_batchnorm_statistics(module: nn.Module, inputs: torch.Tensor, *, batch_size: int = 1024) -> int:
    """Resets and recomputes the running statistics of every batch-norm layer of ``module`` exactly on ``inputs``.

    After the call, ``module.eval()`` normalizes with the mean and (unbiased) variance of each
    layer's input over the whole of ``inputs``, the earlier layers being in eval mode themselves,
    i.e. the statistics a single batch of all ``inputs`` would give. Up to ``batch_size`` inputs it is
    one no-grad pass with the batch-norm layers in train mode and ``momentum=None`` (every other
    module in eval mode); above, one chunked pass per batch-norm layer (stopped after that layer)
    accumulating its input moments in float64. The module's train/eval flags are restored.

    Args:
        module (nn.Module): the network.
        inputs (Tensor): ``[n, ...]`` inputs of ``module``.
        batch_size (int): the largest single pass. Defaults to 1024.

    Returns:
        int: the number of batch-norm layers updated.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_devdagger.modules import recompute_batchnorm_statistics
        >>> net = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
        >>> x = torch.randn(100, 3)
        >>> recompute_batchnorm_statistics(net, x, batch_size=16)
        1
        >>> bool(torch.allclose(net[1].running_mean, net[0](x).mean(0).detach(), atol=1e-6))
        True
    """
    bns = _batchnorms(module)
    if not bns or inputs.shape[0] == 0:
        return 0
    flags = {m: m.training for m in module.modules()}
    n = inputs.shape[0]
    try:
        with torch.no_grad():
            module.eval()
            if n <= batch_size:
                momenta = [bn.momentum for bn in bns]
                for bn in bns:
                    bn.reset_running_stats()
                    bn.momentum = None  # cumulative average: over one batch, that batch's statistics
                    bn.train()
                try:
                    module(inputs)
                finally:
                    for bn, mom in zip(bns, momenta):
                        bn.momentum = mom
            else:
                for bn in bns:
                    acc: dict[str, torch.Tensor | int] = {}

                    def pre_hook(mod, args, acc=acc):
                        x = args[0].to(torch.float64)
                        dims = [0] + list(range(2, x.ndim))
                        s, ss = x.sum(dims), x.square().sum(dims)
                        cnt = x.numel() // x.shape[1]
                        if acc:
                            acc["s"] += s
                            acc["ss"] += ss
                            acc["c"] += cnt
                        else:
                            acc.update(s=s, ss=ss, c=cnt)

                    def stop_hook(mod, args, out):
                        raise _StopForward

                    h1 = bn.register_forward_pre_hook(pre_hook)
                    h2 = bn.register_forward_hook(stop_hook)
                    try:
                        for i in range(0, n, batch_size):
                            try:
                                module(inputs[i : i + batch_size])
                            except _StopForward:
                                pass
                    finally:
                        h1.remove()
                        h2.remove()
                    c = acc["c"]
                    mean = acc["s"] / c
                    var = (acc["ss"] / c - mean.square()).clamp_min(0.0) * (c / max(c - 1, 1))
                    bn.running_mean.copy_(mean.to(bn.running_mean.dtype))
                    bn.running_var.copy_(var.to(bn.running_var.dtype))
                    if bn.num_batches_tracked is not None:
                        bn.num_batches_tracked.fill_(1)
    finally:
        for m, flag in flags.items():
            m.train(flag)
    return len(bns)


# ---------------------------------------------------------------------------------------- helpers
def _encode(feature: nn.Module, x: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    return feature(x).to(dtype)


def _encode_chunks(feature: nn.Module, X: torch.Tensor, chunk: int) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([_encode(feature, X[i : i + chunk]) for i in range(0, X.shape[0], chunk)], 0)


def _standardize_like_policy(policy: GPPolicy, Z: torch.Tensor) -> torch.Tensor:
    mean, std = policy._input_statistics(Z, differentiable=True)
    return (Z - mean) / std


def _standardize_free(Z: torch.Tensor) -> torch.Tensor:
    mean = Z.mean(0)
    std = Z.var(0, correction=0).clamp_min(1e-24).sqrt()
    return (Z - mean) / std


def _temporal_infonce(za: torch.Tensor, zb: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE: each latent's positive is its pair's, the other pairs' are negatives."""
    z = _standardize_free(torch.cat([za, zb], 0))
    za, zb = z[: za.shape[0]], z[za.shape[0] :]
    logits = -torch.cdist(za, zb).square() / temperature
    target = torch.arange(za.shape[0], device=za.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def _subset_rows(n: int, size: int, batch: torch.Tensor | None, generator: torch.Generator) -> torch.Tensor:
    """``size`` random rows of ``n`` (CPU, long): all of ``batch`` first, then others without replacement.

    ``batch=None`` (full batch): a random ``size`` of all ``n``. A batch of ``size`` or more rows is
    returned as it is.
    """
    perm = torch.randperm(n, generator=generator)
    if batch is None:
        return perm[:size]
    batch = batch.cpu()
    take = size - batch.numel()
    if take <= 0:
        return batch
    free = torch.ones(n, dtype=torch.bool)
    free[batch] = False
    return torch.cat([batch, perm[free[perm]][:take]])


class _Batches:
    """Mini-batch indices walking through a fresh random permutation each epoch."""

    def __init__(self, n: int, size: int, generator: torch.Generator, device: torch.device):
        self.n, self.size, self.gen, self.device = n, size, generator, device
        self.perm = torch.randperm(n, generator=generator)
        self.pos = 0

    def next(self) -> torch.Tensor:
        if self.pos + self.size > self.n:
            rest = self.perm[self.pos :]
            self.perm = torch.randperm(self.n, generator=self.gen)
            take = self.size - rest.numel()
            # the new epoch starts after the indices already taken in this batch
            fresh = self.perm[~torch.isin(self.perm, rest)][:take]
            idx = torch.cat([rest, fresh])
            self.perm = torch.cat([fresh, self.perm[~torch.isin(self.perm, fresh)]])
            self.pos = take
        else:
            idx = self.perm[self.pos : self.pos + self.size]
            self.pos += self.size
        return idx.to(self.device)


def _check_aux_targets(aux_targets, n: int, device, policy: GPPolicy, head: nn.Module | None) -> torch.Tensor:
    T = torch.as_tensor(aux_targets)
    if T.is_complex():
        raise ValueError("fit_deep_kernel(aux_targets=...) must be real.")
    T = T.to(torch.float64)
    if T.ndim == 1:
        T = T.unsqueeze(-1)
    if T.ndim != 2 or T.shape[0] != n:
        raise ValueError(
            f"fit_deep_kernel(aux_targets=...) must have shape [n, k] with one row per training point "
            f"(n = {n}, in the policy's row order), got shape {tuple(T.shape)}."
        )
    if not torch.isfinite(T).all():
        raise ValueError("fit_deep_kernel(aux_targets=...) contains non-finite values (nan/inf).")
    k = T.shape[1]
    if head is None and k != policy.input_dim:
        raise ValueError(
            f"fit_deep_kernel(aux_targets=...) has {k} columns, but the feature module has no state_head, so the "
            f"latents themselves (input_dim={policy.input_dim}) regress the targets: pass {policy.input_dim} columns "
            f"or build the encoder with state_head_dim={k}."
        )
    if head is not None and getattr(head, "out_features", k) != k:
        raise ValueError(
            f"fit_deep_kernel(aux_targets=...) has {k} columns but feature.state_head outputs {head.out_features}."
        )
    T = T.to(device=device, dtype=torch.float64)
    mean, std = T.mean(0), T.std(0, correction=0)
    std = torch.where(std > 1e-12 * mean.abs().clamp_min(1.0), std, torch.ones_like(std))
    return (T - mean) / std


def _check_pairs(pairs, obs_shape, device) -> torch.Tensor:
    P = torch.as_tensor(pairs)
    if P.ndim != 2 + len(obs_shape) or P.shape[1] != 2 or tuple(P.shape[2:]) != tuple(obs_shape):
        raise ValueError(
            f"fit_deep_kernel(unlabelled_pairs=...) must have shape [n_pairs, 2, *obs_shape] = "
            f"[n_pairs, 2, {', '.join(map(str, obs_shape))}] (consecutive observations (o_t, o_t+1)), got "
            f"shape {tuple(P.shape)}."
        )
    if P.shape[0] < 2:
        raise ValueError(
            f"fit_deep_kernel(unlabelled_pairs=...) needs at least 2 pairs (the others are the negatives), got {P.shape[0]}."
        )
    if P.is_floating_point() and not torch.isfinite(P).all():
        raise ValueError("fit_deep_kernel(unlabelled_pairs=...) contains non-finite values.")
    return P.to(device=device)  # the feature module takes them as they are (e.g. uint8 or float frames)


def _clone_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict(keep_vars=True).items()}


def _load_state(module: nn.Module, state: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        current = module.state_dict(keep_vars=True)
        for k, v in state.items():
            current[k].copy_(v)


def _collapsed(policy: GPPolicy) -> torch.Tensor:
    """``[m]`` bool: outputs whose GP explains everything as noise or has a constant kernel."""
    gp = policy.gp
    m, d = policy.action_dim, policy.input_dim
    with torch.no_grad():
        s = gp.covar_module.outputscale.reshape(m)
        noise = gp.likelihood.noise.reshape(m)
        ls = gp.covar_module.base_kernel.lengthscale.reshape(m, d)
        return (s < 1e-3 * noise) | (ls.min(-1).values > 100.0 * math.sqrt(d))


def _revive_collapsed_gp(policy: GPPolicy) -> str | None:
    """Restarts GP hyperparameters stuck where the features get no gradient; returns what was done.

    A GP whose outputscale vanished next to its noise (everything explained as noise), or whose
    lengthscales are far beyond the spread of the standardized features (a constant kernel), has an
    (almost) zero gradient w.r.t. its inputs: the joint loop could not move the encoder. This happens
    when a previous fit met uninformative features (e.g. a random encoder). Those outputs restart from
    the constructor's initial outputscale and noise and the lengthscale prior's median.
    """
    gp = policy.gp
    cfg = policy.config()
    m, d = policy.action_dim, policy.input_dim
    with torch.no_grad():
        s = gp.covar_module.outputscale.reshape(m)
        noise = gp.likelihood.noise.reshape(m)
        ls = gp.covar_module.base_kernel.lengthscale.reshape(m, d)
        collapsed = _collapsed(policy)
        if not bool(collapsed.any()):
            return None
        new_s = torch.where(collapsed, torch.full_like(s, cfg["initial_outputscale"]), s)
        new_noise = torch.where(collapsed, torch.full_like(noise, max(cfg["initial_noise"], 2 * cfg["noise_lower_bound"])), noise)
        ls0 = torch.full_like(ls, math.sqrt(d) if cfg["lengthscale_prior"] == "default" else 1.0)
        lo, hi = cfg["lengthscale_lower_bound"], cfg["lengthscale_upper_bound"]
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
        loss, iters = policy._run_optimizer("lbfgs", params, Z, Yt, jitter, iterations, "fast", [0])
    except (NotPSDError, RuntimeError, ValueError, ArithmeticError) as err:
        policy._restore(params, start)
        return f"GP pre-fit failed ({_short(err)}), kept the previous hyperparameters"
    if _collapsed(policy).any():
        # uninformative latents (e.g. a random encoder): their GP optimum explains everything as
        # noise, where the encoder gets no gradient; start from the previous values instead
        policy._restore(params, start)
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

    See the module docstring for the procedure. The loss per step is

    ``nll + state_weight * state_mse + ssl_weight * infonce``

    * ``nll``: negative exact MLL per point (summed over outputs, GP priors included) of all ``n``
      training latents (of a random subset containing the batch with ``mll_subset``, or the policy's
      ``fit_subset``, below ``n``), standardized as the policy standardizes features, targets
      standardized as in :meth:`GPPolicy.fit`;
    * ``state_mse`` (only with ``aux_targets`` ``[n, k]``, aligned with the policy's training rows,
      e.g. the simulator's ground-truth state): mean squared error on the batch between
      ``feature.state_head(z)`` (``z`` the standardized latent, the GP's input) and the targets
      standardized per column; without a ``state_head`` the standardized latent itself regresses the
      targets (then ``k`` must equal ``input_dim``: each latent dimension is tied to one state
      variable);
    * ``infonce`` (only with ``unlabelled_pairs`` ``[n_pairs, 2, *obs_shape]``: consecutive
      observations ``(o_t, o_t+1)``, labelled or not): temporal contrastive loss on a batch of
      ``ssl_batch_size`` pairs, whose positives are the two latents of a pair and negatives the other
      pairs' latents, with logits ``-|z_a - z_b|^2 / ssl_temperature`` on latents standardized over the
      batch (the geometry of the RBF kernel, scale-free; the negatives keep the latents from
      collapsing). It shapes the latent space so that observations close in time are close in the
      GP's input space, without any ground-truth state.

    Rows may be in any order (e.g. mirrored frames with negated labels appended as extra rows).
    The encoder's parameters that do not require grad stay fixed. Everything runs on the policy's
    device. With the policy's ``num_threads="auto"`` the call runs on one CPU thread (on 2 shared
    cores a second OpenMP thread was 1.5x faster when the other core was idle and 16x slower when it
    was busy); set ``num_threads`` on the policy (an int, or None for torch's setting) to change it.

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
        >>> from torchrl_devdagger.modules import GPPolicy, PixelEncoder
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> enc = PixelEncoder(2, image_size=16, blocks=2)
        >>> policy = GPPolicy(2, feature=enc, capacity=64)
        >>> X = torch.rand(40, 6, 16, 16)
        >>> policy.set_data(X, X.mean((1, 2, 3)).unsqueeze(-1))
        >>> result = policy.fit(train_feature=True, max_iterations=20, batch_size=16)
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
            f"GPPolicy.fit(train_feature=True) (deep kernel learning) needs a trainable feature module, e.g. "
            f"PixelEncoder; this policy has {what}, so there is nothing to train with the GP: use "
            "fit(train_feature=False)."
        )
    if optimizer not in ("lbfgs", "adam"):
        raise ValueError(f"GPPolicy.fit(optimizer={optimizer!r}): expected 'lbfgs' or 'adam'.")
    n = policy.n_data
    if n == 0:
        raise RuntimeError(
            "GPPolicy.fit(train_feature=True) called with no training data (n_data == 0). Add data with "
            "policy.set_data(X, Y) or policy.extend(X, Y) first."
        )
    device = policy.device
    X, Y = policy.get_data()
    head = getattr(feature, "state_head", None)
    if head is not None and not isinstance(head, nn.Module):
        head = None
    T = _check_aux_targets(aux_targets, n, device, policy, head) if aux_targets is not None else None
    P = _check_pairs(unlabelled_pairs, policy.obs_shape, device) if unlabelled_pairs is not None else None
    use_state = T is not None and options.state_weight > 0
    use_ssl = P is not None and options.ssl_weight > 0

    # threads: with the policy's num_threads="auto", one thread on CPU. Measured on 2 shared cores
    # (n = 300, 6x64x64 stacks): with the other core idle, 2 threads ran a refit in 4.7-5.3 s instead
    # of 7.5 s; with another process busy on the other core, 10 joint steps took 31 s with 2 threads
    # and 1.9 s with one (OpenMP threads wait for each other at every op). An int or None on the
    # policy is used as it is.
    if policy.num_threads == "auto":
        threads = 1 if device.type == "cpu" else None
    else:
        threads = policy.num_threads
    return _call_with_threads(
        threads, _fit_impl, policy, options, X, Y, T if use_state else None, P if use_ssl else None, head,
        optimizer, objective, t0,
    )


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
    jitter = policy.jitter_levels[0]

    with torch.no_grad():
        y_mean, y_std = policy._target_statistics(Y)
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
        policy._data_version += 1
        msg = (
            f"GPPolicy.fit(train_feature=True) failed: {reason}. The previous feature weights, GP hyperparameters "
            "and normalization statistics were restored; the next fit tries again."
        )
        warnings.warn(msg, GPFitWarning, stacklevel=4)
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
        batches = None if full else _Batches(n, b, gen, device)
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
        ssl_batches = _Batches(P.shape[0], min(options.ssl_batch_size, P.shape[0]), gen, device) if P is not None else None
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
                rows = _subset_rows(n, sub_size, idx, gen).to(device)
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
                nce = _temporal_infonce(zz[: j.numel()], zz[j.numel() :], options.ssl_temperature)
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
        return fail(f"joint loop: {_short(err)}")
    joint_seconds = time.perf_counter() - t_joint

    # ---- batch norm on the whole training set, eval-mode latents, normalization fixed, GP-only fit
    try:
        recompute_batchnorm_statistics(feature, X, batch_size=options.eval_batch_size)
        feature.eval()
        Feat = _encode_chunks(feature, X, options.eval_batch_size)
        if not bool(torch.isfinite(Feat).all()):
            raise _DeepKernelFailed("non-finite eval-mode features")
        with torch.no_grad():
            x_mean, x_std = policy._input_statistics(Feat)
            for name, val in zip(stats_names, (x_mean, x_std, y_mean, y_std)):
                getattr(policy, name).copy_(val)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", GPFitWarning)
            gp_result = _call_with_threads(
                policy._threads_for(policy._fit_size(n), 512), policy._fit, options.gp_iterations, False, optimizer,
                objective, Feat,
            )
        if not gp_result.success:
            raise _DeepKernelFailed(f"the GP-only fit on the eval-mode features failed ({gp_result.message})")
        for m, flag in flags.items():
            m.train(flag)
        policy._rebuild_cache(Feat)
    except _DeepKernelFailed as err:
        return fail(str(err))
    except (NotPSDError, RuntimeError, ValueError, ArithmeticError) as err:
        return fail(f"final fit: {_short(err)}")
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
