"""What a task's env and expert look like to a novice: input shape, label shape, how outputs become actions.

:func:`probe_task` resets the env once, runs the expert on that state and reads the env's action spec,
so every mismatch (an expert that writes no label, a one-hot action spec, a label of another size than
the action) is found before any training step, with a message that names what to change.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, OneHot
from torchrl.envs import EnvBase

__all__ = ["TaskInterface", "probe_task"]


@dataclasses.dataclass(frozen=True)
class TaskInterface:
    """The shapes and the action mapping of a task (from :func:`probe_task`).

    Attributes:
        obs_shape: shape of one novice input (the ``in_keys`` concatenated on the last dim).
        state_shape: shape of ``"observation"`` (what the experts read), or ``None``.
        label_shape: shape of one expert label (the novice's regression target).
        action_mapping: ``discrete`` (one output, ``action = loc > 0``: two actions from a signed command),
            ``argmax`` (K outputs regress the one-hot label, ``action = argmax``) or ``identity`` (continuous).
        action_dim: the novice's outputs.
        num_actions: the number of actions of a categorical action, else ``None``.
        expert_key: the entry the expert's label is read from (``"expert_action"``, or ``"action"``).
        action_size: the entries of one env action (1 for a categorical one): the planes ``env.previous_action`` adds.
    """

    obs_shape: tuple[int, ...]
    state_shape: tuple[int, ...] | None
    label_shape: tuple[int, ...]
    action_mapping: str
    action_dim: int
    num_actions: int | None
    expert_key: str
    action_size: int = 1


def _entry_shape(td: TensorDictBase, key) -> tuple[int, ...]:
    return tuple(td.get(key).shape[td.batch_dims:])


def probe_task(env: EnvBase, expert, in_keys: Sequence[str] = ("observation",), *,
               expert_key: str = "expert_action") -> TaskInterface:
    """Runs ``expert`` once on ``env.reset()`` and reads the env's specs (the env is left reset).

    The label is what the expert writes under ``expert_key``, else its ``"action"``: a float action is the
    label as it is; a categorical action of K > 2 choices becomes a one-hot label of K (an ``argmax``
    novice); of two choices with a one-entry signed label, a ``discrete`` novice (cart-pole's PID command).

    Raises:
        ValueError: a one-hot action spec, an expert that writes neither key, or a label whose size does not
            fit the action; each message says what to change.
    """
    td = env.reset()
    for key in in_keys:
        if key not in td.keys(True):
            raise ValueError(
                f"task.in_keys names {key!r}, which the env does not write (its reset wrote {sorted(map(str, td.keys(True, True)))}): "
                "name the observation entries the novice should read."
            )
    obs_shape = _concat_shape([_entry_shape(td, k) for k in in_keys], in_keys)
    state_shape = _entry_shape(td, "observation") if "observation" in td.keys() else None
    spec = env.action_spec
    if isinstance(spec, OneHot):
        raise ValueError(
            "the env's action spec is one-hot (TorchRL's default for gymnasium's Discrete spaces): build it with "
            "GymEnv(..., categorical_action_encoding=True) so actions are int64 indices."
        )
    categorical = isinstance(spec, Categorical)
    num_actions = int(spec.space.n) if categorical else None
    action_shape = tuple(spec.shape[env.batch_dims:]) if not categorical else ()
    before = set(td.keys(True))
    out = expert(td.clone())
    written = sorted(map(str, set(out.keys(True, True)) - before)) or sorted(map(str, out.keys(True, True)))
    if expert_key in out.keys(True):
        key, label = expert_key, out.get(expert_key)
        label_shape = tuple(label.shape[td.batch_dims:])
    elif "action" in out.keys(True):
        key, label = "action", out.get("action")
        if label.dtype in (torch.int64, torch.int32, torch.long, torch.bool) and categorical:
            label_shape = (num_actions,)  # the one-hot of the expert's choice
        else:
            label_shape = tuple(label.shape[td.batch_dims:])
    else:
        raise ValueError(
            f"the expert ({type(expert).__name__}) wrote {written}, neither {expert_key!r} (its label) nor 'action': "
            f"write the label under {expert_key!r} or the action under 'action'."
        )
    if categorical:
        if label_shape == (1,) and num_actions == 2 and key == expert_key:
            mapping, action_dim = "discrete", 1
        elif label_shape == (num_actions,):
            mapping, action_dim = "argmax", num_actions
        else:
            raise ValueError(
                f"the expert's label {key!r} has shape {label_shape}, but the env has {num_actions} discrete actions: "
                f"write a one-hot label of shape ({num_actions},) (or, for two actions, one signed command of shape (1,))."
            )
    else:
        size = 1
        for n in action_shape:
            size *= n
        if len(label_shape) != 1 or label_shape[0] != size:
            raise ValueError(
                f"the expert's label {key!r} has shape {label_shape}, but the env's continuous action has shape "
                f"{action_shape}: write a label of shape ({size},), the action itself."
            )
        mapping, action_dim = "identity", size
    action_size = 1 if categorical else max(1, action_dim)
    return TaskInterface(obs_shape, state_shape, label_shape, mapping, action_dim, num_actions, key, action_size)


def _concat_shape(shapes: list[tuple[int, ...]], keys: Sequence[str]) -> tuple[int, ...]:
    if len(shapes) == 1:
        return shapes[0]
    if any(len(s) != 1 for s in shapes):
        raise ValueError(f"task.in_keys={list(keys)} have shapes {shapes}: several inputs are concatenated, so each must be 1-d.")
    return (sum(s[0] for s in shapes),)
