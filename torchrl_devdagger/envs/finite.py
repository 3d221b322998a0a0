"""A guard against non-finite observations: stop the run, or end the episode, at the first nan/inf."""
from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.config.env import NONFINITE_MODES

__all__ = ["NONFINITE_MODES", "NonFiniteGuard", "NonFiniteObservationError"]

# What NonFiniteGuard does with a non-finite observation (``env.on_nonfinite``).


class NonFiniteObservationError(ValueError):
    """An env step or reset returned nan or inf in an entry :class:`NonFiniteGuard` checks.

    Attributes:
        key (NestedKey): the entry.
        step_count (list of int, or None): the ``"step_count"`` of the offending envs, if the env
            counts steps.
    """

    def __init__(self, message: str, *, key: NestedKey, step_count: list[int] | None):
        super().__init__(message)
        self.key = key
        self.step_count = step_count


class NonFiniteGuard(Transform):
    """Checks that the env's observations are finite, every step and reset.

    A nan or inf in the state (from a nan action, or a simulator that blew up) would otherwise
    reach the expert, the novice's inputs and the dataset. The guard checks the entries
    ``in_keys`` of each step's and each reset's output and, when one holds a non-finite value:

    - ``on_nonfinite="raise"`` (default): raises :class:`NonFiniteObservationError` (a
      ``ValueError``) naming the entry and the ``"step_count"``;
    - ``on_nonfinite="skip_episode"``: ends the episode on that step (``"truncated"`` and
      ``"done"`` set, so a collector's auto-reset starts the next one), replaces the entry by the
      previous, finite observation of that env (zeros if there is none), records the bool flag
      ``("next", "nonfinite")`` (``[*batch, 1]``, ``False`` on every other step and on resets)
      and counts the episode in :attr:`skipped_episodes`. Nothing non-finite leaves the env.

    A reset cannot be skipped (there is no step to end): a non-finite reset raises in both modes.

    Place it where it sees the base env's state before anything reads it: before the frame
    rendering transforms that draw from the state
    (:class:`~torchrl_devdagger.envs.fast_render.RenderFrames`) and before
    :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` (the expert labels the state).
    :func:`~torchrl_devdagger.envs.make_cartpole_env` always adds one on ``"observation"``.

    The cost of a clean step is one sum per entry, checked with ``math.isfinite`` (a nan or inf
    makes it non-finite; only then does the exact ``torch.isfinite`` check run), and, with
    ``skip_episode``, the ``[*batch, 1]`` flag.

    Args:
        in_keys (sequence of NestedKey): the entries checked. Defaults to ``("observation",)``.
            Entries missing from a step's output, and integer entries, are not checked.
        on_nonfinite (str): ``"raise"`` or ``"skip_episode"``, as above.
        flag_key (NestedKey): where ``skip_episode`` records the flag. Defaults to ``"nonfinite"``.
        warn (bool): with ``skip_episode``, warn at each skipped episode. Defaults to ``True``.

    Attributes:
        skipped_episodes (int): episodes ended by ``skip_episode`` so far (one per env and step).
            In a :class:`~torchrl.envs.ParallelEnv` it lives in the worker processes; the
            ``("next", "nonfinite")`` flags of the data count the same episodes.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), NonFiniteGuard(on_nonfinite="skip_episode"))
        >>> data = env.rollout(10)
        >>> data["next", "nonfinite"].any()
        tensor(False)
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = ("observation",),
        *,
        on_nonfinite: str = "raise",
        flag_key: NestedKey = "nonfinite",
        warn: bool = True,
    ):
        self.on_nonfinite = check_choice("on_nonfinite", on_nonfinite, NONFINITE_MODES)
        in_keys = list(in_keys)
        if not in_keys:
            raise ValueError("NonFiniteGuard got in_keys=[]: name at least one entry to check, e.g. ('observation',).")
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.flag_key = flag_key
        self.warn = bool(warn)
        self.skipped_episodes = 0
        self._skip = self.on_nonfinite == "skip_episode"

    # ---------------------------------------------------------------- step
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = next_tensordict.get(key, None)
            # The hot path: one sum (a nan or inf makes it non-finite; about half the cost of
            # isfinite().all() on a small state); only a non-finite sum, which a huge but finite
            # state can also give, pays for the exact check.
            if value is not None and value.is_floating_point() and not math.isfinite(value.sum()):
                if not torch.isfinite(value).all():
                    return self._on_nonfinite(key, tensordict, next_tensordict)
        if self._skip:
            batch = next_tensordict.batch_size
            next_tensordict.set(self.flag_key, torch.zeros((*batch, 1), dtype=torch.bool, device=next_tensordict.device))
        return next_tensordict

    def _on_nonfinite(self, key: NestedKey, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if not self._skip:
            raise self._error(key, next_tensordict.get(key), next_tensordict, "step")
        batch = next_tensordict.batch_size
        flag = torch.zeros((*batch, 1), dtype=torch.bool, device=next_tensordict.device)
        for key in self.in_keys:
            value = next_tensordict.get(key, None)
            if value is not None and value.is_floating_point():
                flag = flag | ~torch.isfinite(value).reshape(*batch, -1).all(-1, keepdim=True)
        self._skip_episodes(tensordict, next_tensordict, flag)
        next_tensordict.set(self.flag_key, flag)
        return next_tensordict

    def _skip_episodes(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase, flag: torch.Tensor) -> None:
        """The slow path: end the flagged envs' episodes and make their entries finite."""
        batch_ndim = len(next_tensordict.batch_size)
        bad_keys = []
        for key in self.in_keys:
            value = next_tensordict.get(key, None)
            if value is None or not value.is_floating_point():
                continue
            if not torch.isfinite(value).all():
                bad_keys.append(key)
            previous = tensordict.get(key, None)
            if previous is None or previous.shape != value.shape:
                previous = torch.zeros_like(value)
            mask = flag.reshape(*flag.shape[:batch_ndim], *(1,) * (value.ndim - batch_ndim))
            clean = torch.where(mask, previous.to(value.dtype), value)
            clean = torch.where(torch.isfinite(clean), clean, torch.zeros((), dtype=value.dtype, device=value.device))
            next_tensordict.set(key, clean)
        for key in ("truncated", "done"):
            ended = next_tensordict.get(key, None)
            if ended is not None:
                next_tensordict.set(key, ended | flag.reshape(ended.shape))
        skipped = int(flag.sum())
        self.skipped_episodes += skipped
        if self.warn:
            steps = _step_counts(next_tensordict, flag)
            warnings.warn(
                f"NonFiniteGuard: non-finite values (nan or inf) in {', '.join(map(repr, bad_keys))} at "
                f"step_count={steps}; ended {skipped} episode(s) there (env.on_nonfinite=skip_episode, "
                f"{self.skipped_episodes} so far). The step is flagged {('next', self.flag_key)!r} and its "
                "observation replaced by the previous one.",
                RuntimeWarning,
                stacklevel=2,
            )

    # ---------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = tensordict_reset.get(key, None)
            if value is not None and value.is_floating_point() and not torch.isfinite(value).all():
                raise self._error(key, value, tensordict_reset, "reset")
        if self._skip:
            batch = tensordict_reset.batch_size
            tensordict_reset.set(self.flag_key, torch.zeros((*batch, 1), dtype=torch.bool, device=tensordict_reset.device))
        return tensordict_reset

    def _error(self, key: NestedKey, value: torch.Tensor, data: TensorDictBase, where: str) -> NonFiniteObservationError:
        batch = data.batch_size
        bad = ~torch.isfinite(value).reshape(*batch, -1).all(-1, keepdim=True)
        steps = _step_counts(data, bad)
        shown = value[bad.squeeze(-1)] if len(batch) else value
        shown = shown.tolist() if shown.numel() <= 16 else f"{int((~torch.isfinite(shown)).sum())} non-finite of {shown.numel()} values"
        if where == "reset":
            what = (
                f"The env reset returned non-finite values (nan or inf) in {key!r}: {shown}. A reset "
                "cannot be skipped (there is no step to end): check the env's reset and its seed."
            )
        else:
            what = (
                f"The env step returned non-finite values (nan or inf) in {key!r} at step_count={steps}: "
                f"{shown}. The run stops so that nothing non-finite reaches the expert or the dataset. "
                "Find what made the state blow up (e.g. a nan action), or set env.on_nonfinite=skip_episode "
                "(make_env(..., on_nonfinite='skip_episode')) to end such episodes there and go on."
            )
        return NonFiniteObservationError(what, key=key, step_count=steps)

    # ---------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self._skip:
            observation_spec[self.flag_key] = Categorical(
                2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
            )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, on_nonfinite={self.on_nonfinite!r})"


def _step_counts(data: TensorDictBase, bad: torch.Tensor) -> list[int] | None:
    """The ``"step_count"`` of the flagged envs (``bad``: ``[*batch, 1]``), or ``None``."""
    step_count = data.get("step_count", None)
    if step_count is None:
        return None
    return [int(s) for s in step_count.reshape(bad.shape)[bad].tolist()]
