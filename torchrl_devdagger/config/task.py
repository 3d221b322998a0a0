"""The ``task`` group: everything task-specific in one place (env, expert, inputs, symmetry, metric, success).

A recipe runs on any TorchRL env with any expert: ``task=<name>`` picks a shipped task (the yaml files
of ``recipes/conf/task``), and ``task=custom`` with ``task.env._target_`` and ``task.expert._target_``
names your own factories (see ``docs/tasks.md``).
"""
from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Any, ClassVar, List, Optional

from torchrl_devdagger._validation import check_choice, check_int, check_positive
from torchrl_devdagger.config._base import ConfigBase
from torchrl_devdagger.config.env import CROP_NAMES

__all__ = [
    "CARTPOLE_ENVS",
    "METRICS",
    "SUCCESS_RULES",
    "SYMMETRIES",
    "TASK_EXPERTS",
    "TaskConfig",
]

#: The cart-pole envs the library builds itself (``task.env.id``), and whether each is the continuous-force one.
CARTPOLE_ENVS = {
    "CartPole-v1": False,
    "torchrl_devdagger/ContinuousCartPole-v1": True,
    "ContinuousCartPole-v1": True,
}
#: The shipped experts by name, and the env ids each is written for (``None``: any cart-pole env).
TASK_EXPERTS = {
    "pid": None,
    "pd": None,
    "lqr": None,
    "pendulum_swingup": ("Pendulum-v1",),
    "mountain_car": ("MountainCar-v0",),
    "lunar_lander_heuristic": ("LunarLander-v3",),
}
#: What a task reports as its score: the episode return, or cart-pole's balanced duration (equal to the return there).
METRICS = ("return", "balanced_duration")
#: Symmetries a novice may condition on (``novice.mirror``): cart-pole's odd symmetry (state and command negate).
SYMMETRIES = ("cartpole",)
#: How an evaluation episode counts as a success: it ended by termination (the goal), or its return reached a level.
SUCCESS_RULES = ("reached_goal", "return_at_least")
_DOTTED = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+$")


def _factory(name: str, value: Any, what: str) -> dict[str, Any]:
    """A ``{"_target_": "module.callable", **kwargs}`` mapping, checked (nothing is imported here)."""
    value = dict(value)
    target = value.get("_target_")
    if not isinstance(target, str) or not _DOTTED.match(target):
        raise ValueError(
            f"{name}._target_={target!r} is not allowed: name the {what} as a dotted path 'module.callable' (e.g. "
            f"task.{name.split('.')[-1]}._target_=my_module.make_{name.split('.')[-1]}), importable from where the run starts."
        )
    return value


@dataclasses.dataclass
class TaskConfig(ConfigBase):
    """The ``task`` group.

    Attributes:
        name: the task's name (a label in results and tables).
        env: the env (``null``: cart-pole). ``{id: <gymnasium id>, <gymnasium.make kwargs>...}`` builds it with TorchRL's ``GymEnv``
            (``CartPole-v1`` and ``ContinuousCartPole-v1`` through the library's cart-pole pipeline);
            ``{_target_: module.callable, <kwargs>...}`` calls your factory, which returns any TorchRL env
            (``GymEnv``, ``TransformedEnv``, a custom ``EnvBase``). A ``StepCounter`` is added if missing.
        expert: a shipped expert's name (``pid``, ``pd``, ``lqr``, ``pendulum_swingup``, ``mountain_car``,
            ``lunar_lander_heuristic``) or ``{_target_: module.callable, <kwargs>...}`` returning a TensorDict
            module that writes ``"expert_action"`` (the label) or, like any TorchRL actor, ``"action"``.
        in_keys: the observation entry a state novice reads (one key; concatenate several in the env with
            TorchRL's ``CatTensors``).
        features: the state novice's feature step: a cart-pole name (``paper``: theta*100, theta_dot*10;
            ``state``), ``{indices: [...], scales: [...]}``, or ``null`` (the observation as it is).
        symmetry: ``cartpole`` (the task is odd: ``novice.mirror`` may add mirrored labels) or ``null``.
        metric: ``return`` or ``balanced_duration`` (cart-pole; equal to its return): what tables report.
        success: ``null``, ``reached_goal`` (the episode terminated before its cap), or
            ``{return_at_least: <level>}``.
        pixel_crop: the ``env.crop`` of the recipes' visual runs on this task unless the command line sets
            ``env.crop`` (``recipes/conf/base.yaml`` reads it): cart-pole's is ``follow_cart``, the window that
            follows the cart; ``null``: the whole frame.

    A task's yaml file (``recipes/conf/task/<name>.yaml``) also picks the task's protocol and novice presets
    (hydra defaults), which the command line's ``protocol=...`` and ``novice=...`` override.
    """

    _group: ClassVar[str] = "task"

    name: str = "cartpole"
    env: Any = None  # None: {"id": "CartPole-v1"}
    expert: Any = "pid"
    in_keys: List[str] = dataclasses.field(default_factory=lambda: ["observation"])
    features: Any = "paper"
    symmetry: Optional[str] = "cartpole"
    metric: str = "balanced_duration"
    success: Any = None
    pixel_crop: Any = None

    def validate(self) -> None:
        name = self.label
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"{name('name')}={self.name!r} is not allowed: a non-empty name.")
        self.env = self._check_env(self.env)
        self.expert = self._check_expert(self.expert)
        if isinstance(self.in_keys, str):
            self.in_keys = [self.in_keys]
        if not isinstance(self.in_keys, (list, tuple)) or len(self.in_keys) != 1 or not all(isinstance(k, str) and k for k in self.in_keys):
            raise ValueError(
                f"{name('in_keys')}={self.in_keys!r} is not allowed: one observation key, e.g. [observation]. To feed "
                "several entries, concatenate them in your env (torchrl.envs.CatTensors) and name the result."
            )
        self.in_keys = list(self.in_keys)
        self.features = self._check_features(self.features)
        if self.symmetry is not None:
            self.symmetry = check_choice(name("symmetry"), self.symmetry, SYMMETRIES)
        self.metric = check_choice(name("metric"), self.metric, METRICS)
        self.success = self._check_success(self.success)
        if self.pixel_crop is not None and not (self.pixel_crop in CROP_NAMES or isinstance(self.pixel_crop, (list, tuple))):
            raise ValueError(
                f"{name('pixel_crop')}={self.pixel_crop!r} is not allowed: null, a crop name ({', '.join(CROP_NAMES)}) or "
                "[top, left, height, width] (checked as env.crop)."
            )

    # ------------------------------------------------------------------ checks
    def _check_env(self, env: Any) -> dict[str, Any]:
        label = self.label("env")
        if env is None:
            env = "CartPole-v1"
        if isinstance(env, str):
            env = {"id": env}
        if not isinstance(env, Mapping) or ("id" in env) == ("_target_" in env):
            raise ValueError(
                f"{label}={env!r} is not allowed: pass {{id: <gymnasium id>}} (e.g. task.env.id=Pendulum-v1) or "
                "{_target_: module.callable} (your factory returning a TorchRL env), one of the two."
            )
        if "_target_" in env:
            return _factory(label, env, "env factory")
        env = dict(env)
        if not isinstance(env["id"], str) or not env["id"]:
            raise ValueError(f"{label}.id={env['id']!r} is not allowed: a gymnasium env id, e.g. Pendulum-v1.")
        if env["id"] in CARTPOLE_ENVS and len(env) > 1:
            raise ValueError(
                f"{label}={env!r} is not allowed: the cart-pole envs take no gymnasium kwargs here (their options are "
                "the env and protocol groups')."
            )
        return env

    def _check_expert(self, expert: Any) -> Any:
        label = self.label("expert")
        if isinstance(expert, Mapping):
            return _factory(label, expert, "expert factory")
        expert = check_choice(label, expert, TASK_EXPERTS)
        envs = TASK_EXPERTS[expert]
        env_id = self.env.get("id")
        if env_id is not None:
            fits = env_id in CARTPOLE_ENVS if envs is None else env_id in envs
            if not fits:
                meant = "a cart-pole env (CartPole-v1, ContinuousCartPole-v1)" if envs is None else " or ".join(envs)
                raise ValueError(
                    f"{label}={expert!r} is not allowed with task.env.id={env_id!r}: that expert is written for {meant}. "
                    "Pick the task's own expert (task=<name> sets both), or name yours with task.expert._target_."
                )
        return expert

    def _check_features(self, features: Any) -> Any:
        label = self.label("features")
        if features is None:
            return None
        if isinstance(features, str):
            from torchrl_devdagger.config.novice import FEATURES  # a leaf module: no cycle

            if self.env.get("id") not in CARTPOLE_ENVS:
                raise ValueError(
                    f"{label}={features!r} is not allowed for task.env={self.env!r}: the named feature steps "
                    f"({', '.join(FEATURES)}) index cart-pole's state. Use null or {{indices: [...], scales: [...]}}."
                )
            return check_choice(label, features, FEATURES)
        if not isinstance(features, Mapping) or set(features) != {"indices", "scales"}:
            raise ValueError(f"{label}={features!r} is not allowed: a cart-pole name, null or {{indices: [...], scales: [...]}}.")
        indices = [check_int(f"{label}.indices[{i}]", v, minimum=0) for i, v in enumerate(features["indices"])]
        scales = [check_positive(f"{label}.scales[{i}]", v) for i, v in enumerate(features["scales"])]
        if not indices or len(indices) != len(scales):
            raise ValueError(f"{label}: indices and scales must be non-empty lists of the same length, got {features!r}.")
        return {"indices": indices, "scales": scales}

    def _check_success(self, success: Any) -> Any:
        label = self.label("success")
        if success is None or success == "reached_goal":
            return success
        if isinstance(success, Mapping) and set(success) == {"return_at_least"}:
            level = success["return_at_least"]
            if isinstance(level, bool) or not isinstance(level, (int, float)):
                raise ValueError(f"{label}.return_at_least={level!r} is not allowed: a number.")
            return {"return_at_least": float(level)}
        raise ValueError(f"{label}={success!r} is not allowed: null, reached_goal or {{return_at_least: <level>}}.")

    # ------------------------------------------------------------------ derived
    @property
    def is_cartpole(self) -> bool:
        """Whether the env is one of the library's cart-poles (built by :func:`~torchrl_devdagger.envs.make_cartpole_env`)."""
        return self.env.get("id") in CARTPOLE_ENVS

    @property
    def continuous_cartpole(self) -> bool:
        """Whether the env is the continuous-force cart-pole."""
        return bool(CARTPOLE_ENVS.get(self.env.get("id"), False))

    @property
    def custom_env(self) -> bool:
        """Whether the env comes from a user's factory (``task.env._target_``)."""
        return "_target_" in self.env
