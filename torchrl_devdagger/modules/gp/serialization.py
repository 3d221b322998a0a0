"""Saving and loading a GP novice: tensors and plain Python values only, read with ``weights_only=True``.

The file is ``torch.save`` of a dict: ``format``, ``format_version``, ``config`` (the constructor's
wiring and :class:`~torchrl_devdagger.config.GPConfig` options), ``feature`` (the feature module's
registered config, see :mod:`torchrl_devdagger.modules.registry`), ``state_dict`` (the training
buffers cut to their filled rows) and ``data_rows``.
"""
from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch
from tensordict.utils import NestedKey, unravel_key
from torch import nn

from torchrl_devdagger.modules.gp.training_set import allocate_observations, short_error
from torchrl_devdagger.modules.registry import build_feature, feature_config

__all__ = ["FORMAT", "FORMAT_VERSION", "DATA_BUFFERS", "save_policy", "read_policy_file", "key_to_plain", "plain_to_key",
           "dtype_to_str", "str_to_dtype", "trim_data_buffers", "pad_data_buffers", "upgrade_state_dict"]

FORMAT = "torchrl_devdagger.GPPolicy"
#: Version 1: every release so far (the layout has not changed).
FORMAT_VERSION = 1
#: Buffers of capacity rows, filled up to ``num_data``: files and checkpoints keep only the filled rows.
DATA_BUFFERS = ("train_inputs", "train_targets")
#: Constructor arguments of older files that no longer exist (dropped on load).
_REMOVED_OPTIONS = ("num_threads",)


def dtype_to_str(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def str_to_dtype(name: str) -> torch.dtype:
    dtype = getattr(torch, str(name).replace("torch.", ""), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"Unknown dtype {name!r} in a GPPolicy file/config.")
    return dtype


def key_to_plain(key: NestedKey):
    key = unravel_key(key)
    return key if isinstance(key, str) else list(key)


def plain_to_key(key) -> NestedKey:
    return key if isinstance(key, str) else tuple(key)


def trim_data_buffers(state: dict[str, torch.Tensor], rows: int, prefix: str = "") -> dict[str, torch.Tensor]:
    """``state`` with the data buffers cut to their first ``rows`` rows (cloned)."""
    names = {prefix + k for k in DATA_BUFFERS}
    return {k: (v[:rows].clone() if k in names else v) for k, v in state.items()}


def pad_data_buffers(state: dict[str, torch.Tensor], rows: int, capacity: int, prefix: str = "") -> dict[str, torch.Tensor]:
    """``state`` with the data buffers padded with zeros back to ``capacity`` rows."""
    state = dict(state)
    for key in (prefix + k for k in DATA_BUFFERS):
        filled = state[key]
        full = torch.zeros((capacity, *filled.shape[1:]), dtype=filled.dtype, device=filled.device)
        full[:rows] = filled[:rows]
        state[key] = full
    return state


def save_policy(policy, path: str | Path) -> None:
    """Writes ``policy`` to ``path`` atomically (a temporary file, then a rename)."""
    feature = policy.feature
    if feature is None:
        feature_cfg = None
    else:
        feature_cfg = feature_config(feature) or {"type": "module", "class": f"{type(feature).__module__}.{type(feature).__qualname__}"}
    state = {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()}
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": policy.config(),
        "feature": feature_cfg,
        "state_dict": trim_data_buffers(state, policy.n_data),
        "data_rows": policy.n_data,
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")  # a kill leaves the old file or the new one, never half of one
    torch.save(payload, str(tmp))
    os.replace(tmp, path)


def read_policy_file(path: str | Path, feature: nn.Module | None = None) -> tuple[dict[str, Any], nn.Module | None, dict[str, Any]]:
    """Reads a file written by :func:`save_policy`: ``(constructor kwargs, feature module, payload)``.

    ``GPPolicy(feature=feature, **kwargs)`` rebuilds the policy; ``payload["state_dict"]`` holds its state
    with the data buffers cut to ``payload["data_rows"]`` rows (see :func:`pad_data_buffers`).

    Raises:
        ValueError: if the file is not a GPPolicy file, is newer than this library, contains pickled
            objects, or needs ``feature=``.
    """
    try:
        payload = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise ValueError(
            f"GPPolicy.load({str(path)!r}): refusing to load: the file contains objects other than tensors and "
            "plain Python values (torch.load(weights_only=True) rejected it). Files written by GPPolicy.save() "
            f"never do; this one was written by something else or was tampered with. ({short_error(err)})"
        ) from err
    except FileNotFoundError:
        raise
    except (RuntimeError, OSError, EOFError, ValueError) as err:
        raise ValueError(
            f"GPPolicy.load({str(path)!r}): the file is truncated or corrupted ({type(err).__name__}: "
            f"{short_error(err)}); write it again with GPPolicy.save()."
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"GPPolicy.load({str(path)!r}): not a GPPolicy file (written by GPPolicy.save()).")
    version = payload.get("format_version", 0)
    if version > FORMAT_VERSION:
        raise ValueError(
            f"GPPolicy.load({str(path)!r}): the file was written in format version {version}, newer than this "
            f"library's ({FORMAT_VERSION}); upgrade torchrl-devdagger."
        )
    cfg = {k: v for k, v in dict(payload["config"]).items() if k not in _REMOVED_OPTIONS}
    feature_cfg = payload.get("feature")
    if feature is None and feature_cfg is not None:
        if feature_cfg.get("type") == "module":
            raise ValueError(
                f"GPPolicy.load({str(path)!r}): the policy was saved with a feature module of class "
                f"{feature_cfg.get('class')!r}; construct one and pass it: GPPolicy.load(path, feature=MyFeature(...)). "
                "Its weights are restored from the file."
            )
        feature = build_feature(feature_cfg)
    if feature is not None and feature_cfg is None:
        raise ValueError(f"GPPolicy.load({str(path)!r}): the policy was saved without a feature module, but feature= was given.")
    cfg["in_keys"] = [plain_to_key(k) for k in cfg["in_keys"]]
    for k in ("loc_key", "scale_key", "latent_scale_key", "action_key", "prior_std_key", "latent_prior_std_key",
              "heldout_std_key", "latent_heldout_std_key"):
        if cfg.get(k) is not None:
            cfg[k] = plain_to_key(cfg[k])
    cfg["obs_dtype"] = str_to_dtype(cfg["obs_dtype"]) if cfg.get("obs_dtype") else None
    if feature is None:  # the observations are the GP inputs: their shape follows from input_dim
        cfg["obs_shape"] = None
    return cfg, feature, payload


def upgrade_state_dict(policy, state_dict: dict, prefix: str, error_msgs: list[str]) -> None:
    """Prepares ``state_dict`` (in place) for ``policy.load_state_dict``: observation buffers allocated from
    the incoming shape, and the buffers older files lack (``data_version``, the inducing inputs) filled in."""
    key = prefix + "train_inputs"
    incoming = state_dict.get(key)
    if isinstance(incoming, torch.Tensor) and tuple(incoming.shape) != tuple(policy.train_inputs.shape):
        if incoming.shape[:1] == policy.train_inputs.shape[:1]:
            if policy.obs_shape is None and incoming.ndim >= 2 and incoming.shape[1:] != (0,):
                allocate_observations(policy, tuple(incoming.shape[1:]), incoming.dtype)
            elif incoming.ndim == 2 and incoming.shape[1] == 0:  # the source had no data yet: keep ours
                state_dict[key] = torch.zeros_like(policy.train_inputs)
        else:
            error_msgs.append(
                f"GPPolicy: {key} has shape {tuple(incoming.shape)} in the state_dict but {tuple(policy.train_inputs.shape)} "
                f"in this module: construct the module with the same capacity (state_dict capacity "
                f"{incoming.shape[0]}, this module {policy.capacity}) and observation shape."
            )
    if prefix + "data_version" not in state_dict:  # written before data_version existed
        state_dict[prefix + "data_version"] = policy.data_version.clone()
    if policy.options.max_exact_points is not None:
        for name in ("inducing_inputs", "num_inducing"):
            if prefix + name not in state_dict:  # written without max_exact_points: nothing chosen yet
                state_dict[prefix + name] = torch.zeros_like(getattr(policy, name))
