"""A pixel encoder trained by regression onto the simulator's state: the visual novice's state estimate.

:func:`fit_state_estimator` trains a :class:`~torchrl_devdagger.modules.PixelEncoder` whose
``latent_dim`` is the size of a state feature (for cart-pole ``(theta * 100, theta_dot * 10)``) to
output that feature from the frames, by mean squared error. Used as the ``feature`` of a
:class:`~torchrl_devdagger.modules.GPPolicy`, it gives a GP that lives in the state novice's units:
its lengthscales, its linear mean and its predictive std mean what they mean for the state novice.

The targets are the simulator's state, which is free in simulation but privileged: no expert label
is spent on it, and a real robot would need a state estimate from elsewhere (motion capture, the
robot's own sensors) to train the encoder this way. Results that use it say so.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import nn

from torchrl_devdagger._validation import check_int, check_positive
from torchrl_devdagger.config._base import check_non_negative
from torchrl_devdagger.modules.batchnorm import recompute_batchnorm_statistics
from torchrl_devdagger.modules.gp.training_set import short_error

__all__ = ["StateEstimatorFitResult", "ensemble_fit_figures", "fit_state_estimator", "shift_sideways", "state_estimate_error"]


@dataclass
class StateEstimatorFitResult:
    """What :func:`fit_state_estimator` did.

    Attributes:
        success (bool): False if training met a non-finite loss; the encoder's weights and statistics
            were then restored to those from before the call.
        steps (int): Adam steps taken.
        frames (int): training frames (mirror images included).
        initial_rmse (list of float): RMSE of each target before training, eval mode.
        rmse (list of float): RMSE of each target after training, eval mode, on the training frames.
        seconds (float): wall time of the fit.
        message (str): why it failed, or ``""``.
        spread (list of float): an ensemble's fit only: the members' std of each target's estimate,
            averaged over the training frames (empty for one encoder).
    """

    success: bool = True
    steps: int = 0
    frames: int = 0
    initial_rmse: list[float] = field(default_factory=list)
    rmse: list[float] = field(default_factory=list)
    seconds: float = 0.0
    message: str = ""
    spread: list[float] = field(default_factory=list)


def state_estimate_error(encoder: nn.Module, frames: torch.Tensor, targets: torch.Tensor, *, batch_size: int = 512) -> torch.Tensor:
    """RMSE ``[d]`` of ``encoder(frames)`` against ``targets`` ``[n, d]``, eval mode, no grad."""
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.no_grad():
            se = torch.zeros(targets.shape[-1], dtype=torch.float64)
            for i in range(0, frames.shape[0], batch_size):
                pred = encoder(_as_float(frames[i : i + batch_size])).to(torch.float64)
                se += (pred - targets[i : i + batch_size].to(torch.float64)).square().sum(0)
        return (se / max(frames.shape[0], 1)).sqrt()
    finally:
        encoder.train(was_training)


def ensemble_fit_figures(ensemble: nn.Module, frames: torch.Tensor, targets: torch.Tensor, *,
                         batch_size: int = 512) -> tuple[list[float], list[float]]:
    """``(rmse, spread)`` of an ensemble on ``frames`` in one pass, eval mode, no grad: the RMSE ``[d]`` of the
    members' mean estimate against ``targets`` ``[n, d]``, and the members' std (over ``K``) of each estimate,
    averaged over the frames. ``ensemble`` has ``forward_members(x) -> [K, N, d]`` (an
    :class:`~torchrl_devdagger.modules.EncoderEnsemble`)."""
    was_training = ensemble.training
    ensemble.eval()
    try:
        with torch.no_grad():
            se = torch.zeros(targets.shape[-1], dtype=torch.float64)
            spread = torch.zeros(targets.shape[-1], dtype=torch.float64)
            for i in range(0, frames.shape[0], batch_size):
                members = ensemble.forward_members(_as_float(frames[i : i + batch_size]))
                se += (members.mean(0).to(torch.float64) - targets[i : i + batch_size].to(torch.float64)).square().sum(0)
                spread += members.to(torch.float64).std(0, unbiased=False).sum(0)
        n = max(frames.shape[0], 1)
        return (se / n).sqrt().tolist(), (spread / n).tolist()
    finally:
        ensemble.train(was_training)


def shift_sideways(frames: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """``frames`` ``[n, C, H, W]`` with frame ``i`` moved right by ``offsets[i]`` pixels (left if negative), the
    edge column repeated where the frame moved away from it.

    Examples:
        >>> frames = torch.arange(4.0).view(1, 1, 1, 4)
        >>> shift_sideways(frames, torch.tensor([1])).flatten().tolist()
        [0.0, 0.0, 1.0, 2.0]
    """
    n, _, _, width = frames.shape
    columns = (torch.arange(width, device=frames.device) - offsets.to(frames.device).view(n, 1)).clamp_(0, width - 1)
    return frames.gather(-1, columns.view(n, 1, 1, width).expand(frames.shape))


def _as_float(frames: torch.Tensor) -> torch.Tensor:
    return frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()


def fit_state_estimator(
    encoder: nn.Module,
    frames: torch.Tensor,
    targets: torch.Tensor,
    *,
    steps: int = 200,
    batch_size: int = 64,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    shift: int = 0,
    generator: torch.Generator | None = None,
) -> StateEstimatorFitResult:
    """Trains ``encoder`` to map ``frames`` onto ``targets`` by mean squared error (warm-started).

    ``steps`` Adam steps on mini-batches of ``batch_size`` frames drawn without replacement from
    ``frames`` (epoch after epoch), the encoder in train mode. Then the batch-norm statistics are
    recomputed on all frames
    (:func:`~torchrl_devdagger.modules.recompute_batchnorm_statistics`) and the encoder is left in
    eval mode. The encoder's input standardization (``set_input_statistics``) is fixed from the
    frames at the first call, if it has one and it is not set. The targets are used as they are:
    scale them beforehand (e.g. with a
    :class:`~torchrl_devdagger.modules.FeatureScaling`) so that each has a spread of order one to
    ten.

    Args:
        encoder (nn.Module): ``[n, C, H, W] -> [n, d]``, e.g.
            ``PixelEncoder(latent_dim=d, input_standardization=True)``.
        frames (Tensor): ``[n, C, H, W]`` floats in ``[0, 1]`` or ``uint8`` (divided by 255).
        targets (Tensor): ``[n, d]`` finite floats.
        steps (int): Adam steps. Defaults to 200.
        batch_size (int): frames per step. Defaults to 64.
        lr (float): Adam's learning rate. Defaults to 1e-3.
        weight_decay (float): AdamW's decoupled weight decay. Defaults to 0.
        shift (int): each mini-batch frame stack is moved sideways by a random whole number of pixels in
            ``[-shift, shift]`` (its edge columns repeated; all channels alike), drawn from ``generator``:
            for targets that do not depend on the horizontal position in the frame (the pole's angle and
            its rate, wherever the cart is). Defaults to 0 (none).
        generator (torch.Generator, optional): the mini-batch order (default: torch's global RNG).

    Returns:
        StateEstimatorFitResult: ``success=False`` (weights restored) on a non-finite loss.

    Raises:
        ValueError: on shapes that disagree, non-finite targets, or bad options.

    Examples:
        >>> import torch
        >>> from torchrl_devdagger.modules import PixelEncoder, fit_state_estimator
        >>> encoder = PixelEncoder(2, image_size=16, blocks=2)
        >>> frames, targets = torch.rand(32, 6, 16, 16), torch.randn(32, 2)
        >>> result = fit_state_estimator(encoder, frames, targets, steps=5, batch_size=8)
        >>> result.success, len(result.rmse)
        (True, 2)
    """
    steps = check_int("fit_state_estimator(steps)", steps, minimum=0)
    batch_size = check_int("fit_state_estimator(batch_size)", batch_size, minimum=1)
    lr = check_positive("fit_state_estimator(lr)", lr)
    weight_decay = check_non_negative("fit_state_estimator(weight_decay)", weight_decay)
    shift = check_int("fit_state_estimator(shift)", shift, minimum=0)
    if frames.ndim != 4 or targets.ndim != 2 or frames.shape[0] != targets.shape[0]:
        raise ValueError(
            f"fit_state_estimator: frames {tuple(frames.shape)} and targets {tuple(targets.shape)} must be "
            "[n, C, H, W] and [n, d] with the same n."
        )
    if frames.shape[0] == 0:
        raise ValueError("fit_state_estimator: no frames to train on (n = 0).")
    targets = targets.to(torch.float32)
    if not torch.isfinite(targets).all():
        raise ValueError("fit_state_estimator: the targets hold non-finite values; refusing to train on them.")
    start = time.perf_counter()
    n = frames.shape[0]
    result = StateEstimatorFitResult(frames=n)
    saved = {k: v.detach().clone() for k, v in encoder.state_dict().items()}
    if hasattr(encoder, "set_input_statistics") and not bool(getattr(encoder, "input_statistics_set", True)):
        encoder.set_input_statistics(_as_float(frames))
    result.initial_rmse = state_estimate_error(encoder, frames, targets).tolist()
    optimizer = torch.optim.AdamW([p for p in encoder.parameters() if p.requires_grad], lr=lr, weight_decay=weight_decay)
    order, cursor = torch.randperm(n, generator=generator), 0
    encoder.train()
    try:
        for step in range(steps):
            if cursor + min(batch_size, n) > n:
                order, cursor = torch.randperm(n, generator=generator), 0
            idx = order[cursor : cursor + batch_size]
            cursor += len(idx)
            batch = _as_float(frames[idx])
            if shift:
                batch = shift_sideways(batch, torch.randint(-shift, shift + 1, (len(idx),), generator=generator))
            loss = (encoder(batch) - targets[idx]).square().mean()
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss {float(loss.detach())} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            result.steps = step + 1
        recompute_batchnorm_statistics(encoder, _as_float(frames))
    except (FloatingPointError, RuntimeError) as err:
        encoder.load_state_dict(saved)
        result.success, result.message = False, short_error(err)
    encoder.eval()
    result.rmse = state_estimate_error(encoder, frames, targets).tolist()
    result.seconds = time.perf_counter() - start
    return result
