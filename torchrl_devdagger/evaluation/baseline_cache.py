"""A file cache of what a run computes without its novice: the expert's and a random policy's evaluations and the
expert-labelled held-out states are the same in every run that shares their task, env, protocol, seeds and code, so
a benchmark of many runs computes them once per seed."""
from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import warnings
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_devdagger.evaluation.rollouts import EvalStats

__all__ = ["BaselineCache"]


def _canonical(fields: Mapping[str, Any]) -> dict[str, Any]:
    """``fields`` as JSON gives it back (tuples as lists, keys as strings): what a loaded entry is compared with."""
    return json.loads(json.dumps(dict(fields), sort_keys=True, default=str))


class BaselineCache:
    """Baselines' evaluations and held-out states, one file each under ``directory``, keyed by what decides them.

    A baseline's evaluation (:func:`~torchrl_devdagger.evaluation.evaluate_policy` of the expert, or of a random
    policy) and the expert's held-out states (:func:`~torchrl_devdagger.evaluation.collect_heldout_states` with the
    expert acting) depend only on the task, the env, the protocol, the seeds and the code, never on the novice.
    :meth:`get` returns the stored :class:`~torchrl_devdagger.evaluation.EvalStats` of ``(name, fields, extra)``
    if a file holds them, else runs ``evaluate`` and stores its result; :meth:`get_states` does the same for a
    TensorDict. Put in ``fields`` (and ``extra``) everything the result depends on, the code's version (e.g. its
    git commit) included: an entry is found by a hash of them and used only if its stored fields are equal.
    Evaluations are JSON; states are tensors read with ``torch.load(weights_only=True)``: no file runs code. An
    unreadable or non-finite entry is computed again and rewritten. Writes are atomic (a temporary file, then a
    rename), so parallel runs sharing a directory at worst compute the same entry twice.

    Args:
        directory: where the files go (created when first written); ``None``: no cache, :meth:`get` always
            evaluates.
        fields: what the evaluations depend on, JSON-serialisable (other values are written as ``str``).

    Examples:
        >>> import tempfile
        >>> from torchrl_devdagger.evaluation import summarize
        >>> cache = BaselineCache(tempfile.mkdtemp(), {"task": "cartpole", "seeds": [0, 1], "commit": "abc123"})
        >>> calls = []
        >>> first = cache.get("expert", lambda: calls.append(1) or summarize([200, 180], returns=[200.0, 180.0]))
        >>> again = cache.get("expert", lambda: calls.append(1) or summarize([1], returns=[1.0]))
        >>> again.mean_balanced_duration, len(calls), cache.hits
        (190.0, 1, ['expert'])
    """

    def __init__(self, directory: str | os.PathLike | None, fields: Mapping[str, Any]):
        if directory is not None and (not isinstance(directory, (str, os.PathLike)) or not str(directory)):
            raise ValueError(f"BaselineCache(directory={directory!r}): pass a folder path, or None for no cache.")
        self.directory = None if directory is None else Path(directory)
        self.fields = _canonical(fields)
        self.hits: list[str] = []  # the names :meth:`get` found stored

    def _key(self, name: str, extra: Mapping[str, Any] | None) -> dict[str, Any]:
        return {"name": name, "fields": self.fields, "extra": _canonical(extra or {})}

    def path(self, name: str, extra: Mapping[str, Any] | None = None, suffix: str = ".json") -> Path | None:
        """The file of entry ``name`` (``None`` without a directory)."""
        if self.directory is None:
            return None
        digest = hashlib.sha256(json.dumps(self._key(name, extra), sort_keys=True).encode()).hexdigest()[:20]
        return self.directory / f"{name}-{digest}{suffix}"

    def get(self, name: str, evaluate: Callable[[], EvalStats], extra: Mapping[str, Any] | None = None) -> EvalStats:
        """The stored evaluation ``name``, or ``evaluate()`` (stored for the next run); ``extra``: more key fields."""
        def store(stats: EvalStats, tmp: Path) -> None:
            tmp.write_text(json.dumps({**self._key(name, extra), "stats": stats.to_dict()}, indent=1))

        return self._cached(name, extra, ".json", self._load_stats, evaluate, store)

    def get_states(self, name: str, collect: Callable[[], TensorDictBase], extra: Mapping[str, Any] | None = None) -> TensorDictBase:
        """The stored TensorDict ``name`` (e.g. held-out states), or ``collect()`` (stored for the next run)."""
        def store(states: TensorDictBase, tmp: Path) -> None:
            leaves = list(states.items(include_nested=True, leaves_only=True))
            torch.save({"key": json.dumps(self._key(name, extra), sort_keys=True), "batch_size": list(states.batch_size),
                        "keys": [list(k) if isinstance(k, tuple) else [k] for k, _ in leaves],
                        "values": [v for _, v in leaves]}, tmp)

        return self._cached(name, extra, ".pt", self._load_states, collect, store)

    def _cached(self, name: str, extra, suffix: str, load, compute: Callable[[], Any], store: Callable[[Any, Path], None]):
        """The entry's stored value (``load``), or ``compute()`` written by ``store`` (atomically)."""
        path = self.path(name, extra, suffix=suffix)
        if path is None:
            return compute()
        if path.is_file():
            value = self._read(path, name, extra, load)
            if value is not None:
                return value
        value = compute()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        store(value, tmp)
        os.replace(tmp, path)
        return value

    def _read(self, path: Path, name: str, extra, load):
        try:
            value = load(path, self._key(name, extra))
        except (OSError, RuntimeError, ValueError, KeyError, TypeError, AttributeError, EOFError, pickle.UnpicklingError,
                zipfile.BadZipFile) as err:
            warnings.warn(f"BaselineCache: {path} is not a readable entry ({err!r}); computing {name!r} again.", stacklevel=3)
            return None
        if value is not None:
            self.hits.append(name)
        return value

    @staticmethod
    def _load_stats(path: Path, key: dict[str, Any]) -> EvalStats | None:
        entry = json.loads(path.read_text())
        if {k: entry.get(k) for k in key} != key:
            return None  # a hash collision or a hand-edited file: not this evaluation
        stats = EvalStats.from_dict(entry["stats"])
        values = [*stats.episode_lengths, *(stats.returns or [])]
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ValueError("non-finite episode lengths or returns")
        return stats

    @staticmethod
    def _load_states(path: Path, key: dict[str, Any]) -> TensorDictBase | None:
        entry = torch.load(path, weights_only=True)  # tensors, lists and strings only: no code runs
        if entry["key"] != json.dumps(key, sort_keys=True):
            return None
        states = TensorDict({}, batch_size=entry["batch_size"])
        for k, v in zip(entry["keys"], entry["values"], strict=True):
            if not isinstance(v, torch.Tensor) or (v.is_floating_point() and not bool(torch.isfinite(v).all())):
                raise ValueError(f"entry {k} is not a finite tensor")
            states.set(tuple(k), v)
        return states
