"""The whole config of a recipe run (every group), and the rules that relate one group to another."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Optional

from torchrl_devdagger._validation import check_bool, check_int
from torchrl_devdagger.config._base import ConfigBase, as_group
from torchrl_devdagger.config.env import PROTOCOLS, EnvConfig, ExpertConfig, ProtocolConfig
from torchrl_devdagger.config.gate import gate_config
from torchrl_devdagger.config.novice import (
    EncoderConfig,
    EnsembleNoviceConfig,
    GPNoviceConfig,
    MLPNoviceConfig,
    novice_config,
)
from torchrl_devdagger.config.task import CARTPOLE_ENVS, TASK_EXPERTS, TaskConfig
from torchrl_devdagger.config.run import (
    CollectorConfig,
    DatasetConfig,
    DiagnosticsConfig,
    EvaluationConfig,
    LoggerConfig,
)

__all__ = ["RecipeConfig", "required_gp_capacity", "collection_batch", "check_encoder_frames", "check_gp_buffers",
           "ENSEMBLE_PIXELS_ERROR"]

ENSEMBLE_PIXELS_ERROR = (
    "novice.kind='ensemble' with env.from_pixels=true is not supported: the ensemble novice takes state "
    "inputs (\"observation\"); use novice=gp for a visual novice, or env.from_pixels=false."
)

MAX_GP_BUFFER_BYTES = 32 << 30  # the GP's observation buffer (capacity x frame stack, float32)
MAX_ENCODER_FEATURES = 1 << 20  # flattened conv features: channels * (frame_size / 2**blocks)**2

_GROUPS = {
    "task": TaskConfig.from_dict,
    "protocol": ProtocolConfig.from_dict,
    "env": EnvConfig.from_dict,
    "expert": ExpertConfig.from_dict,
    "collector": CollectorConfig.from_dict,
    "dataset": DatasetConfig.from_dict,
    "evaluation": EvaluationConfig.from_dict,
    "diagnostics": DiagnosticsConfig.from_dict,
    "logger": LoggerConfig.from_dict,
    "novice": novice_config,
    "gate": gate_config,
    "encoder": EncoderConfig.from_dict,
}


def check_encoder_frames(encoder: EncoderConfig, env: EnvConfig) -> None:
    """Refuses an encoder that does not fit the env's frames (each block halves them; the first linear layer's size)."""
    if encoder.frame_differences and env.frames < 2:
        raise ValueError(
            f"encoder.frame_differences=true with env.frames={env.frames} is not allowed: the differences are taken "
            "between consecutive stacked frames, so set env.frames >= 2 or encoder.frame_differences=false."
        )
    frame_size = env.frame_size
    most_blocks = max(1, frame_size.bit_length() - 1)
    check_int("encoder.blocks", encoder.blocks, minimum=1, maximum=most_blocks)
    side = frame_size >> encoder.blocks
    if encoder.channels * side * side > MAX_ENCODER_FEATURES:
        raise ValueError(
            f"env.frame_size={frame_size} with encoder.blocks={encoder.blocks} and encoder.channels={encoder.channels} gives "
            f"{encoder.channels * side * side} flattened conv features, more than {MAX_ENCODER_FEATURES}: the first "
            "linear layer would not fit in memory. Lower env.frame_size or encoder.channels, or raise encoder.blocks."
        )


def check_gp_buffers(gp: GPNoviceConfig, env: EnvConfig, action_planes: int = 1) -> None:
    """Refuses a visual GP novice whose frame buffers (allocated in full) would exceed 32 GiB (``action_planes``:
    the planes ``env.previous_action`` adds)."""
    shape = env.novice_pixel_shape(action_planes)
    size = gp.capacity * math.prod(shape) * 4
    if size > MAX_GP_BUFFER_BYTES:
        raise ValueError(
            f"novice.capacity={gp.capacity} frame stacks of shape {shape} (env.frames={env.frames}, "
            f"env.frame_size={env.frame_size}) need {size / 2**30:.1f} GiB of GP buffers, more than "
            f"{MAX_GP_BUFFER_BYTES / 2**30:.0f} GiB (allocated in full at construction): lower novice.pixels.capacity, "
            "env.frame_size or env.frames."
        )


def required_gp_capacity(max_rows: int, labels_between_refits: int, total_labels: int | None = None, *,
                         condition_online: bool = True, mirror: bool = False) -> int:
    """The most points a GP novice holds in a run whose dataset keeps at most ``max_rows`` rows.

    A refit sets the GP's data to the dataset; with ``condition_online`` each label until the next
    refit is added on top (at most ``labels_between_refits``). A run takes at most ``total_labels``
    labels. Mirrored labels double it all.
    """
    rows = check_int("dataset.max_size", max_rows, minimum=1)
    if condition_online:
        rows += check_int("collector.refit_every", labels_between_refits, minimum=0)
    if total_labels is not None:
        rows = min(rows, check_int("collector.total_frames", total_labels, minimum=0))
    return rows * (2 if mirror else 1)


def collection_batch(total_frames: int, refit_every: int, num_envs: int = 1) -> int:
    """The collector's ``frames_per_batch``: env steps per batch, over all ``num_envs`` envs.

    One env: ``gcd(refit_every, total_frames)`` (exactly ``total_frames`` are collected, refits fall
    every ``refit_every`` steps). ``N`` envs: a whole number of collection steps,
    ``N * gcd(ceil(refit_every / N), total_frames / N)``.

    Raises:
        ValueError: if ``total_frames`` is not a multiple of ``num_envs``.
    """
    total_frames = check_int("total_frames", total_frames, minimum=1)
    refit_every = check_int("refit_every", refit_every, minimum=1)
    num_envs = check_int("num_envs", num_envs, minimum=1)
    if total_frames % num_envs:
        raise ValueError(
            f"collector.total_frames={total_frames} is not allowed with collector.num_envs={num_envs}: it counts "
            f"env steps over all envs and must be a multiple of num_envs (e.g. {num_envs * max(1, total_frames // num_envs)})."
        )
    return num_envs * math.gcd(-(-refit_every // num_envs), total_frames // num_envs)


@dataclasses.dataclass
class RecipeConfig(ConfigBase):
    """A recipe run: the BC, vanilla DAgger and DevDAgger recipes are this config with other presets.

    Attributes:
        seed: the run's seed (training env seeds, gate seeds, torch's RNG; evaluation seeds are disjoint).
        device: where the novice lives (``cpu`` or ``cuda``).
        threads: torch intra-op threads of the run, set once at its start (``null``: torch's default).
        progress: show a progress bar.
        resume: a run folder to continue after a kill (``null``: a new run).
        task, protocol, env, expert, collector, dataset, evaluation, diagnostics, logger, novice, gate, encoder:
            the groups (``encoder`` is used by visual runs only).
    """

    _group: ClassVar[str] = ""

    seed: int = 0
    device: str = "cpu"
    threads: Optional[int] = 1
    progress: bool = True
    resume: Optional[str] = None
    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    protocol: ProtocolConfig = dataclasses.field(default_factory=lambda: dataclasses.replace(PROTOCOLS["standard"]))
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    expert: ExpertConfig = dataclasses.field(default_factory=ExpertConfig)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    dataset: DatasetConfig = dataclasses.field(default_factory=DatasetConfig)
    evaluation: EvaluationConfig = dataclasses.field(default_factory=EvaluationConfig)
    diagnostics: DiagnosticsConfig = dataclasses.field(default_factory=DiagnosticsConfig)
    logger: LoggerConfig = dataclasses.field(default_factory=LoggerConfig)
    novice: Any = None  # a novice_config(...): None is the default GP novice (untyped here: each kind has its schema)
    gate: Any = None  # a gate_config(...): None is the default uncertainty gate
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)

    @classmethod
    def from_dict(cls, cfg: Any = None, **overrides: Any) -> "RecipeConfig":
        """Builds and checks a run's config from a mapping of groups (e.g. a composed hydra config)."""
        data = as_group("recipe", cfg)
        data.update(overrides)
        allowed = cls.field_names()
        unknown = sorted(set(data) - set(allowed), key=str)
        if unknown:
            raise ValueError(f"unknown recipe field(s) {unknown}; a recipe config has {', '.join(allowed)}.")
        for group, build in _GROUPS.items():
            if group in data:
                data[group] = build(data[group])
        return cls(**data)

    def validate(self) -> None:
        self.seed = check_int("seed", self.seed, minimum=0)
        if self.threads is not None:
            self.threads = check_int("threads", self.threads, minimum=1)
        self.progress = check_bool("progress", self.progress)
        if not isinstance(self.device, str) or not self.device:
            raise ValueError(f"device={self.device!r} is not allowed: cpu, cuda or cuda:<index>.")
        for group, build in _GROUPS.items():  # groups given as mappings (or left as defaults) become typed
            value = getattr(self, group)
            if not isinstance(value, ConfigBase):
                setattr(self, group, build(value))  # None: the group's defaults
        self._check_task()
        self._check_budget()
        self._check_novice()

    # ------------------------------------------------------------------ derived figures
    @property
    def demo_steps(self) -> int:
        """The protocol's demonstration budget for this run's novice (state or visual)."""
        return self.protocol.visual_bc_demo_steps if self.env.from_pixels else self.protocol.bc_demo_steps

    @property
    def total_frames(self) -> int:
        """Env steps of the run over all envs (``collector.total_frames`` resolved against the protocol)."""
        value = self.collector.total_frames
        return self.protocol.train_frames if value is None else self.demo_steps if isinstance(value, str) else value

    @property
    def refit_every(self) -> int:
        """Env steps between refits (``collector.refit_every`` resolved against the protocol)."""
        value = self.collector.refit_every
        return self.demo_steps if isinstance(value, str) else value

    @property
    def frames_per_batch(self) -> int:
        """The collector's batch: env steps over all envs between two looks at the data."""
        return collection_batch(self.total_frames, self.refit_every, self.collector.all_envs)

    @property
    def labels_between_refits(self) -> int:
        """The most labels a refit period can bring (its env steps)."""
        envs = self.collector.all_envs
        return envs * -(-self.refit_every // envs)

    @property
    def dataset_size(self) -> int:
        """Rows the dataset keeps: ``dataset.max_size``, at most the run's steps (``null``: the run's steps)."""
        size = self.dataset.max_size
        return self.total_frames if size is None else min(size, self.total_frames)

    @property
    def gp_novice(self) -> GPNoviceConfig | None:
        """The GP novice's config as the run uses it (for a visual run ``novice.pixels`` applied, or for the
        state-estimate novice ``novice.estimate``), or None."""
        if not isinstance(self.novice, GPNoviceConfig):
            return None
        if not self.env.from_pixels:
            return self.novice
        return self.novice.for_estimate() if self.encoder.objective == "state_estimate" else self.novice.for_pixels()

    @property
    def input_key(self) -> str:
        """The entry the novice reads: ``"pixels"`` for a visual run, else the task's ``in_keys[0]``."""
        return "pixels" if self.env.from_pixels else self.task.in_keys[0]

    @property
    def expert_name(self) -> Any:
        """The expert the run queries: ``expert.name`` if set, else the task's (a name, or a ``_target_`` mapping)."""
        return self.expert.name if self.expert.name is not None else self.task.expert

    @property
    def features(self) -> Any:
        """The state novice's feature step: ``novice.features`` if set, else the task's."""
        named = getattr(self.novice, "features", None)
        return named if named is not None else self.task.features

    @property
    def mirror(self) -> bool:
        """Whether the novice adds mirrored labels: ``novice.mirror`` if set, else where the task has a symmetry."""
        value = getattr(self.novice, "mirror", None)
        return bool(self.task.symmetry is not None if value is None else value)

    # ------------------------------------------------------------------ cross-group rules
    def _check_task(self) -> None:
        task, env_id = self.task, self.task.env.get("id")
        if self.expert.name is not None and env_id is not None:
            envs = TASK_EXPERTS[self.expert.name]
            if not (env_id in CARTPOLE_ENVS if envs is None else env_id in envs):
                raise ValueError(
                    f"expert.name={self.expert.name!r} is not allowed with task={task.name!r} (task.env.id={env_id!r}): "
                    f"that expert is written for {'cart-pole' if envs is None else ' or '.join(envs)}. Leave expert.name "
                    "null for the task's own expert."
                )
        named = getattr(self.novice, "features", None)
        if named is not None and not task.is_cartpole:
            raise ValueError(
                f"novice.features={named!r} is not allowed with task={task.name!r}: the named feature steps index "
                "cart-pole's state. Leave novice.features null (the task's task.features), or set task.features."
            )
        if getattr(self.novice, "mirror", None) and task.symmetry is None:
            raise ValueError(
                f"novice.mirror=true is not allowed with task={task.name!r}: the task declares no symmetry "
                "(task.symmetry=null), so mirrored labels would be wrong ones. Set novice.mirror=false (or null)."
            )
        if self.env.from_pixels and self.env.renderer == "fast" and not task.is_cartpole:
            raise ValueError(
                f"env.renderer='fast' is not allowed with task={task.name!r}: it draws cart-pole from its state. "
                "Use env.renderer=gymnasium."
            )
        if self.env.crop is not None and not task.is_cartpole:
            raise ValueError(f"env.crop={self.env.crop!r} is not allowed with task={task.name!r}: crops are cart-pole's.")

    def _check_budget(self) -> None:
        total, envs = self.total_frames, self.collector.all_envs
        if total % envs:
            workers = self.collector.num_workers
            what = (f"collector.num_envs={self.collector.num_envs}" if workers == 1
                    else f"collector.num_workers={workers} x collector.num_envs={self.collector.num_envs}")
            raise ValueError(
                f"collector.total_frames={total} is not allowed with {what}: it counts env steps over all envs and "
                f"must be a multiple of {envs} (e.g. {envs * max(1, total // envs)})."
            )

    def _check_novice(self) -> None:
        novice, pixels = self.novice, self.env.from_pixels
        if isinstance(novice, EnsembleNoviceConfig):
            if pixels:
                raise ValueError(ENSEMBLE_PIXELS_ERROR)
            if self.gate.name == "uncertainty":
                raise ValueError(
                    "gate.name='uncertainty' with novice.kind='ensemble' is not allowed: the uncertainty gate "
                    "compares the std with a GP's prior std, which the ensemble does not have (it would query "
                    "every step); use gate=quantile (or random, beta_mixture, always, never)."
                )
        if isinstance(novice, MLPNoviceConfig) and not isinstance(novice, EnsembleNoviceConfig) and self.gate.name in ("uncertainty", "quantile"):
            raise ValueError(
                f"gate.name={self.gate.name!r} with novice.kind='mlp' is not allowed: the gate reads a std, which the "
                "MLP novice does not write; use gate=random, beta_mixture, always or never, or novice=gp or ensemble."
            )
        if pixels:
            check_encoder_frames(self.encoder, self.env)
            if isinstance(novice, GPNoviceConfig):
                check_gp_buffers(self.gp_novice, self.env)
        gp = self.gp_novice
        if getattr(self.gate, "reads_heldout", False) and gp is not None and gp.max_exact_points is not None:
            raise ValueError(
                f"gate.prior=heldout with novice.max_exact_points={gp.max_exact_points!r} is not allowed: the held-out "
                "reference std comes from the exact GP's leave-one-out predictions, which a sparse GP does not have. "
                "Set novice.max_exact_points=null or gate.prior=total."
            )

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        if isinstance(out["env"].get("crop"), tuple):
            out["env"]["crop"] = list(out["env"]["crop"])
        return out

