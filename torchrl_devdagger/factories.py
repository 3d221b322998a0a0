"""Small ``make_*`` factories from plain config values, shared by the recipes.

Each takes the values of one config group (a ``dict`` or an omegaconf ``DictConfig``), checks
them (a bad option raises a ``ValueError`` naming the field before any work starts), and
builds one component.
"""
from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

from torchrl_devdagger._validation import check_choice, check_int, check_positive, check_probability
from torchrl_devdagger.dagger import (
    GATES,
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
from torchrl_devdagger.envs import ENV_NAMES, make_env
from torchrl_devdagger.evaluation import Protocol
from torchrl_devdagger.experts import EXPERTS, CartPoleExpert, make_expert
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
    "num_envs_option",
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


def _get(cfg: Mapping[str, Any] | None, key: str, default: Any = None) -> Any:
    if cfg is None:
        return default
    value = cfg.get(key, default)
    return default if value is None else value


def make_protocol(cfg: Mapping[str, Any]) -> Protocol:
    """A :class:`Protocol` from the ``protocol`` config group."""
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
    collector = cfg.get("collector", {}) or {}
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

    cfg = cfg or {}
    state_weight = float(_get(cfg, "state_weight", 0.0))
    if state_weight < 0:
        raise ValueError(f"encoder.state_weight={state_weight!r}: must be >= 0 (0 switches the auxiliary state head off).")
    return PixelEncoder(
        check_int("encoder.latent_dim", _get(cfg, "latent_dim", 4), minimum=1),
        in_channels=in_channels,
        image_size=frame_size,
        blocks=check_int("encoder.blocks", _get(cfg, "blocks", 4), minimum=1),
        channels=check_int("encoder.channels", _get(cfg, "channels", 6), minimum=1),
        architecture=check_choice("encoder.architecture", _get(cfg, "architecture", "plain"), ("plain", "spectral_residual")),
        state_head_dim=len(FEATURES["paper"][0]) if state_weight > 0 else 0,
    )


def _gp_options(cfg: Mapping[str, Any]) -> dict[str, Any]:
    lengthscale_bounds = list(_get(cfg, "lengthscale_bounds", [1e-3, None]))
    if len(lengthscale_bounds) != 2:
        raise ValueError(f"novice.lengthscale_bounds={lengthscale_bounds!r}: pass [lower, upper] (upper may be null).")
    target_scale = _get(cfg, "target_scale")
    prior = _get(cfg, "lengthscale_prior", "default")
    return dict(
        mean=check_choice("novice.mean", _get(cfg, "mean", "constant"), ("constant", "linear")),
        mean_bias=bool(_get(cfg, "mean_bias", True)),
        input_normalization=check_choice(
            "novice.input_normalization", _get(cfg, "input_normalization", "data"), ("data", "none")
        ),
        target_scale=None if target_scale is None else check_positive("novice.target_scale", target_scale),
        initial_lengthscale=None if _get(cfg, "initial_lengthscale") is None else [float(v) for v in _get(cfg, "initial_lengthscale")],
        initial_noise=check_positive("novice.initial_noise", _get(cfg, "initial_noise", 1e-2)),
        lengthscale_lower_bound=check_positive("novice.lengthscale_bounds[0]", lengthscale_bounds[0]),
        lengthscale_upper_bound=(
            None if lengthscale_bounds[1] is None
            else check_positive("novice.lengthscale_bounds[1]", lengthscale_bounds[1])
        ),
        lengthscale_prior=prior if prior != "none" else None,
        capacity=check_int("novice.capacity", _get(cfg, "capacity", 5000), minimum=1),
        fit_iterations=check_int("novice.fit_iterations", _get(cfg, "fit_iterations", 100), minimum=1),
        warm_fit_iterations=check_int("novice.warm_fit_iterations", _get(cfg, "warm_fit_iterations", 5), minimum=1),
        noise_lower_bound=check_positive("novice.noise_lower_bound", _get(cfg, "noise_lower_bound", 1e-4)),
        fit_subset=None if _get(cfg, "fit_subset") is None else check_int("novice.fit_subset", _get(cfg, "fit_subset"), minimum=16),
        max_exact_points=(
            None if _get(cfg, "max_exact_points") is None
            else check_int("novice.max_exact_points", _get(cfg, "max_exact_points"), minimum=1)
        ),
        inducing_points=check_int("novice.inducing_points", _get(cfg, "inducing_points", 512), minimum=1),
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
    cfg = dict(cfg or {})
    kind = check_choice("novice.kind", _get(cfg, "kind", "gp"), NOVICE_KINDS)
    mapping = "discrete" if discrete else "identity"
    env = env_options(env_cfg)
    pixels = env["from_pixels"]
    if pixels and kind == "ensemble":
        raise ValueError(_ENSEMBLE_PIXELS)
    if pixels:
        overrides = cfg.pop("pixels", None) or {}
        cfg.update(overrides)
        frame_size, frames = env["frame_size"], env["frames"]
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
            num_cells=list(_get(cfg, "num_cells", [64, 64])),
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
            members=check_int("novice.members", _get(cfg, "members", 5), minimum=2),
            num_cells=list(_get(cfg, "num_cells", [32, 32])),
            epochs=_get(cfg, "epochs", 200),
            lr=_get(cfg, "lr", 3e-3),
            mirror=bool(_get(cfg, "mirror", False)),
            seed=check_int("seed", seed, minimum=0),
            action_mapping=mapping,
            in_key=in_key,
        )
    gp = GPPolicy(
        input_dim,
        1,
        in_keys=[in_key],
        feature=feature,
        obs_shape=obs_shape,
        action_mapping=mapping,
        device=device,
        **_gp_options(cfg),
    )
    learner_options: dict[str, Any] = {}
    if pixels:
        encoder_cfg = encoder_cfg or {}
        fit_options = {k: encoder_cfg[k] for k in ENCODER_FIT_OPTIONS if encoder_cfg.get(k) is not None}
        state_weight = float(fit_options.pop("state_weight", 0.0))
        if state_weight > 0:
            fit_options["state_weight"] = state_weight
            learner_options.update(aux_key="observation", aux_transform=make_feature("paper"))
        if float(fit_options.get("ssl_weight", 0.0)) > 0:
            learner_options["pairs_key"] = ("next", "pixels")
        else:
            fit_options.pop("ssl_weight", None)
        learner_options.update(
            mirror_inputs=flip_width,
            train_feature=check_choice("encoder.train_feature", _get(encoder_cfg, "train_feature", "growth"), TRAIN_FEATURE_SCHEDULES),
            feature_growth=float(_get(encoder_cfg, "feature_growth", 1.5)),
            feature_fit_options=fit_options,
        )
    return GPLearner(
        gp,
        condition_online=bool(_get(cfg, "condition_online", True)),
        mirror=bool(_get(cfg, "mirror", False)),
        **learner_options,
    )


_ENSEMBLE_PIXELS = (
    "novice.kind='ensemble' with env.from_pixels=true is not supported: the ensemble novice takes state "
    "inputs (\"observation\"); use novice=gp for a visual novice, or env.from_pixels=false."
)


FLEET_GATES = ("uncertainty", "quantile")


def make_gate_from_config(cfg: Mapping[str, Any], *, seed: int) -> Any:
    """The gate from the ``gate`` config group (``name`` plus that gate's options).

    ``name: quantile`` is a ThriftyDAgger-style :class:`~torchrl_devdagger.dagger.QuantileGate`
    (``rate``, ``std``, ``window``, ``min_history``). ``fleet_budget`` (``null``: no budget), for
    the ``uncertainty`` and ``quantile`` gates, caps the expert's queries per collection step over
    all envs (:class:`~torchrl_devdagger.dagger.FleetGate`); a warm-up wraps it,
    ``WarmupGate(FleetGate(gate, fleet_budget), warmup_steps)``, and respects the budget too.
    """
    name = check_choice("gate.name", _get(cfg, "name", "uncertainty"), GATES)
    options = {k: v for k, v in dict(cfg).items() if k not in ("name", "warmup_steps", "fleet_budget") and v is not None}
    if name in ("beta_mixture", "random"):
        options.setdefault("seed", seed)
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


def make_expert_from_config(cfg: Mapping[str, Any] | None, *, discrete: bool = True) -> CartPoleExpert:
    """The expert from the ``expert`` config group (``name``: pid, pd or lqr)."""
    name = check_choice("expert.name", _get(cfg, "name", "pid"), EXPERTS)
    return make_expert(name, action_type="discrete" if discrete else "continuous")


ENV_OPTIONS = ("name", "from_pixels", "frame_size", "frames", "crop", "renderer", "device")


def env_options(env_cfg: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``env`` config group as :func:`~torchrl_devdagger.envs.make_env` options (name excluded).

    Raises:
        ValueError: for an unknown field of the group, listing the known ones.
    """
    cfg = dict(env_cfg or {})
    unknown = sorted(set(cfg) - set(ENV_OPTIONS))
    if unknown:
        raise ValueError(f"env: unknown field(s) {unknown}; the env group takes {', '.join(ENV_OPTIONS)}.")
    options: dict[str, Any] = {"from_pixels": bool(cfg.get("from_pixels") or False)}
    if options["from_pixels"]:
        options["frame_size"] = check_int("env.frame_size", _get(cfg, "frame_size", 64), minimum=8)
        options["frames"] = check_int("env.frames", _get(cfg, "frames", 2), minimum=1)
        crop = cfg.get("crop")
        options["crop"] = tuple(crop) if isinstance(crop, (list, tuple)) else crop
        renderer = cfg.get("renderer") or "gymnasium"
        if renderer != "gymnasium":  # the default path keeps its old options (and results)
            from torchrl_devdagger.envs.cartpole import RENDERERS

            options["renderer"] = check_choice("env.renderer", renderer, RENDERERS)
    if cfg.get("device") is not None:
        options["device"] = cfg["device"]
    return options


MAX_NUM_ENVS = 1000


def num_envs_option(collector_cfg: Mapping[str, Any] | None) -> int:
    """``collector.num_envs`` (default 1), checked: an integer in ``[1, 1000]``."""
    num_envs = check_int("collector.num_envs", _get(collector_cfg, "num_envs", 1), minimum=1)
    if num_envs > MAX_NUM_ENVS:
        raise ValueError(
            f"collector.num_envs={num_envs} is not allowed: at most {MAX_NUM_ENVS} (the training seeds of "
            "seed s are 1000 * s + i, and must not reach those of seed s + 1)."
        )
    return num_envs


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
    """
    name = check_choice("env.name", _get(env_cfg, "name", "CartPole-v1"), ENV_NAMES)
    num_envs = check_int("collector.num_envs", num_envs, minimum=1)
    options = dict(
        max_steps=protocol.max_steps,
        random_action_prob=check_probability("collector.random_action_prob", random_action_prob),
        **env_options(env_cfg),
    )
    if num_envs == 1:
        env = make_env(name, seed=seed, **options)
    else:
        from torchrl.envs import SerialEnv, TransformedEnv

        makers = [functools.partial(make_env, name, seed=s, **options) for s in training_env_seeds(seed, num_envs)]
        env = TransformedEnv(SerialEnv(num_envs, makers))
    env.append_transform(ExpertQueryTransform(expert, gate, execute_expert=execute_expert))
    return env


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


def make_dataset(
    cfg: Mapping[str, Any] | None,
    *,
    input_key: str = "observation",
    total_frames: int | None = None,
    extra_keys: tuple = (),
) -> LabelledReplayBuffer:
    """The aggregated dataset from the ``dataset`` config group.

    It stores the novice's input entry and, for a visual novice, the ground-truth state beside the
    frames (for an auxiliary state loss and the calibration diagnostics; the novice never reads
    it), and any ``extra_keys`` (``("next", "pixels")`` for a self-supervised loss). ``dataset.max_size: null`` sizes the storage to ``total_frames`` (a run cannot take more
    labels than it collects steps; frames are 96 kB a row, so the storage is not oversized).
    """
    keys = [input_key] if input_key == "observation" else [input_key, "observation"]
    keys += [k for k in extra_keys if k not in keys]
    max_size = _get(cfg, "max_size")
    if max_size is None:
        max_size = total_frames if total_frames is not None else 5000
    return LabelledReplayBuffer(max_size=max_size, input_keys=keys, label_mode=_get(cfg, "label_mode", "expert"))


def check_config(cfg: Mapping[str, Any]) -> None:
    """Validates a recipe config before any work (each ``make_*`` re-checks its own group)."""
    total_frames, _ = collection_budget(cfg, make_protocol(cfg["protocol"]))
    num_envs = num_envs_option(cfg.get("collector"))
    if total_frames % num_envs:
        raise ValueError(
            f"collector.total_frames={total_frames} is not allowed with collector.num_envs={num_envs}: it counts "
            f"env steps over all envs and must be a multiple of num_envs (e.g. {num_envs * max(1, total_frames // num_envs)})."
        )
    gate = cfg.get("gate", {})
    check_choice("gate.name", _get(gate, "name", "uncertainty"), GATES)
    if _get(gate, "alpha") is not None:
        check_positive("gate.alpha", gate["alpha"])
    if _get(gate, "name") == "quantile" or _get(gate, "fleet_budget") is not None:
        make_gate_from_config(gate, seed=0)  # checks rate, std, window, min_history, warmup_steps, fleet_budget
    check_choice("env.name", _get(cfg.get("env"), "name", "CartPole-v1"), ENV_NAMES)
    check_choice("expert.name", _get(cfg.get("expert"), "name", "pid"), EXPERTS)
    novice = cfg.get("novice", {})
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
        encoder = cfg.get("encoder") or {}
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
    cfg = dict(cfg or {})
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
