"""Options of the exact-GP novice, :class:`~torchrl_devdagger.modules.GPPolicy`: one default and one check each."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, List, Optional

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_positive
from torchrl_devdagger.config._base import ConfigBase, check_numbers

__all__ = [
    "GPConfig",
    "ACTION_MAPPINGS",
    "CONSTANT_OUTPUTS",
    "GP_MEANS",
    "GP_OBJECTIVES",
    "INPUT_NORMALIZATIONS",
    "LENGTHSCALE_PRIORS",
    "check_action_mapping",
]

#: How a novice's mean ``loc`` ``[*batch, action_dim]`` becomes the env action:
#:
#: - ``identity``: ``action = loc``, float ``[*batch, action_dim]``, a continuous action of any
#:   dimension (the env clips it to its bounds).
#: - ``discrete``: ``action = loc > 0``, int64 ``[*batch]``: two actions from ONE output (cart-pole's
#:   sign of a continuous command); needs ``action_dim == 1``.
#: - ``argmax``: ``action = loc.argmax(-1)``, int64 ``[*batch]`` (TorchRL's categorical encoding): K
#:   actions from K outputs, each regressing one entry of the expert's one-hot label (float
#:   ``[*batch, K]``); needs ``action_dim == K >= 2``.
ACTION_MAPPINGS = ("identity", "discrete", "argmax")
GP_MEANS = ("constant", "linear")
#: What an output whose labels are all equal keeps after a fit (``GPConfig.constant_outputs``).
CONSTANT_OUTPUTS = ("fit", "prior")
GP_OBJECTIVES = ("fast", "gpytorch")
INPUT_NORMALIZATIONS = ("data", "none")
LENGTHSCALE_PRIORS = ("default", None)


@dataclasses.dataclass
class GPConfig(ConfigBase):
    """Options of :class:`~torchrl_devdagger.modules.GPPolicy` (``GPPolicy(..., config=GPConfig(...))`` or keywords).

    Attributes:
        action_mapping: how the mean ``loc`` ``[*batch, action_dim]`` becomes the action (see
            ``ACTION_MAPPINGS``): ``identity`` (``action = loc``, float ``[*batch, action_dim]``: a continuous
            action of any dimension), ``discrete`` (``action = loc > 0``, int64 ``[*batch]``: two actions
            from one output, ``action_dim=1``) or ``argmax`` (``action = loc.argmax(-1)``, int64 ``[*batch]``:
            K actions from K >= 2 outputs regressing the expert's one-hot label, ``action_dim=K``).
            The pairing with ``action_dim`` is checked when the novice is built (:func:`check_action_mapping`).
        mean: GP prior mean, ``constant`` or ``linear``.
        mean_bias: with ``mean=linear``, whether the mean has a learned offset (``false``: through the origin).
        mean_weight_prior_std: with ``mean=linear``: ``null`` (the fitted weights are taken as exact, as GPyTorch's
            ``LinearMean`` does) or the prior std (> 0, standardized units) of each weight, around its fitted value.
            The weights' posterior variance under that prior and the labels is then added to the latent variance
            (Rasmussen and Williams 2006, section 2.7, explicit basis functions): the std stays up along the input
            directions the labels have not pinned down, where otherwise a linear mean that explains every label
            leaves a std of ~0 everywhere. The mean is unchanged. Exact GPs only (not with ``max_exact_points``).
        capacity: the most training points (the buffers are allocated in full).
        input_normalization: ``data`` (features standardized at fit time) or ``none`` (features as they are).
        target_scale: ``null`` (targets standardized at fit time) or a fixed target unit > 0.
        initial_noise: noise variance before the first fit (standardized units).
        initial_outputscale: outputscale before the first fit.
        initial_lengthscale: lengthscale(s) before the first fit (one, or one per input dim); ``null``: the prior's median.
        noise_lower_bound: lower bound of the noise variance (standardized units).
        outputscale_lower_bound: ``null`` (any positive outputscale) or a lower bound of the outputscale
            (standardized target units). A floor keeps the latent std far from the labels from collapsing where
            the mean explains every label (a linear mean on a few labels drives the outputscale to ~0).
        lengthscale_prior: ``default`` (log-normal around ``sqrt(input_dim)``) or ``null`` (none).
        lengthscale_lower_bound: lower bound of the lengthscales (standardized input units).
        lengthscale_upper_bound: upper bound of the lengthscales, ``null`` for none.
        fit_iterations: L-BFGS iterations of the first fit.
        warm_fit_iterations: L-BFGS iterations of each later (warm-started) fit.
        restart_collapsed: after a warm-started fit, re-fit each output that explains everything as noise
            (outputscale below 1e-3 of its noise) or has a constant kernel from the initial hyperparameters
            (``fit_iterations``), and keep, output by output, whichever fit has the higher marginal likelihood:
            a warm start cannot leave that optimum once the data has outgrown it. An output whose targets are
            all equal (an action the expert never uses) is left as it is: it has nothing but noise to fit.
        constant_outputs: what an output whose labels are all equal (to rounding) keeps after a fit: ``fit``
            (the fitted hyperparameters: the marginal likelihood drives its outputscale to ~0, so its std is ~0
            everywhere, as if the expert could act in no other way anywhere) or ``prior`` (the initial
            outputscale, lengthscales and noise, the mean still fitted: its std is small near the labelled states
            and grows back to the prior's away from them). Mountain car's warm-up labels are all one action.
            Once such an output's labels vary, its next fit starts from the prior (in the new standardized units).
            ``novice=gp_task`` (the recipes' tasks beyond cart-pole) sets ``prior``.
        fit_tolerance_grad: L-BFGS gradient tolerance.
        fit_tolerance_change: L-BFGS tolerance on loss and parameter changes.
        adam_iterations: steps of the Adam fallback.
        adam_lr: learning rate of the Adam fallback.
        jitter_levels: escalating Cholesky jitters, each tried only if the previous failed.
        objective: ``fast`` (exact MLL with an analytic gradient) or ``gpytorch`` (GPyTorch's ``ExactMarginalLogLikelihood``).
        check_finite: refuse non-finite inputs.
        feature_batch_size: batch size for encoding the training set with a feature module.
        fit_subset: ``null`` (fit on every point) or the size (>= 16) of the random subset whose exact MLL a fit maximizes.
        max_exact_points: ``null`` (always exact) or the most points of the exact GP; above, a sparse SGPR GP.
        inducing_points: inducing inputs of the sparse GP (at most ``max_exact_points``).

    Examples:
        >>> GPConfig(mean="linear").warm_fit_iterations
        5
        >>> GPConfig(capacity=0)
        Traceback (most recent call last):
        ...
        ValueError: GPPolicy(capacity)=0 is not allowed: it must be an integer >= 1.
    """

    _group: ClassVar[str] = "GPPolicy"

    action_mapping: str = "identity"
    mean: str = "constant"
    mean_bias: bool = True
    mean_weight_prior_std: Optional[float] = None
    capacity: int = 5000
    input_normalization: str = "data"
    target_scale: Optional[float] = None
    initial_noise: float = 1e-2
    initial_outputscale: float = 1.0
    initial_lengthscale: Any = None
    noise_lower_bound: float = 1e-4
    outputscale_lower_bound: Optional[float] = None
    lengthscale_prior: Optional[str] = "default"
    lengthscale_lower_bound: float = 1e-3
    lengthscale_upper_bound: Optional[float] = None
    fit_iterations: int = 100
    warm_fit_iterations: int = 5
    restart_collapsed: bool = False
    constant_outputs: str = "fit"
    fit_tolerance_grad: float = 1e-5
    fit_tolerance_change: float = 1e-7
    adam_iterations: int = 150
    adam_lr: float = 0.05
    jitter_levels: List[float] = dataclasses.field(default_factory=lambda: [1e-8, 1e-6, 1e-4])
    objective: str = "fast"
    check_finite: bool = True
    feature_batch_size: int = 1024
    fit_subset: Optional[int] = None
    max_exact_points: Optional[int] = None
    inducing_points: int = 512

    @classmethod
    def label(cls, name: str) -> str:
        return f"{cls._group}({name})" if cls._group == "GPPolicy" else super().label(name)

    def validate(self) -> None:
        name = self.label
        self.action_mapping = check_choice(name("action_mapping"), self.action_mapping, ACTION_MAPPINGS)
        self.mean = check_choice(name("mean"), self.mean, GP_MEANS)
        self.mean_bias = check_bool(name("mean_bias"), self.mean_bias)
        if self.mean_weight_prior_std is not None:
            self.mean_weight_prior_std = check_positive(name("mean_weight_prior_std"), self.mean_weight_prior_std)
            if self.mean != "linear":
                raise ValueError(
                    f"{name('mean_weight_prior_std')}={self.mean_weight_prior_std!r} is not allowed with "
                    f"{name('mean')}={self.mean!r}: it is the prior std of a linear mean's weights. Set mean='linear', "
                    "or mean_weight_prior_std=null."
                )
        self.capacity = check_int(name("capacity"), self.capacity, minimum=1)
        self.input_normalization = check_choice(name("input_normalization"), self.input_normalization, INPUT_NORMALIZATIONS)
        if self.target_scale is not None:
            self.target_scale = check_positive(name("target_scale"), self.target_scale)
        self.initial_noise = check_positive(name("initial_noise"), self.initial_noise)
        self.initial_outputscale = check_positive(name("initial_outputscale"), self.initial_outputscale)
        if self.initial_lengthscale is not None:
            self.initial_lengthscale = check_numbers(name("initial_lengthscale"), self.initial_lengthscale)
        self.noise_lower_bound = check_positive(name("noise_lower_bound"), self.noise_lower_bound)
        if self.outputscale_lower_bound is not None:
            self.outputscale_lower_bound = check_positive(name("outputscale_lower_bound"), self.outputscale_lower_bound)
            if not self.initial_outputscale > self.outputscale_lower_bound:
                raise ValueError(
                    f"{name('outputscale_lower_bound')}={self.outputscale_lower_bound!r} is not allowed: it must be below "
                    f"{name('initial_outputscale')}={self.initial_outputscale!r} (or be null for none)."
                )
        if self.lengthscale_prior == "none":  # the YAML spelling of "no prior"
            self.lengthscale_prior = None
        self.lengthscale_prior = check_choice(name("lengthscale_prior"), self.lengthscale_prior, LENGTHSCALE_PRIORS)
        self.lengthscale_lower_bound = check_positive(name("lengthscale_lower_bound"), self.lengthscale_lower_bound)
        if self.lengthscale_upper_bound is not None:
            self.lengthscale_upper_bound = check_positive(name("lengthscale_upper_bound"), self.lengthscale_upper_bound)
            if not self.lengthscale_upper_bound > self.lengthscale_lower_bound:
                raise ValueError(
                    f"{name('lengthscale_upper_bound')}={self.lengthscale_upper_bound!r} is not allowed: it must exceed "
                    f"{name('lengthscale_lower_bound')}={self.lengthscale_lower_bound!r} (or be null for none)."
                )
        if self.initial_lengthscale is not None:
            upper = math.inf if self.lengthscale_upper_bound is None else self.lengthscale_upper_bound
            if not all(self.lengthscale_lower_bound < v < upper for v in self.initial_lengthscale):
                # on a bound the constraint's raw parameter is infinite and every fit fails
                raise ValueError(
                    f"{name('initial_lengthscale')}={self.initial_lengthscale!r}: the initial lengthscales must lie "
                    f"strictly between lengthscale_lower_bound={self.lengthscale_lower_bound!r} and "
                    f"lengthscale_upper_bound={self.lengthscale_upper_bound!r} (on a bound no fit can move them): move "
                    "them inside, or widen the bounds."
                )
        self.fit_iterations = check_int(name("fit_iterations"), self.fit_iterations, minimum=1)
        self.warm_fit_iterations = check_int(name("warm_fit_iterations"), self.warm_fit_iterations, minimum=1)
        self.restart_collapsed = check_bool(name("restart_collapsed"), self.restart_collapsed)
        self.constant_outputs = check_choice(name("constant_outputs"), self.constant_outputs, CONSTANT_OUTPUTS)
        self.fit_tolerance_grad = check_positive(name("fit_tolerance_grad"), self.fit_tolerance_grad)
        self.fit_tolerance_change = check_positive(name("fit_tolerance_change"), self.fit_tolerance_change)
        self.adam_iterations = check_int(name("adam_iterations"), self.adam_iterations, minimum=1)
        self.adam_lr = check_positive(name("adam_lr"), self.adam_lr)
        if isinstance(self.jitter_levels, (str, bytes)) or not hasattr(self.jitter_levels, "__iter__"):
            raise ValueError(f"{name('jitter_levels')}={self.jitter_levels!r} is not allowed: pass a list of jitters, e.g. [1e-8, 1e-6, 1e-4].")
        if not list(self.jitter_levels):
            raise ValueError(f"{name('jitter_levels')}=[] is not allowed: give at least one jitter level, e.g. [1e-8, 1e-6, 1e-4].")
        self.jitter_levels = check_numbers(name("jitter_levels"), list(self.jitter_levels))
        self.objective = check_choice(name("objective"), self.objective, GP_OBJECTIVES)
        self.check_finite = check_bool(name("check_finite"), self.check_finite)
        self.feature_batch_size = check_int(name("feature_batch_size"), self.feature_batch_size, minimum=1)
        if self.fit_subset is not None:
            self.fit_subset = check_int(name("fit_subset"), self.fit_subset, minimum=16)
        if self.max_exact_points is not None:
            self.max_exact_points = check_int(name("max_exact_points"), self.max_exact_points, minimum=1)
        self.inducing_points = check_int(name("inducing_points"), self.inducing_points, minimum=1)
        if self.mean_weight_prior_std is not None and self.max_exact_points is not None:
            raise ValueError(
                f"{name('mean_weight_prior_std')}={self.mean_weight_prior_std!r} is not allowed with "
                f"{name('max_exact_points')}={self.max_exact_points!r}: the weights' variance is computed by the exact "
                "GP only, and above max_exact_points the novice is a sparse GP. Set max_exact_points=null, or "
                "mean_weight_prior_std=null."
            )
        if self.max_exact_points is not None and self.inducing_points > self.max_exact_points:
            raise ValueError(
                f"{name('inducing_points')}={self.inducing_points} is not allowed with {name('max_exact_points')}="
                f"{self.max_exact_points}: inducing_points must not exceed max_exact_points (the sparse GP is used only "
                "for more points than max_exact_points, and its inducing inputs are chosen among the training inputs)."
            )


def check_action_mapping(owner: str, action_mapping: str, action_dim: int) -> str:
    """Returns ``action_mapping`` if it is one of ``ACTION_MAPPINGS`` and fits ``action_dim`` outputs.

    ``owner`` names the novice in the message (``"GPPolicy"``, ``"MLPLearner"``, ...).

    Raises:
        ValueError: for an unknown mapping, ``argmax`` with fewer than two outputs, or ``discrete``
            with other than one output, naming the field, the values and what to do.

    Examples:
        >>> check_action_mapping("GPPolicy", "argmax", 3)
        'argmax'
        >>> check_action_mapping("GPPolicy", "argmax", 1)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: GPPolicy(action_mapping)='argmax' with action_dim=1 is not allowed: ...
    """
    field = f"{owner}(action_mapping)"
    action_mapping = check_choice(field, action_mapping, ACTION_MAPPINGS)
    if action_mapping == "argmax" and action_dim < 2:
        raise ValueError(
            f"{field}='argmax' with action_dim={action_dim} is not allowed: argmax picks one of K >= 2 "
            "outputs (one per action, each regressing the expert's one-hot label). Set action_dim=K, the "
            "number of actions, with one-hot float labels [*, K]; for two actions from one signed output use "
            "action_mapping='discrete' (action = loc > 0)."
        )
    if action_mapping == "discrete" and action_dim != 1:
        raise ValueError(
            f"{field}='discrete' with action_dim={action_dim} is not allowed: 'discrete' maps ONE output to two "
            "actions (action = loc > 0). Set action_dim=1, or for K actions use action_mapping='argmax' with "
            f"action_dim=K (one-hot labels), or action_mapping='identity' for a continuous {action_dim}-d action."
        )
    return action_mapping
