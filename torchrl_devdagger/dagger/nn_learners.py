"""The neural-network novice learners: a plain MLP trained by TorchRL's ``BCLoss``, and an MLP ensemble whose spread
is its uncertainty (EnsembleDAgger); :class:`ActionFromLoc` maps their mean to the env action."""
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
from torchrl_devdagger.config.gp import ACTION_MAPPINGS, check_action_mapping
from torchrl_devdagger.dagger.learners import NoviceLearner, _check_mirror, negate
from torchrl_devdagger.modules.ensemble import MLPEnsemble

__all__ = ["ActionFromLoc", "EnsembleLearner", "MLPLearner"]


class ActionFromLoc(TensorDictModuleBase):
    """Maps the novice's mean ``"loc"`` ``[*batch, action_dim]`` to the env action.

    ``action_mapping`` (as :class:`~torchrl_devdagger.config.GPConfig`'s):

    - ``"discrete"``: ``loc > 0``, int64 ``[*batch]`` (one output, two actions);
    - ``"argmax"``: ``loc.argmax(-1)``, int64 ``[*batch]`` (K >= 2 outputs, K actions);
    - ``"identity"``: ``loc`` itself, float ``[*batch, action_dim]`` (a continuous action).

    Args:
        action_mapping (str): one of the above. Defaults to ``"discrete"``.
        loc_key, action_key (NestedKey): the entries read and written.
        action_dim (int, optional): the number of outputs, to check the mapping against (see
            :func:`~torchrl_devdagger.config.gp.check_action_mapping`); ``None``: not checked.
    """

    def __init__(self, action_mapping: str = "discrete", loc_key: NestedKey = "loc", action_key: NestedKey = "action",
                 action_dim: int | None = None):
        super().__init__()
        if action_dim is None:
            self.action_mapping = check_choice("action_mapping", action_mapping, ACTION_MAPPINGS)
        else:
            self.action_mapping = check_action_mapping("ActionFromLoc", action_mapping, action_dim)
        self.loc_key, self.action_key = loc_key, action_key
        self.in_keys, self.out_keys = [loc_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc = tensordict.get(self.loc_key)
        mapping = self.action_mapping
        if mapping == "discrete":
            action = (loc > 0).long().squeeze(-1)
        elif mapping == "argmax":
            action = loc.argmax(-1)
        else:
            action = loc
        tensordict.set(self.action_key, action)
        return tensordict


def _label_matrix(owner: str, labels: torch.Tensor, n: int, action_dim: int) -> torch.Tensor:
    """``labels`` as float32 ``[n, action_dim]`` (``[n]`` accepted for one output)."""
    if labels.numel() != n * action_dim or (labels.ndim >= 1 and labels.shape[0] != n):
        raise ValueError(
            f"{owner}.refit: got labels of shape {tuple(labels.shape)} for {n} inputs, expected [{n}, {action_dim}] "
            f"(action_dim={action_dim}; one-hot [n, K] labels for action_mapping='argmax': check the "
            "ExpertQueryTransform's label_shape)."
        )
    return labels.to(torch.float32).reshape(n, action_dim)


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

    With ``action_mapping="argmax"`` the MLP has K outputs regressing the expert's one-hot label
    (labels float ``[n, K]``) and acts with their argmax; with ``"identity"`` and ``action_dim=m``
    it acts with its ``m``-d output (labels ``[n, m]``).

    Args:
        input_dim (int): input size of the MLP (the feature step's output size if there is one).
        action_dim (int): command size (1 for ``"discrete"``, K >= 2 for ``"argmax"``).
        feature (nn.Module, optional): fixed feature step before the MLP (e.g. ``FeatureScaling``).
        num_cells (sequence of int): hidden sizes.
        epochs (int), lr (float): optimisation of each refit.
        action_mapping (str): ``"discrete"``, ``"argmax"`` or ``"identity"`` (see :class:`ActionFromLoc`).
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
        self.action_dim = check_int("MLPLearner(action_dim)", action_dim, minimum=1)
        self.action_mapping = check_action_mapping("MLPLearner", action_mapping, action_dim)
        net = MLP(in_features=input_dim, out_features=action_dim, num_cells=list(num_cells), activation_class=nn.Tanh)
        self.network = nn.Sequential(feature, net) if feature is not None else net
        self.rescale = _Rescale(action_dim)
        self.module = nn.Sequential(self.network, self.rescale)
        self.in_key = in_key
        # BCLoss trains the network on standardized labels (expert commands can be ~1e-3); the
        # policy rescales its output to command units.
        actor = TensorDictModule(self.network, in_keys=[in_key], out_keys=["loc"])
        self.policy = TensorDictSequential(
            TensorDictModule(self.module, in_keys=[in_key], out_keys=["loc"]), ActionFromLoc(self.action_mapping)
        )
        self.loss = BCLoss(actor, loss_function="mse")
        self.loss.set_keys(action="loc")
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=self.lr)

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows=None) -> dict[str, Any]:
        start = time.perf_counter()
        labels = _label_matrix("MLPLearner", labels, inputs.shape[0], self.action_dim)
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


class _EnsemblePredictor(nn.Module):
    """An :class:`MLPEnsemble` on standardized labels -> ``(mean, std, std)`` in command units."""

    def __init__(self, ensemble: MLPEnsemble, rescale: _Rescale):
        super().__init__()
        self.ensemble = ensemble
        self.rescale = rescale

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, std = self.ensemble.mean_and_std(x)
        std = std * self.rescale.std
        return torch.addcmul(self.rescale.mean, mean, self.rescale.std), std, std.clone()


class EnsembleLearner(NoviceLearner):
    """An EnsembleDAgger-style novice: ``members`` small MLPs; it acts with their mean, its std is their spread.

    The novice is an :class:`~torchrl_devdagger.modules.MLPEnsemble`. Each refit trains every
    member, from its current weights, on its own bootstrap resample of the whole dataset (drawn
    from the learner's seeded generator, checkpointed with it), ``epochs`` full-batch Adam steps
    on the MSE to the standardized labels (the labels' mean and std fixed at each refit, as
    :class:`MLPLearner` does). The members' losses are summed, so each member follows the Adam
    steps it would follow alone. Between refits the novice does not change (:meth:`condition`
    does nothing).

    The collector's policy reads ``in_key`` and writes ``"loc"`` (the members' mean command, in
    command units), ``"scale"`` and ``"latent_scale"`` (both the sample std across members, in
    command units) and ``"action"``. It writes no prior std, so it pairs with gates that need
    none (:class:`~torchrl_devdagger.dagger.QuantileGate`), not with
    :class:`~torchrl_devdagger.dagger.UncertaintyGate`.

    ``mirror=True`` also trains each member on the mirror image ``(mirror_inputs(x), -u)`` of each
    row of its resample, as :class:`GPLearner`'s option does (the expert is odd in the state): no
    expert query, and the dataset holds the expert's labels only (refused with ``"argmax"``).

    Several outputs: with ``action_mapping="argmax"`` the members have K outputs regressing the
    expert's one-hot label (labels float ``[n, K]``) and the novice acts with the argmax of their
    mean; with ``"identity"`` and ``action_dim=m`` it acts with the ``m``-d mean. ``"scale"`` is
    then the members' spread per output, ``[*batch, K or m]``; a gate reduces it over the outputs
    (:class:`~torchrl_devdagger.dagger.QuantileGate`: its largest value).

    Args:
        input_dim (int): input size of the members (the feature step's output size if there is one).
        action_dim (int): command size (1 for ``"discrete"``, K >= 2 for ``"argmax"``).
        feature (nn.Module, optional): fixed feature step before the members (e.g. ``FeatureScaling``).
        members (int): number of MLPs, >= 2.
        num_cells (sequence of int): hidden sizes of each member.
        epochs (int), lr (float): optimisation of each refit.
        mirror (bool): also train on the mirror image of each label.
        mirror_inputs (callable, optional): the mirror of the inputs (default :func:`negate`).
        seed (int): seed of the generator of the initial weights and the bootstrap resamples.
        action_mapping (str): ``"discrete"``, ``"argmax"`` or ``"identity"`` (see :class:`ActionFromLoc`).
        in_key (NestedKey): observation entry.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.modules import FeatureScaling
        >>> learner = EnsembleLearner(2, 1, feature=FeatureScaling([2, 3], [100.0, 10.0]), epochs=50, mirror=True)
        >>> x = torch.randn(40, 4) * 0.05
        >>> info = learner.refit(x, 10 * x[:, 2:3])
        >>> out = learner.policy(TensorDict(observation=torch.zeros(4), batch_size=[]))
        >>> sorted(k for k in out.keys() if k != "observation")
        ['action', 'latent_scale', 'loc', 'scale']
    """

    def __init__(
        self,
        input_dim: int,
        action_dim: int = 1,
        *,
        feature: nn.Module | None = None,
        members: int = 5,
        num_cells=(32, 32),
        epochs: int = 200,
        lr: float = 3e-3,
        mirror: bool = False,
        mirror_inputs=None,
        seed: int = 0,
        action_mapping: str = "discrete",
        in_key: NestedKey = "observation",
    ):
        self.epochs = check_int("novice.epochs", epochs, minimum=1)
        self.lr = check_positive("novice.lr", lr)
        self.seed = check_int("seed", seed, minimum=0)
        self.mirror = bool(mirror)
        self.action_dim = check_int("EnsembleLearner(action_dim)", action_dim, minimum=1)
        self.action_mapping = check_action_mapping("EnsembleLearner", action_mapping, action_dim)
        _check_mirror("EnsembleLearner", self.mirror, self.action_mapping)
        self.mirror_inputs = mirror_inputs or negate
        self.generator = torch.Generator().manual_seed(self.seed)
        self.ensemble = MLPEnsemble(input_dim, action_dim, members, num_cells, feature, generator=self.generator)
        self.rescale = _Rescale(action_dim)
        self.module = _EnsemblePredictor(self.ensemble, self.rescale)
        self.in_key = in_key
        self.policy = TensorDictSequential(
            TensorDictModule(self.module, in_keys=[in_key], out_keys=["loc", "scale", "latent_scale"]),
            ActionFromLoc(self.action_mapping),
        )
        self.optimizer = torch.optim.Adam(self.ensemble.parameters(), lr=self.lr)

    @property
    def members(self) -> int:
        return self.ensemble.members

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows=None) -> dict[str, Any]:
        start = time.perf_counter()
        n = inputs.shape[0]
        labels = _label_matrix("EnsembleLearner", labels, n, self.action_dim)
        # One bootstrap resample of the dataset per member: [members, n].
        index = torch.randint(n, (self.members, n), generator=self.generator).to(inputs.device)
        x, y = inputs[index], labels[index]
        if self.mirror:
            x, y = torch.cat([x, self.mirror_inputs(x)], 1), torch.cat([y, -y], 1)
            self.rescale.fit(torch.cat([labels, -labels]))
        else:
            self.rescale.fit(labels)
        target = self.rescale.standardize(y)
        for _ in range(self.epochs):
            # Summed over members: member m's gradient is that of its own mean squared error.
            per_member = (self.ensemble.forward_members(x) - target).pow(2).mean((1, 2))
            loss = per_member.sum()
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
        return {
            "fit_seconds": time.perf_counter() - start,
            "fit_ok": float(torch.isfinite(per_member.detach()).all()),
            "fit_loss": float(per_member.detach().mean()),
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "module": self.module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state["module"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
