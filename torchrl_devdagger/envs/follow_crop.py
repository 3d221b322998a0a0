"""A window that follows the cart: the rendered frame cut around the cart, found in the image itself."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torchrl.data import Bounded, TensorSpec
from torchrl.envs.transforms import ObservationTransform
from torchrl.envs.transforms.transforms import _apply_to_composite
from torchrl.envs.transforms.utils import _set_missing_tolerance

from torchrl_devdagger._validation import check_int

__all__ = ["FollowCartCrop", "CART_WINDOW", "find_cart_columns"]

# Gymnasium's 400 x 600 cart-pole frame: the cart is a black 50-pixel-wide block on rows 284-314, the
# track a black line on row 299 and the pole (brown) and the axle (blue) lie above row 299, so rows
# 303-313 hold the cart and nothing else that is dark. The window: rows 140-340 (the cart band of
# CART_CROP), 200 columns around the cart, a square the 64 x 64 resize scales by 3.125 on both axes.
CART_WINDOW = {"top": 140, "height": 200, "width": 200, "search_rows": (303, 314), "object_width": 50}


def find_cart_columns(frames: torch.Tensor, search_rows: tuple[int, int], object_width: int,
                      dark_threshold: int = 80) -> torch.Tensor:
    """The column of the cart's centre in channels-last ``uint8`` frames ``[*batch, H, W, C]``: ``[*batch]`` floats.

    The cart is the run of dark pixels (every channel below ``dark_threshold``) on ``search_rows``; its centre is
    the middle of the first and last dark column. Where the cart leaves the frame on one side, the centre is
    taken ``object_width / 2`` from its visible edge. A frame without a dark pixel there gives its middle column.
    """
    width = frames.shape[-2]
    band = frames[..., search_rows[0] : search_rows[1], :, :]
    dark = (band.amax(-1) < dark_threshold).any(-2)  # [*batch, W]
    found = dark.any(-1)
    first = dark.to(torch.uint8).argmax(-1)
    last = width - 1 - dark.flip(-1).to(torch.uint8).argmax(-1)
    centre = (first + last).to(torch.float32) / 2
    half = (object_width - 1) / 2
    centre = torch.where((first == 0) & (last < width - 1), last - half, centre)
    centre = torch.where((last == width - 1) & (first > 0), first + half, centre)
    return torch.where(found, centre, torch.full_like(centre, (width - 1) / 2))


class FollowCartCrop(ObservationTransform):
    """Cuts a window of the rendered frame around the cart, which it finds in the frame.

    Reads channels-last ``uint8`` frames ``[*batch, H, W, C]`` (gymnasium's render) and writes
    ``[*batch, height, width, C]``: rows ``top .. top + height`` and the ``width`` columns centred on the
    cart (:func:`find_cart_columns`, from the pixels alone: no state is read). Columns beyond the frame are
    white (the background). The cart then stays in the middle of every frame, so its position, which the
    cart-pole experts ignore, no longer moves the image, and the pole is drawn at three times the
    resolution of a whole-frame 64 x 64 resize. Put it before
    :class:`~torchrl_devdagger.envs.pixels.ResizeFrames` (``make_cartpole_env(crop="follow_cart")`` does).
    Each frame of a stack is cut around its own cart, so two stacked frames show the pole's motion relative
    to the cart.

    Args:
        top (int): first row of the window. Defaults to 140 (:data:`CART_WINDOW`).
        height (int): rows of the window. Defaults to 200.
        width (int): columns of the window. Defaults to 200.
        search_rows (tuple of int): ``(first, end)`` rows where the cart is looked for. Defaults to ``(303, 314)``.
        object_width (int): the cart's width in pixels, for a cart half out of the frame. Defaults to 50.
        in_keys (sequence of NestedKey, optional): frame entries. Defaults to ``["pixels"]``.
        out_keys (sequence of NestedKey, optional): defaults to ``in_keys``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("CartPole-v1", from_pixels=True, pixels_only=False), FollowCartCrop())
        >>> env.reset()["pixels"].shape
        torch.Size([200, 200, 3])
    """

    def __init__(
        self,
        top: int = CART_WINDOW["top"],
        height: int = CART_WINDOW["height"],
        width: int = CART_WINDOW["width"],
        *,
        search_rows: Sequence[int] = CART_WINDOW["search_rows"],
        object_width: int = CART_WINDOW["object_width"],
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        self.top = check_int("FollowCartCrop(top)", top, minimum=0)
        self.height = check_int("FollowCartCrop(height)", height, minimum=1)
        self.width = check_int("FollowCartCrop(width)", width, minimum=1)
        rows = tuple(search_rows)
        if len(rows) != 2 or not 0 <= check_int("FollowCartCrop(search_rows[0])", rows[0], minimum=0) < rows[1]:
            raise ValueError(
                f"FollowCartCrop(search_rows)={rows!r} is not allowed: pass (first, end) rows with 0 <= first < end."
            )
        self.search_rows = (int(rows[0]), int(rows[1]))
        self.object_width = check_int("FollowCartCrop(object_width)", object_width, minimum=1)
        in_keys = ["pixels"] if in_keys is None else list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=list(in_keys) if out_keys is None else list(out_keys))

    def _apply_transform(self, frame: torch.Tensor) -> torch.Tensor:
        rows, columns = frame.shape[-3], frame.shape[-2]
        if self.top + self.height > rows or self.search_rows[1] > rows:
            raise ValueError(
                f"FollowCartCrop: frames of {rows} rows are too short for the window rows {self.top}..{self.top + self.height} "
                f"and the search rows {self.search_rows}; expected channels-last frames [..., H, W, C] of the cart-pole render."
            )
        batch = frame.shape[:-3]
        flat = frame.reshape(-1, rows, columns, frame.shape[-1])
        left = (find_cart_columns(flat, self.search_rows, self.object_width).round() - self.width // 2).to(torch.long)
        band = flat[:, self.top : self.top + self.height]
        if flat.shape[0] == 1 and 0 <= int(left[0]) <= columns - self.width:  # one frame, window inside: a view
            start = int(left[0])
            return band[:, :, start : start + self.width].reshape(*batch, self.height, self.width, frame.shape[-1])
        out = torch.full((flat.shape[0], self.height, self.width, flat.shape[-1]), 255, dtype=frame.dtype,
                         device=frame.device)
        for i, start in enumerate(left.tolist()):  # one frame per env: a short loop
            lo, hi = max(start, 0), min(start + self.width, columns)
            if hi > lo:
                out[i, :, lo - start : hi - start] = band[i, :, lo:hi]
        return out.reshape(*batch, self.height, self.width, frame.shape[-1])

    def _reset(self, tensordict, tensordict_reset):
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    @_apply_to_composite
    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        shape = observation_spec.shape
        return Bounded(0, 255, shape=(*shape[:-3], self.height, self.width, shape[-1]), dtype=observation_spec.dtype,
                       device=observation_spec.device)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(top={self.top}, height={self.height}, width={self.width}, "
                f"keys={self.in_keys})")
