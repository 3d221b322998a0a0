"""Evaluation noise: replace the executed action by a uniform random one with some probability."""
from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec
from torchrl.envs.transforms import Transform

from torchrl_devdagger._validation import check_probability

__all__ = ["RandomActionTransform"]


class RandomActionTransform(Transform):
    """With probability ``prob``, the env executes a uniform random action instead of the policy's.

    This is the evaluation noise of the DevDAgger paper's protocol (``prob=0.2``). The replacement
    happens on the way into the base env, so the policy's own ``"action"`` stays untouched in the
    collected data; the step records under ``"next"`` whether the action was replaced
    (``"random_action"``, bool ``[1]``) and the action actually executed (``"executed_action"``).

    Args:
        prob (float): replacement probability, in ``[0, 1]``.
        action_key (NestedKey, optional): defaults to ``"action"``.
        seed (int, optional): seed of the transform's own generator, so the noise is reproducible
            and independent of the policy's random numbers.

    The generator's state is part of the transform's ``state_dict()`` (its ``_extra_state``, a
    uint8 tensor, loadable with ``torch.load(..., weights_only=True)``), so a run resumed from a
    checkpoint of ``env.transform.state_dict()`` draws the same replacements as an uninterrupted one.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
        ...                      RandomActionTransform(0.2, seed=0))
        >>> data = env.rollout(100)
        >>> data["next", "random_action"].float().mean()  # about 0.2
    """

    def __init__(self, prob: float, *, action_key: NestedKey = "action", seed: int | None = None):
        self.prob = check_probability("random_action_prob", prob)
        self.action_key = action_key
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))
        self._flag_key = "_random_action_flag"

    def set_seed(self, seed: int) -> None:
        """Reseeds the transform's generator."""
        self._generator.manual_seed(int(seed))

    # The generator's state travels with the module's state_dict, the nn.Module way.
    def get_extra_state(self) -> torch.Tensor:
        return self._generator.get_state()  # a uint8 tensor, so the state dict holds tensors only

    def set_extra_state(self, state) -> None:
        if not isinstance(state, torch.Tensor) or state.dtype != torch.uint8:
            raise ValueError(
                "RandomActionTransform.load_state_dict: the extra state must be the generator's state, a uint8 "
                f"tensor (what get_extra_state() returns), got {getattr(state, 'dtype', type(state).__name__)}."
            )
        self._generator.set_state(state.detach().cpu())

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        key = prefix + "_extra_state"
        absent = key not in state_dict
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        if absent and key in missing_keys:
            # A state dict from before the generator was saved: load it, keeping the current draws.
            missing_keys.remove(key)
            warnings.warn(
                "RandomActionTransform.load_state_dict: the state dict has no random-action generator "
                f"state ({key!r}); the generator keeps its current state, so the replaced actions differ "
                "from those of the run that wrote it.",
                stacklevel=2,
            )

    @property
    def _action_spec(self) -> TensorSpec:
        return self.parent.full_action_spec[self.action_key]

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch = tensordict.batch_size
        replace = torch.rand(batch, generator=self._generator) < self.prob
        if self.prob > 0 and replace.any():
            spec = self._action_spec
            random_action = _uniform_action(spec, self._generator).to(action.device)
            mask = replace.reshape(tuple(batch) + (1,) * (action.ndim - len(batch))).to(action.device)
            action = torch.where(mask, random_action.expand_as(action), action)
            tensordict.set(self.action_key, action)
        tensordict.set(self._flag_key, replace.unsqueeze(-1).to(action.device))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set("random_action", tensordict.get(self._flag_key))
        next_tensordict.set("executed_action", tensordict.get(self.action_key).clone())
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        tensordict_reset.set("random_action", torch.zeros(*batch, 1, dtype=torch.bool, device=tensordict_reset.device))
        tensordict_reset.set("executed_action", self._action_spec.zero())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self.parent.full_action_spec[self.action_key] if self.parent is not None else None
        batch = observation_spec.shape
        observation_spec["random_action"] = Categorical(
            2, shape=(*batch, 1), dtype=torch.bool, device=observation_spec.device
        )
        if action_spec is not None:
            observation_spec["executed_action"] = action_spec.clone()
        return observation_spec


def _uniform_action(spec: TensorSpec, generator: torch.Generator) -> torch.Tensor:
    """One uniform random action of ``spec`` (categorical, one-hot or box), from ``generator``."""
    if isinstance(spec, OneHot):
        n = spec.space.n
        index = torch.randint(n, spec.shape[:-1], generator=generator)
        return torch.nn.functional.one_hot(index, n).to(spec.dtype)
    if isinstance(spec, Categorical):
        return torch.randint(spec.space.n, spec.shape, generator=generator).to(spec.dtype)
    if isinstance(spec, Bounded):
        low, high = spec.space.low.cpu(), spec.space.high.cpu()
        return (low + (high - low) * torch.rand(spec.shape, generator=generator)).to(spec.dtype)
    raise TypeError(
        f"RandomActionTransform cannot draw a uniform action from a {type(spec).__name__} spec: "
        "use an env whose action spec is Categorical, OneHot or Bounded."
    )
