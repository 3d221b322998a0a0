"""Batch-norm statistics recomputed exactly on a data set (for a feature module used in eval mode)."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["recompute_batchnorm_statistics"]


class _StopForward(Exception):
    pass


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
