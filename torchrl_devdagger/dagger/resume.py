"""Exact resume of a collection env: :class:`EnvSnapshot` records where the env is, and puts it back there.

The transform goes last in a training env. It keeps a reference to the env's last output (what the
collector carries into the next step: the reset output, or the step's next state) and, in
:meth:`~EnvSnapshot.state`, snapshots it with the runtime state of the gymnasium env underneath and
of every transform. :meth:`~EnvSnapshot.arm` makes the env's next reset (the one a new TorchRL
collector does when it is built) return that output instead, with the gymnasium env and the
transforms restored: the collector goes on from the step where the killed run stopped.

Only a single (transformed) gymnasium env can be snapshotted (:func:`can_snapshot`). Any other env
(a custom :class:`~torchrl.envs.EnvBase`, a :class:`~torchrl.envs.SerialEnv` fleet) still
checkpoints everything else, and resumes from the next episode start, not bit-exactly
(:attr:`~torchrl_devdagger.dagger.DAggerTrainer.resume_exact`).
"""
from __future__ import annotations

from typing import Any

from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from torchrl_devdagger.dagger.checkpoint import can_snapshot, gym_env_state, set_gym_env_state

__all__ = ["EnvSnapshot", "can_snapshot", "find_transform"]


def find_transform(env: Any, cls: type[Transform]) -> Transform | None:
    """The first transform of type ``cls`` in a transformed env (``None`` if there is none).

    The outer env's transforms come first (in order, through nested :class:`~torchrl.envs.Compose`),
    then those of its base env if that is a :class:`~torchrl.envs.TransformedEnv` too, and so on.
    """
    while isinstance(env, TransformedEnv):
        stack = [env.transform]
        while stack:
            transform = stack.pop(0)
            if isinstance(transform, cls):
                return transform
            if isinstance(transform, Compose):
                stack[:0] = list(transform.transforms)
        env = env.base_env
    return None


class EnvSnapshot(Transform):
    """Records the env's last output; restores it (with the env's runtime state) at an armed reset.

    Append it last, after every transform whose output the collector carries. It changes no data
    and no spec. Only a single (transformed) :class:`~torchrl.envs.GymEnv` can be snapshotted
    (:func:`can_snapshot`): for any other env :meth:`state` returns ``None`` (a resume then starts a
    new episode, and is not bit-exact).

    Attributes:
        restored (bool): an armed state was put back at a reset (the env continues the killed episode).

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> env = make_cartpole_env(max_steps=100, seed=0).append_transform(EnvSnapshot())
        >>> td = env.rollout(7, break_when_any_done=False)
        >>> state = env.transform[-1].state()
        >>> other = make_cartpole_env(max_steps=100, seed=5).append_transform(EnvSnapshot())
        >>> other.transform[-1].arm(state)
        >>> bool((other.reset()["observation"] == td["next", "observation"][-1]).all())
        True
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._last: TensorDictBase | None = None
        self._keys: list | None = None
        self._armed: dict[str, Any] | None = None
        self.restored = False

    @property
    def armed(self) -> bool:
        """Whether the next reset restores a state (:meth:`arm`)."""
        return self._armed is not None

    @property
    def has_reset(self) -> bool:
        """Whether the env has been reset since this transform was built (a collector resets it when it is built)."""
        return self._last is not None

    def disarm(self) -> None:
        """Forgets an armed state: the next reset is a plain one."""
        self._armed = None

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._keys is None:
            self._keys = list(tensordict_reset.keys(True, True))
        if self._armed is not None:
            state, self._armed = self._armed, None
            env = self.container
            set_gym_env_state(env, state["gym"])
            env.transform.load_state_dict(state["transforms"])
            output = state.get("output", state.get("carrier"))  # "carrier": checkpoints of earlier versions
            saved = TensorDict(output, batch_size=tensordict_reset.batch_size)
            tensordict_reset.update(saved.select(*tensordict_reset.keys(True, True), strict=False))
            self.restored = True
        self._last = tensordict_reset
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._last = next_tensordict
        return next_tensordict

    def state(self) -> dict[str, Any] | None:
        """Where the env is now: its last output, the gymnasium env's and every transform's state (plain values)."""
        env = self.container
        if self._last is None or not isinstance(env, EnvBase) or not can_snapshot(env):
            return None  # not a single GymEnv: not snapshotted (a resume starts a new episode)
        gym = gym_env_state(env)
        keys = [k for k in self._keys if k in self._last.keys(True, True)]
        return {"gym": gym, "transforms": env.transform.state_dict(), "output": self._last.select(*keys).clone().to_dict()}

    def arm(self, state: dict[str, Any] | None) -> None:
        """Makes the next reset restore ``state`` (from :meth:`state`); ``None``: the next reset is a plain one
        (a new episode; the trainer reports the resume as not bit-exact)."""
        self._armed = state
