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

__all__ = ["NoviceLearner", "GPLearner", "MLPLearner", "ActionFromLoc"]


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

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor) -> dict[str, Any]:
        """Refits on the whole dataset; returns metrics (``fit_seconds``, ``fit_ok``, ...)."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        return {"module": self.module.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state["module"])


class GPLearner(NoviceLearner):
    """A :class:`~torchrl_devdagger.modules.GPPolicy` novice.

    ``refit`` sets the GP's data to the whole dataset and maximizes the marginal likelihood
    (warm start). With ``condition_online=True`` each new label is also added to the GP's data the
    moment it is taken, without touching the hyperparameters: conditioning an exact GP is cheap,
    and without it the novice stays at its prior, querying every step, until the first refit.

    The collector's policy is the GP itself: it writes ``"prior_std"`` and ``"latent_prior_std"``
    beside its outputs, so the data of each step carries the prior std that the uncertainty gate
    multiplies.

    ``mirror=True`` also gives the GP the mirror image ``(-x, -y)`` of every label: the prior
    knowledge that the expert is odd in the state (cart-pole's dynamics and the PID are: pushing
    a mirrored cart-pole is the mirrored push). It costs no expert query; the dataset and the
    label counts hold the expert's labels only, and the GP holds twice as many points.
    """

    def __init__(self, gp: nn.Module, *, condition_online: bool = True, mirror: bool = False):
        self.module = gp
        self.condition_online = bool(condition_online)
        self.mirror = bool(mirror)
        self.policy = gp

    def _augment(self, inputs: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.mirror:
            return inputs, labels
        return torch.cat([inputs, -inputs]), torch.cat([labels, -labels])

    def condition(self, inputs: torch.Tensor, labels: torch.Tensor) -> None:
        if self.condition_online and inputs.shape[0] > 0:
            self.module.extend(*self._augment(inputs, labels))

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor) -> dict[str, Any]:
        start = time.perf_counter()
        self.module.set_data(*self._augment(inputs, labels))
        result = self.module.fit()
        ok = bool(getattr(result, "success", result.get("success", True) if isinstance(result, dict) else True))
        return {"fit_seconds": time.perf_counter() - start, "fit_ok": float(ok)}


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

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor) -> dict[str, Any]:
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
