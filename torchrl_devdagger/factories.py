"""Small ``make_*`` factories from plain config values, shared by the recipes.

Each takes the values of one config group (a ``dict`` or an omegaconf ``DictConfig``), checks
them (a bad option raises a ``ValueError`` naming the field before any work starts), and
builds one component.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torchrl_devdagger._validation import check_choice, check_int, check_positive, check_probability
from torchrl_devdagger.dagger import (
    GATES,
    ExpertQueryTransform,
    GPLearner,
    LabelledReplayBuffer,
    MLPLearner,
    NoviceLearner,
    WarmupGate,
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
    "make_eval_env_fn",
    "make_dataset",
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
    )


def make_feature(name: str) -> FeatureScaling:
    """The named feature step (``"paper"`` or ``"state"``)."""
    indices, scales = FEATURES[check_choice("novice.features", name, FEATURES)]
    return FeatureScaling(indices, scales)


def make_learner(cfg: Mapping[str, Any], *, discrete: bool = True, device=None) -> NoviceLearner:
    """The novice from the ``novice`` config group: ``kind: gp`` or ``kind: mlp``."""
    kind = check_choice("novice.kind", _get(cfg, "kind", "gp"), ("gp", "mlp"))
    feature = make_feature(_get(cfg, "features", "paper"))
    mapping = "discrete" if discrete else "identity"
    if kind == "mlp":
        return MLPLearner(
            feature.out_features,
            1,
            feature=feature,
            num_cells=list(_get(cfg, "num_cells", [64, 64])),
            epochs=_get(cfg, "epochs", 300),
            lr=_get(cfg, "lr", 3e-3),
            action_mapping=mapping,
        )
    lengthscale_bounds = list(_get(cfg, "lengthscale_bounds", [1e-3, None]))
    if len(lengthscale_bounds) != 2:
        raise ValueError(f"novice.lengthscale_bounds={lengthscale_bounds!r}: pass [lower, upper] (upper may be null).")
    target_scale = _get(cfg, "target_scale")
    gp = GPPolicy(
        feature.out_features,
        1,
        feature=feature,
        obs_shape=(4,),
        action_mapping=mapping,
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
        lengthscale_prior=_get(cfg, "lengthscale_prior", "default") if _get(cfg, "lengthscale_prior", "default") != "none" else None,
        capacity=check_int("novice.capacity", _get(cfg, "capacity", 5000), minimum=1),
        fit_iterations=check_int("novice.fit_iterations", _get(cfg, "fit_iterations", 100), minimum=1),
        warm_fit_iterations=check_int("novice.warm_fit_iterations", _get(cfg, "warm_fit_iterations", 5), minimum=1),
        noise_lower_bound=check_positive("novice.noise_lower_bound", _get(cfg, "noise_lower_bound", 1e-4)),
        device=device,
    )
    return GPLearner(
        gp, condition_online=bool(_get(cfg, "condition_online", True)), mirror=bool(_get(cfg, "mirror", False))
    )


def make_gate_from_config(cfg: Mapping[str, Any], *, seed: int) -> Any:
    """The gate from the ``gate`` config group (``name`` plus that gate's options)."""
    name = check_choice("gate.name", _get(cfg, "name", "uncertainty"), GATES)
    options = {k: v for k, v in dict(cfg).items() if k not in ("name", "warmup_steps") and v is not None}
    if name in ("beta_mixture", "random"):
        options.setdefault("seed", seed)
    gate = make_gate(name, **options)
    warmup = check_int("gate.warmup_steps", _get(cfg, "warmup_steps", 0), minimum=0)
    return WarmupGate(gate, warmup) if warmup > 0 else gate


def make_expert_from_config(cfg: Mapping[str, Any] | None, *, discrete: bool = True) -> CartPoleExpert:
    """The expert from the ``expert`` config group (``name``: pid, pd or lqr)."""
    name = check_choice("expert.name", _get(cfg, "name", "pid"), EXPERTS)
    return make_expert(name, action_type="discrete" if discrete else "continuous")


def make_training_env(
    env_cfg: Mapping[str, Any] | None,
    protocol: Protocol,
    expert: CartPoleExpert,
    gate: Any,
    *,
    seed: int,
    execute_expert: bool = True,
):
    """The collection env: cart-pole at the protocol's cap (no evaluation noise) + the query transform."""
    name = check_choice("env.name", _get(env_cfg, "name", "CartPole-v1"), ENV_NAMES)
    env = make_env(name, max_steps=protocol.max_steps, seed=seed, device=_get(env_cfg, "device"))
    env.append_transform(ExpertQueryTransform(expert, gate, execute_expert=execute_expert))
    return env


def make_eval_env_fn(env_cfg: Mapping[str, Any] | None, protocol: Protocol):
    """``seed -> env`` for evaluation: the protocol's cap and evaluation noise."""
    name = check_choice("env.name", _get(env_cfg, "name", "CartPole-v1"), ENV_NAMES)

    def make(seed: int):
        return make_env(
            name,
            max_steps=protocol.max_steps,
            random_action_prob=protocol.eval_random_action_prob,
            seed=seed,
        )

    return make


def make_dataset(cfg: Mapping[str, Any] | None) -> LabelledReplayBuffer:
    """The aggregated dataset from the ``dataset`` config group."""
    return LabelledReplayBuffer(
        max_size=_get(cfg, "max_size", 5000), label_mode=_get(cfg, "label_mode", "expert")
    )


def check_config(cfg: Mapping[str, Any]) -> None:
    """Validates a recipe config before any work (each ``make_*`` re-checks its own group)."""
    make_protocol(cfg["protocol"])
    collector = cfg.get("collector", {})
    check_int("collector.refit_every", _get(collector, "refit_every", 30), minimum=1)
    if _get(collector, "total_frames") is not None:
        check_int("collector.total_frames", collector["total_frames"], minimum=1)
    gate = cfg.get("gate", {})
    check_choice("gate.name", _get(gate, "name", "uncertainty"), GATES)
    if _get(gate, "alpha") is not None:
        check_positive("gate.alpha", gate["alpha"])
    check_choice("env.name", _get(cfg.get("env"), "name", "CartPole-v1"), ENV_NAMES)
    check_choice("expert.name", _get(cfg.get("expert"), "name", "pid"), EXPERTS)
    novice = cfg.get("novice", {})
    check_choice("novice.kind", _get(novice, "kind", "gp"), ("gp", "mlp"))
    check_choice("novice.features", _get(novice, "features", "paper"), FEATURES)
    check_int("seed", cfg.get("seed", 0), minimum=0)
