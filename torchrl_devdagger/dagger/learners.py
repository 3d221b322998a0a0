"""Novice learners: what the DAgger trainer refits after each batch. The base class and the GP learner; the MLP
and MLP-ensemble learners are in :mod:`torchrl_devdagger.dagger.nn_learners`."""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.config.novice import TRAIN_FEATURE_SCHEDULES
from torchrl_devdagger.config.recipe import required_gp_capacity
from torchrl_devdagger.modules.gp.deep_kernel import fit_deep_kernel
from torchrl_devdagger.modules.gp.serialization import pad_data_buffers, trim_data_buffers

__all__ = [
    "NoviceLearner",
    "GPLearner",
    "negate",
    "flip_width",
    "TRAIN_FEATURE_SCHEDULES",
]


class NoviceLearner:
    """What the trainer needs of a novice.

    Attributes:
        policy (TensorDictModuleBase): the module the collector runs; writes ``"loc"`` and ``"action"``.
        module (nn.Module): the novice itself (saved as ``novice.pt``).
    """

    policy: TensorDictModuleBase
    module: nn.Module

    def condition(self, inputs: torch.Tensor, labels: torch.Tensor) -> None:
        """Adds labels between refits, if the novice can use them at once (a GP can; an MLP can't)."""

    def observe(self, data: TensorDictBase) -> None:
        """Sees every step of a collected batch, labelled or not (the state-estimate novice keeps its frames); nothing by default."""

    def refit_wanted(self) -> bool:
        """Whether the next refit point should refit even without new labels (new unlabelled data to train on); False by default."""
        return False

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows: TensorDictBase | None = None) -> dict[str, Any]:
        """Refits on the whole dataset; returns metrics (``fit_seconds``, ``fit_ok``, ...).

        ``rows`` are the dataset's rows (all stored entries), for learners that use more than the
        inputs (e.g. a ground-truth state for an auxiliary loss).
        """
        raise NotImplementedError

    def hyperparameters(self) -> dict[str, list[float]]:
        """The novice's hyperparameters now, as plain lists (for the refit log and ``results.json``); none by default."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"module": self.module.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state["module"])


def negate(x: torch.Tensor) -> torch.Tensor:
    """The mirror image of a cart-pole state (or of its features): ``-x``."""
    return -x


def flip_width(x: torch.Tensor) -> torch.Tensor:
    """The mirror image of rendered cart-pole frames ``[..., C, H, W]``: flipped left to right.

    gymnasium draws the cart at ``300 + 125 x`` px with a symmetric pole, so the flipped frame of a
    state is the frame of the negated state (to a fraction of a pixel after the resize).
    """
    return x.flip(-1)




def _check_mirror(owner: str, mirror: bool, action_mapping: str | None) -> None:
    if mirror and action_mapping == "argmax":
        raise ValueError(
            f"{owner}(mirror=True) with action_mapping='argmax' is not allowed: the mirror image of a label is "
            "its negative (an odd expert), and the negative of a one-hot label is no label. Set mirror=False "
            "(novice.mirror=false)."
        )


class GPLearner(NoviceLearner):
    """A :class:`~torchrl_devdagger.modules.GPPolicy` novice.

    ``refit`` sets the GP's data to the whole dataset and maximizes the marginal likelihood
    (warm start). With ``condition_online=True`` each new label is also added to the GP's data the
    moment it is taken, without touching the hyperparameters: conditioning an exact GP is cheap,
    and without it the novice stays at its prior, querying every step, until the first refit.

    The collector's policy is the GP itself: it writes ``"prior_std"`` and ``"latent_prior_std"``
    beside its outputs, so the data of each step carries the prior std that the uncertainty gate
    multiplies.

    ``mirror=True`` also gives the GP the mirror image ``(mirror_inputs(x), -y)`` of every label:
    the prior knowledge that the expert is odd in the state (cart-pole's dynamics and the PID are:
    pushing a mirrored cart-pole is the mirrored push). For states the mirror is ``-x``
    (:func:`negate`); for rendered frames it is a left-right flip (:func:`flip_width`). It costs
    no expert query; the dataset and the label counts hold the expert's labels only, and the GP
    holds twice as many points. It is refused for a GP with ``action_mapping="argmax"`` (the
    negative of a one-hot label is no label).

    Labels are what the GP regresses: ``[n, action_dim]`` commands, or one-hot floats ``[n, K]``
    for ``action_mapping="argmax"`` (e.g. from ``ExpertQueryTransform(..., label_shape=(K,))``).

    A visual novice (a GP whose ``feature`` is a CNN encoder) also trains its encoder: the
    deep-kernel fit ``fit_deep_kernel(gp, **feature_fit_options)``. It is the expensive
    part of a refit, so ``train_feature`` says when it runs: ``"always"``, ``"never"`` (default: a fixed
    encoder), or ``"growth"`` (the visual recipes'): at the first refit and whenever the dataset has grown by
    the factor ``feature_growth`` since the last encoder fit; the refits in between fit the GP
    hyperparameters on the cached latents only.

    Args:
        gp (GPPolicy): the novice.
        condition_online (bool): condition on each label between refits.
        mirror (bool): add the mirror image of each label.
        mirror_inputs (callable, optional): the mirror of the inputs (default :func:`negate`).
        train_feature (str): ``"never"``, ``"always"`` or ``"growth"`` (only with a trainable feature).
        feature_growth (float): dataset growth factor between encoder fits (``"growth"``), > 1.
        feature_fit_options (dict, optional): keyword options of the deep-kernel fit.
        aux_key (NestedKey, optional): dataset entry of the ground-truth state whose (scaled)
            value the encoder's auxiliary head regresses (privileged information, training only).
        aux_transform (callable, optional): maps ``rows[aux_key]`` to the auxiliary targets.
        pairs_key (NestedKey, optional): dataset entry of the observation that followed each input
            (``("next", "pixels")``): the consecutive pairs of the self-supervised loss.
        feature_fit (callable): the deep-kernel fit, ``feature_fit(gp, **options)``. Defaults to
            :func:`~torchrl_devdagger.modules.fit_deep_kernel`.
    """

    def __init__(
        self,
        gp: nn.Module,
        *,
        condition_online: bool = True,
        mirror: bool = False,
        mirror_inputs=None,
        train_feature: str = "never",
        feature_growth: float = 1.5,
        feature_fit_options: dict[str, Any] | None = None,
        aux_key: NestedKey | None = None,
        aux_transform=None,
        pairs_key: NestedKey | None = None,
        feature_fit: Callable[..., Any] = fit_deep_kernel,
    ):
        self.module = gp
        self.condition_online = bool(condition_online)
        self.mirror = bool(mirror)
        _check_mirror("GPLearner", self.mirror, getattr(gp, "action_mapping", None))
        self.mirror_inputs = mirror_inputs or negate
        self.train_feature = check_choice("GPLearner(train_feature)", train_feature, TRAIN_FEATURE_SCHEDULES)
        self.feature_growth = float(feature_growth)
        if not self.feature_growth > 1.0:
            raise ValueError(f"GPLearner(feature_growth)={feature_growth!r} (encoder.feature_growth): must be > 1 (the dataset growth between encoder fits).")
        self.feature_fit_options = dict(feature_fit_options or {})
        self.aux_key = aux_key
        self.aux_transform = aux_transform
        self.pairs_key = pairs_key
        self.feature_fit = feature_fit
        self.policy = gp
        self._feature_fit_size = 0  # dataset rows at the last encoder fit

    def _augment(self, inputs: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.mirror:
            return inputs, labels
        return torch.cat([inputs, self.mirror_inputs(inputs)]), torch.cat([labels, -labels])

    def condition(self, inputs: torch.Tensor, labels: torch.Tensor) -> None:
        if self.condition_online and inputs.shape[0] > 0:
            x, y = self._augment(inputs, labels)
            capacity, n = getattr(self.module, "capacity", None), getattr(self.module, "n_data", None)
            if capacity is not None and n is not None and n + x.shape[0] > capacity:
                raise ValueError(
                    f"GPLearner.condition: the GP holds {n} of novice.capacity={capacity} points and {x.shape[0]} more "
                    f"arrived{' (with their mirror images)' if self.mirror else ''} before the next refit. Its capacity "
                    "must cover the dataset's rows (dataset.max_size) plus the labels of one refit period "
                    f"(collector.refit_every){', twice that with novice.mirror=true' if self.mirror else ''}: raise "
                    "novice.capacity, or lower dataset.max_size (with dataset.when_full='drop_oldest' or "
                    "'drop_lowest_std') or collector.refit_every; GPLearner.check_capacity() checks this before a run."
                )
            self.module.extend(x, y)

    def required_capacity(self, max_rows: int, labels_between_refits: int, total_labels: int | None = None) -> int:
        """The most points the GP holds in a run whose dataset keeps at most ``max_rows`` rows (see
        :func:`~torchrl_devdagger.config.required_gp_capacity`)."""
        return required_gp_capacity(max_rows, labels_between_refits, total_labels,
                                    condition_online=self.condition_online, mirror=self.mirror)

    def check_capacity(self, max_rows: int, labels_between_refits: int, total_labels: int | None = None) -> int:
        """Raises a ``ValueError`` before a run whose GP would overflow its fixed-capacity buffers.

        See :meth:`required_capacity`; returns it. A GP never reallocates its buffers: without this
        check, a run with too small a ``novice.capacity`` stops at the first label that does not fit.

        Raises:
            ValueError: naming ``novice.capacity``, the capacity needed and how to get there.
        """
        need = self.required_capacity(max_rows, labels_between_refits, total_labels)
        capacity = getattr(self.module, "capacity", None)
        if capacity is not None and need > capacity:
            raise ValueError(
                f"novice.capacity={capacity} is too small: with dataset.max_size={max_rows} and up to "
                f"{labels_between_refits} labels between refits (collector.refit_every)"
                f"{', mirrored (novice.mirror=true)' if self.mirror else ''}, the GP holds up to {need} points. "
                f"Set novice.capacity >= {need}, or lower dataset.max_size (with dataset.when_full='drop_oldest' "
                "or 'drop_lowest_std') or collector.refit_every."
            )
        return need

    def _feature_fit_due(self, n: int) -> bool:
        if self.train_feature == "never" or getattr(self.module, "feature", None) is None:
            return False
        if self.train_feature == "always" or self._feature_fit_size == 0:
            return True
        return n >= self.feature_growth * self._feature_fit_size

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows=None) -> dict[str, Any]:
        start = time.perf_counter()
        self.module.set_data(*self._augment(inputs, labels))
        n = inputs.shape[0]
        info: dict[str, Any] = {}
        if self._feature_fit_due(n):
            options = dict(self.feature_fit_options)
            if self.aux_key is not None:
                if rows is None:
                    raise ValueError("GPLearner: an auxiliary state loss needs the dataset rows (refit(..., rows=...)).")
                targets = rows.get(self.aux_key).to(torch.float64)
                if self.aux_transform is not None:
                    targets = self.aux_transform(targets)
                options["aux_targets"] = torch.cat([targets, -targets]) if self.mirror else targets
            if self.pairs_key is not None:
                if rows is None:
                    raise ValueError("GPLearner: a self-supervised loss needs the dataset rows (refit(..., rows=...)).")
                pairs = torch.stack([inputs, rows.get(self.pairs_key)], 1)  # consecutive frame stacks
                options["unlabelled_pairs"] = torch.cat([pairs, self.mirror_inputs(pairs)]) if self.mirror else pairs
            result = self.feature_fit(self.module, **options)
            self._feature_fit_size = n
            info["feature_fit"] = 1.0
        else:
            result = self.module.fit()
        ok = bool(getattr(result, "success", result.get("success", True) if isinstance(result, dict) else True))
        info.update({"fit_seconds": time.perf_counter() - start, "fit_ok": float(ok)})
        return info

    def hyperparameters(self) -> dict[str, list[float]]:
        """The GP's ``outputscale``, ``noise`` and ``prior_std`` (one per output) and ``lengthscale`` (flattened),
        in the label's units: the figures the uncertainty gate's threshold ``alpha * prior_std`` comes from."""
        gp = self.module
        return {"outputscale": gp.outputscale.tolist(), "noise": gp.noise.tolist(),
                "lengthscale": gp.lengthscale.reshape(-1).tolist(), "prior_std": gp.prior_std.tolist()}

    def state_dict(self) -> dict[str, Any]:
        # the GP's training buffers have a fixed capacity (for weight sync): keep only their filled rows
        state = {"module": self.module.state_dict(), "feature_fit_size": self._feature_fit_size}
        n = getattr(self.module, "n_data", None)
        if n is not None:  # a GPPolicy
            state["module"] = trim_data_buffers(state["module"], int(n))
            state["data_rows"] = int(n)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        module = dict(state["module"])
        if "data_rows" in state:
            module = pad_data_buffers(module, int(state["data_rows"]), self.module.capacity)
        self.module.load_state_dict(module)
        self._feature_fit_size = int(state.get("feature_fit_size", 0))
