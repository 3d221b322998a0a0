"""Novice learners: what the DAgger trainer refits after each batch, GP, MLP or MLP ensemble."""
from __future__ import annotations

import time
from collections.abc import Callable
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
from torchrl_devdagger.config.novice import TRAIN_FEATURE_SCHEDULES
from torchrl_devdagger.config.recipe import required_gp_capacity
from torchrl_devdagger.modules.ensemble import MLPEnsemble
from torchrl_devdagger.modules.gp.deep_kernel import fit_deep_kernel
from torchrl_devdagger.modules.gp.serialization import pad_data_buffers, trim_data_buffers

__all__ = [
    "NoviceLearner",
    "GPLearner",
    "MLPLearner",
    "EnsembleLearner",
    "ActionFromLoc",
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


def _check_mirror(owner: str, mirror: bool, action_mapping: str | None) -> None:
    if mirror and action_mapping == "argmax":
        raise ValueError(
            f"{owner}(mirror=True) with action_mapping='argmax' is not allowed: the mirror image of a label is "
            "its negative (an odd expert), and the negative of a one-hot label is no label. Set mirror=False "
            "(novice.mirror=false)."
        )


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
