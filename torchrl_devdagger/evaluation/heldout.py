"""Held-out states for calibration: seeded rollouts labelled by an expert that sees every step."""
from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, OneHot
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_devdagger._validation import check_int, check_probability
from torchrl_devdagger.envs.random_action import _uniform_action

__all__ = ["collect_heldout_states"]


@torch.no_grad()
def collect_heldout_states(
    make_env: Callable[[int], EnvBase],
    seeds: Sequence[int],
    max_steps: int,
    *,
    expert: Callable[[TensorDictBase], TensorDictBase],
    behaviour: Callable[[TensorDictBase], TensorDictBase] | None = None,
    behaviour_random_prob: float = 0.2,
    reset_behaviour: Callable[[], None] | None = None,
    observation_key: NestedKey = "observation",
    pixels_key: NestedKey = "pixels",
    command_key: NestedKey = "expert_action",
    action_key: NestedKey = "action",
) -> TensorDict:
    """Rolls out a behaviour policy on seeded envs and records every visited state with the expert's label.

    One episode per seed on ``make_env(seed)`` (at most ``max_steps`` steps, ending early when the
    env is done). At every step the expert is called first, so a stateful expert (the PID) sees
    every step of the episode whatever acts; its command (``command_key``) is the label of that
    state. The executed action is the expert's own (``behaviour=None``) or the behaviour policy's
    (e.g. a novice, under deterministic exploration, so the states come from the novice's own
    distribution); with probability ``behaviour_random_prob`` it is replaced by a uniform random
    action (the paper's evaluation noise), drawn from a generator seeded with the episode's seed,
    so the result is deterministic for fixed seeds. ``make_env`` should therefore build an env
    *without* its own random-action noise (or pass ``behaviour_random_prob=0``).

    A float action (a novice with ``action_mapping="identity"`` writes its mean) is mapped to
    ``(action > 0)`` on a categorical action spec, the sign convention of the experts.

    Args:
        make_env: builds a seeded env, ``make_env(seed)``.
        seeds: one episode each; keep them disjoint from the training seeds.
        max_steps: the episode cap, at least 1.
        expert: the labeller, a TensorDict module writing ``command_key`` (e.g.
            :class:`~torchrl_devdagger.experts.PIDExpert`); ``expert.reset()`` is called before
            each episode when it exists.
        behaviour: the acting policy, or ``None`` for the expert itself.
        behaviour_random_prob: probability that a uniform random action is executed instead.
        reset_behaviour: called before each episode (for a stateful behaviour policy).
        observation_key: the ground-truth state entry.
        pixels_key: the frames entry, recorded when the env has it.
        command_key: where the expert writes its continuous command.
        action_key: the env action entry.

    Returns:
        a TensorDict ``[N]`` (``N`` the number of visited steps) with ``observation_key``,
        ``pixels_key`` (when present), ``command_key`` (the expert's label), ``"action"`` (the
        executed action), ``"random_action"`` (bool ``[1]``: the action was replaced),
        ``"step_count"`` (``[1]``) and ``"episode"`` (int64: the seed's index in ``seeds``).

    Raises:
        ValueError: for an empty ``seeds``, ``max_steps < 1``, a probability outside ``[0, 1]``,
            or an expert that does not write ``command_key``.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> from torchrl_devdagger.experts import PIDExpert
        >>> heldout = collect_heldout_states(
        ...     lambda seed: make_cartpole_env(max_steps=100, seed=seed), [100, 101], 100,
        ...     expert=PIDExpert())
        >>> heldout["observation"].shape[-1], heldout["expert_action"].shape[-1]
        (4, 1)
    """
    seeds = [check_int("seeds[]", s) for s in seeds]
    if not seeds:
        raise ValueError("collect_heldout_states(seeds=[]): pass at least one seed.")
    max_steps = check_int("max_steps", max_steps, minimum=1)
    prob = check_probability("behaviour_random_prob", behaviour_random_prob)
    rows: list[TensorDict] = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for index, seed in enumerate(seeds):
            env = make_env(seed)
            try:
                rows.extend(
                    _episode(env, seed, index, max_steps, expert, behaviour, prob, reset_behaviour,
                             observation_key, pixels_key, command_key, action_key)
                )
            finally:
                env.close()
    return torch.stack(rows, 0).contiguous()


def _episode(env, seed, index, max_steps, expert, behaviour, prob, reset_behaviour,
             observation_key, pixels_key, command_key, action_key) -> list[TensorDict]:
    if hasattr(expert, "reset"):
        expert.reset()
    if reset_behaviour is not None:
        reset_behaviour()
    generator = torch.Generator().manual_seed(seed)
    spec = env.full_action_spec[action_key]
    categorical = isinstance(spec, (Categorical, OneHot))
    td = env.reset()
    rows = []
    for _ in range(max_steps):
        td = expert(td)
        command = td.get(command_key, None)
        if command is None:
            raise ValueError(
                f"collect_heldout_states: the expert {type(expert).__name__} did not write command_key="
                f"{command_key!r}; pass the key it writes its continuous command to."
            )
        command = command.clone()
        if behaviour is None:
            action = td.get(action_key)
        else:
            action = behaviour(td.clone(False)).get(action_key)
            if categorical and action.is_floating_point():
                action = (action > 0).long().reshape(spec.shape)
        replace = bool(torch.rand((), generator=generator) < prob) if prob > 0 else False
        if replace:
            action = _uniform_action(spec, generator).to(action.device)
        action = action.to(spec.dtype).reshape(spec.shape)
        row = {
            observation_key: td.get(observation_key).clone(),
            command_key: command,
            "action": action.clone(),
            "random_action": torch.tensor([replace]),
            "step_count": td.get("step_count").clone().reshape(1) if "step_count" in td.keys()
            else torch.tensor([len(rows)]),
            "episode": torch.tensor(index),
        }
        if pixels_key in td.keys(include_nested=True):
            row[pixels_key] = td.get(pixels_key).clone()
        rows.append(TensorDict(row, batch_size=[]))
        td.set(action_key, action)
        td = env.step(td)
        if bool(td.get(("next", "done")).any()):
            break
        td = step_mdp(td, keep_other=False)
    return rows
