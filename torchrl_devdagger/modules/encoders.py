"""Pixel encoders of the visual novice: stacked frames to a small latent, the GP's input.

:class:`PixelEncoder` maps ``[*batch, C, H, W]`` images (two stacked RGB frames by default, floats
in ``[0, 1]``) to ``[*batch, latent_dim]``. It is the ``feature`` module of a
:class:`~torchrl_devdagger.modules.GPPolicy`, trained jointly with the GP by deep kernel learning
(:func:`~torchrl_devdagger.modules.fit_deep_kernel`). Two architectures:

* ``"plain"``: the DevDAgger paper's CNN (its Fig. 2 and the authors' code): blocks of
  ``[5x5 conv (SAME padding), BatchNorm2d, ReLU, 2x2 max-pool]``, flatten, then linear layers that
  shrink by 4 (``96 -> 24 -> latent`` at 64 x 64 with 4 blocks of 6 channels).
* ``"spectral_residual"``: a distance-aware variant in the style of DUE/SNGP. Residual blocks
  ``x + f(x)`` whose branch ``f`` is built from convolutions normalized by their exact operator
  norm (power iteration on the convolution itself), so that ``Lip(f) <= spectral_coeff < 1`` and
  each block is bi-Lipschitz: ``(1 - c) |dx| <= |d(x + f(x))| <= (1 + c) |dx|``. Features then
  cannot collapse distinct inputs onto each other inside the residual stack, and frames unlike the
  training frames tend to map away from the training latents (where the GP's std is high) instead
  of onto them. Downsampling is 2x2 average pooling; the head is spectral-normalized linear layers
  (``torch.nn.utils.parametrizations.spectral_norm``), so the whole encoder is Lipschitz.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils import parametrize
from torch.nn.utils.parametrizations import spectral_norm

from torchrl_devdagger._validation import check_choice, check_int, check_positive
from torchrl_devdagger.config.novice import ENCODER_ARCHITECTURES
from torchrl_devdagger.modules.registry import register_feature

__all__ = ["PixelEncoder", "make_encoder", "ENCODER_ARCHITECTURES"]



class _ConvOperatorNorm(nn.Module):
    """Parametrization ``W -> W / max(1, sigma(W) / target)``, ``sigma`` the conv's operator norm.

    ``sigma`` is the largest singular value of the *convolution* (stride 1, zero padding) acting on
    inputs of a fixed shape, estimated by power iteration with ``conv2d`` and its adjoint
    ``conv_transpose2d`` (as in DUE's ``spectral_norm_conv``). Unlike the spectral norm of the
    reshaped ``[out, in * k * k]`` weight matrix (which can underestimate the operator norm by up to
    a factor ``k``), this bounds the layer's Lipschitz constant itself. In train mode every forward
    runs ``n_power_iterations`` and stores ``sigma``; in eval mode the stored ``sigma`` is used (no
    extra convolution on the per-step path).
    """

    def __init__(self, weight: torch.Tensor, in_shape: tuple[int, int, int], padding: int, target: float, n_power_iterations: int = 1):
        super().__init__()
        self.padding = int(padding)
        self.target = float(target)
        self.n_power_iterations = int(n_power_iterations)
        u = torch.randn(1, *in_shape, dtype=weight.dtype, device=weight.device)
        self.register_buffer("u", u / u.norm().clamp_min(1e-12))
        self.register_buffer("sigma", torch.ones((), dtype=weight.dtype, device=weight.device))
        with torch.no_grad():
            v = self._power_iteration(weight, 30)
            self.sigma.copy_((F.conv2d(self.u, weight, padding=self.padding) * v).sum())

    def _power_iteration(self, weight: torch.Tensor, steps: int) -> torch.Tensor:
        u = self.u
        v = None
        for _ in range(steps):
            v = F.conv2d(u, weight, padding=self.padding)
            v = v / v.norm().clamp_min(1e-12)
            u = F.conv_transpose2d(v, weight, padding=self.padding)
            u = u / u.norm().clamp_min(1e-12)
        self.u.copy_(u)
        return v

    def forward(self, weight: torch.Tensor) -> torch.Tensor:
        if self.training:
            with torch.no_grad():
                v = self._power_iteration(weight, self.n_power_iterations)
            u = self.u.clone()  # a leaf for autograd; later power iterations update self.u in place
            sigma = (F.conv2d(u, weight, padding=self.padding) * v).sum()
            with torch.no_grad():
                self.sigma.copy_(sigma.detach())
        else:
            sigma = self.sigma
        return weight / torch.clamp(sigma / self.target, min=1.0)


def _lipschitz_conv(in_ch: int, out_ch: int, hw: tuple[int, int], target: float) -> nn.Conv2d:
    conv = nn.Conv2d(in_ch, out_ch, 3, padding=1)
    parametrize.register_parametrization(conv, "weight", _ConvOperatorNorm(conv.weight.detach(), (in_ch, *hw), 1, target))
    return conv


class _SpectralResidualBlock(nn.Module):
    """``y = x + c * conv_b(relu(conv_a(relu(x))))`` with ``Lip(conv_a) <= 1``, ``Lip(conv_b) <= c``."""

    def __init__(self, channels: int, hw: tuple[int, int], coeff: float):
        super().__init__()
        self.conv_a = _lipschitz_conv(channels, channels, hw, 1.0)
        self.conv_b = _lipschitz_conv(channels, channels, hw, coeff)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv_b(F.relu(self.conv_a(F.relu(x))))


@register_feature
class PixelEncoder(nn.Module):
    """CNN encoder of stacked frames: ``[*batch, C, H, W]`` in ``[0, 1]`` to ``[*batch, latent_dim]``.

    ``"plain"`` (default, the DevDAgger paper's network): ``blocks`` blocks of ``[Conv2d(5x5,
    padding=2), BatchNorm2d, ReLU, MaxPool2d(2)]`` with ``channels`` channels, flatten
    (``channels * (H / 2^blocks) * (W / 2^blocks)`` = 96 at the defaults), then linear layers of
    ``hidden_sizes`` (default: one layer of a quarter of the flattened size, 24) with ReLU between
    them and none after the last, ending at ``latent_dim``.

    ``"spectral_residual"``: a Lipschitz-controlled 3x3 stem conv (``C -> channels``), then
    ``blocks`` times [2x2 average pooling, residual block ``x + f(x)`` with ``Lip(f) <=
    spectral_coeff``], flatten, spectral-normalized linear layers of the same sizes. No batch norm
    (it would void the Lipschitz bound). See the module docstring.

    Integer (``uint8``) inputs are divided by 255; float inputs are used as they are. The batch
    dimensions are flattened for the convolutions and restored in the output; an unbatched
    ``[C, H, W]`` image gives ``[latent_dim]``. The network runs in the dtype of its parameters.

    Args:
        latent_dim (int): output dimension (the GP input dimension). The paper tries 2, 4, 8, 16.
            Defaults to 4.

    Keyword Args:
        in_channels (int): input channels ``C``. Defaults to 6 (two stacked RGB frames).
        image_size (int or (int, int)): input ``H`` and ``W``. Defaults to 64.
        architecture (str): ``"plain"`` or ``"spectral_residual"``. Defaults to ``"plain"``.
        blocks (int): number of conv blocks (each halves the resolution). Defaults to 4.
        channels (int): channels of every block. Defaults to 6 (the authors' code).
        hidden_sizes (sequence of int, optional): widths of the hidden linear layers between the
            flattened features and the latent. Defaults to ``(flat // 4,)`` (``96 -> 24 -> latent``);
            ``()`` for a single linear layer.
        spectral_coeff (float): Lipschitz bound of each residual branch (``"spectral_residual"``),
            in ``(0, 1)``. Defaults to 0.95.
        input_standardization (bool): standardize inputs by a mean image and a residual std fixed
            from data (:meth:`set_input_statistics`; the first deep-kernel fit sets them). Defaults to True.
        state_head_dim (int): if > 0, adds ``state_head = nn.Linear(latent_dim, state_head_dim)``,
            an auxiliary head regressing the simulator's state from the latent during deep kernel
            training (not used by :meth:`forward`). Defaults to 0 (no head).
        frame_differences (bool): append the differences of consecutive stacked frames as extra input
            channels (``frame_{i+1} - frame_i``, ``(frames - 1) * frame_channels`` of them), standardized by
            their own mean image and residual std: the pole's sub-pixel motion is a few percent of a
            pixel's intensity in the frames, but the whole signal of the difference. The first conv
            could compute them; given explicitly they are not drowned by the static scene at
            initialization. Channels after the frames (action planes) are kept as they are. Defaults to False.
        frame_channels (int): channels of one frame (3: RGB). Defaults to 3.
        frames (int, optional): frames stacked in the leading ``frames * frame_channels`` input channels.
            Defaults to ``in_channels // frame_channels``.

    Raises:
        ValueError: for invalid arguments (naming the argument, its value and what is allowed) and,
            in :meth:`forward`, for inputs not shaped ``[..., C, H, W]``.

    Examples:
        >>> import torch
        >>> from torchrl_devdagger.modules import PixelEncoder
        >>> enc = PixelEncoder(latent_dim=4).eval()
        >>> enc(torch.rand(8, 6, 64, 64)).shape
        torch.Size([8, 4])
        >>> enc(torch.rand(6, 64, 64)).shape
        torch.Size([4])
        >>> small = PixelEncoder(2, in_channels=6, image_size=16, blocks=2, architecture="spectral_residual")
        >>> small(torch.rand(3, 5, 6, 16, 16)).shape
        torch.Size([3, 5, 2])
        >>> moving = PixelEncoder(2, in_channels=7, frame_differences=True, frames=2)  # two RGB frames, one action plane
        >>> moving.conv_in_channels, moving(torch.rand(5, 7, 64, 64)).shape
        (10, torch.Size([5, 2]))
    """

    def __init__(
        self,
        latent_dim: int = 4,
        *,
        in_channels: int = 6,
        image_size: int | Sequence[int] = 64,
        architecture: str = "plain",
        blocks: int = 4,
        channels: int = 6,
        hidden_sizes: Sequence[int] | None = None,
        spectral_coeff: float = 0.95,
        state_head_dim: int = 0,
        input_standardization: bool = True,
        frame_differences: bool = False,
        frame_channels: int = 3,
        frames: int | None = None,
    ) -> None:
        super().__init__()
        latent_dim = check_int("PixelEncoder(latent_dim)", latent_dim, minimum=1)
        in_channels = check_int("PixelEncoder(in_channels)", in_channels, minimum=1)
        architecture = check_choice("PixelEncoder(architecture)", architecture, ENCODER_ARCHITECTURES)
        blocks = check_int("PixelEncoder(blocks)", blocks, minimum=1)
        channels = check_int("PixelEncoder(channels)", channels, minimum=1)
        state_head_dim = check_int("PixelEncoder(state_head_dim)", state_head_dim, minimum=0)
        spectral_coeff = check_positive("PixelEncoder(spectral_coeff)", spectral_coeff)
        if not spectral_coeff < 1.0:
            raise ValueError(
                f"PixelEncoder(spectral_coeff)={spectral_coeff!r} is not allowed: it must be in (0, 1) (the Lipschitz "
                "bound of each residual branch; >= 1 lets a block collapse distinct inputs)."
            )
        frame_channels = check_int("PixelEncoder(frame_channels)", frame_channels, minimum=1)
        frames = in_channels // frame_channels if frames is None else check_int("PixelEncoder(frames)", frames, minimum=1)
        if frames * frame_channels > in_channels:
            raise ValueError(
                f"PixelEncoder(frames)={frames} with frame_channels={frame_channels} needs {frames * frame_channels} input "
                f"channels, more than in_channels={in_channels}: the frames are the leading channels of the input."
            )
        self.frame_differences = bool(frame_differences)
        if self.frame_differences and frames < 2:
            raise ValueError(
                f"PixelEncoder(frame_differences=True) needs at least 2 stacked frames, got frames={frames} "
                f"(in_channels={in_channels}, frame_channels={frame_channels}): stack more frames (env.frames) or turn "
                "the differences off."
            )
        self.frame_channels = frame_channels
        self.frames = frames
        self.diff_channels = (frames - 1) * frame_channels if self.frame_differences else 0
        self.conv_in_channels = in_channels + self.diff_channels
        if isinstance(image_size, (list, tuple)):
            if len(image_size) != 2:
                raise ValueError(
                    f"PixelEncoder(image_size)={tuple(image_size)!r} is not allowed: pass one int or (height, width)."
                )
            height, width = (check_int(f"PixelEncoder(image_size[{i}])", s, minimum=1) for i, s in enumerate(image_size))
        else:
            height = width = check_int("PixelEncoder(image_size)", image_size, minimum=1)
        h, w = height, width
        for _ in range(blocks):
            h, w = h // 2, w // 2
        if h < 1 or w < 1:
            raise ValueError(
                f"PixelEncoder(blocks)={blocks} is not allowed for image_size=({height}, {width}): each block halves "
                f"the resolution, so blocks must be at most {int(math.log2(min(height, width)))} for this image size."
            )
        flat = channels * h * w
        if hidden_sizes is None:
            hidden_sizes = (flat // 4,) if flat // 4 >= 1 else ()
        hidden_sizes = tuple(check_int(f"PixelEncoder(hidden_sizes[{i}])", s, minimum=1) for i, s in enumerate(hidden_sizes))

        self.latent_dim = latent_dim
        self.in_channels = in_channels
        self.image_size = (height, width)
        self.architecture = architecture
        self.blocks = blocks
        self.channels = channels
        self.hidden_sizes = hidden_sizes
        self.spectral_coeff = spectral_coeff
        self.state_head_dim = state_head_dim
        self.flat_features = flat

        layers: list[nn.Module] = []
        if architecture == "plain":
            c = self.conv_in_channels
            for _ in range(blocks):
                layers += [
                    nn.Conv2d(c, channels, 5, padding=2, bias=False),  # the batch norm's shift is the bias
                    nn.BatchNorm2d(channels),
                    nn.ReLU(),
                    nn.MaxPool2d(2),
                ]
                c = channels
        else:
            hw = (height, width)
            layers.append(_lipschitz_conv(self.conv_in_channels, channels, hw, 1.0))
            for _ in range(blocks):
                hw = (hw[0] // 2, hw[1] // 2)
                layers += [nn.AvgPool2d(2), _SpectralResidualBlock(channels, hw, spectral_coeff)]
        layers.append(nn.Flatten())
        self.conv = nn.Sequential(*layers)
        sizes = (flat, *hidden_sizes, latent_dim)
        head: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            lin = nn.Linear(a, b)
            if architecture == "spectral_residual":
                lin = spectral_norm(lin)
            head.append(lin)
            if i < len(sizes) - 2:
                head.append(nn.ReLU())
        self.head = nn.Sequential(*head)
        self.state_head = nn.Linear(latent_dim, state_head_dim) if state_head_dim > 0 else None
        self.input_standardization = bool(input_standardization)
        # (x - pixel_mean) / pixel_scale: a rendered scene is mostly static background, and the
        # pole's sub-pixel moves are a few percent of a pixel's intensity; without this the first
        # layer sees a near-constant image. Set from data by set_input_statistics (the first
        # deep-kernel fit does it), then fixed.
        self.register_buffer("pixel_mean", torch.zeros(in_channels, height, width))
        self.register_buffer("pixel_scale", torch.ones(()))
        self.register_buffer("input_statistics_set", torch.zeros((), dtype=torch.bool))
        if self.frame_differences:  # only then: state dicts of encoders without them keep their keys
            self.register_buffer("diff_mean", torch.zeros(self.diff_channels, height, width))
            self.register_buffer("diff_scale", torch.ones(()))

    def _differences(self, x: torch.Tensor) -> torch.Tensor:
        """``frame_{i+1} - frame_i`` of images ``x`` ``[N, C, H, W]`` (floats): ``[N, diff_channels, H, W]``."""
        n = self.frames * self.frame_channels
        return x[:, self.frame_channels : n] - x[:, : n - self.frame_channels]

    @torch.no_grad()
    def set_input_statistics(self, x: torch.Tensor) -> None:
        """Fixes the input standardization to the mean image and the residual std of images ``x`` ``[N, C, H, W]``."""
        if not self.input_standardization:
            return
        if x.ndim != 4 or tuple(x.shape[1:]) != self.input_shape or x.shape[0] == 0:
            raise ValueError(
                f"PixelEncoder.set_input_statistics: expected images [N >= 1, {', '.join(map(str, self.input_shape))}], "
                f"got {tuple(x.shape)}."
            )
        x = x.to(self.pixel_mean.dtype) / (255.0 if not x.is_floating_point() else 1.0)
        pairs = [(x, self.pixel_mean, self.pixel_scale)]
        if self.frame_differences:
            pairs.append((self._differences(x), self.diff_mean, self.diff_scale))
        for images, mean_buffer, scale_buffer in pairs:
            mean = images.mean(0)
            scale = (images - mean).std()
            mean_buffer.copy_(mean)
            scale_buffer.copy_(scale if float(scale) > 1e-6 else torch.ones_like(scale))
        self.input_statistics_set.fill_(True)

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of one input image."""
        return (self.in_channels, *self.image_size)

    def config(self) -> dict[str, Any]:
        """The constructor arguments as plain Python values (``make_encoder(enc.config())`` rebuilds it)."""
        return {
            "latent_dim": self.latent_dim,
            "in_channels": self.in_channels,
            "image_size": list(self.image_size),
            "architecture": self.architecture,
            "blocks": self.blocks,
            "channels": self.channels,
            "hidden_sizes": list(self.hidden_sizes),
            "spectral_coeff": self.spectral_coeff,
            "state_head_dim": self.state_head_dim,
            "input_standardization": self.input_standardization,
            "frame_differences": self.frame_differences,
            "frame_channels": self.frame_channels,
            "frames": self.frames,
        }

    def to_config(self) -> dict[str, Any]:
        """``{"type": "PixelEncoder", **config()}``: what :meth:`from_config` (and ``GPPolicy.load``) rebuilds."""
        return {"type": "PixelEncoder", **self.config()}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "PixelEncoder":
        """Rebuilds an encoder from :meth:`to_config` (or :meth:`config`); its weights come from a state dict."""
        return make_encoder(config)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Latents ``[*batch, latent_dim]`` of images ``x`` ``[*batch, C, H, W]``."""
        shape = self.input_shape
        if x.ndim < 3 or tuple(x.shape[-3:]) != shape:
            raise ValueError(
                f"PixelEncoder: expected images of shape [..., C, H, W] = [..., {shape[0]}, {shape[1]}, {shape[2]}] "
                f"(in_channels={shape[0]}, image_size={self.image_size}), got a tensor of shape {tuple(x.shape)}. "
                "Stack the frames on the channel dimension, channels first."
            )
        batch = x.shape[:-3]
        param = self.head[0].bias
        if not x.is_floating_point():
            x = x.to(param.dtype).div_(255.0)
        elif x.dtype != param.dtype:
            x = x.to(param.dtype)
        x = x.reshape(-1, *shape)
        if x.shape[0] == 0:
            return x.new_zeros(*batch, self.latent_dim)
        if self.frame_differences:
            d = self._differences(x)
            if self.input_standardization:
                d = (d - self.diff_mean) / self.diff_scale
        if self.input_standardization:
            x = (x - self.pixel_mean) / self.pixel_scale
        if self.frame_differences:
            x = torch.cat([x, d], dim=1)
        z = self.head(self.conv(x))
        return z.reshape(*batch, self.latent_dim)

    def extra_repr(self) -> str:
        return (
            f"latent_dim={self.latent_dim}, architecture={self.architecture!r}, input_shape={self.input_shape}, "
            f"blocks={self.blocks}, channels={self.channels}, frame_differences={self.frame_differences}"
        )


def make_encoder(name_or_cfg: str | Mapping[str, Any] | PixelEncoder = "plain", **overrides: Any) -> PixelEncoder:
    """Builds a :class:`PixelEncoder` from an architecture name or a config dict (e.g. :meth:`PixelEncoder.config`).

    Args:
        name_or_cfg: ``"plain"``, ``"spectral_residual"``, a dict of :class:`PixelEncoder` arguments
            (``"architecture"`` among them, or ``"type": "PixelEncoder"``), or an encoder (returned as is
            when there are no overrides).
        **overrides: constructor arguments that replace those of the config.

    Raises:
        ValueError: for an unknown name, unknown config keys or invalid values.

    Examples:
        >>> from torchrl_devdagger.modules import make_encoder
        >>> make_encoder("spectral_residual", latent_dim=8).latent_dim
        8
        >>> enc = make_encoder({"architecture": "plain", "latent_dim": 2})
        >>> make_encoder(enc.config()).config() == enc.config()
        True
    """
    if isinstance(name_or_cfg, PixelEncoder):
        if not overrides:
            return name_or_cfg
        cfg = name_or_cfg.config()
    elif isinstance(name_or_cfg, str):
        check_choice("make_encoder(name_or_cfg)", name_or_cfg, ENCODER_ARCHITECTURES)
        cfg = {"architecture": name_or_cfg}
    elif isinstance(name_or_cfg, Mapping):
        cfg = dict(name_or_cfg)
        kind = cfg.pop("type", "PixelEncoder")
        if kind != "PixelEncoder":
            raise ValueError(f"make_encoder: config type={kind!r} is not allowed: choose 'PixelEncoder'.")
    else:
        raise ValueError(
            f"make_encoder(name_or_cfg={name_or_cfg!r}) is not allowed: pass an architecture name "
            f"({', '.join(map(repr, ENCODER_ARCHITECTURES))}), a config dict or a PixelEncoder."
        )
    cfg.update(overrides)
    allowed = ("latent_dim", "in_channels", "image_size", "architecture", "blocks", "channels", "hidden_sizes",
               "spectral_coeff", "state_head_dim", "input_standardization", "frame_differences", "frame_channels", "frames")
    unknown = sorted(set(cfg) - set(allowed))
    if unknown:
        raise ValueError(f"make_encoder: unknown config key(s) {unknown}; allowed: {', '.join(allowed)}.")
    return PixelEncoder(**cfg)
