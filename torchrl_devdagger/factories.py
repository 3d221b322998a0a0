"""Small ``make_*`` factories: one component each, from a typed config (or a plain mapping of one group).

A recipe builds its run from a :class:`~torchrl_devdagger.config.RecipeConfig` with these; every
check of a field is in the config classes (:mod:`torchrl_devdagger.config`), so a bad option fails
when the config is built, before any work.
"""
from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from torchrl.envs import EnvBase, SerialEnv, TransformedEnv

from torchrl_devdagger.config import (
    DatasetConfig,
    EncoderConfig,
    EnvConfig,
    ExpertConfig,
    GateConfig,
    GPNoviceConfig,
    LoggerConfig,
    MLPNoviceConfig,
    EnsembleNoviceConfig,
    RecipeConfig,
    gate_config,
    novice_config,
)
from torchrl_devdagger.config.novice import FEATURES
from torchrl_devdagger.config.recipe import ENSEMBLE_PIXELS_ERROR, check_encoder_frames, check_gp_buffers
from torchrl_devdagger.dagger import (
    EnsembleLearner,
    ExpertQueryTransform,
    FleetGate,
    GPLearner,
    LabelledReplayBuffer,
    MLPLearner,
    NoviceLearner,
    WarmupGate,
    flip_width,
    make_gate as build_gate,
)
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import RetryingExpert, make_expert as build_expert
from torchrl_devdagger.modules import FeatureScaling, GPPolicy, PixelEncoder

__all__ = [
    "EVAL_SEED_OFFSET",
    "CALIBRATION_SEED_OFFSET",
    "eval_seeds",
    "make_dataset",
    "make_eval_env_fn",
    "make_expert",
    "make_feature",
    "make_gate",
    "make_learner",
    "make_logger",
    "make_pixel_encoder",
    "make_training_env",
    "make_training_env_fns",
    "training_env_seeds",
]

#: Evaluation seeds live far from training seeds (a training run of seed s uses env seeds s or 1000 s + i).
EVAL_SEED_OFFSET = 1_000_000
#: Held-out states of the calibration diagnostics: seeds disjoint from training and evaluation.
CALIBRATION_SEED_OFFSET = 2_000_000


def training_env_seeds(seed: int, num_envs: int = 1) -> list[int]:
    """The env seeds of a training run of seed ``seed``: ``[seed]`` alone, ``1000 * seed + i`` for N envs."""
    return [int(seed)] if num_envs == 1 else [1000 * int(seed) + i for i in range(num_envs)]


def eval_seeds(seed: int, episodes: int, offset: int = EVAL_SEED_OFFSET) -> list[int]:
    """The evaluation seeds of training seed ``seed``: disjoint from every training seed."""
    return [offset + 1000 * int(seed) + i for i in range(int(episodes))]


def make_expert(cfg: ExpertConfig | Mapping | None = None, *, continuous: bool = False):
    """The expert of the ``expert`` group; with a timeout or retries, wrapped in a :class:`~torchrl_devdagger.experts.RetryingExpert`."""
    cfg = ExpertConfig.from_dict(cfg)
    expert = build_expert(cfg.name, action_type="continuous" if continuous else "discrete")
    if cfg.timeout_s is None and cfg.retries == 0:
        return expert
    return RetryingExpert(expert, timeout_s=cfg.timeout_s, retries=cfg.retries)


def make_gate(cfg: GateConfig | Mapping | None = None, *, seed: int = 0):
    """The gate of the ``gate`` group: ``WarmupGate(FleetGate(gate, fleet_budget), warmup_steps)`` where those are set."""
    cfg = gate_config(cfg)
    options = cfg.gate_kwargs()
    if cfg.name in ("beta_mixture", "random"):
        options["seed"] = seed
    gate = build_gate(cfg.name, **options)
    if cfg.fleet_budget is not None:
        gate = FleetGate(gate, cfg.fleet_budget)
    return WarmupGate(gate, cfg.warmup_steps) if cfg.warmup_steps > 0 else gate


def make_feature(name: str) -> FeatureScaling:
    """The named state feature step (``"paper"`` or ``"state"``, see :data:`~torchrl_devdagger.config.novice.FEATURES`)."""
    indices, scales = FEATURES[name]
    return FeatureScaling(indices, scales)


def make_pixel_encoder(cfg: EncoderConfig | Mapping | None, env: EnvConfig) -> PixelEncoder:
    """The CNN of a visual novice (the ``encoder`` group) for the frames of ``env``."""
    cfg = EncoderConfig.from_dict(cfg)
    check_encoder_frames(cfg, env)
    return PixelEncoder(
        cfg.latent_dim,
        in_channels=env.obs_shape[0],
        image_size=env.frame_size,
        blocks=cfg.blocks,
        channels=cfg.channels,
        architecture=cfg.architecture,
        state_head_dim=len(FEATURES["paper"][0]) if cfg.state_weight > 0 else 0,
    )


def make_learner(
    novice: Any = None,
    *,
    env: EnvConfig | Mapping | None = None,
    encoder: EncoderConfig | Mapping | None = None,
    device=None,
    seed: int = 0,
) -> NoviceLearner:
    """The novice of the ``novice`` group (``kind``: gp, mlp or ensemble) for the env of ``env``.

    A visual run (``env.from_pixels``) reads ``"pixels"``: the GP's feature step is the CNN of the
    ``encoder`` group, trained with the GP (deep kernel learning), ``novice.pixels`` overrides the
    GP's options, and the mirror is a left-right flip of the frames.
    """
    novice, env = novice_config(novice), EnvConfig.from_dict(env)
    mapping = "identity" if env.continuous else "discrete"
    pixels = env.from_pixels
    in_key = env.input_key
    if isinstance(novice, EnsembleNoviceConfig):
        if pixels:
            raise ValueError(ENSEMBLE_PIXELS_ERROR)
        feature = make_feature(novice.features)
        return EnsembleLearner(
            feature.out_features, 1, feature=feature, members=novice.members, num_cells=novice.num_cells,
            epochs=novice.epochs, lr=novice.lr, mirror=novice.mirror, seed=seed, action_mapping=mapping, in_key=in_key,
        )
    if isinstance(novice, MLPNoviceConfig):  # from pixels: the MLP on the encoder's latents
        feature = make_pixel_encoder(encoder, env) if pixels else make_feature(novice.features)
        input_dim = feature.latent_dim if pixels else feature.out_features
        return MLPLearner(
            input_dim, 1, feature=feature, num_cells=novice.num_cells, epochs=novice.epochs, lr=novice.lr,
            action_mapping=mapping, in_key=in_key,
        )
    gp_cfg = novice.for_pixels() if pixels else novice
    learner_options: dict[str, Any] = {}
    if pixels:
        check_gp_buffers(gp_cfg, env)
        encoder = EncoderConfig.from_dict(encoder)
        feature = make_pixel_encoder(encoder, env)
        input_dim = feature.latent_dim
        if encoder.state_weight > 0:
            learner_options.update(aux_key="observation", aux_transform=make_feature("paper"))
        if encoder.ssl_weight > 0:
            learner_options["pairs_key"] = ("next", "pixels")
        learner_options.update(
            mirror_inputs=flip_width, train_feature=encoder.train_feature, feature_growth=encoder.feature_growth,
            feature_fit_options=encoder.fit_options().to_dict(),
        )
    else:
        feature = make_feature(gp_cfg.features)
        input_dim = feature.out_features
    gp = GPPolicy(
        input_dim, 1, in_keys=[in_key], feature=feature, obs_shape=env.obs_shape, device=device,
        config=gp_cfg.gp_options().replace(action_mapping=mapping),
    )
    return GPLearner(gp, condition_online=gp_cfg.condition_online, mirror=gp_cfg.mirror, **learner_options)


def make_dataset(
    cfg: DatasetConfig | Mapping | None = None,
    *,
    input_key: str = "observation",
    total_frames: int | None = None,
    extra_keys: tuple = (),
    learner: NoviceLearner | None = None,
    labels_between_refits: int | None = None,
) -> LabelledReplayBuffer:
    """The aggregated dataset of the ``dataset`` group.

    It stores the novice's input entry and, for a visual novice, the ground-truth state beside the
    frames (for an auxiliary loss and the diagnostics; the novice never reads it), and any
    ``extra_keys``. ``max_size: null`` sizes it to ``total_frames``; a larger ``max_size`` is lowered to
    it. With ``learner`` and ``labels_between_refits`` a GP novice's capacity is checked against the cap.

    Examples:
        >>> dataset = make_dataset({"max_size": 2000, "when_full": "drop_oldest"}, total_frames=100_000)
        >>> dataset.max_size, dataset.when_full
        (2000, 'drop_oldest')
    """
    cfg = DatasetConfig.from_dict(cfg)
    keys = [input_key] if input_key == "observation" else [input_key, "observation"]
    keys += [k for k in extra_keys if k not in keys]
    if cfg.max_size is None:
        max_size = total_frames if total_frames is not None else 5000
    else:
        max_size = cfg.max_size if total_frames is None else min(cfg.max_size, total_frames)
    if learner is not None and labels_between_refits is not None and hasattr(learner, "check_capacity"):
        try:
            learner.check_capacity(max_size, labels_between_refits, total_frames)
        except ValueError as err:
            if cfg.max_size is None:
                raise ValueError(
                    f"{err} (dataset.max_size=null: the run's total_frames={total_frames} rows, from collector.total_frames "
                    "or protocol.train_frames.)"
                ) from err
            raise
    return LabelledReplayBuffer(max_size=max_size, input_keys=keys, label_mode=cfg.label_mode, when_full=cfg.when_full)


def make_training_env(
    cfg: RecipeConfig,
    expert,
    gate,
    *,
    seeds: list[int] | None = None,
    on_label: Callable | None = None,
) -> EnvBase:
    """The collection env of a run: cart-pole at the protocol's cap, then the expert-query transform.

    With ``collector.num_envs > 1`` it is a fleet: a :class:`~torchrl.envs.SerialEnv` of copies, each
    with its own seed and step counter, and the query transform once over the batch (the gate sees
    the envs of a step together). ``seeds`` (default :func:`training_env_seeds`) are the envs' seeds.
    ``collector.random_action_prob`` replaces the executed action by a uniform random one that often
    (DART-style noise); labels stay the expert's commands.
    """
    num_envs = cfg.collector.num_envs if seeds is None else len(seeds)
    seeds = training_env_seeds(cfg.seed, num_envs) if seeds is None else [int(s) for s in seeds]
    options = dict(max_steps=cfg.protocol.max_steps, random_action_prob=cfg.collector.random_action_prob, **cfg.env.env_kwargs())
    if num_envs == 1:
        env = make_cartpole_env(seed=seeds[0], **options)
    else:
        env = TransformedEnv(SerialEnv(num_envs, [functools.partial(make_cartpole_env, seed=s, **options) for s in seeds]))
    label_shape = (1,)
    env.append_transform(
        ExpertQueryTransform(expert, gate, execute_expert=cfg.collector.execute_expert, label_shape=label_shape, on_label=on_label)
    )
    return env


def _worker_env(cfg: dict[str, Any], seeds: list[int], gate_seed: int) -> EnvBase:
    cfg = RecipeConfig.from_dict(cfg)
    return make_training_env(cfg, make_expert(cfg.expert, continuous=cfg.env.continuous), make_gate(cfg.gate, seed=gate_seed), seeds=seeds)


def make_training_env_fns(cfg: RecipeConfig) -> list[Callable[[], EnvBase]]:
    """One picklable env factory per collector worker (``collector.num_workers``).

    Worker ``w`` builds :func:`make_training_env` with its own expert and gate over
    ``collector.num_envs`` envs, seeded with its share of the seeds of a fleet of all the run's envs,
    and a gate seed ``1000 * seed + w``.
    """
    workers, per_worker = cfg.collector.num_workers, cfg.collector.num_envs
    plain = cfg.to_dict()
    all_seeds = training_env_seeds(cfg.seed, workers * per_worker)
    return [
        functools.partial(_worker_env, plain, seeds=all_seeds[w * per_worker:(w + 1) * per_worker], gate_seed=1000 * cfg.seed + w)
        for w in range(workers)
    ]


def make_eval_env_fn(cfg: RecipeConfig) -> Callable[[int], EnvBase]:
    """``seed -> env`` for evaluation: the protocol's cap and evaluation noise."""
    options = dict(max_steps=cfg.protocol.max_steps, random_action_prob=cfg.protocol.eval_random_action_prob, **cfg.env.env_kwargs())

    def make(seed: int) -> EnvBase:
        return make_cartpole_env(seed=seed, **options)

    return make


def make_logger(cfg: LoggerConfig | Mapping | None, run_dir: str | Path, state: Mapping[str, Any] | None = None):
    """A TorchRL logger writing under ``run_dir/logs`` (``backend``: csv, tensorboard, wandb, or none: ``None``)."""
    from torchrl.record.loggers import get_logger

    cfg = LoggerConfig.from_dict(cfg)
    if cfg.backend == "none":
        return None
    if cfg.backend == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError as err:
            raise ImportError('logger=tensorboard needs tensorboard: pip install "torchrl-devdagger[tensorboard]".') from err
    return get_logger(cfg.backend, logger_name=str(Path(run_dir) / "logs"), experiment_name=cfg.exp_name, state_dict=state)

