"""The last executed action as constant image planes: the push that two stacked frames do not show."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec
from torchrl.envs.transforms import Transform

__all__ = ["PreviousActionPlanes", "action_plane_count", "mirror_action_planes"]

#: The plane value of "no action yet" (an episode's first frame): the middle of the action's range.
NEUTRAL = 0.5


def action_plane_count(spec: TensorSpec) -> int:
    """The planes :class:`PreviousActionPlanes` appends for an action of ``spec``: 1 for a categorical action, the
    number of entries of a box action."""
    if isinstance(spec, OneHot):
        raise TypeError(
            "PreviousActionPlanes: a one-hot action spec is not supported; build the env with "
            "categorical_action_encoding=True (int64 actions)."
        )
    if isinstance(spec, Categorical):
        return max(1, spec.shape.numel())
    if isinstance(spec, Bounded):
        return max(1, spec.shape.numel())
    raise TypeError(
        f"PreviousActionPlanes: the action spec is a {type(spec).__name__}; it needs a Categorical or a Bounded "
        "one (its range maps the action onto [0, 1])."
    )


class PreviousActionPlanes(Transform):
    """Appends the action the env executed on the last step as constant planes to stacked frames.

    Two stacked frames show ``theta_t - theta_{t-1}``, the velocity before the last push; the state at ``t``
    already includes that push (cart-pole integrates with explicit Euler steps), so a CNN reading only the
    frames cannot tell it. This transform gives it the push: each frame stack ``[..., C, H, W]`` under
    ``in_keys`` becomes ``[..., C + k, H, W]``, its last ``k`` channels constant planes holding the executed
    action scaled onto ``[0, 1]`` by the action spec's range (a categorical action of ``n`` choices: ``a / (n -
    1)``; a box action: ``(a - low) / (high - low)`` per entry, clamped). On a reset the planes hold 0.5 (no
    action yet). The novice knows its own last action, so this is no expert label and no privileged state.

    The action read is the one the env executed, after every transform that changes it on the way in (a
    random-action noise, an expert that took over), so the transform must sit after them in the env's chain
    (:func:`~torchrl_devdagger.envs.make_cartpole_env` appends it after its noise; the expert-query transform,
    appended later, replaces the action in place before the step). The mirror image of a frame stack with
    planes (a left-right flip and the negated action) is :func:`mirror_action_planes`. Each env of a batch is
    expected to reset as a whole (TorchRL's ``SerialEnv``/``ParallelEnv`` of single envs): a reset writes the
    neutral planes on every env of the batch it resets.

    Args:
        in_keys (sequence of NestedKey): the frame stacks to extend. Defaults to ``["pixels"]``.
        action_key (NestedKey): the action entry. Defaults to ``"action"``.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> env = make_cartpole_env(from_pixels=True, previous_action=True, renderer="fast", seed=0)
        >>> td = env.reset()
        >>> td["pixels"].shape, float(td["pixels"][-1].mean())
        (torch.Size([7, 64, 64]), 0.5)
        >>> td = env.rand_step(td)
        >>> float(td["next", "pixels"][-1, 0, 0]) == float(td["action"])  # 0: left, 1: right
        True
    """

    def __init__(self, in_keys: Sequence[NestedKey] | None = None, *, action_key: NestedKey = "action"):
        in_keys = ["pixels"] if in_keys is None else list(in_keys)
        super().__init__(in_keys=in_keys, out_keys=in_keys)
        self.action_key = action_key
        self._range: tuple[torch.Tensor, torch.Tensor] | None = None  # (low, 1 / (high - low)), read once

    def set_container(self, container) -> None:
        self._range = None  # another env: another action spec
        super().set_container(container)

    def reset_parent(self) -> None:
        self._range = None
        super().reset_parent()

    def _action_range(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, 1 / (high - low))`` ``[k]`` of the parent's action spec, computed on the first step."""
        if self._range is None or self._range[0].device != torch.device(device):
            spec = self.parent.full_action_spec[self.action_key]
            k = action_plane_count(spec)
            if isinstance(spec, Categorical):
                low, high = torch.zeros(k), torch.full((k,), float(max(int(spec.space.n) - 1, 1)))
            else:
                low = spec.space.low.reshape(-1).to(torch.float32).expand(k)
                high = spec.space.high.reshape(-1).to(torch.float32).expand(k)
            self._range = (low.to(device), (1.0 / (high - low).clamp_min(1e-12)).to(device))
        return self._range

    def _planes(self, frames: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """``frames`` ``[*b, C, H, W]`` with ``values`` ``[*b, k]`` appended as ``k`` constant planes."""
        planes = values.to(frames.dtype)[..., None, None].expand(*values.shape, *frames.shape[-2:])
        return torch.cat([frames, planes], dim=-3)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch = next_tensordict.batch_size
        for key in self.in_keys:
            frames = next_tensordict.get(key)
            low, inv_span = self._action_range(frames.device)
            values = ((action.to(torch.float32).reshape(*batch, -1) - low) * inv_span).clamp(0, 1)
            next_tensordict.set(key, self._planes(frames, values))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        k = action_plane_count(self.parent.full_action_spec[self.action_key])
        for key in self.in_keys:
            frames = tensordict_reset.get(key)
            values = torch.full((*tensordict_reset.batch_size, k), NEUTRAL, device=frames.device)
            tensordict_reset.set(key, self._planes(frames, values))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        k = action_plane_count(self.parent.full_action_spec[self.action_key])
        for key in self.in_keys:
            spec = observation_spec[key]
            shape = (*spec.shape[:-3], spec.shape[-3] + k, *spec.shape[-2:])
            observation_spec[key] = Bounded(0.0, 1.0, shape=shape, dtype=spec.dtype, device=spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, action_key={self.action_key!r})"


class mirror_action_planes:  # noqa: N801 - used as a function, a class to be picklable with its plane count
    """The mirror image of frame stacks ``[..., C + k, H, W]`` whose last ``k`` channels are action planes.

    A left-right flip of the frames (:func:`~torchrl_devdagger.dagger.flip_width`) and of the planes' action:
    a plane value ``v`` becomes ``1 - v`` (``255 - v`` for ``uint8`` frames), the negated action of a range
    symmetric about zero, or the other one of two choices. Pass it as the learner's ``mirror_inputs``.

    Args:
        planes (int): ``k``, the action planes at the end of the channels (>= 1).

    Examples:
        >>> x = torch.zeros(7, 4, 4); x[-1] = 1.0
        >>> float(mirror_action_planes(1)(x)[-1].mean())
        0.0
    """

    def __init__(self, planes: int):
        if not isinstance(planes, int) or planes < 1:
            raise ValueError(f"mirror_action_planes(planes={planes!r}): give the number of action planes, an int >= 1.")
        self.planes = planes

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out = x.flip(-1)
        top = 255 if x.dtype == torch.uint8 else 1
        frames, planes = out[..., : -self.planes, :, :], out[..., -self.planes :, :, :]
        return torch.cat([frames, top - planes], dim=-3)

    def __repr__(self) -> str:
        return f"mirror_action_planes({self.planes})"
