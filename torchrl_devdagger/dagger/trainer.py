"""The DAgger trainer: TorchRL's collector loop, with a refit of the novice after every batch."""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector, Collector
from torchrl.envs import EnvBase, TransformedEnv

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.dagger.checkpoint import (
    gym_env_state,
    load_checkpoint,
    save_checkpoint,
    set_gym_env_state,
)
from torchrl_devdagger.dagger.collectors import make_collector, sync_policy
from torchrl_devdagger.dagger.dataset import LabelledReplayBuffer
from torchrl_devdagger.dagger.learners import NoviceLearner
from torchrl_devdagger.dagger.query_transform import ExpertQueryTransform

__all__ = ["DAggerTrainer", "TrainResult", "collection_batch", "find_query_transform", "WORKERS_RESUME_ERROR"]

_FORMAT = "torchrl-devdagger-checkpoint"

BATCHED_RESUME_ERROR = (
    "resume is not supported for a run over several envs (collector.num_envs > 1, a batched env): exact "
    "resume needs the runtime state of every gymnasium env inside the SerialEnv and of its buffers, which "
    "the checkpoint does not hold yet. Rerun from scratch, or use collector.num_envs=1 for resumable runs "
    "(the checkpoints of a fleet run still hold the novice, the dataset, the gate and the results so far)."
)

WORKERS_RESUME_ERROR = (
    "resume is not supported for a run on collector workers (collector.num_workers > 1 or collector.backend=ray): the envs, "
    "experts and gates live in the worker processes, whose runtime state the checkpoint does not hold. "
    "Rerun from scratch, or collect in-process (collector.num_workers=1, collector.backend=multiprocessing) "
    "for resumable runs (the checkpoints of a run on workers still hold the novice, the dataset and the "
    "results so far)."
)


def find_query_transform(env: EnvBase) -> ExpertQueryTransform:
    """The :class:`ExpertQueryTransform` of a transformed env (raises if there is none)."""
    if isinstance(env, TransformedEnv):
        transforms = getattr(env.transform, "transforms", [env.transform])
        for transform in transforms:
            if isinstance(transform, ExpertQueryTransform):
                return transform
    raise ValueError(
        "The env has no ExpertQueryTransform: append one with "
        "env.append_transform(ExpertQueryTransform(expert, gate)) before training."
    )


def collection_batch(total_frames: int, refit_every: int, num_envs: int = 1) -> int:
    """The collector's ``frames_per_batch``: env steps per batch, over all ``num_envs`` envs.

    One env: ``gcd(refit_every, total_frames)``. ``N`` envs: a batch is a whole number of
    collection steps (one step of each env, ``N`` env steps): ``N * gcd(ceil(refit_every / N),
    total_frames / N)``, so ``refit_every`` is rounded up to a multiple of ``N`` (30 with 8 envs
    refits every 32 env steps) and ``total_frames`` must be a multiple of ``N``.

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


@dataclass
class TrainResult:
    """What a training run produced (also in the checkpoint and the logs).

    ``frames`` counts env steps over all envs (``num_envs`` per collection step). The per-env
    figures (lists of ``num_envs`` values) sum to the totals: ``labels_per_env`` to
    ``expert_labels``, ``novice_steps_per_env`` (steps the expert did not drive) to ``frames -
    expert_steps``, ``denied_per_env`` (queries a :class:`~torchrl_devdagger.dagger.FleetGate`
    budget refused) to ``denied_queries``. ``max_labels_per_step`` is the most labels taken in
    one collection step, over all envs.
    """

    frames: int = 0
    expert_labels: int = 0
    forced_labels: int = 0
    self_labels: int = 0
    expert_steps: int = 0
    context_switches: int = 0
    refits: int = 0
    failed_fits: int = 0
    refit_seconds: float = 0.0
    wall_seconds: float = 0.0
    episode_lengths: list[int] = field(default_factory=list)
    thresholds: list[float] = field(default_factory=list)
    query_rates: list[float] = field(default_factory=list)
    labels_per_batch: list[int] = field(default_factory=list)
    curve: list[dict[str, float]] = field(default_factory=list)
    num_envs: int = 1
    labels_per_env: list[int] = field(default_factory=list)
    novice_steps_per_env: list[int] = field(default_factory=list)
    denied_queries: int = 0
    denied_per_env: list[int] = field(default_factory=list)
    max_labels_per_step: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def novice_share_per_env(self) -> list[float]:
        """Per env, the share of its steps that the novice drove (the expert did not)."""
        steps = self.frames / max(self.num_envs, 1)
        return [n / steps if steps else math.nan for n in self.novice_steps_per_env]


class DAggerTrainer:
    """Runs a DAgger variant inside a TorchRL :class:`~torchrl.collectors.Collector`.

    The env carries an :class:`ExpertQueryTransform` (expert + gate). The collector runs the
    novice's policy; after each batch the trainer stores the labelled rows in the
    :class:`LabelledReplayBuffer`, and every ``refit_every`` collection steps (if labels came in)
    refits the novice on the whole dataset (the threshold follows, see
    :class:`UncertaintyGate`), logs, and writes a checkpoint. The collector's batches are
    ``gcd(refit_every, total_frames)`` steps, so that exactly ``total_frames`` are collected.
    Between refits, each label also reaches the novice at once through
    :meth:`NoviceLearner.condition` (a GP conditions on it; an MLP ignores it).

    Checkpoints (``run_dir/checkpoint/``, written atomically after every refit and at the end, the
    previous one kept) hold the novice, the dataset (with the replay buffer's own ``dumps``), gate, expert and
    RNG states, the logger step, and the env's runtime state, so ``resume=True`` continues a killed
    run exactly: same labels, same dataset, same results as an uninterrupted run with that seed.

    A fleet: ``env`` may be a batched env of N envs (``TransformedEnv(SerialEnv(N, ...),
    ExpertQueryTransform(...))``, see :func:`~torchrl_devdagger.factories.make_training_env`).
    ``total_frames`` and ``refit_every`` then count env steps over all envs (N per collection
    step; see :func:`collection_batch` for the batch size); labels, episode lengths, thresholds
    and query rates are over all envs, in time order (a batch ``[N, T]`` is read step by step,
    env by env: the dataset's ``"collection_step"`` of the label of env ``i`` at fleet step ``t``
    is ``t * N + i``), and :class:`TrainResult` adds per-env figures. Checkpoints of a fleet run
    hold everything but the envs' runtime state (that of N gymnasium envs inside a
    :class:`~torchrl.envs.SerialEnv` is not snapshotted): ``resume=True`` with a batched env raises.

    Workers: ``env`` may be a sequence of ``W`` env factories (picklable callables; each builds
    a worker's env, a single env or a batched one of ``E`` envs, with its own
    :class:`ExpertQueryTransform`, expert and gate). The collection then runs on TorchRL's
    multi-process collector (``backend="multiprocessing"``) or Ray collector (``backend="ray"``),
    see :func:`~torchrl_devdagger.dagger.make_collector`; the run counts ``W * E`` envs, in worker
    order, as a fleet does. The novice is refitted here, in the trainer's process, and its weights
    and buffers (the GP's training set and hyperparameters) reach every worker through TorchRL's
    weight sync after each batch that changed it: a refit, or new labels, which the trainer
    conditions the novice on at the end of the batch (in-process, a label conditions the novice at
    once; with workers, a worker's labels reach all workers at the end of the batch, every
    ``frames_per_batch / W`` steps). Each worker's gate decides for its own envs (a
    :class:`~torchrl_devdagger.dagger.FleetGate` budget is per worker, a warm-up is counted per
    worker). ``resume=True`` with workers raises.

    An expert that gives up (an :class:`~torchrl_devdagger.experts.ExpertUnavailableError` inside
    the :class:`ExpertQueryTransform`, which then flags the step ``("next", "expert_failed")`` and
    stops querying): the trainer stores the batch as usual, writes a checkpoint holding every label
    so far (the batch in flight included) and raises the error, with a note on how to resume.

    Args:
        env (EnvBase or sequence of callables): a single env, or a batched env with a 1-D batch (N
            envs), with an :class:`ExpertQueryTransform`; or the env factories of the workers.
        learner (NoviceLearner): the novice and how to refit it.
        dataset (LabelledReplayBuffer): the aggregated dataset.
        total_frames (int): env steps (collection steps with one env); a multiple of N.
        refit_every (int): env steps between refits (rounded up to a multiple of N).
        input_key (NestedKey): the dataset entry the novice learns from (``"pixels"`` for a visual novice).
        policy_device (torch.device, optional): where the collector runs the novice (e.g. ``"cuda"``);
            the env, the expert and the dataset stay on the env's device.
        logger: a TorchRL logger, or ``None``.
        run_dir (str or Path, optional): where checkpoints go; ``None`` writes none.
        progress (bool): show a tqdm progress bar.
        resume (bool): continue from the checkpoint in ``run_dir``.
        callbacks (sequence of callables, optional): each is called as ``callback(trainer)`` after
            every batch (after the refit, before the checkpoint), e.g. to evaluate the novice
            during training; what a callback stores in ``trainer.result.curve`` is checkpointed.
            A callback must not draw from torch's global RNG (wrap it in
            ``torch.random.fork_rng()``), or a resumed run would differ from an uninterrupted one.
        backend (str): with env factories, ``"multiprocessing"`` (default) or ``"ray"``.
        ray_init_config (mapping, optional): ``ray.init`` options with ``backend="ray"``, e.g.
            ``{"address": "auto"}`` for a running cluster; default: a local instance.
    """

    def __init__(
        self,
        env: EnvBase,
        learner: NoviceLearner,
        dataset: LabelledReplayBuffer,
        *,
        total_frames: int,
        refit_every: int = 30,
        input_key: NestedKey = "observation",
        policy_device: torch.device | str | None = None,
        logger=None,
        run_dir: str | Path | None = None,
        progress: bool = True,
        resume: bool = False,
        callbacks: Sequence[Callable[["DAggerTrainer"], None]] = (),
        backend: str = "multiprocessing",
        ray_init_config: dict[str, Any] | None = None,
    ):
        self.env_factories: list[Callable[[], EnvBase]] | None = None
        if not isinstance(env, EnvBase):
            if not isinstance(env, Sequence) or not env or not all(callable(f) for f in env):
                raise TypeError(
                    f"DAggerTrainer(env) takes an env or a non-empty sequence of env factories (one per worker), "
                    f"got {type(env).__name__}."
                )
            self.env_factories = list(env)
            env = self.env_factories[0]()  # a probe: the envs' batch size and query transform
        self.env = env
        self.backend = backend
        self.ray_init_config = ray_init_config
        self.num_workers = 1 if self.env_factories is None else len(self.env_factories)
        self.learner = learner
        self.dataset = dataset
        self.total_frames = check_int("total_frames", total_frames, minimum=1)
        self.refit_every = check_int("refit_every", refit_every, minimum=1)
        self.input_key = input_key
        self.policy_device = policy_device
        self.logger = logger
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.progress = bool(progress)
        self.callbacks = list(callbacks)
        self.query = find_query_transform(env)
        if len(env.batch_size) > 1:
            raise ValueError(f"DAggerTrainer takes a single env or a 1-D batch of envs, got batch size {tuple(env.batch_size)}.")
        self.num_envs = env.batch_size.numel() * self.num_workers
        self.batched = self.num_envs > 1
        if self.env_factories is None:
            self.query.on_label = self._on_label
        else:  # the workers label; the probe only told the envs' shape
            env.close(raise_if_closed=False)
        self.frames_per_batch = collection_batch(self.total_frames, self.refit_every, self.num_envs)
        self._refit_frames = self.num_envs * -(-self.refit_every // self.num_envs)
        self.result = TrainResult(num_envs=self.num_envs)
        self._previous_executed: torch.Tensor | None = None
        self._labels_since_refit = 0
        self._novice_changed = False
        self._resume_state: dict[str, Any] | None = None
        if resume:
            if self.run_dir is None:
                raise ValueError("resume=True needs run_dir, the folder of the run to continue.")
            if self.env_factories is not None:
                raise ValueError(WORKERS_RESUME_ERROR)
            if self.batched:
                raise ValueError(BATCHED_RESUME_ERROR)
            self._resume_state, self._resume_path = load_checkpoint(self.run_dir)
            if int(self._resume_state.get("num_workers", 1)) != 1:
                raise ValueError(WORKERS_RESUME_ERROR)
            if int(self._resume_state.get("num_envs", 1)) != 1:
                raise ValueError(BATCHED_RESUME_ERROR)

    # ---------------------------------------------------------------- collection
    def _on_label(self, states: TensorDictBase, labels: torch.Tensor) -> None:
        self.learner.condition(states.get(self.input_key), labels)

    def _make_collector(self, frames: int) -> BaseCollector:
        # Batches of gcd(refit_every, total_frames) steps: exactly total_frames are collected
        # (1000 with refits every 30 gives batches of 10) and refits fall every refit_every steps.
        # With N envs a batch is N * (collection steps); see collection_batch.
        return make_collector(
            self.env if self.env_factories is None else self.env_factories,
            self.learner.policy,
            frames_per_batch=self.frames_per_batch,
            total_frames=frames,
            backend=self.backend,
            policy_device=self.policy_device,
            ray_init_config=self.ray_init_config,
        )

    def train(self) -> TrainResult:
        """Collects ``total_frames`` steps, refitting after each batch; returns the run's figures."""
        start = time.perf_counter()
        if self._resume_state is not None:
            self._restore(self._resume_state)
        remaining = self.total_frames - self.result.frames
        if remaining <= 0:
            return self.result
        collector = self._make_collector(remaining)
        if self._resume_state is not None:
            self._restore_runtime(collector, self._resume_state)
            self._resume_state = None
        bar = self._progress_bar()
        try:
            for data in collector:
                refitted = self._process_batch(data)
                failure = self._expert_failure(data)
                if failure is not None:  # the labels so far are stored: keep them, then stop
                    if self.run_dir is not None:
                        self.save(collector)
                    raise failure
                if self._novice_changed:
                    sync_policy(collector, self.learner.policy)
                self.result.wall_seconds += time.perf_counter() - start
                for callback in self.callbacks:  # not counted in the training time
                    callback(self)
                start = time.perf_counter()
                finished = self.result.frames >= self.total_frames
                # Batches without labels change nothing a resume could lose: a resume from the
                # last refit replays them exactly.
                if self.run_dir is not None and (refitted or finished):
                    self.save(collector)
                if bar is not None:
                    bar.update(data.numel())
                    bar.set_postfix(self._postfix(), refresh=False)
        finally:
            if bar is not None:
                bar.close()
            collector.shutdown()
        return self.result

    def _expert_failure(self, data: TensorDictBase) -> Exception | None:
        """The error of an expert that gave up in this batch (``"expert_failed"``), or ``None``."""
        failed = data.get(("next", "expert_failed"), None)
        if failed is None or not bool(failed.any()):
            return None
        if self.env_factories is None and self.query.failed_error is not None:
            error = self.query.failed_error
        else:  # the error itself stayed in the worker
            from torchrl_devdagger.experts import ExpertUnavailableError

            worker_error = RuntimeError("the error was raised in a collector worker; see its warning")
            error = ExpertUnavailableError(
                "The expert of a collector worker gave up (see the worker's warning for its attempts and last error).",
                attempts=0, timeout_s=None, last_error=worker_error,
            )
        where = f"; the checkpoint in {self.run_dir / 'checkpoint'} holds every label so far" if self.run_dir is not None else ""
        error.add_note(
            f"DAggerTrainer stopped after {self.result.frames} env steps with {self.result.expert_labels} expert "
            f"labels{where}: restore the expert and rerun with resume=<run dir>."
        )
        return error

    def _progress_bar(self):
        if not self.progress:
            return None
        from tqdm.auto import tqdm

        return tqdm(total=self.total_frames, initial=self.result.frames, desc="collection steps", unit="step")

    def _postfix(self) -> dict[str, Any]:
        recent = self.result.episode_lengths[-5:]
        return {
            "labels": self.result.expert_labels,
            "dataset": len(self.dataset),
            "episode": f"{sum(recent) / len(recent):.0f}" if recent else "-",
        }

    def _process_batch(self, data: TensorDictBase) -> bool:
        """Stores the batch's labels, refits if there are new ones (returns whether it did), logs."""
        if self.batched:
            # [N, T] (or [W, E, T] from W workers of E envs) -> [T, N] -> rows in time order, env
            # by env within a step (the order in which the gate decided and the novice
            # conditioned on the labels).
            data = data.reshape(self.num_envs, -1).permute(1, 0)
        data = data.reshape(-1)
        n = data.shape[0]
        data.set("collection_step", torch.arange(self.result.frames, self.result.frames + n))
        rows = self.dataset.extend_labelled(data)
        self.result.frames += n
        queried = data.get(("next", "expert_queried")).reshape(-1)
        executed = data.get(("next", "expert_executed")).reshape(-1)
        self.result.expert_labels += int(queried.sum())
        self.result.forced_labels += int(data.get(("next", "expert_forced")).sum())
        self.result.self_labels += int(rows["self_labelled"].sum()) if len(rows) else 0
        self.result.expert_steps += int(executed.sum())
        self.result.context_switches += self._count_switches(data, executed)
        self._count_per_env(data, queried, executed)
        self.result.labels_per_batch.append(int(queried.sum()))
        self.result.query_rates.append(float(queried.float().mean()))
        done = data.get(("next", "done")).reshape(-1)
        lengths = data.get(("next", "step_count")).reshape(-1)[done].tolist() if done.any() else []
        self.result.episode_lengths.extend(int(x) for x in lengths)

        self._labels_since_refit += len(rows)
        fit_info: dict[str, Any] = {}
        refit_due = self.result.frames % self._refit_frames == 0 or self.result.frames >= self.total_frames
        refit = refit_due and self._labels_since_refit > 0
        self._novice_changed = refit
        if self.env_factories is not None and len(rows) and not refit:
            # the workers' labels: what on_label does at once in-process, at the end of the batch
            expert_rows = rows[~rows["self_labelled"]]
            if len(expert_rows):
                self.learner.condition(expert_rows.get(self.input_key), expert_rows.get("label"))
                self._novice_changed = True
        if refit:
            self._labels_since_refit = 0
            dataset_rows = self.dataset[:]  # one copy of the dataset per refit
            fit_info = self.learner.refit(dataset_rows.get(self.input_key), dataset_rows.get("label"), rows=dataset_rows)
            self.result.refits += 1
            self.result.refit_seconds += fit_info.get("fit_seconds", 0.0)
            self.result.failed_fits += int(not fit_info.get("fit_ok", 1.0))
        thresholds = data.get(("next", "query_threshold")).reshape(-1)
        finite = thresholds[torch.isfinite(thresholds)]
        threshold = float(finite[-1]) if finite.numel() else math.nan
        self.result.thresholds.append(threshold)
        self._log(data, queried, threshold, lengths, fit_info)
        return bool(fit_info)

    def _count_switches(self, data: TensorDictBase, executed: torch.Tensor) -> int:
        """Expert <-> novice hand-overs within episodes (each env's), across batch boundaries too."""
        n_envs = self.num_envs
        executed = executed.reshape(-1, n_envs)  # [T, N]
        previous = self._previous_executed
        first_of_episode = data.get("step_count").reshape(-1, n_envs) == 0
        shifted = torch.cat([executed[:1] if previous is None else previous.reshape(1, n_envs), executed[:-1]])
        switches = (executed != shifted) & ~first_of_episode
        self._previous_executed = executed[-1].clone()
        return int(switches.sum())

    def _count_per_env(self, data: TensorDictBase, queried: torch.Tensor, executed: torch.Tensor) -> None:
        """Per-env labels, novice steps and denied queries, and the most labels of one collection step."""
        result, n_envs = self.result, self.num_envs
        queried, executed = queried.reshape(-1, n_envs), executed.reshape(-1, n_envs)  # [T, N]
        denied = data.get(("next", "expert_denied"), None)
        denied = torch.zeros_like(queried) if denied is None else denied.reshape(-1, n_envs)
        for name, counts in (
            ("labels_per_env", queried.sum(0)),
            ("novice_steps_per_env", (~executed).sum(0)),
            ("denied_per_env", denied.sum(0)),
        ):
            current = getattr(result, name)
            if len(current) != n_envs:
                current = [0] * n_envs
            setattr(result, name, [a + int(b) for a, b in zip(current, counts.tolist())])
        result.denied_queries += int(denied.sum())
        result.max_labels_per_step = max(result.max_labels_per_step, int(queried.sum(1).max()))

    def _log(self, data, queried, threshold, lengths, fit_info) -> None:
        if self.logger is None:
            return
        step = self.result.frames
        scalars = {
            "collection/expert_labels": self.result.expert_labels,
            "collection/dataset_size": len(self.dataset),
            "collection/query_rate": float(queried.float().mean()),
            "collection/context_switches": self.result.context_switches,
            "gate/threshold": threshold,
        }
        if lengths:
            scalars["collection/episode_length"] = sum(lengths) / len(lengths)
        if "scale" in data.keys():
            scalars["novice/mean_scale"] = float(data["scale"].float().mean())
        for key, value in fit_info.items():
            scalars[f"train/{key}"] = float(value)
        for name, value in scalars.items():
            if value is not None and not (isinstance(value, float) and math.isnan(value)):
                self.logger.log_scalar(name, value, step=step)

    # ---------------------------------------------------------------- checkpoints
    def _controller_state(self) -> dict[str, Any] | None:
        getter = getattr(self.query.expert, "state_dict_controller", None)
        return getter() if getter is not None else None

    def save(self, collector: BaseCollector | None = None) -> None:
        """Writes the checkpoint of the run so far to ``run_dir/checkpoint/``."""
        state = {
            "format": _FORMAT,
            "num_envs": self.num_envs,
            "num_workers": self.num_workers,
            "result": self.result.to_dict(),
            "learner": self.learner.state_dict(),
            # with workers, the gates and experts that ran are the workers'
            "gate": self.query.gate.state_dict() if self.env_factories is None else None,
            "expert": self._controller_state() if self.env_factories is None else None,
            "torch_rng": torch.get_rng_state(),
            "previous_executed": self._previous_executed,
            "labels_since_refit": self._labels_since_refit,
            "logger": self.logger.state_dict() if hasattr(self.logger, "state_dict") else None,
        }
        if collector is not None and self.env_factories is None and not self.batched:
            # in-process single env only: a fleet's or a worker's env state is not snapshotted
            carrier = collector._carrier.exclude("collector")
            state["env"] = {
                "gym": gym_env_state(self.env),
                "transforms": self.env.transform.state_dict(),
                "carrier": carrier.to_dict(),
            }
        save_checkpoint(self.run_dir, state, extra_dirs={"dataset": self._dump_dataset})

    def _dump_dataset(self, path: Path) -> None:
        path.mkdir(parents=True, exist_ok=True)
        if len(self.dataset) > 0:
            self.dataset.dumps(path)

    def _restore(self, state: dict[str, Any]) -> None:
        self.result = TrainResult(**state["result"])
        if not self.result.labels_per_env:  # a checkpoint from before the per-env figures
            self.result.labels_per_env = [self.result.expert_labels]
            self.result.novice_steps_per_env = [self.result.frames - self.result.expert_steps]
            self.result.denied_per_env = [self.result.denied_queries]
        self.learner.load_state_dict(state["learner"])
        self.query.gate.load_state_dict(state["gate"])
        if state["expert"] is not None:
            self.query.expert.load_controller_state(state["expert"])
        self._previous_executed = state["previous_executed"]
        self._labels_since_refit = int(state["labels_since_refit"])
        dataset_dir = self._resume_path / "dataset"  # the checkpoint loaded: checkpoint.prev/ after a fallback
        if self.result.expert_labels + self.result.self_labels > 0:
            self.dataset.loads(dataset_dir)
        received = getattr(self.dataset, "rows_received", len(self.dataset))  # rows stored, evicted ones included
        if received != self.result.expert_labels + self.result.self_labels:
            warnings.warn(
                f"The resumed dataset has received {received} rows for {self.result.expert_labels} expert labels "
                f"and {self.result.self_labels} self-labels.",
                stacklevel=2,
            )

    def _restore_runtime(self, collector: Collector, state: dict[str, Any]) -> None:
        env_state = state.get("env")
        if env_state is None:
            warnings.warn("The checkpoint has no env state: the resumed run starts a new episode.", stacklevel=2)
        else:
            set_gym_env_state(self.env, env_state["gym"])
            self.env.transform.load_state_dict(env_state["transforms"])
            carrier = TensorDict(env_state["carrier"], batch_size=collector._carrier.batch_size)
            collector._carrier.update(carrier)
        torch.set_rng_state(state["torch_rng"])
