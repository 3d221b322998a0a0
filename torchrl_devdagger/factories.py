"""Small ``make_*`` factories: one component each, from a typed config (or a plain mapping of one group).

A recipe builds its run from a :class:`~torchrl_devdagger.config.RecipeConfig` with these; every
check of a field is in the config classes (:mod:`torchrl_devdagger.config`), so a bad option fails
when the config is built, before any work.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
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
from torchrl_devdagger.config.task import TaskConfig
from torchrl_devdagger.config.recipe import ENSEMBLE_PIXELS_ERROR, check_encoder_frames, check_gp_buffers
from torchrl_devdagger.dagger import (
    EnsembleLearner,
    ExpertQueryTransform,
    FleetGate,
    PacedGate,
    GPLearner,
    LabelBudgetGate,
    LabelledReplayBuffer,
    MLPLearner,
    NoviceLearner,
    StateEstimateLearner,
    WarmupGate,
    flip_width,
    split_budget,
    make_gate as build_gate,
)
from torchrl_devdagger.envs import make_cartpole_env, mirror_action_planes
from torchrl_devdagger.envs.interface import TaskInterface, probe_task
from torchrl_devdagger.envs.task_env import locate, make_gym_env, make_user_env
from torchrl_devdagger.experts import RetryingExpert, make_expert as build_expert
from torchrl_devdagger.modules import EncoderEnsemble, FeatureScaling, GPPolicy, PixelEncoder, make_encoder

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
    "make_task_env",
    "make_training_env",
    "probe",
    "make_training_env_fns",
    "make_success_fn",
    "training_env_seeds",
]

#: Evaluation seeds live far from training seeds (a training run of seed s uses env seeds s or 1000 s + i).
EVAL_SEED_OFFSET = 1_000_000
#: Held-out states of the calibration diagnostics: seeds disjoint from training and evaluation.
CALIBRATION_SEED_OFFSET = 2_000_000


RESUME_SEED_STRIDE = 7919  # the env seeds of a run's r-th resume from an episode start: shifted by r strides


def training_env_seeds(seed: int, num_envs: int = 1, resumes: int = 0) -> list[int]:
    """The env seeds of a training run of seed ``seed``: ``[seed]`` alone, ``1000 * seed + i`` for N envs.

    ``resumes``: the run's resumes from an episode start so far; each shifts the seeds by ``RESUME_SEED_STRIDE``,
    so that the envs of a resumed run do not replay the initial states of the run's first episodes.
    """
    shift = RESUME_SEED_STRIDE * int(resumes)
    return [int(seed) + shift] if num_envs == 1 else [1000 * int(seed) + i + shift for i in range(num_envs)]


def eval_seeds(seed: int, episodes: int, offset: int = EVAL_SEED_OFFSET) -> list[int]:
    """The evaluation seeds of training seed ``seed``: disjoint from every training seed."""
    return [offset + 1000 * int(seed) + i for i in range(int(episodes))]


def make_expert(cfg: ExpertConfig | Mapping | None = None, task: TaskConfig | Mapping | None = None):
    """The task's expert (``expert.name`` if set, else ``task.expert``); with a timeout or retries, wrapped in a
    :class:`~torchrl_devdagger.experts.RetryingExpert`.

    ``task.expert`` is a shipped expert's name or ``{_target_: module.callable, **kwargs}``: your factory,
    called with those keyword arguments, returning a TensorDict module.
    """
    cfg, task = ExpertConfig.from_dict(cfg), TaskConfig.from_dict(task)
    spec = cfg.name if cfg.name is not None else task.expert
    if isinstance(spec, Mapping):
        kwargs = {k: v for k, v in spec.items() if k != "_target_"}
        expert = locate(spec["_target_"], "task.expert._target_")(**kwargs)
        if not callable(expert):
            raise TypeError(f"task.expert._target_={spec['_target_']!r} returned a {type(expert).__name__}, not a TensorDict module.")
    elif spec in ("pid", "pd", "lqr"):
        expert = build_expert(spec, action_type="continuous" if task.continuous_cartpole else "discrete")
    else:
        expert = build_expert(spec)
    if cfg.timeout_s is None and cfg.retries == 0:
        return expert
    return RetryingExpert(expert, timeout_s=cfg.timeout_s, retries=cfg.retries)


def make_gate(cfg: GateConfig | Mapping | None = None, *, seed: int = 0, label_budget: int | None = None,
              action_mapping: str | None = None, total_steps: int | None = None):
    """The gate of the ``gate`` group: ``LabelBudgetGate(WarmupGate(FleetGate(gate, fleet_budget), warmup_steps),
    label_budget)`` where those are set (``label_budget``: ``collector.label_budget``, a worker's share on workers),
    with ``PacedGate(gate, label_budget, total_steps)`` in place of the fleet gate for ``gate.pace=true``
    (``total_steps``: the env-steps this gate sees, ``collector.total_frames`` or a worker's share).
    ``action_mapping``: the task's (:func:`probe`), for ``gate=decision`` and ``gate=oracle`` with ``gate.mapping=null``."""
    cfg = gate_config(cfg)
    options = cfg.gate_kwargs()
    if cfg.name in ("beta_mixture", "random"):
        options["seed"] = seed
    if cfg.name in ("decision", "oracle") and options["mapping"] is None:
        if action_mapping is None:
            raise ValueError(f"gate={cfg.name} with gate.mapping=null needs the task's action mapping: pass "
                             "make_gate(..., action_mapping=probe(task).action_mapping), or set gate.mapping.")
        options["mapping"] = action_mapping
    gate = build_gate(cfg.name, **options)
    if cfg.pace:
        if label_budget is None or total_steps is None:
            raise ValueError("gate.pace=true needs a label budget to spend: set collector.label_budget (make_gate(..., "
                             "label_budget=K, total_steps=collector.total_frames)).")
        if label_budget > 0:
            gate = PacedGate(gate, label_budget, total_steps, slack=cfg.pace_slack, integral=cfg.pace_integral)
    if cfg.fleet_budget is not None:
        gate = FleetGate(gate, cfg.fleet_budget)
    if cfg.warmup_steps > 0:
        gate = WarmupGate(gate, cfg.warmup_steps)
    return LabelBudgetGate(gate, label_budget) if label_budget is not None else gate


def make_feature(name: Any) -> FeatureScaling | None:
    """The state feature step: a cart-pole name (``"paper"``, ``"state"``, see :data:`~torchrl_devdagger.config.novice.FEATURES`),
    ``{"indices": [...], "scales": [...]}``, or ``None`` (no feature step: the observation as it is)."""
    if name is None:
        return None
    indices, scales = FEATURES[name] if isinstance(name, str) else (name["indices"], name["scales"])
    return FeatureScaling(indices, scales)


def make_pixel_encoder(cfg: EncoderConfig | Mapping | None, env: EnvConfig, state_dim: int = 2,
                       action_planes: int = 1) -> PixelEncoder:
    """The CNN of a visual novice (the ``encoder`` group) for the frames of ``env``; ``state_dim``: the size of the
    state-regression head's target (used when ``encoder.state_weight > 0``); ``action_planes``: the entries of the
    env's action, the planes ``env.previous_action`` appends (``TaskInterface.action_size``)."""
    cfg = EncoderConfig.from_dict(cfg)
    check_encoder_frames(cfg, env)
    return PixelEncoder(
        cfg.latent_dim,
        in_channels=env.novice_pixel_shape(action_planes)[0],
        image_size=env.frame_size,
        blocks=cfg.blocks,
        channels=cfg.channels,
        architecture=cfg.architecture,
        state_head_dim=state_dim if cfg.state_weight > 0 else 0,
        frame_differences=cfg.frame_differences,
        frames=env.frames,
    )


def probe(task: TaskConfig | Mapping | None = None, env: EnvConfig | Mapping | None = None, expert=None) -> TaskInterface:
    """The task's :class:`~torchrl_devdagger.envs.interface.TaskInterface`, from one reset of a state env and one
    expert call (``expert``: default a fresh :func:`make_expert` of the task; a stateful expert is changed by the
    call, so do not pass the one the run will query); the probe env is closed."""
    task = TaskConfig.from_dict(task)
    state_env = make_task_env(task, EnvConfig.from_dict({**as_dict(env), "from_pixels": False}), seed=0, max_steps=10)
    try:
        return probe_task(state_env, make_expert(None, task) if expert is None else expert, task.in_keys)
    finally:
        state_env.close(raise_if_closed=False)


def as_dict(cfg: Any) -> dict[str, Any]:
    """A config (dataclass or mapping, or ``None``) as a plain dict."""
    if cfg is None:
        return {}
    return cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)


def make_learner(
    novice: Any = None,
    *,
    env: EnvConfig | Mapping | None = None,
    encoder: EncoderConfig | Mapping | None = None,
    task: TaskConfig | Mapping | None = None,
    interface: TaskInterface | None = None,
    device=None,
    seed: int = 0,
    gate: GateConfig | Mapping | None = None,
) -> NoviceLearner:
    """The novice of the ``novice`` group (``kind``: gp, mlp or ensemble) for the task ``task`` (default cart-pole).

    Its outputs and action mapping follow the task (``interface``, default :func:`probe`): one output and
    ``loc > 0`` for cart-pole's command, K outputs and their argmax for K discrete actions, one output per
    dimension of a continuous action. Its features are ``novice.features`` or the task's; it mirrors labels
    where ``novice.mirror`` says (``null``: where the task has a symmetry). A visual run
    (``env.from_pixels``) reads ``"pixels"``: the GP's feature step is the CNN of the ``encoder`` group,
    trained with the GP (deep kernel learning), ``novice.pixels`` overrides the GP's options, and the mirror
    is a left-right flip of the frames. ``gate`` (the run's ``gate`` group, optional): a GP novice also writes
    what that gate reads beyond the std and the prior stds (the held-out reference of ``gate.prior=heldout``).
    """
    novice, env, task = novice_config(novice), EnvConfig.from_dict(env), TaskConfig.from_dict(task)
    heldout = gate_config(gate).novice_keys() if gate is not None else {}
    interface = probe(task, env) if interface is None else interface
    mapping, action_dim = interface.action_mapping, interface.action_dim
    pixels = env.from_pixels
    in_key = "pixels" if pixels else task.in_keys[0]
    named = getattr(novice, "features", None)
    features = named if named is not None else task.features
    mirror = getattr(novice, "mirror", None)
    mirror = bool(task.symmetry is not None if mirror is None else mirror)
    state_feature = make_feature(features)
    planes = interface.action_size
    pixel_shape = env.novice_pixel_shape(planes)
    mirror_frames = mirror_action_planes(planes) if env.previous_action else flip_width

    def state_inputs() -> tuple[Any, int]:
        dim = state_feature.out_features if state_feature is not None else int(interface.obs_shape[-1])
        return state_feature, dim

    if isinstance(novice, EnsembleNoviceConfig):
        if pixels:
            raise ValueError(ENSEMBLE_PIXELS_ERROR)
        feature, input_dim = state_inputs()
        return EnsembleLearner(
            input_dim, action_dim, feature=feature, members=novice.members, num_cells=novice.num_cells,
            epochs=novice.epochs, lr=novice.lr, mirror=mirror, seed=seed, action_mapping=mapping, in_key=in_key,
        )
    aux_dim = state_inputs()[1]
    if isinstance(novice, MLPNoviceConfig):  # from pixels: the MLP on the encoder's latents
        if pixels and EncoderConfig.from_dict(encoder).objective == "state_estimate":
            raise ValueError(
                "encoder.objective=state_estimate needs a GP novice (novice=gp): the state-estimate novice is a GP "
                f"on the estimated state; novice.kind={novice.kind!r} trains its encoder with the novice."
            )
        if pixels:
            feature = make_pixel_encoder(encoder, env, aux_dim, planes)
            input_dim = feature.latent_dim
        else:
            feature, input_dim = state_inputs()
        return MLPLearner(
            input_dim, action_dim, feature=feature, num_cells=novice.num_cells, epochs=novice.epochs, lr=novice.lr,
            action_mapping=mapping, in_key=in_key,
        )
    encoder = EncoderConfig.from_dict(encoder)
    if pixels and encoder.objective == "state_estimate":
        return _state_estimate_learner(novice, env, encoder, state_feature, int(interface.obs_shape[-1]), mapping,
                                       action_dim, mirror, device, seed, planes, pixel_shape, mirror_frames, heldout)
    gp_cfg = novice.for_pixels() if pixels else novice
    learner_options: dict[str, Any] = {}
    if pixels:
        check_gp_buffers(gp_cfg, env, planes)
        feature = make_pixel_encoder(encoder, env, aux_dim, planes)
        input_dim, obs_shape = feature.latent_dim, pixel_shape
        if encoder.state_weight > 0:
            learner_options.update(aux_key="observation", aux_transform=state_feature)
        if encoder.ssl_weight > 0:
            learner_options["pairs_key"] = ("next", "pixels")
        learner_options.update(
            mirror_inputs=mirror_frames, train_feature=encoder.train_feature, feature_growth=encoder.feature_growth,
            feature_fit_options=encoder.fit_options().to_dict(),
        )
    else:
        (feature, input_dim), obs_shape = state_inputs(), interface.obs_shape
    gp = GPPolicy(
        input_dim, action_dim, in_keys=[in_key], feature=feature, obs_shape=obs_shape, device=device,
        config=gp_cfg.gp_options().replace(action_mapping=mapping), **heldout,
    )
    return GPLearner(gp, condition_online=gp_cfg.condition_online, mirror=mirror, **learner_options)


def _float64(state):
    """The state observation as it is (float64): the targets of a state estimate without a feature step."""
    return state.to(torch.float64)


def _state_estimate_learner(novice: GPNoviceConfig, env: EnvConfig, encoder: EncoderConfig, state_feature,
                            obs_dim: int, mapping: str, action_dim: int, mirror: bool, device,
                            seed: int, planes: int, pixel_shape: tuple[int, ...],
                            mirror_frames: Callable, heldout: dict[str, str]) -> StateEstimateLearner:
    """The GP on the state a CNN estimates from the frames (``encoder.objective=state_estimate``): the state
    novice's GP options (``novice.pixels`` gives only the capacity; ``novice.estimate`` overrides them) on the encoder's estimate of the task's
    state feature (without one, of the whole state observation)."""
    state_dim = state_feature.out_features if state_feature is not None else obs_dim
    gp_cfg = novice.for_estimate()
    check_gp_buffers(gp_cfg, env, planes)
    feature = make_pixel_encoder(dataclasses.replace(encoder, latent_dim=state_dim, state_weight=0.0), env, action_planes=planes)
    if encoder.members > 1:
        feature = EncoderEnsemble([feature] + [make_encoder(feature.config()) for _ in range(encoder.members - 1)])
    gp = GPPolicy(
        state_dim, action_dim, in_keys=["pixels"], feature=feature, obs_shape=pixel_shape, device=device,
        config=gp_cfg.gp_options().replace(action_mapping=mapping), **heldout,
    )
    return StateEstimateLearner(
        gp, state_transform=state_feature if state_feature is not None else _float64, max_frames=encoder.max_frames, estimator_options=encoder.estimator_options(),
        **encoder.estimator_schedule(),
        seed=seed, train_feature=encoder.train_feature, feature_growth=encoder.feature_growth,
        bootstrap=encoder.bootstrap, condition_online=gp_cfg.condition_online, mirror=mirror,
        mirror_inputs=mirror_frames,
    )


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
    keys = [input_key, "observation"] if input_key == "pixels" else [input_key]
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


def make_task_env(
    task: TaskConfig | Mapping | None = None,
    env: EnvConfig | Mapping | None = None,
    *,
    seed: int | None = None,
    max_steps: int = 500,
    random_action_prob: float = 0.0,
) -> EnvBase:
    """One env of the task, observed as the ``env`` group says (state, or stacked frames).

    Cart-pole is :func:`~torchrl_devdagger.envs.make_cartpole_env`; another gymnasium id is
    :func:`~torchrl_devdagger.envs.task_env.make_gym_env`; ``task.env._target_`` is your factory, through
    :func:`~torchrl_devdagger.envs.task_env.make_user_env` (a ``StepCounter`` is added if missing).

    Examples:
        >>> env = make_task_env({"name": "pendulum", "env": {"id": "Pendulum-v1"}, "expert": "pendulum_swingup",
        ...                      "features": None, "symmetry": None, "metric": "return"}, seed=0, max_steps=200)
        >>> env.rollout(5)["observation"].shape
        torch.Size([5, 3])
    """
    task, env = TaskConfig.from_dict(task), EnvConfig.from_dict(env)
    options = dict(max_steps=max_steps, random_action_prob=random_action_prob, seed=seed, on_nonfinite=env.on_nonfinite)
    if task.is_cartpole:
        return make_cartpole_env(continuous=task.continuous_cartpole, **options, **{
            k: v for k, v in env.env_kwargs().items() if k != "on_nonfinite"})
    pixels = dict(from_pixels=env.from_pixels, frame_size=env.frame_size, frames=env.frames,
                  previous_action=env.previous_action)
    if task.custom_env:
        kwargs = {k: v for k, v in task.env.items() if k != "_target_"}
        return make_user_env(task.env["_target_"], factory_kwargs=kwargs, **pixels, **options)
    gym_kwargs = {k: v for k, v in task.env.items() if k != "id"}
    if env.from_pixels:
        gym_kwargs.setdefault("render_mode", "rgb_array")
    return make_gym_env(task.env["id"], gym_kwargs=gym_kwargs, device=env.device, **pixels, **options)


def make_training_env(
    cfg: RecipeConfig,
    expert,
    gate,
    *,
    seeds: list[int] | None = None,
    on_label: Callable | None = None,
    interface: TaskInterface | None = None,
) -> EnvBase:
    """The collection env of a run: the task's env at the protocol's cap, then the expert-query transform.

    With ``collector.num_envs > 1`` it is a fleet: a :class:`~torchrl.envs.SerialEnv` of copies, each
    with its own seed and step counter, and the query transform once over the batch (the gate sees
    the envs of a step together). ``seeds`` (default :func:`training_env_seeds`) are the envs' seeds.
    ``collector.random_action_prob`` replaces the executed action by a uniform random one that often
    (DART-style noise); labels stay the expert's. ``interface`` (default :func:`probe`) gives the
    label's shape.
    """
    num_envs = cfg.collector.num_envs if seeds is None else len(seeds)
    seeds = training_env_seeds(cfg.seed, num_envs) if seeds is None else [int(s) for s in seeds]
    options = dict(max_steps=cfg.protocol.max_steps, random_action_prob=cfg.collector.random_action_prob)
    if num_envs == 1:
        env = make_task_env(cfg.task, cfg.env, seed=seeds[0], **options)
    else:
        env = TransformedEnv(SerialEnv(num_envs, [functools.partial(make_task_env, cfg.task, cfg.env, seed=s, **options) for s in seeds]))
    interface = probe(cfg.task, cfg.env, make_expert(cfg.expert, cfg.task)) if interface is None else interface
    env.append_transform(
        ExpertQueryTransform(expert, gate, execute_expert=cfg.collector.execute_expert, label_shape=interface.label_shape,
                             on_label=on_label)
    )
    return env


def _worker_env(cfg: dict[str, Any], seeds: list[int], gate_seed: int, label_budget: int | None = None) -> EnvBase:
    cfg = RecipeConfig.from_dict(cfg)
    interface = probe(cfg.task, cfg.env)
    gate = make_gate(cfg.gate, seed=gate_seed, label_budget=label_budget, action_mapping=interface.action_mapping,
                     total_steps=cfg.total_frames // cfg.collector.num_workers)
    return make_training_env(cfg, make_expert(cfg.expert, cfg.task), gate, seeds=seeds, interface=interface)


def make_training_env_fns(cfg: RecipeConfig, *, resumes: int = 0) -> list[Callable[[], EnvBase]]:
    """One picklable env factory per collector worker (``collector.num_workers``).

    Worker ``w`` builds :func:`make_training_env` with its own expert and gate over
    ``collector.num_envs`` envs, seeded with its share of the seeds of a fleet of all the run's envs
    (:func:`training_env_seeds`, ``resumes`` included), a gate seed ``1000 * seed + w``, and its share of
    ``collector.label_budget`` (:func:`~torchrl_devdagger.dagger.split_budget`).
    """
    workers, per_worker = cfg.collector.num_workers, cfg.collector.num_envs
    plain = cfg.to_dict()
    all_seeds = training_env_seeds(cfg.seed, workers * per_worker, resumes)
    budget = cfg.collector.label_budget
    budgets = split_budget(budget, workers) if budget is not None else [None] * workers
    return [
        functools.partial(_worker_env, plain, seeds=all_seeds[w * per_worker:(w + 1) * per_worker], gate_seed=1000 * cfg.seed + w,
                          label_budget=budgets[w])
        for w in range(workers)
    ]


def make_eval_env_fn(cfg: RecipeConfig, *, from_pixels: bool | None = None) -> Callable[[int], EnvBase]:
    """``seed -> env`` for evaluation: the task's env at the protocol's cap and evaluation noise
    (``from_pixels``: override ``env.from_pixels``, e.g. ``False`` for the expert's state env)."""
    env = cfg.env if from_pixels is None else cfg.env.replace(from_pixels=from_pixels)
    return functools.partial(_eval_env, cfg.task, env, cfg.protocol.max_steps, cfg.protocol.eval_random_action_prob)


def _eval_env(task: TaskConfig, env: EnvConfig, max_steps: int, random_action_prob: float, seed: int) -> EnvBase:
    return make_task_env(task, env, seed=seed, max_steps=max_steps, random_action_prob=random_action_prob)


def make_success_fn(task: TaskConfig | Mapping | None):
    """The task's success rule (``task.success``) as ``episode -> bool``, or ``None``."""
    from torchrl_devdagger.evaluation import metrics  # the evaluation package imports the factories' configs only

    task = TaskConfig.from_dict(task)
    if task.success is None:
        return None
    if task.success == "reached_goal":
        return metrics.success_reached_goal
    return metrics.success_return_at_least(task.success["return_at_least"])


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

