"""Small ``make_*`` factories from plain config values, shared by the recipes.

Each takes the values of one config group (a ``dict`` or an omegaconf ``DictConfig``), checks
them (a bad option raises a ``ValueError`` naming the field before any work starts), and
builds one component.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_positive, check_probability
from torchrl_devdagger.dagger import (
    GATES,
    LABEL_MODES,
    EnsembleLearner,
    ExpertQueryTransform,
    FleetGate,
    GPLearner,
    LabelledReplayBuffer,
    MLPLearner,
    NoviceLearner,
    TRAIN_FEATURE_SCHEDULES,
    WarmupGate,
    flip_width,
    make_gate,
)
from torchrl_devdagger.dagger.dataset import WHEN_FULL
from torchrl_devdagger.envs import ENV_NAMES, NONFINITE_MODES, make_env
from torchrl_devdagger.evaluation import Protocol
from torchrl_devdagger.experts import EXPERTS, CartPoleExpert, RetryingExpert, make_expert
from torchrl_devdagger.modules import FeatureScaling, GPPolicy

__all__ = [
    "FEATURES",
    "check_config",
    "make_expert_from_config",
    "make_feature",
    "make_gate_from_config",
    "make_learner",
    "make_protocol",
    "make_training_env",
    "make_training_env_fns",
    "num_envs_option",
    "workers_options",
    "training_env_seeds",
    "make_eval_env_fn",
    "make_dataset",
    "make_encoder",
    "env_options",
    "collection_budget",
    "novice_input_key",
]

# Named feature steps of the cart-pole state [x, x_dot, theta, theta_dot].
FEATURES = {
    "paper": ([2, 3], [100.0, 10.0]),  # the authors' code: theta * 100, theta_dot * 10
    "state": ([0, 1, 2, 3], [1.0, 1.0, 100.0, 10.0]),  # the full state, angles scaled as above
}


def _group(name: str, cfg: Any) -> dict[str, Any]:
    """A config group as a plain dict (``None`` is empty), or a ``ValueError`` naming the group."""
    if cfg is None:
        return {}
    if not isinstance(cfg, Mapping):
        raise ValueError(
            f"{name}={cfg!r} is not allowed: the {name} group is a mapping of options (e.g. {name}.<field>=<value> "
            f"overrides), not a {type(cfg).__name__}."
        )
    return dict(cfg)


def _get(cfg: Mapping[str, Any] | None, key: str, default: Any = None) -> Any:
    if cfg is None:
        return default
    value = cfg.get(key, default)
    return default if value is None else value


def make_protocol(cfg: Mapping[str, Any]) -> Protocol:
    """A :class:`Protocol` from the ``protocol`` config group."""
    cfg = _group("protocol", cfg)
    return Protocol(
        name=check_choice("protocol.name", _get(cfg, "name"), ("paper", "standard")),
        max_steps=check_int("protocol.max_steps", _get(cfg, "max_steps"), minimum=1),
        eval_random_action_prob=check_probability(
            "protocol.eval_random_action_prob", _get(cfg, "eval_random_action_prob", 0.0)
        ),
        eval_episodes=check_int("protocol.eval_episodes", _get(cfg, "eval_episodes"), minimum=1),
        train_frames=check_int("protocol.train_frames", _get(cfg, "train_frames"), minimum=1),
        bc_demo_steps=check_int("protocol.bc_demo_steps", _get(cfg, "bc_demo_steps"), minimum=1),
        visual_bc_demo_steps=check_int("protocol.visual_bc_demo_steps", _get(cfg, "visual_bc_demo_steps", 1000), minimum=1),
    )


BUDGET_NAMES = ("bc_demo",)


def collection_budget(cfg: Mapping[str, Any], protocol: Protocol) -> tuple[int, int]:
    """``(total_frames, refit_every)`` of a run from its ``collector`` group.

    ``total_frames: null`` is the protocol's ``train_frames``; ``bc_demo`` (for either field) is
    the protocol's demonstration budget, ``bc_demo_steps`` for a state novice and
    ``visual_bc_demo_steps`` for a visual one.
    """
    collector = _group("collector", cfg.get("collector"))
    demo = protocol.visual_bc_demo_steps if env_options(cfg.get("env"))["from_pixels"] else protocol.bc_demo_steps

    def resolve(field: str, default: int) -> int:
        value = collector.get(field)
        if value is None:
            return default
        if isinstance(value, str):
            check_choice(f"collector.{field}", value, BUDGET_NAMES)
            return demo
        return check_int(f"collector.{field}", value, minimum=1)

    total = resolve("total_frames", protocol.train_frames)
    return total, resolve("refit_every", 30)


def make_feature(name: str) -> FeatureScaling:
    """The named feature step (``"paper"`` or ``"state"``)."""
    indices, scales = FEATURES[check_choice("novice.features", name, FEATURES)]
    return FeatureScaling(indices, scales)


def novice_input_key(env_cfg: Mapping[str, Any] | None) -> str:
    """The entry the novice reads: ``"pixels"`` for a visual run, ``"observation"`` (the state) otherwise."""
    return "pixels" if env_options(env_cfg)["from_pixels"] else "observation"


ENCODER_FIT_OPTIONS = (
    "feature_lr", "gp_lr", "weight_decay", "max_iterations", "batch_size", "patience", "min_delta", "state_weight", "ssl_weight",
)


ENCODER_FIELDS = ("architecture", "latent_dim", "blocks", "channels", "train_feature", "feature_growth", *ENCODER_FIT_OPTIONS)


def make_encoder(cfg: Mapping[str, Any] | None, *, in_channels: int, frame_size: int):
    """The CNN encoder of a visual novice from the ``encoder`` config group."""
    from torchrl_devdagger.modules.encoders import PixelEncoder

    cfg = _group("encoder", cfg)
    state_weight = _non_negative("encoder.state_weight", _get(cfg, "state_weight", 0.0), "0 switches the auxiliary state head off")
    frame_size = check_int("env.frame_size", frame_size, minimum=1)
    # each block halves the resolution (PixelEncoder loops over the blocks: bound them before it does)
    most_blocks = max(1, frame_size.bit_length() - 1)
    blocks = check_int("encoder.blocks", _get(cfg, "blocks", 4), minimum=1, maximum=most_blocks)
    channels = check_int("encoder.channels", _get(cfg, "channels", 6), minimum=1, maximum=MAX_ENCODER_WIDTH)
    side = frame_size >> blocks
    if channels * side * side > MAX_ENCODER_FEATURES:
        raise ValueError(
            f"env.frame_size={frame_size} with encoder.blocks={blocks} and encoder.channels={channels} gives "
            f"{channels * side * side} flattened conv features, more than {MAX_ENCODER_FEATURES}: the first linear layer "
            "would not fit in memory. Lower env.frame_size or encoder.channels, or raise encoder.blocks."
        )
    return PixelEncoder(
        check_int("encoder.latent_dim", _get(cfg, "latent_dim", 4), minimum=1, maximum=MAX_ENCODER_WIDTH),
        in_channels=in_channels,
        image_size=frame_size,
        blocks=blocks,
        channels=channels,
        architecture=check_choice("encoder.architecture", _get(cfg, "architecture", "plain"), ("plain", "spectral_residual")),
        state_head_dim=len(FEATURES["paper"][0]) if state_weight > 0 else 0,
    )


def _non_negative(name: str, value: Any, meaning: str = "") -> float:
    """``value`` as a finite float >= 0 (a ``ValueError`` naming ``name`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}={value!r} is not allowed: it must be a finite number >= 0" + (f" ({meaning})." if meaning else "."))
    return float(value)


MAX_GP_CAPACITY = 1_000_000  # the GP's buffers are allocated in full at construction
MAX_GP_BUFFER_BYTES = 32 << 30  # the GP's observation buffer (capacity x frame stack, float32)
MAX_FRAMES = 16  # env.frames, for a visual novice
MAX_FRAME_SIZE = 1024  # env.frame_size, for a visual novice
MAX_LAYER_WIDTH = 4096  # hidden units of one MLP layer
MAX_MEMBERS = 100
MAX_ENCODER_WIDTH = 1024  # encoder.latent_dim and encoder.channels
MAX_ENCODER_FEATURES = 1 << 20  # flattened conv features: channels * (frame_size / 2**blocks)**2


def _positive_numbers(name: str, value: Any) -> list[float]:
    """One positive finite number or a list of them, as a list of floats (a ``ValueError`` naming ``name`` otherwise)."""
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    if not values:
        raise ValueError(f"{name}={value!r} is not allowed: pass a number > 0 or a non-empty list of them.")
    return [check_positive(f"{name}[{i}]" if isinstance(value, (list, tuple)) else name, v) for i, v in enumerate(values)]


def _int_list(name: str, value: Any, *, maximum: int) -> list[int]:
    """A list of ints in ``[1, maximum]`` (a ``ValueError`` naming ``name`` otherwise)."""
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name}={value!r} is not allowed: pass a list of layer sizes, e.g. [64, 64].")
    return [check_int(f"{name}[{i}]", v, minimum=1, maximum=maximum) for i, v in enumerate(value)]


def _lengthscale_bounds(cfg: Mapping[str, Any]) -> tuple[float, float | None]:
    bounds = _get(cfg, "lengthscale_bounds", [1e-3, None])
    if not isinstance(bounds, (list, tuple)) or len(bounds) != 2:
        raise ValueError(f"novice.lengthscale_bounds={bounds!r}: pass [lower, upper] (upper may be null).")
    lower = check_positive("novice.lengthscale_bounds[0]", bounds[0])
    upper = None if bounds[1] is None else check_positive("novice.lengthscale_bounds[1]", bounds[1])
    if upper is not None and not upper > lower:
        raise ValueError(
            f"novice.lengthscale_bounds={list(bounds)!r} is not allowed: the upper bound must exceed the lower one "
            "(or be null for none)."
        )
    return lower, upper


def _gp_options(cfg: Mapping[str, Any]) -> dict[str, Any]:
    lower, upper = _lengthscale_bounds(cfg)
    target_scale = _get(cfg, "target_scale")
    prior = _get(cfg, "lengthscale_prior", "default")
    if prior not in ("default", "none"):
        raise ValueError(f"novice.lengthscale_prior={prior!r} is not allowed: choose one of 'default', 'none' (or null).")
    initial_lengthscale = _get(cfg, "initial_lengthscale")
    return dict(
        mean=check_choice("novice.mean", _get(cfg, "mean", "constant"), ("constant", "linear")),
        mean_bias=check_bool("novice.mean_bias", _get(cfg, "mean_bias", True)),
        input_normalization=check_choice(
            "novice.input_normalization", _get(cfg, "input_normalization", "data"), ("data", "none")
        ),
        target_scale=None if target_scale is None else check_positive("novice.target_scale", target_scale),
        initial_lengthscale=None if initial_lengthscale is None else _positive_numbers("novice.initial_lengthscale", initial_lengthscale),
        initial_noise=check_positive("novice.initial_noise", _get(cfg, "initial_noise", 1e-2)),
        lengthscale_lower_bound=lower,
        lengthscale_upper_bound=upper,
        lengthscale_prior=prior if prior != "none" else None,
        capacity=check_int("novice.capacity", _get(cfg, "capacity", 5000), minimum=1, maximum=MAX_GP_CAPACITY),
        fit_iterations=check_int("novice.fit_iterations", _get(cfg, "fit_iterations", 100), minimum=1),
        warm_fit_iterations=check_int("novice.warm_fit_iterations", _get(cfg, "warm_fit_iterations", 5), minimum=1),
        noise_lower_bound=check_positive("novice.noise_lower_bound", _get(cfg, "noise_lower_bound", 1e-4)),
        fit_subset=None if _get(cfg, "fit_subset") is None else check_int("novice.fit_subset", _get(cfg, "fit_subset"), minimum=16),
        max_exact_points=(
            None if _get(cfg, "max_exact_points") is None
            else check_int("novice.max_exact_points", _get(cfg, "max_exact_points"), minimum=1)
        ),
        inducing_points=check_int("novice.inducing_points", _get(cfg, "inducing_points", 512), minimum=1, maximum=MAX_GP_CAPACITY),
    )


NOVICE_KINDS = ("gp", "mlp", "ensemble")


def make_learner(
    cfg: Mapping[str, Any],
    *,
    discrete: bool = True,
    device=None,
    env_cfg: Mapping[str, Any] | None = None,
    encoder_cfg: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> NoviceLearner:
    """The novice from the ``novice`` config group: ``kind: gp``, ``kind: mlp`` or ``kind: ensemble``.

    ``kind: ensemble`` is an EnsembleDAgger-style :class:`~torchrl_devdagger.dagger.EnsembleLearner`
    (state inputs only); ``seed`` (the run's seed) seeds its initial weights and its bootstrap
    resamples.

    With ``env.from_pixels=true`` (``env_cfg``) the novice reads ``"pixels"``: the GP's feature
    step is the CNN encoder of the ``encoder`` group (trained with the GP, deep kernel learning),
    the options under ``novice.pixels`` override the state-based ones, the mirror is a left-right
    flip of the frames, and ``encoder.state_weight > 0`` adds the auxiliary state head.
    """
    cfg = _group("novice", cfg)
    kind = check_choice("novice.kind", _get(cfg, "kind", "gp"), NOVICE_KINDS)
    mapping = "discrete" if discrete else "identity"
    env = env_options(env_cfg)
    pixels = env["from_pixels"]
    if pixels and kind == "ensemble":
        raise ValueError(_ENSEMBLE_PIXELS)
    if pixels:
        overrides = _group("novice.pixels", cfg.pop("pixels", None))
        cfg.update(overrides)
        frames = check_int("env.frames", env["frames"], minimum=1, maximum=MAX_FRAMES)
        frame_size = check_int("env.frame_size", env["frame_size"], minimum=8, maximum=MAX_FRAME_SIZE)
        obs_shape = (3 * frames, frame_size, frame_size)
        feature = make_encoder(encoder_cfg, in_channels=3 * frames, frame_size=frame_size)
        input_dim = feature.latent_dim
    else:
        cfg.pop("pixels", None)
        feature = make_feature(_get(cfg, "features", "paper"))
        obs_shape, input_dim = (4,), feature.out_features
    in_key = "pixels" if pixels else "observation"
    if kind == "mlp":
        return MLPLearner(
            input_dim,
            1,
            feature=feature,
            num_cells=_int_list("novice.num_cells", _get(cfg, "num_cells", [64, 64]), maximum=MAX_LAYER_WIDTH),
            epochs=_get(cfg, "epochs", 300),
            lr=_get(cfg, "lr", 3e-3),
            action_mapping=mapping,
            in_key=in_key,
        )
    if kind == "ensemble":
        return EnsembleLearner(
            input_dim,
            1,
            feature=feature,
            members=check_int("novice.members", _get(cfg, "members", 5), minimum=2, maximum=MAX_MEMBERS),
            num_cells=_int_list("novice.num_cells", _get(cfg, "num_cells", [32, 32]), maximum=MAX_LAYER_WIDTH),
            epochs=_get(cfg, "epochs", 200),
            lr=_get(cfg, "lr", 3e-3),
            mirror=check_bool("novice.mirror", _get(cfg, "mirror", False)),
            seed=check_int("seed", seed, minimum=0),
            action_mapping=mapping,
            in_key=in_key,
        )
    gp_options = _gp_options(cfg)
    if pixels:
        size = gp_options["capacity"] * math.prod(obs_shape) * 4
        if size > MAX_GP_BUFFER_BYTES:
            raise ValueError(
                f"novice.capacity={gp_options['capacity']} frame stacks of shape {obs_shape} (env.frames={frames}, "
                f"env.frame_size={frame_size}) need {size / 2**30:.1f} GiB of GP buffers, more than "
                f"{MAX_GP_BUFFER_BYTES / 2**30:.0f} GiB (allocated in full at construction): lower novice.pixels.capacity, "
                "env.frame_size or env.frames."
            )
    gp = GPPolicy(
        input_dim,
        1,
        in_keys=[in_key],
        feature=feature,
        obs_shape=obs_shape,
        action_mapping=mapping,
        device=device,
        **gp_options,
    )
    learner_options: dict[str, Any] = {}
    if pixels:
        encoder_cfg = _group("encoder", encoder_cfg)
        fit_options = {k: encoder_cfg[k] for k in ENCODER_FIT_OPTIONS if encoder_cfg.get(k) is not None}
        state_weight = _non_negative("encoder.state_weight", fit_options.pop("state_weight", 0.0))
        if state_weight > 0:
            fit_options["state_weight"] = state_weight
            learner_options.update(aux_key="observation", aux_transform=make_feature("paper"))
        if _non_negative("encoder.ssl_weight", fit_options.get("ssl_weight", 0.0)) > 0:
            learner_options["pairs_key"] = ("next", "pixels")
        else:
            fit_options.pop("ssl_weight", None)
        learner_options.update(
            mirror_inputs=flip_width,
            train_feature=check_choice("encoder.train_feature", _get(encoder_cfg, "train_feature", "growth"), TRAIN_FEATURE_SCHEDULES),
            feature_growth=_feature_growth(_get(encoder_cfg, "feature_growth", 1.5)),
            feature_fit_options=fit_options,
        )
        from torchrl_devdagger.modules.deep_kernel import DeepKernelFit

        try:  # checked now, not at the first refit
            DeepKernelFit(**fit_options)
        except (TypeError, ValueError) as err:
            raise ValueError(f"encoder: {err} (the encoder group's fit options: {', '.join(ENCODER_FIT_OPTIONS)}).") from err
    return GPLearner(
        gp,
        condition_online=check_bool("novice.condition_online", _get(cfg, "condition_online", True)),
        mirror=check_bool("novice.mirror", _get(cfg, "mirror", False)),
        **learner_options,
    )


def _feature_growth(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 1):
        raise ValueError(
            f"encoder.feature_growth={value!r} is not allowed: it must be a finite number > 1 (the dataset growth "
            "between encoder fits)."
        )
    return float(value)


_ENSEMBLE_PIXELS = (
    "novice.kind='ensemble' with env.from_pixels=true is not supported: the ensemble novice takes state "
    "inputs (\"observation\"); use novice=gp for a visual novice, or env.from_pixels=false."
)


FLEET_GATES = ("uncertainty", "quantile")
MAX_GATE_WINDOW = 1_000_000  # gate.window: the quantile gate's history, allocated in full


def make_gate_from_config(cfg: Mapping[str, Any], *, seed: int) -> Any:
    """The gate from the ``gate`` config group (``name`` plus that gate's options).

    ``name: quantile`` is a ThriftyDAgger-style :class:`~torchrl_devdagger.dagger.QuantileGate`
    (``rate``, ``std``, ``window``, ``min_history``). ``fleet_budget`` (``null``: no budget), for
    the ``uncertainty`` and ``quantile`` gates, caps the expert's queries per collection step over
    all envs (:class:`~torchrl_devdagger.dagger.FleetGate`); a warm-up wraps it,
    ``WarmupGate(FleetGate(gate, fleet_budget), warmup_steps)``, and respects the budget too.
    """
    cfg = _group("gate", cfg)
    name = check_choice("gate.name", _get(cfg, "name", "uncertainty"), GATES)
    options = {k: v for k, v in cfg.items() if k not in ("name", "warmup_steps", "fleet_budget") and v is not None}
    if name in ("beta_mixture", "random"):
        options.setdefault("seed", seed)
    if "window" in options:  # the quantile gate preallocates [window, num_envs] at its first call
        options["window"] = check_int("gate.window", options["window"], minimum=1, maximum=MAX_GATE_WINDOW)
    gate = make_gate(name, **options)
    budget = _get(cfg, "fleet_budget")
    if budget is not None:
        if name not in FLEET_GATES:
            raise ValueError(
                f"gate.fleet_budget={budget!r} is not allowed with gate.name={name!r}: a fleet budget ranks the "
                f"uncertain envs by std / threshold, which only the {' and '.join(FLEET_GATES)} gates have; "
                "set gate.fleet_budget=null."
            )
        gate = FleetGate(gate, check_int("gate.fleet_budget", budget, minimum=1))
    warmup = check_int("gate.warmup_steps", _get(cfg, "warmup_steps", 0), minimum=0)
    return WarmupGate(gate, warmup) if warmup > 0 else gate


def make_expert_from_config(cfg: Mapping[str, Any] | None, *, discrete: bool = True) -> CartPoleExpert | RetryingExpert:
    """The expert from the ``expert`` config group.

    Fields: ``name`` (pid, pd or lqr); ``timeout_s`` (``null``, the default, or seconds > 0 a
    call may take) and ``retries`` (an integer >= 0, default 0: attempts after a failed one).
    With a timeout or retries the expert is wrapped in
    :class:`~torchrl_devdagger.experts.RetryingExpert`, which raises
    :class:`~torchrl_devdagger.experts.ExpertUnavailableError` when every attempt of a call
    failed; with neither (the default) it is the bare expert.

    Raises:
        ValueError: for a bad field, naming it, before the expert is built.
    """
    cfg = _group("expert", cfg)
    name = check_choice("expert.name", _get(cfg, "name", "pid"), EXPERTS)
    timeout_s = _get(cfg, "timeout_s")
    if timeout_s is not None:
        try:
            timeout_s = check_positive("expert.timeout_s", timeout_s)
        except ValueError as error:
            raise ValueError(f"{error} Use null for no timeout.") from None
    retries = check_int("expert.retries", _get(cfg, "retries", 0), minimum=0)
    expert = make_expert(name, action_type="discrete" if discrete else "continuous")
    if timeout_s is None and retries == 0:
        return expert
    return RetryingExpert(expert, timeout_s=timeout_s, retries=retries)


ENV_OPTIONS = ("name", "from_pixels", "frame_size", "frames", "crop", "renderer", "on_nonfinite", "device")


def env_options(env_cfg: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``env`` config group as :func:`~torchrl_devdagger.envs.make_env` options (name excluded).

    ``on_nonfinite`` (``raise``, the default, or ``skip_episode``) is what a nan or inf in the
    state does (:class:`~torchrl_devdagger.envs.NonFiniteGuard`); it is passed on only when it is
    not the default.

    Raises:
        ValueError: for an unknown field of the group, listing the known ones, or a bad value.
    """
    cfg = _group("env", env_cfg)
    unknown = sorted(set(cfg) - set(ENV_OPTIONS))
    if unknown:
        raise ValueError(f"env: unknown field(s) {unknown}; the env group takes {', '.join(ENV_OPTIONS)}.")
    pixels = cfg.get("from_pixels")
    options: dict[str, Any] = {"from_pixels": False if pixels is None else check_bool("env.from_pixels", pixels)}
    if options["from_pixels"]:
        options["frame_size"] = check_int("env.frame_size", _get(cfg, "frame_size", 64), minimum=8, maximum=1024)
        options["frames"] = check_int("env.frames", _get(cfg, "frames", 2), minimum=1, maximum=16)
        crop = cfg.get("crop")
        options["crop"] = tuple(crop) if isinstance(crop, (list, tuple)) else crop
        renderer = cfg.get("renderer") or "gymnasium"
        if renderer != "gymnasium":  # the default path keeps its old options (and results)
            from torchrl_devdagger.envs.cartpole import RENDERERS

            options["renderer"] = check_choice("env.renderer", renderer, RENDERERS)
    on_nonfinite = _get(cfg, "on_nonfinite", "raise")
    if on_nonfinite not in NONFINITE_MODES:
        raise ValueError(
            f"env.on_nonfinite={on_nonfinite!r} is not allowed: choose one of {', '.join(map(repr, NONFINITE_MODES))} "
            "(raise: stop the run at a nan or inf state; skip_episode: end that episode and go on)."
        )
    if on_nonfinite != "raise":  # the default path keeps its old options
        options["on_nonfinite"] = on_nonfinite
    if cfg.get("device") is not None:
        options["device"] = cfg["device"]
    return options


MAX_NUM_ENVS = 1000


def num_envs_option(collector_cfg: Mapping[str, Any] | None) -> int:
    """``collector.num_envs`` (default 1), checked: an integer in ``[1, 1000]``."""
    num_envs = check_int("collector.num_envs", _get(_group("collector", collector_cfg), "num_envs", 1), minimum=1)
    if num_envs > MAX_NUM_ENVS:
        raise ValueError(
            f"collector.num_envs={num_envs} is not allowed: at most {MAX_NUM_ENVS} (the training seeds of "
            "seed s are 1000 * s + i, and must not reach those of seed s + 1)."
        )
    return num_envs


MAX_NUM_WORKERS = 256
WORKER_BACKENDS = ("multiprocessing", "ray")


def workers_options(collector_cfg: Mapping[str, Any] | None) -> dict[str, Any]:
    """``collector.num_workers`` (default 1), ``collector.backend`` and ``collector.ray_address``, checked.

    ``num_workers=1`` with ``backend=multiprocessing`` collects in this process (TorchRL's
    :class:`~torchrl.collectors.Collector`); ``num_workers > 1`` on TorchRL's multi-process
    collector; ``backend=ray`` on TorchRL's Ray collector (any ``num_workers``), on a local Ray
    instance, or on the cluster at ``ray_address`` (``"auto"``: the one this machine belongs
    to; ``"ray://<head>:10001"``: a remote head).

    Returns:
        dict: ``num_workers`` (int), ``backend`` (str), ``ray_init_config`` (dict or ``None``).
    """
    collector_cfg = _group("collector", collector_cfg)
    workers = check_int("collector.num_workers", _get(collector_cfg, "num_workers", 1), minimum=1)
    if workers > MAX_NUM_WORKERS:
        raise ValueError(
            f"collector.num_workers={workers} is not allowed: at most {MAX_NUM_WORKERS} (with num_envs envs "
            "each, the training seeds 1000 * seed + i must stay below those of the next seed)."
        )
    backend = check_choice("collector.backend", _get(collector_cfg, "backend", "multiprocessing") or "multiprocessing", WORKER_BACKENDS)
    address = _get(collector_cfg, "ray_address")
    if address is not None and (not isinstance(address, str) or not address):
        raise ValueError(
            f"collector.ray_address={address!r} is not allowed: null (a local Ray instance), \"auto\" or "
            "\"ray://<head node>:10001\"."
        )
    if address is not None and backend != "ray":
        raise ValueError(f"collector.ray_address={address!r} needs collector.backend=ray (got {backend!r}).")
    init = None
    if backend == "ray":
        init = {"address": address} if address is not None else {"num_cpus": workers, "include_dashboard": False}
    return {"num_workers": workers, "backend": backend, "ray_init_config": init}


def training_env_seeds(seed: int, num_envs: int = 1) -> list[int]:
    """The env seeds of a training run of seed ``seed``: ``[seed]`` alone, ``1000 * seed + i`` for N envs.

    Disjoint from the evaluation seeds (``1_000_000 + ...``) for ``seed < 1000``.
    """
    return [int(seed)] if num_envs == 1 else [1000 * int(seed) + i for i in range(num_envs)]


def make_training_env(
    env_cfg: Mapping[str, Any] | None,
    protocol: Protocol,
    expert: CartPoleExpert,
    gate: Any,
    *,
    seed: int,
    execute_expert: bool = True,
    random_action_prob: float = 0.0,
    num_envs: int = 1,
    seeds: list[int] | None = None,
):
    """The collection env: cart-pole at the protocol's cap + the query transform.

    ``random_action_prob`` (``collector.random_action_prob``, default 0: the paper's training has
    no noise) replaces the executed action, expert's or novice's, by a uniform random one with that
    probability, as DART injects noise into demonstrations: the run visits (and the gate can ask
    about) the perturbed states an evaluation with noise reaches. Labels stay the expert's
    commands at the visited states.

    ``num_envs`` (``collector.num_envs``) > 1 builds a fleet: a TorchRL
    :class:`~torchrl.envs.SerialEnv` of ``num_envs`` copies of the env, each with its own seed
    (:func:`training_env_seeds`) and its own step counter (and noise generator), and the query
    transform appended once over the batch, so the gate sees the N envs of a step together (a
    :class:`~torchrl_devdagger.dagger.FleetGate` shares its budget among them) and the expert
    keeps one controller per env. ``num_envs=1`` is the single env, as before.

    ``seeds`` (default :func:`training_env_seeds` of ``seed``) gives the envs' seeds, e.g. a
    worker's share of a multi-worker run (:func:`make_training_env_fns`).
    """
    name = check_choice("env.name", _get(env_cfg, "name", "CartPole-v1"), ENV_NAMES)
    num_envs = check_int("collector.num_envs", num_envs, minimum=1)
    seeds = training_env_seeds(seed, num_envs) if seeds is None else [int(s) for s in seeds]
    if len(seeds) != num_envs:
        raise ValueError(f"make_training_env: {len(seeds)} seeds for num_envs={num_envs} envs.")
    options = dict(
        max_steps=protocol.max_steps,
        random_action_prob=check_probability("collector.random_action_prob", random_action_prob),
        **env_options(env_cfg),
    )
    if num_envs == 1:
        env = make_env(name, seed=seeds[0], **options)
    else:
        from torchrl.envs import SerialEnv, TransformedEnv

        makers = [functools.partial(make_env, name, seed=s, **options) for s in seeds]
        env = TransformedEnv(SerialEnv(num_envs, makers))
    env.append_transform(ExpertQueryTransform(expert, gate, execute_expert=execute_expert))
    return env


def _worker_training_env(env_cfg, protocol, expert_cfg, gate_cfg, *, seeds, gate_seed, execute_expert, random_action_prob):
    import torch

    torch.set_num_threads(1)  # one core per worker: the workers are the parallelism
    return make_training_env(
        env_cfg, protocol, make_expert_from_config(expert_cfg), make_gate_from_config(gate_cfg, seed=gate_seed),
        seed=seeds[0], execute_expert=execute_expert, random_action_prob=random_action_prob,
        num_envs=len(seeds), seeds=seeds,
    )


def make_training_env_fns(
    env_cfg: Mapping[str, Any] | None,
    protocol: Protocol,
    expert_cfg: Mapping[str, Any] | None,
    gate_cfg: Mapping[str, Any] | None,
    *,
    seed: int,
    num_workers: int,
    num_envs: int = 1,
    execute_expert: bool = True,
    random_action_prob: float = 0.0,
) -> list:
    """The env factories of a multi-worker run: ``num_workers`` picklable callables, one per worker.

    Worker ``w`` builds :func:`make_training_env` with its own expert and gate (from their config
    groups) over ``num_envs`` envs, seeded with its share ``[w * num_envs, (w + 1) * num_envs)``
    of :func:`training_env_seeds` of ``num_workers * num_envs`` envs (so the run's envs are
    seeded as a fleet of that size is), and a gate seed ``1000 * seed + w`` (random gates draw
    independent streams). The configs are copied into plain containers: the factories pickle
    (TorchRL starts its workers with ``spawn``).
    """
    workers = check_int("collector.num_workers", num_workers, minimum=1)
    num_envs = check_int("collector.num_envs", num_envs, minimum=1)
    plain = [_plain(c) for c in (env_cfg, expert_cfg, gate_cfg)]
    all_seeds = training_env_seeds(seed, workers * num_envs)
    return [
        functools.partial(
            _worker_training_env, plain[0], protocol, plain[1], plain[2] or {},
            seeds=all_seeds[w * num_envs:(w + 1) * num_envs], gate_seed=1000 * int(seed) + w,
            execute_expert=bool(execute_expert), random_action_prob=float(random_action_prob or 0.0),
        )
        for w in range(workers)
    ]


def _plain(cfg):
    if cfg is None:
        return None
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return dict(cfg)


def make_eval_env_fn(env_cfg: Mapping[str, Any] | None, protocol: Protocol):
    """``seed -> env`` for evaluation: the protocol's cap and evaluation noise."""
    name = check_choice("env.name", _get(env_cfg, "name", "CartPole-v1"), ENV_NAMES)
    options = env_options(env_cfg)

    def make(seed: int):
        return make_env(
            name,
            max_steps=protocol.max_steps,
            random_action_prob=protocol.eval_random_action_prob,
            seed=seed,
            **options,
        )

    return make


DATASET_FIELDS = ("max_size", "label_mode", "when_full")


def make_dataset(
    cfg: Mapping[str, Any] | None,
    *,
    input_key: str = "observation",
    total_frames: int | None = None,
    extra_keys: tuple = (),
    learner: NoviceLearner | None = None,
    labels_between_refits: int | None = None,
) -> LabelledReplayBuffer:
    """The aggregated dataset from the ``dataset`` config group.

    It stores the novice's input entry and, for a visual novice, the ground-truth state beside the
    frames (for an auxiliary state loss and the calibration diagnostics; the novice never reads
    it), and any ``extra_keys`` (``("next", "pixels")`` for a self-supervised loss). ``dataset.max_size: null`` sizes the storage to ``total_frames`` (a run cannot take more
    labels than it collects steps; frames are 96 kB a row, so the storage is not oversized), and a
    larger ``max_size`` is lowered to ``total_frames`` (the storage is allocated in full at the first label).

    ``dataset.when_full`` says what a full dataset does with new labels: ``error`` (default: refuse
    them, the run stops), ``drop_oldest`` (a ring buffer) or ``drop_lowest_std`` (evict the row of
    lowest novice std when it was labelled); see :class:`~torchrl_devdagger.dagger.LabelledReplayBuffer`.
    With ``learner`` and ``labels_between_refits`` (the env steps of one refit period) the GP
    novice's capacity is checked against the cap (:meth:`GPLearner.check_capacity
    <torchrl_devdagger.dagger.GPLearner.check_capacity>`) before any work.

    Raises:
        ValueError: for an unknown field, a bad value (naming the field), or a GP capacity too small
            for the cap.

    Examples:
        >>> dataset = make_dataset({"max_size": 2000, "when_full": "drop_oldest"}, total_frames=100_000)
        >>> dataset.max_size, dataset.when_full
        (2000, 'drop_oldest')
    """
    cfg = _group("dataset", cfg)
    unknown = sorted(set(cfg) - set(DATASET_FIELDS))
    if unknown:
        raise ValueError(f"dataset: unknown field(s) {unknown}; the dataset group takes {', '.join(DATASET_FIELDS)}.")
    keys = [input_key] if input_key == "observation" else [input_key, "observation"]
    keys += [k for k in extra_keys if k not in keys]
    max_size = _get(cfg, "max_size")
    if max_size is None:
        max_size = total_frames if total_frames is not None else 5000
    else:
        max_size = check_int("dataset.max_size", max_size, minimum=1)
        if total_frames is not None:  # a run takes at most one row per step; the storage is allocated in full
            max_size = min(max_size, total_frames)
    max_size = check_int("dataset.max_size (null: collector.total_frames)", max_size, minimum=1)
    label_mode = check_choice("dataset.label_mode", _get(cfg, "label_mode", "expert"), LABEL_MODES)
    when_full = check_choice("dataset.when_full", _get(cfg, "when_full", "error"), WHEN_FULL)
    if learner is not None and labels_between_refits is not None and hasattr(learner, "check_capacity"):
        try:
            learner.check_capacity(max_size, labels_between_refits, total_frames)
        except ValueError as err:
            if _get(cfg, "max_size") is None:
                raise ValueError(
                    f"{err} (dataset.max_size=null: the run's total_frames={total_frames} rows, from collector.total_frames "
                    "or protocol.train_frames.)"
                ) from err
            raise
    return LabelledReplayBuffer(max_size=max_size, input_keys=keys, label_mode=label_mode, when_full=when_full)


def check_config(cfg: Mapping[str, Any]) -> None:
    """Validates a recipe config before any work (each ``make_*`` re-checks its own group)."""
    total_frames, _ = collection_budget(cfg, make_protocol(cfg["protocol"]))
    num_envs = num_envs_option(cfg.get("collector"))
    workers = workers_options(cfg.get("collector"))["num_workers"]
    if workers * num_envs > MAX_NUM_ENVS:
        raise ValueError(
            f"collector.num_workers={workers} x collector.num_envs={num_envs} envs is not allowed: at most "
            f"{MAX_NUM_ENVS} envs in all (the training seeds of seed s are 1000 * s + i)."
        )
    if total_frames % (num_envs * workers):
        envs = num_envs * workers
        what = f"collector.num_envs={num_envs}" if workers == 1 else f"collector.num_workers={workers} x collector.num_envs={num_envs}"
        raise ValueError(
            f"collector.total_frames={total_frames} is not allowed with {what}: it counts "
            f"env steps over all envs and must be a multiple of {envs} (e.g. {envs * max(1, total_frames // envs)})."
        )
    collector = _group("collector", cfg.get("collector"))
    if collector.get("execute_expert") is not None:
        check_bool("collector.execute_expert", collector["execute_expert"])
    check_probability("collector.random_action_prob", collector.get("random_action_prob") or 0.0)
    gate = _group("gate", cfg.get("gate"))
    check_choice("gate.name", _get(gate, "name", "uncertainty"), GATES)
    if _get(gate, "alpha") is not None:
        check_positive("gate.alpha", gate["alpha"])
    if _get(gate, "name") == "quantile" or _get(gate, "fleet_budget") is not None:
        make_gate_from_config(gate, seed=0)  # checks rate, std, window, min_history, warmup_steps, fleet_budget
    check_choice("env.name", _get(_group("env", cfg.get("env")), "name", "CartPole-v1"), ENV_NAMES)
    make_expert_from_config(_group("expert", cfg.get("expert")))  # checks name, timeout_s, retries
    novice = _group("novice", cfg.get("novice"))
    kind = check_choice("novice.kind", _get(novice, "kind", "gp"), NOVICE_KINDS)
    check_choice("novice.features", _get(novice, "features", "paper"), FEATURES)
    pixels = env_options(cfg.get("env"))["from_pixels"]
    if kind == "ensemble":
        if pixels:
            raise ValueError(_ENSEMBLE_PIXELS)
        check_int("novice.members", _get(novice, "members", 5), minimum=2)
        check_int("novice.epochs", _get(novice, "epochs", 200), minimum=1)
        check_positive("novice.lr", _get(novice, "lr", 3e-3))
        if _get(gate, "name", "uncertainty") == "uncertainty":
            raise ValueError(
                "gate.name='uncertainty' with novice.kind='ensemble' is not allowed: the uncertainty gate "
                "compares the std with a GP's prior std, which the ensemble does not have (it would query "
                "every step); use gate=quantile (or random, beta_mixture, always, never)."
            )
    if pixels:
        encoder = _group("encoder", cfg.get("encoder"))
        unknown = sorted(set(encoder) - set(ENCODER_FIELDS))
        if unknown:
            raise ValueError(f"encoder: unknown field(s) {unknown}; the encoder group takes {', '.join(ENCODER_FIELDS)}.")
        check_choice("encoder.train_feature", _get(encoder, "train_feature", "growth"), TRAIN_FEATURE_SCHEDULES)
    check_int("seed", cfg.get("seed", 0), minimum=0)


EVALUATION_FIELDS = ("baselines", "curve_points", "curve_episodes")


def evaluation_options(cfg: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``evaluation`` config group, checked: ``baselines``, ``curve_points``, ``curve_episodes``.

    Raises:
        ValueError: for an unknown field, or a value out of range, naming the field.
    """
    cfg = _group("evaluation", cfg)
    unknown = sorted(set(cfg) - set(EVALUATION_FIELDS))
    if unknown:
        raise ValueError(f"evaluation: unknown field(s) {unknown}; the evaluation group takes {', '.join(EVALUATION_FIELDS)}.")
    baselines = cfg.get("baselines", True)
    if not isinstance(baselines, bool):
        raise ValueError(f"evaluation.baselines={baselines!r}: expected true or false.")
    points = cfg.get("curve_points") or []
    if not isinstance(points, (list, tuple)):
        raise ValueError(f"evaluation.curve_points={points!r}: expected a list of fractions in (0, 1], e.g. [0.1, 0.3].")
    for p in points:
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0.0 < float(p) <= 1.0):
            raise ValueError(f"evaluation.curve_points: {p!r} is not a fraction in (0, 1] of the collection budget.")
    episodes = check_int("evaluation.curve_episodes", cfg.get("curve_episodes", 5), minimum=1)
    return {"baselines": baselines, "curve_points": [float(p) for p in points], "curve_episodes": episodes}
