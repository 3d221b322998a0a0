"""Resume: :class:`RunCheckpoint` reads a run folder's last checkpoint, and :class:`EnvSnapshot` records where the
collection env is and puts it back there.

:class:`EnvSnapshot` goes last in a training env. It keeps a reference to the env's last output (what the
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

from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from torchrl_devdagger.dagger.checkpoint import can_snapshot, gym_env_state, load_checkpoint, set_gym_env_state

__all__ = ["EnvSnapshot", "RunCheckpoint", "WORKERS_RESUME_ERROR", "can_snapshot", "find_transform"]

WORKERS_RESUME_ERROR = (
    "This checkpoint of a run on collector workers (collector.num_workers > 1 or collector.backend=ray) holds no "
    "state of the workers' gates and experts (it was written by torchrl-devdagger before they were checkpointed): "
    "a resume would restart every worker's gate (warming up again, replaying its random draws) instead of "
    "continuing it. Rerun from scratch; the checkpoints of runs on workers now hold those states and resume."
)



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


class RunCheckpoint:
    """The last checkpoint of a run folder, read before the run's collector is built.

    Load it, give the env its runtime state (:meth:`restore_env`, before the collector's first reset),
    build the collector for the remaining :attr:`frames`, and pass it to :class:`DAggerTrainer`
    (``checkpoint=``), which restores the rest.

    Every run resumes. A checkpoint that holds the env's runtime state (:attr:`exact`: a single
    in-process GymEnv with an :class:`EnvSnapshot`) continues the killed episode bit-exactly; any
    other (a custom env, a SerialEnv fleet, the envs of collector workers) resumes from the next
    episode start, with every label of the checkpoint kept and none collected twice (the trainer's
    :attr:`DAggerTrainer.resume_exact` is then ``False``). A run on workers resumes with as many
    workers, each given back its gate and expert state (:func:`~torchrl_devdagger.dagger.load_worker_query_states`).

    Raises:
        ValueError: for a checkpoint of a run on workers written before worker states were checkpointed
            (see ``WORKERS_RESUME_ERROR``).
        CheckpointError: when no checkpoint can be read.
    """

    def __init__(self, run_dir: str | Path):
        self.state, self.path = load_checkpoint(run_dir)
        if self.on_workers and not self.state.get("workers"):
            raise ValueError(WORKERS_RESUME_ERROR)

    @property
    def on_workers(self) -> bool:
        """Whether the run collected on workers (its envs, gates and experts in other processes)."""
        return not self.state.get("in_process", True) or int(self.state.get("num_workers", 1)) != 1

    @property
    def num_workers(self) -> int:
        """The run's collector workers (1 in-process)."""
        return len(self.state["workers"]) if self.on_workers else 1

    @property
    def frames(self) -> int:
        """Env steps the run had collected."""
        return int(self.state["result"]["frames"])

    @property
    def num_envs(self) -> int:
        """Envs the run collected from."""
        return int(self.state.get("num_envs", 1))

    @property
    def exact(self) -> bool:
        """Whether this checkpoint holds the env's runtime state, so that a resume continues the killed episode
        bit-exactly (with :meth:`restore_env` called before the collector is built)."""
        return self.state.get("env") is not None

    @property
    def resume_exact(self) -> bool:
        """Whether the run up to this checkpoint was bit-exact: never resumed, or only resumed exactly."""
        return bool(self.state.get("resume_exact", True))

    def restore_env(self, env) -> bool:
        """Arms the env's :class:`EnvSnapshot` so that its next reset continues the run's episode.

        Returns whether it did: ``False`` for a checkpoint without the env's state (:attr:`exact` is
        ``False``: the collector's first reset starts a new episode), for which the env needs no
        :class:`EnvSnapshot`.

        Raises:
            ValueError: for an exact checkpoint and an env without an :class:`EnvSnapshot`.
        """
        snapshot = find_transform(env, EnvSnapshot) if isinstance(env, EnvBase) else None  # env factories: workers
        if not self.exact:
            if snapshot is not None:
                snapshot.arm(None)
            return False
        if snapshot is None:
            raise ValueError(
                "RunCheckpoint.restore_env: the checkpoint holds the env's runtime state but the env has no "
                "EnvSnapshot transform: append EnvSnapshot() last, as the run that wrote the checkpoint did."
            )
        snapshot.arm(self.state.get("env"))
        return True
