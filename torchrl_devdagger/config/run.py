"""The ``collector``, ``dataset``, ``evaluation``, ``diagnostics`` and ``logger`` groups of a recipe run."""
from __future__ import annotations

import dataclasses
from typing import ClassVar, List, Optional, Union

from torchrl_devdagger._validation import check_bool, check_choice, check_int, check_probability
from torchrl_devdagger.config._base import ConfigBase

__all__ = [
    "BACKENDS",
    "BUDGET_NAMES",
    "LABEL_MODES",
    "LOGGER_BACKENDS",
    "WHEN_FULL",
    "CollectorConfig",
    "DatasetConfig",
    "DiagnosticsConfig",
    "EvaluationConfig",
    "LoggerConfig",
]

#: Where collector workers run: TorchRL's multi-process collector, or its Ray collector.
BACKENDS = ("multiprocessing", "ray")
#: ``collector.total_frames`` / ``refit_every`` may name the protocol's demonstration budget.
BUDGET_NAMES = ("bc_demo",)
#: Who labels: the expert only, or also the novice's own outputs where the expert was not asked.
LABEL_MODES = ("expert", "expert_and_novice")
#: What a full dataset does with a new label.
WHEN_FULL = ("error", "drop_oldest", "drop_lowest_std")
LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "none")
MAX_NUM_ENVS = 1000  # training seeds of seed s are 1000 * s + i
MAX_NUM_WORKERS = 256


@dataclasses.dataclass
class CollectorConfig(ConfigBase):
    """The ``collector`` group: how much is collected, how often the novice is refitted, and where.

    Attributes:
        total_frames: env steps of the run (over all envs); ``null``: the protocol's ``train_frames``;
            ``bc_demo``: the protocol's demonstration budget.
        refit_every: env steps between refits; ``bc_demo``: one refit at the end of the demonstrations.
        execute_expert: where queried, the expert's action is executed (the paper's choice).
        random_action_prob: DART-style noise: a uniform random action replaces the executed one this often.
        num_envs: > 1: a fleet of envs sharing the expert (a ``SerialEnv``).
        num_workers: > 1: TorchRL's multi-process collector, ``num_envs`` envs each.
        backend: ``multiprocessing`` or ``ray`` (TorchRL's Ray collector; ``pip install "torchrl-devdagger[ray]"``).
        ray_address: ``backend=ray``: ``null`` starts a local Ray instance; ``auto`` or ``ray://<head>:10001`` joins a cluster.
        label_budget: the most expert labels the run may take, warm-up included (``null``: no cap); once spent, no
            gate queries and the novice drives (:class:`~torchrl_devdagger.dagger.LabelBudgetGate`; on workers, split
            over them). A gate that stops asking earlier uses fewer.
    """

    _group: ClassVar[str] = "collector"

    total_frames: Union[int, str, None] = None
    refit_every: Union[int, str] = 30
    execute_expert: bool = True
    random_action_prob: float = 0.0
    num_envs: int = 1
    num_workers: int = 1
    backend: str = "multiprocessing"
    ray_address: Optional[str] = None
    label_budget: Optional[int] = None

    def validate(self) -> None:
        name = self.label
        if self.label_budget is not None:
            self.label_budget = check_int(name("label_budget"), self.label_budget, minimum=0)
        for field in ("total_frames", "refit_every"):
            value = getattr(self, field)
            if isinstance(value, str):
                check_choice(name(field), value, BUDGET_NAMES)
            elif value is not None or field == "refit_every":
                setattr(self, field, check_int(name(field), value, minimum=1))
        self.execute_expert = check_bool(name("execute_expert"), self.execute_expert)
        self.random_action_prob = check_probability(name("random_action_prob"), self.random_action_prob)
        self.num_envs = check_int(name("num_envs"), self.num_envs, minimum=1)
        if self.num_envs > MAX_NUM_ENVS:
            raise ValueError(
                f"collector.num_envs={self.num_envs} is not allowed: at most {MAX_NUM_ENVS} (the training seeds of "
                "seed s are 1000 * s + i, and must not reach those of seed s + 1)."
            )
        self.num_workers = check_int(name("num_workers"), self.num_workers, minimum=1)
        if self.num_workers > MAX_NUM_WORKERS:
            raise ValueError(
                f"collector.num_workers={self.num_workers} is not allowed: at most {MAX_NUM_WORKERS} (with num_envs "
                "envs each, the training seeds 1000 * seed + i must stay below those of the next seed)."
            )
        if self.num_workers * self.num_envs > MAX_NUM_ENVS:
            raise ValueError(
                f"collector.num_workers={self.num_workers} x collector.num_envs={self.num_envs} envs is not allowed: at "
                f"most {MAX_NUM_ENVS} envs in all (the training seeds of seed s are 1000 * s + i)."
            )
        self.backend = check_choice(name("backend"), self.backend, BACKENDS)
        address = self.ray_address
        if address is not None and (not isinstance(address, str) or not address):
            raise ValueError(
                f"collector.ray_address={address!r} is not allowed: null (a local Ray instance), \"auto\" or "
                "\"ray://<head node>:10001\"."
            )
        if address is not None and self.backend != "ray":
            raise ValueError(f"collector.ray_address={address!r} needs collector.backend=ray (got {self.backend!r}).")

    @property
    def all_envs(self) -> int:
        """Envs over all workers."""
        return self.num_envs * self.num_workers

    @property
    def in_process(self) -> bool:
        """Whether the collection runs in this process (one worker, not on Ray)."""
        return self.num_workers == 1 and self.backend == "multiprocessing"

    @property
    def ray_init_config(self) -> Optional[dict]:
        """``ray.init`` keyword arguments for ``backend=ray`` (None otherwise)."""
        if self.backend != "ray":
            return None
        if self.ray_address is not None:
            return {"address": self.ray_address}
        return {"num_cpus": self.num_workers, "include_dashboard": False}


@dataclasses.dataclass
class DatasetConfig(ConfigBase):
    """The ``dataset`` group: the aggregated labels the novice is refitted on.

    Attributes:
        max_size: rows kept; ``null``: the run's ``total_frames`` (a run takes at most one label per step).
        label_mode: ``expert`` or ``expert_and_novice`` (the authors' self-labelling, for faithfulness runs).
        when_full: ``error`` (refuse new labels), ``drop_oldest`` (ring buffer) or ``drop_lowest_std``
            (evict the row of lowest novice std when it was labelled).
    """

    _group: ClassVar[str] = "dataset"

    max_size: Optional[int] = None
    label_mode: str = "expert"
    when_full: str = "error"

    def validate(self) -> None:
        if self.max_size is not None:
            self.max_size = check_int(self.label("max_size"), self.max_size, minimum=1)
        self.label_mode = check_choice(self.label("label_mode"), self.label_mode, LABEL_MODES)
        self.when_full = check_choice(self.label("when_full"), self.when_full, WHEN_FULL)


@dataclasses.dataclass
class EvaluationConfig(ConfigBase):
    """The ``evaluation`` group.

    Attributes:
        baselines: also evaluate the expert and a random policy on the same evaluation seeds.
        curve_points: learning curve: evaluate the novice at these fractions of the collection budget
            (besides the final evaluation); ``[]``: none.
        curve_episodes: episodes per curve point (the first of the run's evaluation seeds).
        figures: write ``curves.png`` (the task metric against expert labels: the curve points, the final
            evaluation, the expert's and random policy's levels) and ``queries.png`` (labels and the gate's
            score against collection steps).
        baseline_cache: a folder where the baselines' evaluations and the diagnostics' held-out states are
            kept (:class:`~torchrl_devdagger.evaluation.BaselineCache`, keyed by the task, expert, env, the
            protocol's episode cap and evaluation noise, the seeds and the git commit), so runs that share
            them compute them once; ``None``: every run evaluates them. Clear it after changing the code outside git.
    """

    _group: ClassVar[str] = "evaluation"

    baselines: bool = True
    curve_points: List[float] = dataclasses.field(default_factory=lambda: [0.25, 0.5])
    curve_episodes: int = 5
    figures: bool = True
    baseline_cache: Optional[str] = None

    def validate(self) -> None:
        if self.baseline_cache is not None and (not isinstance(self.baseline_cache, str) or not self.baseline_cache):
            raise ValueError(f"evaluation.baseline_cache={self.baseline_cache!r}: expected a folder path, or null for no cache.")
        if not isinstance(self.baselines, bool):
            raise ValueError(f"evaluation.baselines={self.baselines!r}: expected true or false.")
        points = [] if self.curve_points is None else self.curve_points
        if not isinstance(points, (list, tuple)):
            raise ValueError(f"evaluation.curve_points={points!r}: expected a list of fractions in (0, 1], e.g. [0.1, 0.3].")
        for p in points:
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0.0 < float(p) <= 1.0):
                raise ValueError(f"evaluation.curve_points: {p!r} is not a fraction in (0, 1] of the collection budget.")
        self.curve_points = [float(p) for p in points]
        self.curve_episodes = check_int(self.label("curve_episodes"), self.curve_episodes, minimum=1)
        self.figures = check_bool(self.label("figures"), self.figures)


@dataclasses.dataclass
class DiagnosticsConfig(ConfigBase):
    """The ``diagnostics`` group: calibration of the novice's std on held-out states.

    Attributes:
        episodes: held-out episodes (0: no diagnostics).
        random_action_prob: held-out behaviour: the expert, with this much uniform random action.
        figures: also write ``calibration.png``, ``latent_space.png`` (visual) or ``uncertainty_map.png`` (state).
    """

    _group: ClassVar[str] = "diagnostics"

    episodes: int = 10
    random_action_prob: float = 0.2
    figures: bool = False

    def validate(self) -> None:
        self.episodes = check_int(self.label("episodes"), self.episodes, minimum=0)
        self.random_action_prob = check_probability(self.label("random_action_prob"), self.random_action_prob)
        self.figures = check_bool(self.label("figures"), self.figures)


@dataclasses.dataclass
class LoggerConfig(ConfigBase):
    """The ``logger`` group: a TorchRL logger under the run folder's ``logs/``.

    Attributes:
        backend: ``csv``, ``tensorboard`` (``pip install "torchrl-devdagger[tensorboard]"``), ``wandb`` or ``none``.
        exp_name: the experiment's name.
    """

    _group: ClassVar[str] = "logger"

    backend: str = "csv"
    exp_name: str = "devdagger"

    def validate(self) -> None:
        self.backend = check_choice(self.label("backend"), self.backend, LOGGER_BACKENDS)
