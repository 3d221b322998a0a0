"""A batched torch cart-pole renderer: ``B`` small frames straight from ``B`` states.

gymnasium draws one 600 x 400 frame per env with pygame, and the pixel pipeline then shrinks it
to 64 x 64 (:class:`~torchrl_devdagger.envs.pixels.ResizeFrames`). :func:`render_cartpole`
produces the shrunk frames directly: the same scene (cart, pole, axle and track, in gymnasium's
canvas coordinates and colours) is integrated against the same antialiasing filter that the
resize applies, without ever building the large frame.

How: every shape of the scene crosses a canvas row in one interval (cart, pole and axle are
convex), so a frame is a sum over canvas rows of coloured intervals. The horizontal filter of an
interval is exact area coverage, read from a cached cumulative table of the resize's column
weights (a linear interpolation at the two end points); the vertical filter is the resize's row
weights, applied as one matrix product. Rows are sampled once per canvas row, as pygame's scanline
rasterizer does, so there is no supersampling factor to tune: the result is the box-filtered
scene resized with torch's own antialiased-bilinear weights. The painter's order of gymnasium
(cart, pole, axle, then the track line over everything) is kept by subtracting the covered parts
of each interval. Per call the work is a few tensor ops over ``[rows, B, window]``, where
``rows`` (about 150) are the canvas rows the batch's cart and pole can touch and ``window`` (about
10 of 64) the output columns around each cart, then one ``[out rows, rows] @ [rows, B * window]``
product; there is no Python loop over envs or pixels (``bench/pixel_pipeline.py`` measures it).
"""
from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import ObservationTransform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.envs.pixels import CART_CROP

__all__ = ["render_cartpole", "RenderFrames"]

# gymnasium's CartPoleEnv.render(), in canvas pixels. The canvas is 600 x 400; pygame's y axis
# (row index before the final vertical flip) points up in the picture: image row = 399 - y.
_CANVAS_W, _CANVAS_H = 600, 400
_SCALE = _CANVAS_W / (2 * 2.4)  # world_width = 2 * x_threshold: 125 px per metre
_TRACK_Y = 100  # carty, also the row of the black track line drawn last, over everything
_PIVOT_Y = _TRACK_Y + 30.0 / 4  # carty + axleoffset
# Effective extents of what pygame fills: it truncates vertex coordinates and fills scanline
# intervals inclusively, which on average grows every shape by half a pixel on each side.
_CART_HALF_W = 50.0 / 2 + 0.5
_CART_ROWS = (85, 115)  # y = carty -/+ cartheight / 2, both rows filled
_POLE_HALF_W = 10.0 / 2 + 0.5
_POLE_BOTTOM = -10.0 / 2 - 0.5
_POLE_TOP = _SCALE * 2 * 0.5 - 10.0 / 2 + 0.5  # polelen - polewidth / 2 (length = 0.5 m)
# filled_circle + aacircle of radius 5 at (int(cartx), int(107.5)): half-width of the axle disc in
# each of its 11 rows, measured on gymnasium's frames (rows 102..112, end rows antialiased).
_AXLE_Y = int(_PIVOT_Y)
_AXLE_HALF_W = (2.0, 3.5, 4.5, 5.5, 5.5, 5.5, 5.5, 5.5, 4.5, 3.5, 2.0)
_AXLE_ROWS = (_AXLE_Y - 5, _AXLE_Y + 5)

_CART_RGB = (0, 0, 0)
_POLE_RGB = (202, 152, 101)
_AXLE_RGB = (129, 132, 203)


def check_crop(crop: Sequence[int] | str | None) -> tuple[int, int, int, int]:
    """Returns ``crop`` as a ``(top, left, height, width)`` box inside the 400 x 600 canvas.

    ``None`` is the whole canvas and ``"cart"`` is :data:`~torchrl_devdagger.envs.pixels.CART_CROP`.

    Raises:
        ValueError: naming ``crop`` for anything else or a box that leaves the canvas.
    """
    if crop is None:
        return (0, 0, _CANVAS_H, _CANVAS_W)
    if isinstance(crop, str):
        if crop != "cart":
            raise ValueError(f"crop={crop!r} is not allowed: choose 'cart', a (top, left, height, width) box or None.")
        return CART_CROP
    try:
        crop = tuple(crop)
    except TypeError:
        raise ValueError(
            f"crop={crop!r} is not allowed: pass (top, left, height, width) in canvas pixels, 'cart' or None."
        ) from None
    if len(crop) != 4:
        raise ValueError(
            f"crop={crop!r} is not allowed: pass (top, left, height, width) in canvas pixels, 'cart' or None."
        )
    top, left, height, width = (check_int(f"crop[{i}]", c, minimum=0 if i < 2 else 1) for i, c in enumerate(crop))
    if top + height > _CANVAS_H or left + width > _CANVAS_W:
        raise ValueError(
            f"crop={crop!r} is not allowed: the box must lie inside the {_CANVAS_H} x {_CANVAS_W} canvas "
            f"(top + height <= {_CANVAS_H}, left + width <= {_CANVAS_W})."
        )
    return (top, left, height, width)


def _resize_weights(n_in: int, n_out: int) -> torch.Tensor:
    """``[n_in, n_out]`` weights of torch's antialiased bilinear resize along one axis."""
    eye = torch.eye(n_in, dtype=torch.float64).view(1, n_in, 1, n_in)
    w = F.interpolate(eye, size=(1, n_out), mode="bilinear", antialias=True, align_corners=False)
    return w.view(n_in, n_out)


class _Tables:
    """Everything :func:`render_cartpole` needs that depends only on (frame_size, crop, device)."""

    def __init__(self, frame_size: int, crop: tuple[int, int, int, int], device: torch.device):
        top, left, height, width = crop
        size = frame_size
        self.size, self.left, self.width = size, float(left), float(width)
        self.col_scale = width / size  # crop pixels per output column
        wx = _resize_weights(width, size)  # [width, S]
        cum = torch.cat([torch.zeros(1, size, dtype=wx.dtype), wx.cumsum(0)[:-1]])
        # G_j(u) = cum[n, j] + (u - n) * wx[n, j] for n = floor(u): the filter of output column j
        # integrated over [0, u] (u in crop pixels), stored flat as pairs at n * S + j.
        self.col_table = torch.stack([cum, wx], dim=-1).reshape(-1).to(device=device, dtype=torch.float32)

        wy_img = _resize_weights(height, size).T  # [S, height] over image rows of the crop
        wy = torch.zeros(size, _CANVAS_H, dtype=wy_img.dtype)  # over pygame rows y
        img_row = (_CANVAS_H - 1 - torch.arange(_CANVAS_H)) - top
        inside = (img_row >= 0) & (img_row < height)
        wy[:, inside] = wy_img[:, img_row[inside]]
        # The track line covers its whole row in black, over every shape: it belongs to the
        # background, and the shapes get no weight in that row.
        self.background = (1.0 - wy[:, _TRACK_Y]).to(device=device, dtype=torch.float32).view(1, 1, size, 1)
        wy[:, _TRACK_Y] = 0.0
        self.background_frame = self.background.expand(1, 3, size, size).contiguous()
        # Output rows reached by each canvas row y: [first, last], or (size, -1) for none.
        nz = wy != 0
        any_nz = nz.any(0)
        first = torch.where(any_nz, nz.to(torch.int8).argmax(0), torch.full_like(any_nz, size, dtype=torch.long))
        last = torch.where(any_nz, size - 1 - nz.flip(0).to(torch.int8).argmax(0), torch.full_like(first, -1))
        self.row_first, self.row_last = first.tolist(), last.tolist()

        ink = {name: 1.0 - torch.tensor(rgb, dtype=wy.dtype) / 255.0 for name, rgb in
               (("cart", _CART_RGB), ("pole", _POLE_RGB), ("axle", _AXLE_RGB))}
        k_c, k_p, k_d = ink["cart"].view(3, 1, 1), ink["pole"].view(3, 1, 1), ink["axle"].view(3, 1, 1)
        c0, c1 = _CART_ROWS
        a0, a1 = _AXLE_ROWS
        w_cart, w_axle = wy[:, c0 : c1 + 1], wy[:, a0 : a1 + 1]
        # Intervals drawn in the cart rows, in the order of the rows of ``q`` in render_cartpole:
        # the cart C (one row for all cart rows), cart & pole per cart row, the axle D per axle
        # row, pole & axle per axle row. The painter's order makes the visible cart
        # C - C&P - D + P&D (the axle lies inside the cart), the visible pole P - P&D and the
        # visible axle D; each is weighted by its ink 1 - rgb / 255 per channel.
        small = torch.cat(
            [k_c * w_cart.sum(1, keepdim=True), -k_c * w_cart, (k_d - k_c) * w_axle, (k_c - k_p) * w_axle], dim=2
        )  # [3, S, 1 + 31 + 11 + 11]
        rows_small = [r for r in range(c0, c1 + 1) if self.row_last[r] >= 0]
        self.small_rows = (
            (min(self.row_first[r] for r in rows_small), max(self.row_last[r] for r in rows_small))
            if rows_small
            else (0, -1)
        )
        i0, i1 = self.small_rows
        self.left_small = small[:, i0 : i1 + 1].reshape(3 * (i1 + 1 - i0), small.shape[2]).to(device=device, dtype=torch.float32)
        self.wy = wy.to(device=device, dtype=torch.float32)  # pole rows, ink k_pole applied after
        self.pole_ink = k_p.to(device=device, dtype=torch.float32)  # [3, 1, 1]
        self.axle_half_w = torch.tensor(_AXLE_HALF_W, device=device, dtype=torch.float32).view(-1, 1)


@functools.lru_cache(maxsize=32)
def _tables(frame_size: int, crop: tuple[int, int, int, int], device: torch.device) -> _Tables:
    return _Tables(frame_size, crop, device)


def _coverage(tables: _Tables, u: torch.Tensor, col0: torch.Tensor, cols: int) -> torch.Tensor:
    """``[*u.shape, cols]``: filter of output columns ``col0 + k`` integrated over ``[0, u]``."""
    u = u.clamp(0.0, tables.width)
    n = u.floor().clamp_(max=tables.width - 1)
    frac = (u - n).unsqueeze(-1)
    start = n.to(torch.long).mul_(tables.size).add_(col0)
    # Row p of this view is the (cum, w) pairs of output columns p % S .. p % S + cols - 1 at
    # pixel p // S: one contiguous read of 2 * cols floats per end point.
    windows = tables.col_table.as_strided((tables.col_table.shape[0] // 2 - cols + 1, 2 * cols), (2, 1))
    cum, w = windows.index_select(0, start.view(-1)).view(*u.shape, cols, 2).unbind(-1)
    return torch.addcmul(cum, frac, w)


def render_cartpole(
    states: torch.Tensor, frame_size: int = 64, crop: Sequence[int] | str | None = None
) -> torch.Tensor:
    """Draws cart-pole frames from states, as gymnasium's renderer followed by ``ResizeFrames``.

    The frame of state ``[x, x_dot, theta, theta_dot]`` shows gymnasium's scene (600 x 400
    canvas, 125 px per metre, 50 x 30 black cart centred at ``x``, 10 x 125 pole rotated by
    ``theta`` around the axle, the axle disc and the black track line, white background), cut to
    ``crop`` and shrunk to ``frame_size`` x ``frame_size`` with the antialiasing filter of
    :class:`~torchrl_devdagger.envs.pixels.ResizeFrames`, computed directly at the small size.
    Only ``x`` and ``theta`` matter; any value is drawn (a cart off the canvas is clipped).

    Args:
        states (torch.Tensor): ``[*batch, 4]`` states, any float dtype and device.
        frame_size (int): output height and width, at least 8. Defaults to 64.
        crop (tuple, str, optional): ``(top, left, height, width)`` window of the 400 x 600
            image (rows counted from the top, as in ``ResizeFrames``), ``"cart"`` for
            :data:`~torchrl_devdagger.envs.pixels.CART_CROP`, or ``None`` for the whole frame.

    Returns:
        ``[*batch, 3, frame_size, frame_size]`` float32 frames in ``[0, 1]`` on the device of
        ``states``.

    Raises:
        ValueError: for ``states`` whose last dim is not 4 or that are not finite, or a bad
            ``frame_size`` or ``crop``.

    Examples:
        >>> frames = render_cartpole(torch.zeros(64, 4))
        >>> frames.shape, frames.dtype
        (torch.Size([64, 3, 64, 64]), torch.float32)
        >>> render_cartpole(torch.tensor([0.5, 0.0, 0.1, 0.0]), frame_size=32, crop="cart").shape
        torch.Size([3, 32, 32])
    """
    if not isinstance(states, torch.Tensor):
        states = torch.as_tensor(states)
    if states.ndim == 0 or states.shape[-1] != 4:
        raise ValueError(
            f"states of shape {tuple(states.shape)} is not allowed: pass [*batch, 4] cart-pole states "
            "(x, x_dot, theta, theta_dot)."
        )
    frame_size = check_int("frame_size", frame_size, minimum=8)
    tables = _tables(frame_size, check_crop(crop), states.device)
    size = frame_size
    batch = states.shape[:-1]
    states = states.reshape(-1, 4).to(torch.float32)
    n_frames = states.shape[0]
    frames = tables.background_frame.expand(n_frames, 3, size, size).clone(memory_format=torch.contiguous_format)
    if n_frames == 0:
        return frames.view(*batch, 3, size, size)

    # Batch along the last dim from here on: [rows, B] tensors, so that the vertical filter is
    # one matrix product over rows for the whole batch.
    cart_u = states[:, 0] * _SCALE + (_CANVAS_W / 2 - tables.left)  # [B] in crop pixels
    sin, cos = states[:, 2].sin(), states[:, 2].cos()

    # Extent of the pole's corners around the pivot: height (rows) and width (output columns).
    half_w_sin, half_w_cos = (_POLE_HALF_W * sin).abs(), (_POLE_HALF_W * cos).abs()
    y_hi = half_w_sin + torch.maximum(_POLE_TOP * cos, _POLE_BOTTOM * cos)
    y_lo = -half_w_sin + torch.minimum(_POLE_TOP * cos, _POLE_BOTTOM * cos)
    x_hi = torch.clamp(half_w_cos + torch.maximum(_POLE_TOP * sin, _POLE_BOTTOM * sin), min=_CART_HALF_W)
    x_lo = torch.clamp(-half_w_cos + torch.minimum(_POLE_TOP * sin, _POLE_BOTTOM * sin), max=-_CART_HALF_W)
    # Output columns whose filter (with one column of margin) may reach the drawing.
    col_lo = ((cart_u + x_lo) / tables.col_scale - 1.5).floor()
    col_hi = ((cart_u + x_hi) / tables.col_scale + 0.5).ceil()
    y_min, y_max, span = torch.stack([y_lo.min(), y_hi.max(), (col_hi - col_lo).max()]).tolist()
    if not all(map(math.isfinite, (y_min, y_max, span))):
        raise ValueError("states with a NaN or infinite x or theta are not allowed: pass finite cart-pole states.")
    cols = int(min(size, max(1, span + 1)))
    col0 = col_lo.clamp(0, size - cols).to(torch.long)  # [B]: first column of each frame's window

    # Canvas rows the pole may touch in this batch; its intervals are also needed in the cart's rows.
    pole0 = max(0, math.floor(_PIVOT_Y + y_min - 0.5))
    pole1 = min(_CANVAS_H - 1, math.ceil(_PIVOT_Y + y_max - 0.5))
    row0, row1 = min(_CART_ROWS[0], pole0), max(_CART_ROWS[1], pole1)
    n_rows = row1 + 1 - row0
    h = (torch.arange(n_rows, device=states.device, dtype=torch.float32) + (row0 + 0.5 - _PIVOT_Y)).unsqueeze(1)

    # Pole interval in each row: the row's centre line (height h above the pivot) clipped by the
    # two slabs of the rotated rectangle, in its own frame px = X cos - h sin, py = X sin + h cos.
    eps = 1e-6
    inv_cos = 1.0 / torch.where(cos >= 0, cos.clamp(min=eps), cos.clamp(max=-eps))
    inv_sin = 1.0 / torch.where(sin >= 0, sin.clamp(min=eps), sin.clamp(max=-eps))
    t1, t2 = (h * sin - _POLE_HALF_W) * inv_cos, (h * sin + _POLE_HALF_W) * inv_cos
    t3, t4 = (_POLE_BOTTOM - h * cos) * inv_sin, (_POLE_TOP - h * cos) * inv_sin
    pole_lo = torch.maximum(torch.minimum(t1, t2), torch.minimum(t3, t4)) + cart_u  # [R, B]
    pole_hi = torch.maximum(torch.minimum(torch.maximum(t1, t2), torch.maximum(t3, t4)) + cart_u, pole_lo)

    cart_u = cart_u.unsqueeze(0)
    cart_lo, cart_hi = cart_u - _CART_HALF_W, cart_u + _CART_HALF_W
    c = slice(_CART_ROWS[0] - row0, _CART_ROWS[1] - row0 + 1)
    a = slice(_AXLE_ROWS[0] - row0, _AXLE_ROWS[1] - row0 + 1)
    cp_lo = torch.maximum(pole_lo[c], cart_lo)
    cp_hi = torch.maximum(torch.minimum(pole_hi[c], cart_hi), cp_lo)
    axle_lo, axle_hi = cart_u - tables.axle_half_w, cart_u + tables.axle_half_w
    pa_lo = torch.maximum(pole_lo[a], axle_lo)
    pa_hi = torch.maximum(torch.minimum(pole_hi[a], axle_hi), pa_lo)

    # Every interval's filtered measure G(hi) - G(lo) in each frame's column window.
    p = slice(pole0 - row0, pole1 - row0 + 1)
    lo = torch.cat([cart_lo, cp_lo, axle_lo, pa_lo, pole_lo[p]])
    hi = torch.cat([cart_hi, cp_hi, axle_hi, pa_hi, pole_hi[p]])
    n_q = lo.shape[0]
    cov = _coverage(tables, torch.cat([hi, lo]), col0, cols)  # [2Q, B, cols]
    q = (cov[:n_q] - cov[n_q:]).view(n_q, n_frames * cols)
    n_small = n_q - (pole1 + 1 - pole0)

    # Vertical filter (only over the output rows these canvas rows reach), then the inks.
    p0 = min(tables.row_first[pole0 : pole1 + 1])
    p1 = max(tables.row_last[pole0 : pole1 + 1])
    s0, s1 = tables.small_rows
    reached = [(i0, i1) for i0, i1 in ((p0, p1), (s0, s1)) if i1 >= i0]
    if not reached:  # the crop shows none of these rows
        return frames.view(*batch, 3, size, size)
    r0, r1 = min(i0 for i0, _ in reached), max(i1 for _, i1 in reached)
    ink = frames.new_zeros(3, r1 + 1 - r0, n_frames * cols)
    if p1 >= p0:
        pole = torch.matmul(tables.wy[p0 : p1 + 1, pole0 : pole1 + 1], q[n_small:])  # [rows, B * cols]
        ink[:, p0 - r0 : p1 + 1 - r0] = tables.pole_ink * pole
    if s1 >= s0:
        small = torch.matmul(tables.left_small, q[:n_small]).view(3, s1 + 1 - s0, -1)
        ink[:, s0 - r0 : s1 + 1 - r0] += small
    window = torch.sub(tables.background[0, :, r0 : r1 + 1], ink).clamp_(0.0, 1.0)
    window = window.view(3, r1 + 1 - r0, n_frames, cols).permute(2, 0, 1, 3)
    index = (col0.unsqueeze(1) + torch.arange(cols, device=states.device)).view(n_frames, 1, 1, cols)
    frames[:, :, r0 : r1 + 1].scatter_(3, index.expand(window.shape), window)
    return frames.view(*batch, 3, size, size)


class RenderFrames(ObservationTransform):
    """Renders cart-pole frames from the state with :func:`render_cartpole`.

    Reads the ground-truth ``[*batch, 4]`` state and writes a new ``[*batch, 3, size, size]``
    float32 frame entry in ``[0, 1]`` with a :class:`~torchrl.data.Bounded` spec: the same entry
    that gymnasium's renderer followed by
    :class:`~torchrl_devdagger.envs.pixels.ResizeFrames` produces, without rendering the
    600 x 400 frame (the env needs no ``render_mode``). It is applied on reset too, so it can be
    followed by :class:`~torchrl.envs.CatFrames`. The input entry is kept.

    Args:
        size (int): output height and width, at least 8. Defaults to 64.
        crop (tuple of int, str, optional): ``(top, left, height, width)`` window of the 400 x 600
            image, ``"cart"`` for :data:`~torchrl_devdagger.envs.pixels.CART_CROP`, or ``None``
            (default) for the whole frame, as in ``ResizeFrames``.
        in_keys (sequence of NestedKey, optional): state entries. Defaults to ``["observation"]``.
        out_keys (sequence of NestedKey, optional): frame entries. Defaults to ``["pixels"]``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), RenderFrames(64))
        >>> td = env.reset()
        >>> td["pixels"].shape, td["observation"].shape
        (torch.Size([3, 64, 64]), torch.Size([4]))
    """

    def __init__(
        self,
        size: int = 64,
        *,
        crop: Sequence[int] | str | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        self.size = check_int("frame_size", size, minimum=8)
        box = check_crop(crop)
        self.crop = None if box == (0, 0, _CANVAS_H, _CANVAS_W) else box
        if in_keys is None:
            in_keys = ["observation"]
        if out_keys is None:
            out_keys = ["pixels"] if len(in_keys) == 1 else None
        if out_keys is None or len(out_keys) != len(in_keys):
            raise ValueError(
                f"out_keys={out_keys!r} is not allowed: pass one frame key per state key in in_keys={list(in_keys)!r}."
            )
        super().__init__(in_keys=in_keys, out_keys=out_keys)

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        return render_cartpole(state, self.size, self.crop)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            state_spec = observation_spec[in_key]
            observation_spec[out_key] = Bounded(
                low=0.0,
                high=1.0,
                shape=(*state_spec.shape[:-1], 3, self.size, self.size),
                dtype=torch.float32,
                device=state_spec.device,
            )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={self.size}, crop={self.crop}, in_keys={self.in_keys}, out_keys={self.out_keys})"
