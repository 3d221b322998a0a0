"""The ``novice`` and ``encoder`` groups: the learner DAgger refits, and the CNN of a visual novice."""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Dict, List, Optional

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_positive
from torchrl_devdagger.config._base import ConfigBase, as_group, check_non_negative
from torchrl_devdagger.config.deep_kernel import DeepKernelFit
from torchrl_devdagger.config.gp import GPConfig

__all__ = [
    "ENCODER_ARCHITECTURES",
    "ENCODER_OBJECTIVES",
    "FEATURES",
    "NOVICE_KINDS",
    "TRAIN_FEATURE_SCHEDULES",
    "EncoderConfig",
    "EnsembleNoviceConfig",
    "GPNoviceConfig",
    "MLPNoviceConfig",
    "novice_config",
]

#: Named feature steps of the cart-pole state ``[x, x_dot, theta, theta_dot]``: (indices, scales).
FEATURES = {
    "paper": ([2, 3], [100.0, 10.0]),  # the authors' code: theta * 100, theta_dot * 10
    "state": ([0, 1, 2, 3], [1.0, 1.0, 100.0, 10.0]),  # the full state, angles scaled as above
}
NOVICE_KINDS = ("gp", "mlp", "ensemble")
ENCODER_ARCHITECTURES = ("plain", "spectral_residual")
#: How a visual novice's encoder is trained: with the GP on its labels, or by regression onto the state.
ENCODER_OBJECTIVES = ("marginal_likelihood", "state_estimate")
MAX_ENSEMBLE_MEMBERS = 16  # encoder.members (modules.encoder_ensemble imports it from here)
MAX_FRAMES = 1_000_000  # encoder.max_frames: frames a state-estimate novice keeps
#: When a visual GP novice retrains its encoder: every refit, never, or when the dataset has grown.
TRAIN_FEATURE_SCHEDULES = ("never", "always", "growth")
MAX_GP_CAPACITY = 1_000_000  # the GP's buffers are allocated in full at construction
MAX_LAYER_WIDTH = 4096
MAX_MEMBERS = 100
MAX_ENCODER_WIDTH = 1024  # encoder.latent_dim and encoder.channels


def _features(name: str, value: Any) -> Optional[str]:
    """``null`` (the task's feature step, ``task.features``) or a cart-pole name of :data:`FEATURES`."""
    return None if value is None else check_choice(name, value, FEATURES)


def _mirror(name: str, value: Any) -> Optional[bool]:
    """``null`` (mirror where the task has a symmetry, ``task.symmetry``) or a bool."""
    return None if value is None else check_bool(name, value)


def _layers(name: str, value: Any) -> List[int]:
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name}={value!r} is not allowed: pass a list of layer sizes, e.g. [64, 64].")
    return [check_int(f"{name}[{i}]", v, minimum=1, maximum=MAX_LAYER_WIDTH) for i, v in enumerate(value)]


@dataclasses.dataclass
class GPNoviceConfig(GPConfig):
    """``novice.kind=gp``: a :class:`~torchrl_devdagger.modules.GPPolicy` (every :class:`GPConfig` field) and how it learns.

    Attributes:
        kind: ``gp``.
        features: ``null`` (the task's, ``task.features``) or a cart-pole feature step (``paper``: theta*100,
            theta_dot*10; ``state``: all four).
        mirror: also condition on ``(-x, -u)`` for each label (cart-pole's odd symmetry; no extra query);
            ``null``: where the task has that symmetry (``task.symmetry``).
        condition_online: condition on each label the moment it is taken (hyperparameters refit per batch).
        pixels: overrides of the fields above for a visual novice (``env.from_pixels=true``) trained with the GP
            (deep kernel learning).
        estimate: overrides of the fields above for the GP of the state-estimate novice
            (``encoder=state_estimate``), which otherwise takes the state novice's options and the capacity of
            ``pixels``.

    ``action_mapping`` follows the task (``discrete`` for cart-pole's command, ``argmax`` for K actions,
    ``identity`` for continuous ones).
    """

    _group: ClassVar[str] = "novice"

    kind: str = "gp"
    features: Optional[str] = None
    mirror: Optional[bool] = None
    condition_online: bool = True
    pixels: Dict[str, Any] = dataclasses.field(default_factory=dict)
    estimate: Dict[str, Any] = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        super().validate()
        self.kind = check_choice(self.label("kind"), self.kind, ("gp",))
        self.features = _features(self.label("features"), self.features)
        self.mirror = _mirror(self.label("mirror"), self.mirror)
        self.condition_online = check_bool(self.label("condition_online"), self.condition_online)
        self.capacity = check_int(self.label("capacity"), self.capacity, minimum=1, maximum=MAX_GP_CAPACITY)
        self.inducing_points = check_int(self.label("inducing_points"), self.inducing_points, minimum=1, maximum=MAX_GP_CAPACITY)
        for group in ("pixels", "estimate"):
            overrides = as_group(f"novice.{group}", getattr(self, group))
            nested = sorted({"pixels", "estimate", "kind"} & set(overrides))
            unknown = sorted(set(overrides) - set(self.field_names())) + nested
            if unknown:
                raise ValueError(f"novice.{group}: unknown field(s) {unknown}; it overrides the novice's other fields.")
            setattr(self, group, overrides)

    def for_pixels(self) -> "GPNoviceConfig":
        """This config with the ``pixels`` overrides applied (what a visual novice uses)."""
        overrides = dict(self.pixels)
        if not overrides:
            return dataclasses.replace(self, pixels={})
        try:
            return dataclasses.replace(self, pixels={}, **overrides)
        except ValueError as err:
            raise ValueError(str(err).replace("novice.", "novice.pixels.", 1)) from None

    def for_estimate(self) -> "GPNoviceConfig":
        """This config as the state-estimate novice's GP uses it: the ``pixels`` capacity, then ``estimate``."""
        try:
            return dataclasses.replace(self, pixels={}, estimate={}, **{"capacity": self.for_pixels().capacity, **self.estimate})
        except ValueError as err:
            raise ValueError(str(err).replace("novice.", "novice.estimate.", 1)) from None

    def gp_options(self) -> GPConfig:
        """The :class:`GPConfig` part, for ``GPPolicy(config=...)``."""
        return GPConfig(**{k: getattr(self, k) for k in GPConfig.field_names()})


@dataclasses.dataclass
class MLPNoviceConfig(ConfigBase):
    """``novice.kind=mlp``: a plain MLP trained by TorchRL's ``BCLoss`` (MSE on the expert's command).

    Attributes:
        kind: ``mlp``.
        features: ``null`` (the task's, ``task.features``) or a cart-pole feature step (see ``FEATURES``).
        num_cells: hidden layer sizes.
        epochs: full-batch Adam steps per refit.
        lr: Adam learning rate.
    """

    _group: ClassVar[str] = "novice"

    kind: str = "mlp"
    features: Optional[str] = None
    num_cells: List[int] = dataclasses.field(default_factory=lambda: [64, 64])
    epochs: int = 300
    lr: float = 3e-3

    def validate(self) -> None:
        self.kind = check_choice(self.label("kind"), self.kind, ("mlp",))
        self.features = _features(self.label("features"), self.features)
        self.num_cells = _layers(self.label("num_cells"), self.num_cells)
        self.epochs = check_int(self.label("epochs"), self.epochs, minimum=1)
        self.lr = check_positive(self.label("lr"), self.lr)


@dataclasses.dataclass
class EnsembleNoviceConfig(MLPNoviceConfig):
    """``novice.kind=ensemble``: EnsembleDAgger-style MLPs on bootstrap resamples (mean acts, spread is the std).

    Attributes:
        members: MLPs, >= 2.
        mirror: also train on ``(-x, -u)`` for each label; ``null``: where the task has that symmetry.
    """

    kind: str = "ensemble"
    num_cells: List[int] = dataclasses.field(default_factory=lambda: [32, 32])
    epochs: int = 200
    members: int = 5
    mirror: Optional[bool] = None

    def validate(self) -> None:
        self.kind = check_choice(self.label("kind"), self.kind, ("ensemble",))
        self.features = _features(self.label("features"), self.features)
        self.num_cells = _layers(self.label("num_cells"), self.num_cells)
        self.epochs = check_int(self.label("epochs"), self.epochs, minimum=1)
        self.lr = check_positive(self.label("lr"), self.lr)
        self.members = check_int(self.label("members"), self.members, minimum=2, maximum=MAX_MEMBERS)
        self.mirror = _mirror(self.label("mirror"), self.mirror)


_NOVICES: dict[str, type[ConfigBase]] = {"gp": GPNoviceConfig, "mlp": MLPNoviceConfig, "ensemble": EnsembleNoviceConfig}


def novice_config(cfg: Any = None) -> GPNoviceConfig | MLPNoviceConfig | EnsembleNoviceConfig:
    """The typed config of the novice ``cfg["kind"]`` names (default ``gp``), from a mapping."""
    if isinstance(cfg, tuple(_NOVICES.values())):
        return cfg
    data = as_group("novice", cfg)
    kind = check_choice("novice.kind", data.get("kind", "gp"), NOVICE_KINDS)
    return _NOVICES[kind].from_dict(data)


@dataclasses.dataclass
class EncoderConfig(DeepKernelFit):
    """The ``encoder`` group: the CNN of a visual novice (every :class:`DeepKernelFit` field: how it is trained).

    Attributes:
        architecture: ``plain`` (the paper's CNN) or ``spectral_residual`` (distance-preserving, DUE/SNGP style).
        latent_dim: size of the latent, the GP's input.
        blocks: conv blocks (each halves the resolution).
        channels: channels of each conv block.
        train_feature: ``growth`` (retrain when the dataset grew by ``feature_growth``), ``always`` or ``never``.
        feature_growth: dataset growth between encoder fits, > 1.
        state_weight: > 0: an auxiliary head regresses the simulator's state (theta*100, theta_dot*10); 0: none.
        ssl_weight: > 0: a temporal contrastive loss on consecutive frame stacks; 0: none.
        objective: how the encoder is trained. ``marginal_likelihood`` (deep kernel learning, jointly with the
            GP on its labels) or ``state_estimate``: by regression onto the task's scaled state (its feature
            step, ``task.features``; without one the whole state observation) on every frame the run has seen; the GP then lives on the estimated state
            with the state novice's options (``novice.pixels`` is not applied) and ``latent_dim`` is ignored
            (the encoder outputs the state feature). The state is privileged information: free in simulation,
            no expert label.
        estimator_steps: the fewest Adam steps of a state-estimator fit (``objective=state_estimate``).
        estimator_steps_per_frame: a fit also runs until the estimator's steps over the run add up to this
            many per frame seen, so that a run with few fits (BC's one, at the end) trains as long as one with
            many; with cart-pole's DevDAgger schedule every fit stays at ``estimator_steps``.
        estimator_batch_size: frames per step of a state-estimator fit.
        estimator_lr: learning rate of a state-estimator fit.
        estimator_weight_decay: decoupled weight decay of a state-estimator fit.
        estimator_shift: each training frame stack of a state-estimator fit is moved sideways by a random
            whole number of pixels up to this many (edge columns repeated), a different shift each step: the
            state targets do not depend on where the cart is in the frame. 0: no shift.
        max_frames: frames (with their states) a state-estimate novice keeps; the oldest are dropped.
        frame_differences: the CNN also reads the differences of consecutive stacked frames as extra input
            channels, standardized on their own (``PixelEncoder(frame_differences=True)``); needs ``env.frames >= 2``.
        members: encoders of the state estimate (``objective=state_estimate`` only). 1: one encoder; K >= 2: an
            :class:`~torchrl_devdagger.modules.EncoderEnsemble` whose members are fitted on bootstrap resamples of
            the frames; the GP lives on their mean estimate and its std adds the spread of the GP's means at the
            members' estimates (the gate's score then grows where they disagree). Each member costs its own fit
            and its own forward pass at every step.
        bootstrap: with ``members >= 2``, each member is fitted on its own resample (with replacement) of the
            frames; false: all on the same frames, differing by their initial weights and mini-batch order.
    """

    _group: ClassVar[str] = "encoder"

    architecture: str = "plain"
    latent_dim: int = 4
    blocks: int = 4
    channels: int = 6
    train_feature: str = "growth"
    feature_growth: float = 1.5
    state_weight: float = 0.0
    ssl_weight: float = 0.0
    objective: str = "marginal_likelihood"
    estimator_steps: int = 200
    estimator_steps_per_frame: float = 1.5
    estimator_batch_size: int = 64
    estimator_lr: float = 1e-3
    estimator_weight_decay: float = 0.0
    estimator_shift: int = 0
    max_frames: int = 5000
    frame_differences: bool = False
    members: int = 1
    bootstrap: bool = True

    @classmethod
    def label(cls, name: str) -> str:
        return f"encoder.{name}"

    def validate(self) -> None:
        super().validate()
        self.architecture = check_choice(self.label("architecture"), self.architecture, ENCODER_ARCHITECTURES)
        self.latent_dim = check_int(self.label("latent_dim"), self.latent_dim, minimum=1, maximum=MAX_ENCODER_WIDTH)
        self.blocks = check_int(self.label("blocks"), self.blocks, minimum=1)
        self.channels = check_int(self.label("channels"), self.channels, minimum=1, maximum=MAX_ENCODER_WIDTH)
        self.train_feature = check_choice(self.label("train_feature"), self.train_feature, TRAIN_FEATURE_SCHEDULES)
        growth = self.feature_growth
        if isinstance(growth, bool) or not isinstance(growth, (int, float)) or not growth > 1 or growth == float("inf"):
            raise ValueError(
                f"encoder.feature_growth={growth!r} is not allowed: it must be a finite number > 1 (the dataset growth "
                "between encoder fits)."
            )
        self.feature_growth = float(growth)
        check_non_negative(self.label("state_weight"), self.state_weight, "0 switches the auxiliary state head off")
        self.objective = check_choice(self.label("objective"), self.objective, ENCODER_OBJECTIVES)
        self.estimator_steps = check_int(self.label("estimator_steps"), self.estimator_steps, minimum=0)
        self.estimator_steps_per_frame = check_non_negative(self.label("estimator_steps_per_frame"), self.estimator_steps_per_frame)
        self.estimator_batch_size = check_int(self.label("estimator_batch_size"), self.estimator_batch_size, minimum=1)
        self.estimator_lr = check_positive(self.label("estimator_lr"), self.estimator_lr)
        self.estimator_weight_decay = check_non_negative(self.label("estimator_weight_decay"), self.estimator_weight_decay)
        self.estimator_shift = check_int(self.label("estimator_shift"), self.estimator_shift, minimum=0)
        self.max_frames = check_int(self.label("max_frames"), self.max_frames, minimum=1, maximum=MAX_FRAMES)
        self.frame_differences = check_bool(self.label("frame_differences"), self.frame_differences)
        self.members = check_int(self.label("members"), self.members, minimum=1, maximum=MAX_ENSEMBLE_MEMBERS)
        self.bootstrap = check_bool(self.label("bootstrap"), self.bootstrap)
        if self.members > 1 and self.objective != "state_estimate":
            raise ValueError(
                f"encoder.members={self.members} with encoder.objective={self.objective!r}: an ensemble of encoders is "
                "built for the state estimate only (encoder=state_estimate, the default visual novice). Set "
                "encoder.members=1, or encoder.objective=state_estimate."
            )
        if self.objective == "state_estimate" and (self.state_weight > 0 or self.ssl_weight > 0):
            which = "state_weight" if self.state_weight > 0 else "ssl_weight"
            raise ValueError(
                f"encoder.{which}={getattr(self, which)!r} with encoder.objective=state_estimate: the auxiliary losses "
                "belong to deep kernel learning (objective=marginal_likelihood). Set it to 0, or use "
                "encoder=state_estimate, whose encoder is trained on the state alone."
            )

    def estimator_options(self) -> dict:
        """The keywords of :func:`~torchrl_devdagger.modules.fit_state_estimator` these fields set."""
        return {"steps": self.estimator_steps, "batch_size": self.estimator_batch_size, "lr": self.estimator_lr,
                "weight_decay": self.estimator_weight_decay, "shift": self.estimator_shift}

    def estimator_schedule(self) -> dict:
        """The :class:`~torchrl_devdagger.dagger.StateEstimateLearner` options these fields set (beside the fit's)."""
        return {"steps_per_frame": self.estimator_steps_per_frame}
