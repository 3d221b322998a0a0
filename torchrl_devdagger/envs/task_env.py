"""Any task's env for DevDAgger: a gymnasium id through TorchRL's ``GymEnv``, or a user's own factory.

Both get what the loop relies on: a ``StepCounter`` at the protocol's cap, the non-finite guard on the
state, the pixel transforms for a visual novice, and the evaluation/collection noise.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_probability
from torchrl_devdagger.envs.action_planes import PreviousActionPlanes
from torchrl_devdagger.envs.cartpole import GymEnv
from torchrl_devdagger.envs.finite import NONFINITE_MODES, NonFiniteGuard
from torchrl_devdagger.envs.pixels import CatFrames, ResizeFrames
from torchrl_devdagger.envs.random_action import RandomActionTransform

__all__ = ["find_step_counter", "locate", "make_gym_env", "make_user_env"]


def locate(path: str, field: str) -> Callable:
    """The callable at the dotted ``path`` (``module.callable``), imported; errors name ``field``."""
    module_name, _, attr = path.rpartition(".")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ImportError(
            f"{field}={path!r}: cannot import the module {module_name!r} ({err}). Run from the folder that holds it, "
            "or add that folder to PYTHONPATH."
        ) from err
    target = getattr(module, attr, None)
    if not callable(target):
        raise ValueError(f"{field}={path!r}: the module {module_name!r} has no callable {attr!r}.")
    return target


def find_step_counter(env: EnvBase) -> StepCounter | None:
    """The env's :class:`~torchrl.envs.StepCounter`, looked for through nested transformed envs and composes."""
    while isinstance(env, TransformedEnv):
        stack = [env.transform]
        while stack:
            t = stack.pop()
            if isinstance(t, StepCounter):
                return t
            if isinstance(t, Compose):
                stack.extend(t.transforms)
        env = env.base_env
    return None


def _wrap(base: EnvBase, *, max_steps: int, from_pixels: bool, frame_size: int, frames: int, random_action_prob: float,
          on_nonfinite: str, seed: int | None, state_key: str = "observation",
          previous_action: bool = False) -> TransformedEnv:
    env = base if isinstance(base, TransformedEnv) else TransformedEnv(base)
    transforms = []
    if find_step_counter(env) is None:
        transforms.append(StepCounter(max_steps=max_steps))
    if from_pixels:
        if "pixels" not in env.observation_spec.keys(True):
            raise ValueError("env.from_pixels=true, but the env writes no 'pixels' entry: build it so it renders "
                             "(gymnasium envs: render_mode='rgb_array').")
        transforms.append(ResizeFrames(frame_size, in_keys=["pixels"]))
        if frames > 1:
            transforms.append(CatFrames(N=frames, dim=-3, in_keys=["pixels"]))
    if random_action_prob > 0:
        transforms.append(RandomActionTransform(random_action_prob, seed=seed))
    if state_key in env.observation_spec.keys(True):
        transforms.append(NonFiniteGuard(in_keys=(state_key,), on_nonfinite=on_nonfinite))
    if from_pixels and check_bool("previous_action", previous_action):  # last: it reads the executed action
        transforms.append(PreviousActionPlanes(in_keys=["pixels"]))
    for t in transforms:
        env.append_transform(t)
    if seed is not None:
        env.set_seed(int(seed))
    return env


def _check(max_steps, frame_size, frames, random_action_prob, on_nonfinite, seed):
    return (check_int("max_steps", max_steps, minimum=1), check_int("frame_size", frame_size, minimum=8),
            check_int("frames", frames, minimum=1), check_probability("random_action_prob", random_action_prob),
            check_choice("on_nonfinite", on_nonfinite, NONFINITE_MODES), None if seed is None else check_int("seed", seed))


def make_gym_env(
    env_id: str,
    *,
    max_steps: int = 1000,
    from_pixels: bool = False,
    frame_size: int = 64,
    frames: int = 2,
    previous_action: bool = False,
    random_action_prob: float = 0.0,
    on_nonfinite: str = "raise",
    seed: int | None = None,
    device: torch.device | str | None = None,
    gym_kwargs: Mapping[str, Any] | None = None,
) -> TransformedEnv:
    """A gymnasium env as a TorchRL env for the DAgger loop.

    The state is ``"observation"``; discrete actions are categorical (int64, ``categorical_action_encoding``);
    episodes are capped at ``max_steps`` (gymnasium's ``max_episode_steps`` and a ``StepCounter``). With
    ``from_pixels`` the rendered frame is resized to ``frame_size`` and the last ``frames`` frames are stacked
    under ``"pixels"`` (``[3 * frames, frame_size, frame_size]``), as for cart-pole.

    Args:
        env_id (str): the gymnasium id, e.g. ``"Pendulum-v1"``.
        max_steps (int): episode cap.
        from_pixels (bool): add the stacked ``"pixels"`` entry.
        frame_size (int): side of the frames.
        frames (int): frames stacked.
        previous_action (bool): with ``from_pixels``, append the last executed action as constant planes to
            ``"pixels"`` (:class:`~torchrl_devdagger.envs.action_planes.PreviousActionPlanes`).
        random_action_prob (float): how often a uniform random action replaces the policy's.
        on_nonfinite (str): ``"raise"`` or ``"skip_episode"`` at a nan/inf state.
        seed (int, optional): seeds the env and the noise.
        device: device of the env's outputs.
        gym_kwargs (mapping, optional): keyword arguments of ``gymnasium.make`` (e.g. ``continuous=True``).

    Examples:
        >>> env = make_gym_env("Pendulum-v1", max_steps=200, seed=0)
        >>> env.rollout(3)["observation"].shape
        torch.Size([3, 3])
    """
    max_steps, frame_size, frames, random_action_prob, on_nonfinite, seed = _check(
        max_steps, frame_size, frames, random_action_prob, on_nonfinite, seed)
    kwargs = dict(gym_kwargs or {})
    base = GymEnv(env_id, from_pixels=bool(from_pixels), pixels_only=False, categorical_action_encoding=True,
                  max_episode_steps=max_steps, device=device, **kwargs)
    return _wrap(base, max_steps=max_steps, from_pixels=from_pixels, frame_size=frame_size, frames=frames,
                 random_action_prob=random_action_prob, on_nonfinite=on_nonfinite, seed=seed,
                 previous_action=previous_action)


def make_user_env(
    factory: Callable[..., EnvBase] | str,
    *,
    max_steps: int = 1000,
    from_pixels: bool = False,
    frame_size: int = 64,
    frames: int = 2,
    previous_action: bool = False,
    random_action_prob: float = 0.0,
    on_nonfinite: str = "raise",
    seed: int | None = None,
    factory_kwargs: Mapping[str, Any] | None = None,
) -> TransformedEnv:
    """A user's env (``factory(**factory_kwargs)``, or the dotted path of one) made ready for the DAgger loop.

    A ``StepCounter`` capped at ``max_steps`` is appended where the env has none (an existing one keeps its
    own cap), then the pixel transforms (``from_pixels``: the env must write ``"pixels"``), the noise and the
    non-finite guard on ``"observation"``; the env is seeded with ``seed``.

    Raises:
        TypeError: if the factory does not return a TorchRL ``EnvBase``.
    """
    max_steps, frame_size, frames, random_action_prob, on_nonfinite, seed = _check(
        max_steps, frame_size, frames, random_action_prob, on_nonfinite, seed)
    if isinstance(factory, str):
        factory = locate(factory, "task.env._target_")
    env = factory(**dict(factory_kwargs or {}))
    if not isinstance(env, EnvBase):
        raise TypeError(
            f"task.env._target_ returned a {type(env).__name__}, not a TorchRL env: return an EnvBase (e.g. "
            "torchrl.envs.GymEnv(...), a TransformedEnv or your own EnvBase subclass)."
        )
    return _wrap(env, max_steps=max_steps, from_pixels=from_pixels, frame_size=frame_size, frames=frames,
                 random_action_prob=random_action_prob, on_nonfinite=on_nonfinite, seed=seed,
                 previous_action=previous_action)
