"""Cart-pole environments for DevDAgger: ground-truth states and, optionally, stacked frames."""
from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from torchrl.data import Categorical, OneHot
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs import GymEnv as _TorchRLGymEnv

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_probability
from torchrl_devdagger.config.env import CROP_NAMES, RENDERERS  # the crops and renderers the env group takes
from torchrl_devdagger.envs.action_planes import PreviousActionPlanes
from torchrl_devdagger.envs.continuous_cartpole import CONTINUOUS_CARTPOLE_ID, register
from torchrl_devdagger.envs.fast_render import RenderFrames, check_crop
from torchrl_devdagger.envs.finite import NONFINITE_MODES, NonFiniteGuard
from torchrl_devdagger.envs.follow_crop import FollowCartCrop
from torchrl_devdagger.envs.pixels import CART_CROP, CatFrames, ResizeFrames
from torchrl_devdagger.envs.random_action import RandomActionTransform

__all__ = ["make_cartpole_env", "make_env", "ENV_NAMES", "RENDERERS"]

#: The cart-pole env names :func:`make_env` takes, and whether each is the continuous-force one.
ENV_NAMES = {
    "CartPole-v1": False,
    "cartpole": False,
    "torchrl_devdagger/ContinuousCartPole-v1": True,
    "ContinuousCartPole-v1": True,
    "continuous_cartpole": True,
}

# Gymnasium renders through pygame; with no screen it must not try to open one.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

_OPTIONS = (
    "max_steps",
    "from_pixels",
    "frame_size",
    "frames",
    "crop",
    "renderer",
    "random_action_prob",
    "continuous",
    "previous_action",
    "on_nonfinite",
    "seed",
    "device",
)


class GymEnv(_TorchRLGymEnv):
    """TorchRL's :class:`~torchrl.envs.GymEnv`, handing a single categorical action to gymnasium as an ``int``.

    TorchRL's :meth:`read_action` converts it to numpy through the action spec, then to ``int``;
    this takes the ``int`` of the tensor directly (the same value). Other actions (continuous,
    one-hot, batched) go through TorchRL's conversion.
    """

    def read_action(self, action):
        categorical = self.__dict__.get("_categorical_action")
        if categorical is None:
            spec = self.action_spec
            categorical = isinstance(spec, Categorical) and not isinstance(spec, OneHot) and not self._is_batched
            self.__dict__["_categorical_action"] = categorical
        if categorical and isinstance(action, torch.Tensor) and action.numel() == 1:
            return int(action)
        return super().read_action(action)


def make_cartpole_env(
    *,
    max_steps: int = 500,
    from_pixels: bool = False,
    frame_size: int = 64,
    frames: int = 2,
    crop: Sequence[int] | str | None = None,
    renderer: str = "gymnasium",
    random_action_prob: float = 0.0,
    continuous: bool = False,
    previous_action: bool = False,
    on_nonfinite: str = "raise",
    seed: int | None = None,
    device: torch.device | str | None = None,
    **unknown: Any,
) -> TransformedEnv:
    """Builds gymnasium's cart-pole as a TorchRL env, with stacked frames if asked.

    The env always carries the ground-truth state ``[x, x_dot, theta, theta_dot]`` under
    ``"observation"`` (the experts read it; a visual novice must not) and the episode step under
    ``"step_count"``. With ``from_pixels=True`` it also renders every step and reset, resizes the
    frame to ``frame_size`` and stacks the last ``frames`` frames on the channel axis, oldest
    first: ``"pixels"`` is float32 ``[3 * frames, frame_size, frame_size]`` in ``[0, 1]``.

    Actions: ``CartPole-v1`` takes a categorical action (int64, ``0`` pushes left, ``1`` right);
    ``continuous=True`` builds the continuous-force variant (float ``[1]`` in ``[-1, 1]``).

    Args:
        max_steps (int): episode cap (truncation). 500 for the standard protocol, 100 for the
            paper protocol.
        from_pixels (bool): add the rendered, resized, stacked ``"pixels"`` entry.
        frame_size (int): output frame height and width, at least 8.
        frames (int): number of consecutive frames stacked, at least 1.
        crop (tuple, str, optional): ``(top, left, height, width)`` window of the 400 x 600 frame
            to keep before resizing, ``"cart"`` for the band that holds the cart and pole
            (:data:`~torchrl_devdagger.envs.pixels.CART_CROP`), or ``"follow_cart"`` for a 200 x 200
            window centred on the cart, found in each frame
            (:class:`~torchrl_devdagger.envs.follow_crop.FollowCartCrop`; gymnasium's renderer only).
            ``None`` keeps the whole frame.
        renderer (str): how the frames are made. ``"gymnasium"`` (default) renders gymnasium's
            600 x 400 frame with pygame and resizes it
            (:class:`~torchrl_devdagger.envs.pixels.ResizeFrames`); ``"fast"`` draws the small
            frame straight from the state with
            :class:`~torchrl_devdagger.envs.fast_render.RenderFrames` (same scene, filter, spec
            and frame stacking; the gymnasium env then renders nothing).
        random_action_prob (float): probability that the executed action is replaced by a
            uniform random one (the paper's evaluation noise is 0.2).
        continuous (bool): continuous-force variant instead of the discrete one.
        previous_action (bool): with ``from_pixels``, append the action executed on the last step
            (after the noise) as a constant plane to ``"pixels"``
            (:class:`~torchrl_devdagger.envs.action_planes.PreviousActionPlanes`): ``[3 * frames + 1,
            frame_size, frame_size]``; 0.5 on a reset.
        on_nonfinite (str): what a nan or inf in the state does
            (:class:`~torchrl_devdagger.envs.finite.NonFiniteGuard`, always on): ``"raise"``
            (default) stops with a :class:`~torchrl_devdagger.envs.finite.NonFiniteObservationError`
            naming the step; ``"skip_episode"`` ends the episode on that step, keeps the state
            finite and flags the step ``("next", "nonfinite")``. The guard checks
            ``"observation"`` before the frames are drawn from it (``renderer="fast"``) and
            before anything appended later (the expert) reads it. Gymnasium's renderer draws
            inside the base env, before any transform, and raises on a nan state (``"cannot
            convert float NaN to integer"``): for pixels that must survive a nan state, use
            ``renderer="fast"``.
        seed (int, optional): seeds the env and the random-action noise.
        device (torch.device, optional): device of the env's outputs.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv`.

    Raises:
        ValueError: for an option out of range or an unknown option name, before any env is built.

    Examples:
        >>> env = make_cartpole_env(from_pixels=True, max_steps=100)
        >>> td = env.reset()
        >>> td["pixels"].shape, td["observation"].shape
        (torch.Size([6, 64, 64]), torch.Size([4]))
        >>> fast = make_cartpole_env(from_pixels=True, renderer="fast")
        >>> fast.observation_spec["pixels"] == env.observation_spec["pixels"]
        True
    """
    if unknown:
        raise ValueError(
            f"make_cartpole_env got unknown option(s) {sorted(unknown)}: allowed options are "
            f"{', '.join(_OPTIONS)}."
        )
    max_steps = check_int("max_steps", max_steps, minimum=1)
    frame_size = check_int("frame_size", frame_size, minimum=8)
    frames = check_int("frames", frames, minimum=1)
    random_action_prob = check_probability("random_action_prob", random_action_prob)
    on_nonfinite = check_choice("on_nonfinite", on_nonfinite, NONFINITE_MODES)
    previous_action = check_bool("previous_action", previous_action)
    follow = isinstance(crop, str) and check_choice("crop", crop, CROP_NAMES) == "follow_cart"
    if isinstance(crop, str):
        crop = None if follow else CART_CROP
    renderer = check_choice("renderer", renderer, RENDERERS)
    if follow and from_pixels and renderer != "gymnasium":
        raise ValueError(
            f"crop='follow_cart' with renderer={renderer!r} is not allowed: the window finds the cart in gymnasium's "
            "rendered frame; use renderer='gymnasium', or crop='cart' with the fast renderer."
        )
    if from_pixels and renderer == "fast":
        crop = check_crop(crop)  # RenderFrames' checks, before any env is built
    if seed is not None:
        seed = check_int("seed", seed)

    env_name = CONTINUOUS_CARTPOLE_ID if continuous else "CartPole-v1"
    if continuous:
        register()
    base_env = GymEnv(
        env_name,
        from_pixels=bool(from_pixels) and renderer == "gymnasium",
        pixels_only=False,
        categorical_action_encoding=True,
        max_episode_steps=max_steps,
        device=device,
    )
    transforms = [StepCounter()]
    # The state's guard sees the base env's output after the step counter (its errors name the
    # step) and before whatever reads the state: RenderFrames, which draws the frame from it, and
    # the expert-query transform appended after this Compose. The other transforms never read the
    # state, so elsewhere it comes last and leaves their places (and checkpointed state-dict
    # keys) as they were.
    guard = NonFiniteGuard(in_keys=("observation",), on_nonfinite=on_nonfinite)
    if from_pixels:
        if renderer == "fast":
            transforms.append(guard)
            transforms.append(RenderFrames(frame_size, crop=crop, in_keys=["observation"], out_keys=["pixels"]))
        else:
            if follow:
                transforms.append(FollowCartCrop(in_keys=["pixels"]))
            transforms.append(ResizeFrames(frame_size, crop=crop, in_keys=["pixels"]))
        if frames > 1:
            transforms.append(CatFrames(N=frames, dim=-3, in_keys=["pixels"]))
    if random_action_prob > 0:
        transforms.append(RandomActionTransform(random_action_prob, seed=seed))
    if not (from_pixels and renderer == "fast"):
        transforms.append(guard)
    if from_pixels and previous_action:  # last: it reads the executed action, after the noise
        transforms.append(PreviousActionPlanes(in_keys=["pixels"]))
    env = TransformedEnv(base_env, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_env(name: str = "CartPole-v1", **options: Any) -> TransformedEnv:
    """Builds an env by name: ``"CartPole-v1"`` or ``"ContinuousCartPole-v1"`` (and aliases).

    Keyword options are those of :func:`make_cartpole_env`.

    Raises:
        ValueError: for an unknown name, listing the known ones.
    """
    continuous = ENV_NAMES.get(check_choice("env.name", name, ENV_NAMES))
    return make_cartpole_env(continuous=continuous, **options)
