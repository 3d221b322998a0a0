"""Novice learners: what the DAgger trainer refits after each batch, GP or MLP."""
from __future__ import annotations

import time
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP
from torchrl.objectives import BCLoss

from torchrl_devdagger._validation import check_choice, check_int, check_positive

__all__ = ["NoviceLearner", "GPLearner", "MLPLearner", "ActionFromLoc", "negate", "flip_width", "TRAIN_FEATURE_SCHEDULES"]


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

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows: TensorDictBase | None = None) -> dict[str, Any]:
        """Refits on the whole dataset; returns metrics (``fit_seconds``, ``fit_ok``, ...).

        ``rows`` are the dataset's rows (all stored entries), for learners that use more than the
        inputs (e.g. a ground-truth state for an auxiliary loss).
        """
        raise NotImplementedError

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


TRAIN_FEATURE_SCHEDULES = ("never", "always", "growth")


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
    holds twice as many points.

    A visual novice (a GP whose ``feature`` is a CNN encoder) also trains its encoder: the
    deep-kernel fit ``gp.fit(train_feature=True, **feature_fit_options)``. It is the expensive
    part of a refit, so ``train_feature`` says when it runs: ``"always"``, ``"never"`` (a fixed
    encoder), or ``"growth"`` (default): at the first refit and whenever the dataset has grown by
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
    ):
        self.module = gp
        self.condition_online = bool(condition_online)
        self.mirror = bool(mirror)
        self.mirror_inputs = mirror_inputs or negate
        self.train_feature = check_choice("GPLearner(train_feature)", train_feature, TRAIN_FEATURE_SCHEDULES)
        self.feature_growth = float(feature_growth)
        if not self.feature_growth > 1.0:
            raise ValueError(f"GPLearner(feature_growth)={feature_growth!r} (encoder.feature_growth): must be > 1 (the dataset growth between encoder fits).")
        self.feature_fit_options = dict(feature_fit_options or {})
        self.aux_key = aux_key
        self.aux_transform = aux_transform
        self.pairs_key = pairs_key
        self.policy = gp
        self._feature_fit_size = 0  # dataset rows at the last encoder fit

    def _augment(self, inputs: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.mirror:
            return inputs, labels
        return torch.cat([inputs, self.mirror_inputs(inputs)]), torch.cat([labels, -labels])

    def condition(self, inputs: torch.Tensor, labels: torch.Tensor) -> None:
        if self.condition_online and inputs.shape[0] > 0:
            self.module.extend(*self._augment(inputs, labels))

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
            result = self.module.fit(train_feature=True, **options)
            self._feature_fit_size = n
            info["feature_fit"] = 1.0
        else:
            result = self.module.fit()
        ok = bool(getattr(result, "success", result.get("success", True) if isinstance(result, dict) else True))
        info.update({"fit_seconds": time.perf_counter() - start, "fit_ok": float(ok)})
        return info

    def state_dict(self) -> dict[str, Any]:
        return {"module": self.module.state_dict(), "feature_fit_size": self._feature_fit_size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state["module"])
        self._feature_fit_size = int(state.get("feature_fit_size", 0))


class ActionFromLoc(TensorDictModuleBase):
    """Maps a continuous command ``"loc"`` to the env action: ``1`` where > 0 (discrete) or ``loc`` itself."""

    def __init__(self, action_mapping: str = "discrete", loc_key: NestedKey = "loc", action_key: NestedKey = "action"):
        super().__init__()
        self.action_mapping = check_choice("action_mapping", action_mapping, ("discrete", "identity"))
        self.loc_key, self.action_key = loc_key, action_key
        self.in_keys, self.out_keys = [loc_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc = tensordict.get(self.loc_key)
        action = (loc > 0).long().squeeze(-1) if self.action_mapping == "discrete" else loc
        tensordict.set(self.action_key, action)
        return tensordict


class _Rescale(nn.Module):
    """``y = x * std + mean`` with ``mean``/``std`` of the labels, fixed at each refit."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, labels: torch.Tensor) -> None:
        self.mean.copy_(labels.mean(0))
        std = labels.std(0) if labels.shape[0] > 1 else torch.ones_like(self.std)
        self.std.copy_(torch.where(std > 0, std, torch.ones_like(std)))

    def standardize(self, labels: torch.Tensor) -> torch.Tensor:
        return (labels - self.mean) / self.std

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


class MLPLearner(NoviceLearner):
    """A plain MLP novice trained by TorchRL's :class:`~torchrl.objectives.BCLoss` (MSE on the command).

    What most users would try first; reported beside the GP. Each refit trains ``epochs`` full-batch
    Adam steps from the current weights on the whole dataset.

    Args:
        input_dim (int): input size of the MLP (the feature step's output size if there is one).
        action_dim (int): command size.
        feature (nn.Module, optional): fixed feature step before the MLP (e.g. ``FeatureScaling``).
        num_cells (sequence of int): hidden sizes.
        epochs (int), lr (float): optimisation of each refit.
        action_mapping (str): ``"discrete"`` or ``"identity"``.
        in_key (NestedKey): observation entry.
    """

    def __init__(
        self,
        input_dim: int,
        action_dim: int = 1,
        *,
        feature: nn.Module | None = None,
        num_cells=(64, 64),
        epochs: int = 300,
        lr: float = 3e-3,
        action_mapping: str = "discrete",
        in_key: NestedKey = "observation",
    ):
        self.epochs = check_int("novice.epochs", epochs, minimum=1)
        self.lr = check_positive("novice.lr", lr)
        net = MLP(in_features=input_dim, out_features=action_dim, num_cells=list(num_cells), activation_class=nn.Tanh)
        self.network = nn.Sequential(feature, net) if feature is not None else net
        self.rescale = _Rescale(action_dim)
        self.module = nn.Sequential(self.network, self.rescale)
        self.in_key = in_key
        # BCLoss trains the network on standardized labels (expert commands can be ~1e-3); the
        # policy rescales its output to command units.
        actor = TensorDictModule(self.network, in_keys=[in_key], out_keys=["loc"])
        self.policy = TensorDictSequential(
            TensorDictModule(self.module, in_keys=[in_key], out_keys=["loc"]), ActionFromLoc(action_mapping)
        )
        self.loss = BCLoss(actor, loss_function="mse")
        self.loss.set_keys(action="loc")
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=self.lr)

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows=None) -> dict[str, Any]:
        start = time.perf_counter()
        labels = labels.to(torch.float32)
        self.rescale.fit(labels)
        batch = TensorDict({self.in_key: inputs, "loc": self.rescale.standardize(labels)}, batch_size=[inputs.shape[0]])
        for _ in range(self.epochs):
            loss = self.loss(batch)["loss_bc"]
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
        return {"fit_seconds": time.perf_counter() - start, "fit_ok": 1.0, "fit_loss": float(loss)}

    def state_dict(self) -> dict[str, Any]:
        return {"module": self.module.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state["module"])
        self.optimizer.load_state_dict(state["optimizer"])
