"""Atomic, code-free checkpoints, and the runtime state of a gymnasium env that makes resume exact."""
from __future__ import annotations

import io
import json
import math
import os
import pickle
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase, TransformedEnv

__all__ = [
    "CheckpointError",
    "UnsafeCheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "can_snapshot",
    "gym_env_state",
    "set_gym_env_state",
]

_FILE = "checkpoint.pt"
_COMPLETE = "COMPLETE"  # written last into checkpoint.tmp/: the new checkpoint is whole
_PICKLE_SUFFIXES = (".pkl", ".pickle")  # read with pickle.load by torchrl / tensordict (prefetch.pkl, other.pickle)
_TORCH_SUFFIXES = (".pt", ".t", ".pth")  # read with torch.load (a replay buffer's transform.t)


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupted or not a checkpoint of this project."""


class UnsafeCheckpointError(CheckpointError):
    """A file of a checkpoint folder would run code when loaded: the run folder is refused outright.

    Unlike a truncated or corrupted checkpoint, this does not fall back to ``checkpoint.prev/``:
    a run folder holding pickled code has been tampered with (or written by something else).
    """


def _fsync_path(path: Path) -> None:
    """fsyncs a file or a folder (best effort: a file system that cannot is skipped)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_fsync_dir = _fsync_path


def save_checkpoint(directory: str | Path, state: dict[str, Any], *, extra_dirs: dict[str, Any] | None = None) -> Path:
    """Writes ``state`` atomically to ``directory/checkpoint/`` and keeps the previous one.

    The new checkpoint is written to ``checkpoint.tmp/`` (``torch.save`` of tensors and plain
    Python values, then the ``extra_dirs``, all fsynced, then a ``COMPLETE`` marker), then
    ``checkpoint/`` becomes ``checkpoint.prev/`` and the new one takes its place with
    ``os.replace``: a kill at any point leaves a complete ``checkpoint/``, or (between the two
    renames) a ``checkpoint.prev/`` and a ``COMPLETE`` ``checkpoint.tmp/`` that
    :func:`load_checkpoint` puts in place. ``extra_dirs`` maps sub-folder names to callables
    writing into a path (e.g. a replay buffer's ``dumps``).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp, current, previous = directory / "checkpoint.tmp", directory / "checkpoint", directory / "checkpoint.prev"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    with open(tmp / _FILE, "wb") as file:
        torch.save(state, file)
        file.flush()
        os.fsync(file.fileno())
    for name, writer in (extra_dirs or {}).items():
        writer(tmp / name)
        _fsync_tree(tmp / name)
    with open(tmp / _COMPLETE, "w") as file:
        file.write("complete\n")
        file.flush()
        os.fsync(file.fileno())
    _fsync_dir(tmp)
    if current.exists():
        if previous.exists():
            shutil.rmtree(previous)
        os.replace(current, previous)
    # A kill here leaves checkpoint.prev/ and a COMPLETE checkpoint.tmp/ but no checkpoint/:
    # load_checkpoint finishes the commit (see _finish_interrupted_save).
    _commit(tmp, current)
    _fsync_dir(directory)
    return current


def _fsync_tree(path: Path) -> None:
    """fsyncs the files and folders that a writer of ``extra_dirs`` left under ``path``."""
    if not path.exists():
        return
    for root, _, files in os.walk(path):
        for name in files:
            _fsync_path(Path(root) / name)
        _fsync_dir(Path(root))


def _commit(tmp: Path, current: Path) -> None:
    try:
        os.replace(tmp, current)
    except FileNotFoundError:
        if not current.exists():
            raise
        # a concurrent load_checkpoint finished this commit already


def _finish_interrupted_save(directory: Path) -> None:
    """Completes a save killed between its two renames (no ``checkpoint/``, a whole ``checkpoint.tmp/``)."""
    tmp, current = directory / "checkpoint.tmp", directory / "checkpoint"
    if current.exists() or not (tmp / _COMPLETE).is_file():
        return
    _refuse_code(tmp)
    try:
        _load_one(tmp)
    except CheckpointError as err:
        warnings.warn(f"Ignoring the interrupted checkpoint write {tmp}: {err}", stacklevel=3)
        return
    try:
        _commit(tmp, current)
        _fsync_dir(directory)
    except OSError as err:  # e.g. a read-only run folder: fall back to checkpoint.prev/
        warnings.warn(f"Cannot finish the interrupted checkpoint write {tmp} -> {current}: {err}", stacklevel=3)
        return
    warnings.warn(
        f"A kill interrupted the last checkpoint write of {directory} after it was complete: "
        f"{tmp.name}/ became {current.name}/.",
        stacklevel=3,
    )


class _NoGlobals(pickle.Unpickler):
    """Unpickles plain values only: any class or function named by the pickle stops it."""

    def find_class(self, module: str, name: str):
        raise _PickledCode(f"{module}.{name}")

    def persistent_load(self, pid):
        raise _PickledCode(f"persistent id {pid!r}")


class _PickledCode(Exception):
    pass


def _refuse_code(path: Path) -> None:
    """Raises :class:`UnsafeCheckpointError` if a file under ``path`` would run code when loaded.

    ``checkpoint.pt`` itself is read with ``torch.load(weights_only=True)`` (see :func:`_load_one`).
    The other files are those of ``extra_dirs`` (a replay buffer's dump): torchrl's
    ``ReplayBuffer.loads`` reads ``prefetch.pkl`` with ``pickle.load``, tensordict's
    ``load_memmap`` reads any ``other.pickle`` with ``pickle.load``, and ``transform.t`` with
    ``torch.load``. A pickle is accepted only if it names no class or function (so ``pickle.load``
    of it cannot call anything), a torch file only if ``torch.load(weights_only=True)`` reads it.
    """
    if not path.is_dir():
        return
    for file in sorted(path.rglob("*")):
        if not file.is_file() or file == path / _FILE:
            continue
        if file.name.endswith(_PICKLE_SUFFIXES):
            try:
                data = file.read_bytes()
                _NoGlobals(io.BytesIO(data)).load()
            except _PickledCode as err:
                raise UnsafeCheckpointError(
                    f"Refusing to load the checkpoint folder {path}: {file} is a pickle that names {err} "
                    "(a class or function), so unpickling it (torchrl's ReplayBuffer.loads and tensordict's "
                    "load_memmap use pickle.load) could run code from the file. This project never writes "
                    "such a file: the run folder was tampered with or written by something else."
                ) from None
            except Exception:  # truncated or not a pickle, with no code before the damage: _check_extra_dirs reports it
                continue
        elif file.name.endswith(_TORCH_SUFFIXES):
            try:
                torch.load(file, weights_only=True, map_location="cpu")
            except pickle.UnpicklingError as err:
                raise UnsafeCheckpointError(
                    f"Refusing to load the checkpoint folder {path}: {file} holds objects other than tensors "
                    f"and plain values (torch.load(weights_only=True) rejected it: {_gist(err, 200)}), "
                    "and it would be read with torch.load."
                ) from None
            except Exception:
                continue


def _check_extra_dirs(path: Path, state: dict[str, Any]) -> None:
    """Raises :class:`CheckpointError` if the files beside ``checkpoint.pt`` are incomplete or corrupted.

    Every ``*.json`` must parse, every pickle and torch file must load (code-free, see
    :func:`_refuse_code`); every tensor a ``meta.json`` of a memory-mapped tensordict lists
    must have its file, at least as long as the tensor (tensordict skips a missing file and maps a
    short one, which reads zeros or crashes with SIGBUS); a replay-buffer dump must hold the
    files that ``ReplayBuffer.loads`` reads; each memory-mapped tensordict must load with
    ``allow_pickle=False``.
    """
    from tensordict import TensorDict

    for file in sorted(path.rglob("*")):
        if not file.is_file() or file == path / _FILE:
            continue
        try:
            if file.name.endswith(".json"):
                json.loads(file.read_text())
            elif file.name.endswith(_PICKLE_SUFFIXES):
                _NoGlobals(io.BytesIO(file.read_bytes())).load()  # _refuse_code ran first: plain values only
            elif file.name.endswith(_TORCH_SUFFIXES):
                torch.load(file, weights_only=True, map_location="cpu")
        except Exception as err:
            raise CheckpointError(
                f"The checkpoint file {file} is truncated or corrupted ({type(err).__name__}: {_gist(err, 200)})."
            ) from None
    roots = []
    for meta_file in sorted(path.rglob("meta.json")):
        _check_memmap_files(meta_file)
        if not (meta_file.parent.parent / "meta.json").exists():
            roots.append(meta_file.parent)
    dumps = [d for d in sorted(path.iterdir()) if d.is_dir() and ((d / "buffer_metadata.json").exists() or (d / "storage").is_dir())]
    for dump in dumps:
        for needed in ("buffer_metadata.json", "storage/storage_metadata.json", "writer/metadata.json"):
            if not (dump / needed).is_file():
                raise CheckpointError(f"The replay-buffer dump {dump} of the checkpoint is incomplete: {dump / needed} is missing.")
    result = state.get("result")
    labels = int(result.get("expert_labels", 0)) + int(result.get("self_labels", 0)) if isinstance(result, dict) else 0
    dataset = path / "dataset"
    if labels > 0 and dataset.is_dir() and not (dataset / "buffer_metadata.json").is_file():
        raise CheckpointError(f"The checkpoint holds {labels} labels but its dataset dump {dataset} is empty or incomplete.")
    for root in roots:
        try:
            TensorDict.load_memmap(root, allow_pickle=False)
        except Exception as err:
            raise CheckpointError(
                f"The memory-mapped tensors in {root} cannot be read ({type(err).__name__}: {_gist(err)})."
            ) from None


def _check_memmap_files(meta_file: Path) -> None:
    try:
        from tensordict._utils_key_json import _encode_key_for_filesystem
    except ImportError:  # a tensordict without robust file names
        def _encode_key_for_filesystem(key, robust=True):
            return key
    meta = json.loads(meta_file.read_text())
    if not isinstance(meta, dict):
        raise CheckpointError(f"The checkpoint file {meta_file} is not a tensordict's metadata.")
    for key, entry in meta.items():
        if not isinstance(entry, dict) or "shape" not in entry or "dtype" not in entry or entry.get("is_nested"):
            continue
        try:
            numel = math.prod(int(n) for n in entry["shape"])
            dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."))
            itemsize = dtype.itemsize
        except (TypeError, ValueError, AttributeError):
            raise CheckpointError(f"The checkpoint file {meta_file} has a bad entry {key!r}: {entry}.") from None
        if numel == 0:
            continue
        names = dict.fromkeys([f"{_encode_key_for_filesystem(key)}.memmap", f"{key}.memmap"])
        file = next((meta_file.parent / n for n in names if (meta_file.parent / n).is_file()), None)
        if file is None:
            raise CheckpointError(f"The checkpoint lacks the tensor file of {key!r} listed in {meta_file}.")
        if file.stat().st_size < numel * itemsize:
            raise CheckpointError(
                f"The checkpoint file {file} is truncated: {file.stat().st_size} bytes for {numel * itemsize}."
            )


def _gist(err: BaseException, limit: int = 300) -> str:
    """The informative part of an error message, on one line (torch's weights_only errors open with advice)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    telling = [line for line in lines if re.search(r"GLOBAL|Unsupported|WeightsUnpickler|central directory|invalid load key", line)]
    return " ".join(telling or lines)[:limit] or "no message"


def _load_one(path: Path) -> dict[str, Any]:
    file = path / _FILE
    if not file.exists():
        raise CheckpointError(f"No checkpoint file at {file}.")
    try:
        state = torch.load(file, weights_only=True, map_location="cpu")
    except Exception as err:  # weights_only=True: whatever the failure, no code from the file ran
        raise CheckpointError(
            f"The checkpoint {file} cannot be read safely ({type(err).__name__}: {_gist(err)}). It is truncated, "
            "corrupted, or holds objects other than tensors and plain values; checkpoints are loaded with "
            "weights_only=True, so no code from the file runs."
        ) from None
    if not isinstance(state, dict) or state.get("format") != "torchrl-devdagger-checkpoint":
        raise CheckpointError(f"{file} is not a torchrl-devdagger checkpoint.")
    _check_extra_dirs(path, state)
    return state


def load_checkpoint(directory: str | Path) -> tuple[dict[str, Any], Path]:
    """Loads the newest good checkpoint of ``directory``: ``checkpoint/``, else ``checkpoint.prev/``.

    A checkpoint is good when ``checkpoint.pt`` reads with ``torch.load(weights_only=True)`` and the
    files beside it (the dataset dump) are complete. A save killed after its new checkpoint was
    whole but before it took the place of ``checkpoint/`` is finished first. No file is unpickled
    with code: a folder holding a pickle that names a class or function is refused.

    Returns:
        ``(state, path)``: the state and the checkpoint folder it came from.

    Raises:
        UnsafeCheckpointError: when a file of ``checkpoint/`` or ``checkpoint.prev/`` would run code
            when loaded (no fallback), naming the file.
        CheckpointError: when neither can be read, naming the files.
    """
    directory = Path(directory)
    _finish_interrupted_save(directory)
    for name in ("checkpoint", "checkpoint.prev"):
        _refuse_code(directory / name)
    errors = []
    for name in ("checkpoint", "checkpoint.prev"):
        path = directory / name
        try:
            state = _load_one(path)
        except CheckpointError as err:
            errors.append(str(err))
            continue
        if name != "checkpoint":
            warnings.warn(f"Resuming from the previous checkpoint {path}: {errors[-1]}", stacklevel=2)
        return state, path
    raise CheckpointError(f"No usable checkpoint in {directory}: " + " | ".join(errors))


def _base_env(env: EnvBase) -> EnvBase:
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _snapshot_refusal(env: EnvBase) -> str | None:
    """Why the runtime state of ``env`` cannot be snapshotted (``None``: it can)."""
    from torchrl.envs import GymWrapper

    base = _base_env(env)
    if not isinstance(base, GymWrapper):
        return f"a {type(base).__name__} is not a GymEnv"
    if base.batch_size.numel() != 1 or len(base.batch_size) != 0:
        return f"a batched {type(base).__name__} (batch_size={tuple(base.batch_size)}) is not a single env"
    gym_env = getattr(base, "_env", None)
    if gym_env is None:
        return f"the {type(base).__name__} holds no gymnasium env"
    unwrapped = _wrapper_chain(gym_env)[-1]
    if getattr(getattr(unwrapped, "np_random", None), "bit_generator", None) is None:
        return f"the gymnasium env {type(unwrapped).__name__} has no numpy generator"
    return None


def can_snapshot(env: EnvBase) -> bool:
    """Whether :func:`gym_env_state` can snapshot ``env``: a single (transformed) GymEnv over a gymnasium env.

    Any other env (a custom EnvBase, a SerialEnv or ParallelEnv fleet, a vectorized gym env) is resumed
    from a new episode instead, not bit-exactly.
    """
    return _snapshot_refusal(env) is None


def _gym_envs(env: EnvBase) -> list[Any]:
    refusal = _snapshot_refusal(env)
    if refusal is not None:
        raise TypeError(
            f"Cannot snapshot the runtime state of a {type(_base_env(env)).__name__} ({refusal}): exact resume "
            "supports a single GymEnv (optionally transformed); any other env resumes from a new episode."
        )
    return [_base_env(env)._env]


def _wrapper_chain(gym_env):
    chain = [gym_env]
    while hasattr(chain[-1], "env"):
        chain.append(chain[-1].env)
    return chain


def gym_env_state(env: EnvBase) -> dict[str, Any]:
    """The runtime state of a (transformed) GymEnv over a classic-control env, as plain values.

    The physical state, the termination counter, the time-limit counter and the env's random
    generator: with them restored, the env continues exactly where it was.
    """
    (gym_env,) = _gym_envs(env)
    chain = _wrapper_chain(gym_env)
    unwrapped = chain[-1]
    state = getattr(unwrapped, "state", None)
    rng = unwrapped.np_random.bit_generator.state
    return {
        "physical_state": None if state is None else torch.as_tensor(np.asarray(state, dtype=np.float64)),
        "steps_beyond_terminated": getattr(unwrapped, "steps_beyond_terminated", None),
        "elapsed_steps": [getattr(w, "_elapsed_steps", None) for w in chain],
        # 128-bit generator words do not fit a tensor: kept as decimal strings.
        "np_random": {
            "bit_generator": rng["bit_generator"],
            "state": {k: str(v) for k, v in rng["state"].items()},
            "has_uint32": int(rng["has_uint32"]),
            "uinteger": int(rng["uinteger"]),
        },
    }


def set_gym_env_state(env: EnvBase, snapshot: dict[str, Any]) -> None:
    """Restores what :func:`gym_env_state` returned."""
    (gym_env,) = _gym_envs(env)
    chain = _wrapper_chain(gym_env)
    unwrapped = chain[-1]
    if snapshot["physical_state"] is not None:
        unwrapped.state = snapshot["physical_state"].numpy().astype(np.float64)
    unwrapped.steps_beyond_terminated = snapshot["steps_beyond_terminated"]
    for wrapper, elapsed in zip(chain, snapshot["elapsed_steps"]):
        if elapsed is not None:
            wrapper._elapsed_steps = elapsed
    rng = snapshot["np_random"]
    unwrapped.np_random.bit_generator.state = {
        "bit_generator": rng["bit_generator"],
        "state": {k: int(v) for k, v in rng["state"].items()},
        "has_uint32": rng["has_uint32"],
        "uinteger": rng["uinteger"],
    }
