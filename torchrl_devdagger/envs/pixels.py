"""Rendered frames to small float images: the first stage of the pixel pipeline."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, TensorSpec
from torchrl.envs.transforms import CatFrames as _TorchRLCatFrames, ObservationTransform
from torchrl.envs.transforms.utils import _set_missing_tolerance
from torchrl.envs.transforms.transforms import _apply_to_composite

from torchrl_devdagger._validation import check_int

__all__ = ["ResizeFrames", "CatFrames", "CART_CROP"]

# Rows 140..340 of gymnasium's 400x600 cart-pole frame hold the track, the cart and the pole at
# any angle before termination (cart top at y=100 from the bottom, pole 125 px long). Cropping
# them out of the frame keeps a 64 x 64 frame from spending most of its rows on white sky.
CART_CROP = (140, 0, 200, 600)


class ResizeFrames(ObservationTransform):
    """Resizes rendered ``uint8`` frames to ``[C, size, size]`` floats in ``[0, 1]``.

    Reads images of shape ``[*batch, H, W, C]`` (channels last, as gymnasium renders them) or
    ``[*batch, C, H, W]`` and writes ``[*batch, C, size, size]`` float32 images. The resize runs
    on the ``uint8`` image with torch's antialiased bilinear interpolation (cheaper than converting
    the full frame to float first), then the small image is scaled to ``[0, 1]`` and
    clamped, so the :class:`~torchrl.data.Bounded` spec always holds. It is applied on reset too.

    TorchRL's :class:`~torchrl.envs.transforms.Resize` relies on torchvision, which is not a
    dependency of this project; this transform only needs torch.

    Args:
        size (int): output height and width, at least 8.
        crop (tuple of int, optional): ``(top, left, height, width)`` window cut out of the frame
            before resizing, in input pixels. ``None`` (default) keeps the whole frame.
            :data:`CART_CROP` is the band of a cart-pole frame where the cart and the pole are.
        in_keys (sequence of NestedKey, optional): image entries. Defaults to ``["pixels"]``.
        out_keys (sequence of NestedKey, optional): defaults to ``in_keys``.
        channels_last (bool, optional): whether the input is ``[H, W, C]``. Defaults to ``True``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(
        ...     GymEnv("CartPole-v1", from_pixels=True, pixels_only=False), ResizeFrames(64)
        ... )
        >>> env.reset()["pixels"].shape
        torch.Size([3, 64, 64])
    """

    def __init__(
        self,
        size: int = 64,
        *,
        crop: Sequence[int] | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        channels_last: bool = True,
    ):
        self.size = check_int("frame_size", size, minimum=8)
        if crop is not None:
            if len(crop) != 4:
                raise ValueError(
                    f"crop={crop!r} is not allowed: pass (top, left, height, width) in input pixels, or None."
                )
            crop = tuple(check_int(f"crop[{i}]", c, minimum=0 if i < 2 else 1) for i, c in enumerate(crop))
        self.crop = crop
        self.channels_last = bool(channels_last)
        if in_keys is None:
            in_keys = ["pixels"]
        if out_keys is None:
            out_keys = list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=out_keys)

    def _apply_transform(self, frame: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            frame = frame.movedim(-1, -3)
        if self.crop is not None:
            top, left, height, width = self.crop
            frame = frame[..., top : top + height, left : left + width]
        batch = frame.shape[:-3]
        if len(batch) != 1:  # F.interpolate takes [N, C, H, W]
            frame = frame.unsqueeze(0) if not batch else frame.reshape(-1, *frame.shape[-3:])
        if not frame.dtype.is_floating_point and frame.dtype != torch.uint8:
            frame = frame.to(torch.uint8)
        small = F.interpolate(frame, size=(self.size, self.size), mode="bilinear", antialias=True, align_corners=False)
        if small.dtype == torch.uint8:
            small = small.to(torch.float32).div_(255.0)
        else:
            small = small.to(torch.float32).clamp_(0.0, 1.0)
        if len(batch) != 1:
            small = small.squeeze(0) if not batch else small.reshape(*batch, *small.shape[-3:])
        return small

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset

    @_apply_to_composite
    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        shape = observation_spec.shape
        if self.channels_last:
            channels, batch = shape[-1], shape[:-3]
        else:
            channels, batch = shape[-3], shape[:-3]
        return Bounded(
            low=0.0,
            high=1.0,
            shape=(*batch, channels, self.size, self.size),
            dtype=torch.float32,
            device=observation_spec.device,
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={self.size}, crop={self.crop}, keys={self.in_keys})"


class CatFrames(_TorchRLCatFrames):
    """TorchRL's :class:`~torchrl.envs.CatFrames` with a cheaper env step; called the same way.

    Same arguments, outputs, buffer (``_cat_buffers_<key>``, so the same ``state_dict()``) and
    reset behaviour. On a step that resets nothing, the new stack is one concatenation of the
    buffer's newest frames and the new frame, copied back into the buffer (TorchRL's rolls the
    buffer, copies the frame in and clones it). Resets, the first call (which creates the
    buffer), and data whose shape, dtype or device differs from the buffer's go through
    TorchRL's code.
    """

    def _call(self, next_tensordict: TensorDictBase, _reset=None) -> TensorDictBase:
        if _reset is not None or self.future or self.mask_key is not None:
            return super()._call(next_tensordict, _reset=_reset)
        dim, buffers = self.dim, self._buffers
        stacks = []
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            buffer = buffers.get(f"_cat_buffers_{in_key}")
            data = next_tensordict.get(in_key)
            if (
                buffer is None
                or isinstance(buffer, torch.nn.parameter.UninitializedBuffer)
                or data.dtype != buffer.dtype
                or data.device != buffer.device
                or data.ndim != buffer.ndim
            ):
                return super()._call(next_tensordict)
            axis = data.ndim + dim
            d = data.shape[axis]
            if d > buffer.shape[axis]:
                return super()._call(next_tensordict)
            kept = buffer.narrow(axis, d, buffer.shape[axis] - d)
            if kept.shape[:axis] != data.shape[:axis] or kept.shape[axis + 1 :] != data.shape[axis + 1 :]:
                return super()._call(next_tensordict)
            stacks.append((buffer, out_key, torch.cat((kept, data), axis)))
        for buffer, out_key, stack in stacks:
            buffer.copy_(stack)
            next_tensordict.set(out_key, stack)
        return next_tensordict
