"""Atomic, code-free checkpoints, and the runtime state of a gymnasium env that makes resume exact."""
from __future__ import annotations

import os
import pickle
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase, TransformedEnv

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "gym_env_state",
    "set_gym_env_state",
]

_FILE = "checkpoint.pt"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupted or not a checkpoint of this project."""


def _fsync_dir(path: Path) -> None:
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


def save_checkpoint(directory: str | Path, state: dict[str, Any], *, extra_dirs: dict[str, Any] | None = None) -> Path:
    """Writes ``state`` atomically to ``directory/checkpoint/`` and keeps the previous one.

    The new checkpoint is written to ``checkpoint.tmp/`` (``torch.save`` of tensors and plain
    Python values, fsynced), then ``checkpoint/`` becomes ``checkpoint.prev/`` and the new one
    takes its place with ``os.replace``: a kill at any point leaves a complete ``checkpoint/`` or
    ``checkpoint.prev/``. ``extra_dirs`` maps sub-folder names to callables writing into a path
    (e.g. a replay buffer's ``dumps``).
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
    _fsync_dir(tmp)
    if current.exists():
        if previous.exists():
            shutil.rmtree(previous)
        os.replace(current, previous)
    os.replace(tmp, current)
    _fsync_dir(directory)
    return current


def _load_one(path: Path) -> dict[str, Any]:
    file = path / _FILE
    if not file.exists():
        raise CheckpointError(f"No checkpoint file at {file}.")
    try:
        state = torch.load(file, weights_only=True, map_location="cpu")
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, AttributeError, TypeError) as err:
        raise CheckpointError(
            f"The checkpoint {file} cannot be read safely ({type(err).__name__}: {str(err)[:300]}). It is truncated, "
            "corrupted, or holds objects other than tensors and plain values; checkpoints are loaded with "
            "weights_only=True, so no code from the file runs."
        ) from None
    if not isinstance(state, dict) or state.get("format") != "torchrl-devdagger-checkpoint":
        raise CheckpointError(f"{file} is not a torchrl-devdagger checkpoint.")
    return state


def load_checkpoint(directory: str | Path) -> tuple[dict[str, Any], Path]:
    """Loads the newest good checkpoint of ``directory``: ``checkpoint/``, else ``checkpoint.prev/``.

    Returns:
        ``(state, path)``: the state and the checkpoint folder it came from.

    Raises:
        CheckpointError: when neither can be read, naming the files.
    """
    directory = Path(directory)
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


def _gym_envs(env: EnvBase) -> list[Any]:
    while isinstance(env, TransformedEnv):
        env = env.base_env
    gym_env = getattr(env, "_env", None)
    if gym_env is None:
        raise TypeError(
            f"Cannot snapshot the runtime state of a {type(env).__name__}: exact resume supports a single "
            "GymEnv (optionally transformed). Use collector.num_workers=1 for resumable runs."
        )
    return [gym_env]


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
