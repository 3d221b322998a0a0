"""The prediction cache of a GP novice: the posterior it predicts from, rebuilt once after any change.

A :class:`PredictionCache` holds an :class:`~torchrl_devdagger.modules.gp.ExactGPPredictor` (or, for
a sparse GP, a :class:`~torchrl_devdagger.modules.gp.SparseGPPredictor`) built from the policy's
training set and fitted hyperparameters, and the key of what it was built from: tensor versions and
storages of the policy's buffers and of its feature module's tensors, and the values of the GP
hyperparameters (GPyTorch's setters bump no version). The next prediction after any change rebuilds
it; after appends only (:meth:`~torchrl_devdagger.modules.GPPolicy.extend`), the rebuild extends the
cached factor instead of factorizing again.
"""
from __future__ import annotations

import torch
from linear_operator.utils.errors import NanError, NotPSDError
from torch import nn

from torchrl_devdagger.modules.gp.exact_predictor import ExactGPPredictor
from torchrl_devdagger.modules.gp.inducing import choose_inducing_inputs
from torchrl_devdagger.modules.gp.sparse_predictor import SparseGPPredictor
from torchrl_devdagger.modules.gp.training_set import training_features

__all__ = ["PredictionCache"]


class PredictionCache:
    """The cached posterior of one policy; each method takes that policy.

    Attributes:
        predictor: the current predictor (``None`` before the first build).
        rebuilds (int): how many times a predictor was built (appends included).
        appends (int): how many of those extended the previous predictor after ``extend()``.
    """

    def __init__(self) -> None:
        self.predictor: ExactGPPredictor | SparseGPPredictor | None = None
        self.rebuilds = 0
        self.appends = 0
        self._key: tuple | None = None
        self._append_key: tuple | None = None
        self._values: list[torch.Tensor] = []
        self._watched = False
        self._feature_modules: list[nn.Module] = []
        self._gp_slots: list[tuple[nn.Module, str]] = []

    # ------------------------------------------------------------------ validity
    def _watch(self, policy) -> None:
        """Collects what the cache depends on (modules, not tensors: a weight sync may swap tensors in)."""
        self._feature_modules = list(policy.feature.modules()) if policy.feature is not None else []
        self._gp_slots = [(mod._parameters, name) for mod in policy.gp.modules() for name, p in mod._parameters.items() if p is not None]
        self._watched = True

    def _state_key(self, policy) -> tuple:
        """Versions and storages of the policy's buffers and of the feature module's tensors."""
        key = [policy._data_version, policy.data_version.item()]
        tensors = list(policy._buffers.values())
        for mod in self._feature_modules:
            tensors += mod._parameters.values()
            tensors += mod._buffers.values()
        key += [t._version for t in tensors if t is not None]
        key += [t.data_ptr() for t in tensors if t is not None]
        return tuple(key)

    def _gp_unchanged(self) -> bool:
        # by value: GPyTorch's setters (e.g. ``kernel.lengthscale = 2``) write through ``.data``, no version bump
        equal = torch.equal
        return all(equal(params[name], cached) for (params, name), cached in zip(self._gp_slots, self._values))

    def valid(self, policy) -> bool:
        """Whether :attr:`predictor` reflects the policy as it is now."""
        return self.predictor is not None and self._state_key(policy) == self._key and self._gp_unchanged()

    def invalidate(self) -> None:
        """Forces a rebuild at the next prediction."""
        self.predictor = None
        self._key = None
        self._watched = False

    def get(self, policy):
        """The predictor for the policy as it is now (rebuilt if anything changed)."""
        if self.valid(policy):
            return self.predictor
        return self.rebuild(policy)

    def before_extend(self, policy) -> bool:
        """Called before ``extend`` writes rows: whether only appends happened since the last build."""
        predictor = self.predictor
        if predictor is None or predictor.A is None or not self._gp_unchanged():
            return False
        key = self._state_key(policy)
        return key == self._key or key == self._append_key

    def after_extend(self, policy, append_only: bool) -> None:
        """Called after ``extend`` wrote rows: the next build may extend the predictor if ``append_only``."""
        self._append_key = self._state_key(policy) if append_only else None

    # ------------------------------------------------------------------ build
    def rebuild(self, policy, features: torch.Tensor | None = None):
        """Builds the predictor from the policy's data and hyperparameters (or extends it after appends).

        ``features`` (``[n_data, input_dim]``, the current eval-mode features of the training set, e.g.
        just computed by a deep-kernel fit) skips their recomputation.
        """
        if not self._watched:
            self._watch(policy)
        predictor = self.predictor
        if (
            features is None
            and predictor is not None
            and self._append_key is not None
            and self._state_key(policy) == self._append_key
            and self._gp_unchanged()
            and isinstance(predictor, SparseGPPredictor) == policy.sparse  # never across max_exact_points
        ):
            n0, n1 = predictor.n, int(policy.num_data)
            with torch.no_grad():
                if n1 > n0 and predictor.append(training_features(policy, n0), policy.train_targets[n0:n1]):
                    self._append_key = None
                    self._key = self._state_key(policy)
                    self.rebuilds += 1
                    self.appends += 1
                    return predictor
        self._append_key = None
        with torch.no_grad():
            predictor = self._build(policy, features)
        self.predictor = predictor
        self._key = self._state_key(policy)
        self._values = [params[name].detach().clone() for params, name in self._gp_slots]
        self.rebuilds += 1
        return predictor

    @staticmethod
    def _build(policy, features: torch.Tensor | None):
        n_data = int(policy.num_data)  # a load_state_dict or weight sync may have changed it
        F = training_features(policy) if features is None else features.detach().to(torch.float64)
        hp = {k: v.detach() for k, v in policy.gp.hyperparameters().items()}
        sparse = policy.sparse
        if sparse and int(policy.num_inducing) == 0:  # past the switch without a sparse fit yet
            choose_inducing_inputs(policy, F)
        predictor_cls, extra = (SparseGPPredictor, (policy.inducing_inputs,)) if sparse else (ExactGPPredictor, ())
        statistics = dict(input_mean=policy.input_mean, input_std=policy.input_std,
                          target_mean=policy.target_mean, target_std=policy.target_std)
        if not sparse and policy.options.mean_weight_prior_std is not None:
            statistics.update(weight_prior_std=policy.options.mean_weight_prior_std, basis_bias=policy.options.mean_bias)
        last_error = None
        for jitter in policy.options.jitter_levels:
            try:
                return predictor_cls(F, policy.train_targets[:n_data], *extra, **statistics, jitter=jitter, **hp)
            except NanError as err:  # no jitter helps: the data or hyperparameters are out of range
                raise ValueError(
                    f"GPPolicy: the kernel matrix of the {n_data} training points contains NaN ({err}): the training "
                    "inputs or the hyperparameters are out of the range float64 can handle. Rescale the "
                    "observations and targets, then set_data() and fit() again."
                ) from err
            except NotPSDError as err:  # pragma: no cover - needs pathological hyperparameters
                last_error = err
        raise RuntimeError(  # pragma: no cover
            f"GPPolicy: the kernel matrix of the {n_data} training points"
            + (f" ({policy.options.inducing_points} inducing inputs, sparse GP)" if sparse else "")
            + f" is not positive definite even with jitter {policy.options.jitter_levels[-1]:g} ({last_error}). "
            "Increase noise_lower_bound or remove duplicated points."
        )
