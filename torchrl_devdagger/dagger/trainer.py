"""The DAgger trainer: the per-batch work of a DAgger run inside a TorchRL collector that the caller built.

For every batch of the collector: the labelled rows go to the dataset (:meth:`DAggerTrainer.store`),
the novice is refitted when due (:meth:`~DAggerTrainer.refit`), the new weights reach the
collector's workers (:meth:`~DAggerTrainer.sync`), the batch is logged, and after each refit a
checkpoint is written (:meth:`~DAggerTrainer.save`). :meth:`~DAggerTrainer.train` is that loop;
``recipes/devdagger/devdagger.py`` writes it out.
"""
from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector, Collector

from torchrl_devdagger._validation import check_int
from torchrl_devdagger.dagger.checkpoint import load_checkpoint, save_checkpoint
from torchrl_devdagger.dagger.collectors import sync_policy
from torchrl_devdagger.dagger.dataset import LabelledReplayBuffer
from torchrl_devdagger.dagger.learners import NoviceLearner
from torchrl_devdagger.dagger.query_transform import ExpertQueryTransform
from torchrl_devdagger.dagger.resume import EnvSnapshot, find_transform
from torchrl_devdagger.dagger.stats import TrainResult, time_ordered
from torchrl_devdagger.experts.reliable import ExpertUnavailableError

__all__ = ["DAggerTrainer", "RunCheckpoint", "TrainResult", "WORKERS_RESUME_ERROR", "BATCHED_RESUME_ERROR"]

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


class RunCheckpoint:
    """The last checkpoint of a run folder, read before the run's collector is built.

    Load it, give the env its runtime state (:meth:`restore_env`, before the collector's first reset),
    build the collector for the remaining :attr:`frames`, and pass it to :class:`DAggerTrainer`
    (``checkpoint=``), which restores the rest.

    Raises:
        ValueError: for a checkpoint of a run over several envs or on workers (not resumable).
        CheckpointError: when no checkpoint can be read.
    """

    def __init__(self, run_dir: str | Path):
        self.state, self.path = load_checkpoint(run_dir)
        if not self.state.get("in_process", True) or int(self.state.get("num_workers", 1)) != 1:
            raise ValueError(WORKERS_RESUME_ERROR)
        if int(self.state.get("num_envs", 1)) != 1:
            raise ValueError(BATCHED_RESUME_ERROR)

    @property
    def frames(self) -> int:
        """Env steps the run had collected."""
        return int(self.state["result"]["frames"])

    def restore_env(self, env) -> None:
        """Arms the env's :class:`EnvSnapshot` so that its next reset continues the run's episode."""
        snapshot = find_transform(env, EnvSnapshot)
        if snapshot is None:
            raise ValueError("RunCheckpoint.restore_env: the env has no EnvSnapshot transform (append one last).")
        snapshot.arm(self.state.get("env"))


class DAggerTrainer:
    """Refits a novice on the labels an :class:`ExpertQueryTransform` takes inside a TorchRL collector.

    The collector runs ``learner.policy`` on an env that carries an :class:`ExpertQueryTransform`
    (expert and gate). Per batch the trainer stores the labelled rows in the dataset in time order,
    refits the novice on the whole dataset every ``refit_every`` env steps (if labels came in), logs,
    and writes a checkpoint after each refit and at the end. In-process, each label also reaches the
    novice at once (:meth:`NoviceLearner.condition`, through the transform's ``on_label``); on
    workers, at the end of the batch, with a weight sync.

    Args:
        collector (BaseCollector): the caller's collector, with ``frames_per_batch`` from
            :func:`~torchrl_devdagger.config.collection_batch` (workers: see
            :func:`~torchrl_devdagger.dagger.make_collector`).
        learner (NoviceLearner): the novice and how to refit it.
        dataset (LabelledReplayBuffer): the aggregated dataset.
        total_frames (int): env steps of the whole run (over all envs).
        refit_every (int): env steps between refits (rounded up to a multiple of ``num_envs``).
        num_envs (int): envs the collector steps (over all workers).
        input_key (NestedKey): the dataset entry the novice learns from.
        query (ExpertQueryTransform, optional): the in-process env's transform (default: found in
            ``collector.env``); None on workers.
        logger: a TorchRL logger, or None.
        run_dir (str or Path, optional): where checkpoints go (``run_dir/checkpoint/``); None: none.
        checkpoint (RunCheckpoint, optional): the checkpoint to continue from.
        callbacks (sequence of callables): ``callback(trainer)`` after every batch (before its
            checkpoint); must not draw from torch's global RNG.

    Examples:
        >>> from torchrl_devdagger.dagger import GPLearner, LabelledReplayBuffer, UncertaintyGate, make_collector
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> from torchrl_devdagger.experts import PIDExpert
        >>> from torchrl_devdagger.modules import FeatureScaling, GPPolicy
        >>> learner = GPLearner(GPPolicy(2, feature=FeatureScaling([2, 3], [100.0, 10.0]), obs_shape=(4,),
        ...                              action_mapping="discrete"))
        >>> env = make_cartpole_env(max_steps=100, seed=0)
        >>> env.append_transform(ExpertQueryTransform(PIDExpert(), UncertaintyGate(0.7)))  # doctest: +ELLIPSIS
        TransformedEnv(...)
        >>> collector = make_collector(env, learner.policy, frames_per_batch=10, total_frames=100)
        >>> trainer = DAggerTrainer(collector, learner, LabelledReplayBuffer(100), total_frames=100, refit_every=30)
        >>> trainer.train().frames
        100
    """

    def __init__(
        self,
        collector: BaseCollector,
        learner: NoviceLearner,
        dataset: LabelledReplayBuffer,
        *,
        total_frames: int,
        refit_every: int = 30,
        num_envs: int = 1,
        input_key: NestedKey = "observation",
        query: ExpertQueryTransform | None = None,
        logger=None,
        run_dir: str | Path | None = None,
        checkpoint: RunCheckpoint | None = None,
        callbacks: Sequence[Callable[["DAggerTrainer"], None]] = (),
    ):
        self.collector = collector
        self.learner = learner
        self.dataset = dataset
        self.total_frames = check_int("total_frames", total_frames, minimum=1)
        self.refit_every = check_int("refit_every", refit_every, minimum=1)
        self.num_envs = check_int("num_envs", num_envs, minimum=1)
        self.input_key = input_key
        self.logger = logger
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.callbacks = list(callbacks)
        self.in_process = isinstance(collector, Collector)
        self.env = env = collector.env if self.in_process else None  # the in-process collector's env
        self.query = query if query is not None else find_transform(env, ExpertQueryTransform)
        if self.in_process and self.query is None:
            raise ValueError(
                "The collector's env has no ExpertQueryTransform: append one with "
                "env.append_transform(ExpertQueryTransform(expert, gate)) before building the collector."
            )
        self._snapshot = find_transform(env, EnvSnapshot) if self.num_envs == 1 else None
        if self.query is not None:
            self.query.on_label = self._on_label
        self._refit_frames = self.num_envs * -(-self.refit_every // self.num_envs)
        self.result = TrainResult(num_envs=self.num_envs)
        self._previous_executed: torch.Tensor | None = None
        self._labels_since_refit = 0
        self._novice_changed = False
        self.checkpoint = checkpoint  # the checkpoint this run continues (None for a new run)
        if checkpoint is not None:
            self._restore(checkpoint)

    # ---------------------------------------------------------------- the steps of a batch
    @property
    def frames(self) -> int:
        """Env steps collected so far (over all envs)."""
        return self.result.frames

    @property
    def finished(self) -> bool:
        """Whether the run has collected ``total_frames``."""
        return self.result.frames >= self.total_frames

    def _on_label(self, states: TensorDictBase, labels: torch.Tensor) -> None:
        self.learner.condition(states.get(self.input_key), labels)

    def store(self, data: TensorDictBase) -> TensorDictBase:
        """Puts a batch's labelled rows into the dataset (in time order) and counts the batch; returns the rows.

        On workers the novice is also conditioned on the batch's expert labels here (in-process it
        was, label by label, during the batch).
        """
        data = time_ordered(data, self.num_envs, self.result.frames)
        rows = self.dataset.extend_labelled(data)
        self._previous_executed, self._threshold, self._lengths = self.result.record(data, rows, self._previous_executed)
        self._labels_since_refit += len(rows)
        self._last_batch = data
        self._novice_changed = False
        if not self.in_process and len(rows) and not self.refit_due():
            expert_rows = rows[~rows["self_labelled"]]
            if len(expert_rows):
                self.learner.condition(expert_rows.get(self.input_key), expert_rows.get("label"))
                self._novice_changed = True
        return rows

    def refit_due(self) -> bool:
        """Whether a refit falls at this point of the run (every ``refit_every`` env steps and at the end) with new labels."""
        due = self.result.frames % self._refit_frames == 0 or self.finished
        return due and self._labels_since_refit > 0

    def refit(self) -> dict[str, Any]:
        """Refits the novice on the whole dataset; returns the fit's figures (``fit_seconds``, ``fit_ok``, ...)."""
        self._labels_since_refit = 0
        rows = self.dataset[:]  # one copy of the dataset per refit
        info = self.learner.refit(rows.get(self.input_key), rows.get("label"), rows=rows)
        self.result.refits += 1
        self.result.refit_seconds += info.get("fit_seconds", 0.0)
        self.result.failed_fits += int(not info.get("fit_ok", 1.0))
        self._novice_changed = True
        return info

    def sync(self) -> None:
        """Sends the novice's weights and buffers to the collector's workers if the batch changed it."""
        if self._novice_changed:
            sync_policy(self.collector, self.learner.policy)

    def log(self, fit: dict[str, Any] | None = None) -> None:
        """Logs the last batch (and its refit's figures) at the step count of its end."""
        if self.logger is None:
            return
        data = self._last_batch
        queried = data.get(("next", "expert_queried")).reshape(-1)
        scalars = {
            "collection/expert_labels": self.result.expert_labels,
            "collection/dataset_size": len(self.dataset),
            "collection/query_rate": float(queried.float().mean()),
            "collection/context_switches": self.result.context_switches,
            "gate/threshold": self._threshold,
        }
        if self._lengths:
            scalars["collection/episode_length"] = sum(self._lengths) / len(self._lengths)
        if "scale" in data.keys():
            scalars["novice/mean_scale"] = float(data["scale"].float().mean())
        for key, value in (fit or {}).items():
            scalars[f"train/{key}"] = float(value)
        for name, value in scalars.items():
            if value is not None and not (isinstance(value, float) and math.isnan(value)):
                self.logger.log_scalar(name, value, step=self.result.frames)

    def stop_if_expert_failed(self) -> None:
        """If the expert gave up in the last batch: writes a checkpoint holding every label so far, then raises its error."""
        failed = self._last_batch.get(("next", "expert_failed"), None)
        if failed is None or not bool(failed.any()):
            return
        if self.query is not None and self.query.failed_error is not None:
            error = self.query.failed_error
        else:  # the error itself stayed in the worker
            error = ExpertUnavailableError(
                "The expert of a collector worker gave up (see the worker's warning for its attempts and last error).",
                attempts=0, timeout_s=None, last_error=RuntimeError("the error was raised in a collector worker; see its warning"),
            )
        if self.run_dir is not None:
            self.save()
        where = f"; the checkpoint in {self.run_dir / 'checkpoint'} holds every label so far" if self.run_dir is not None else ""
        error.add_note(
            f"DAggerTrainer stopped after {self.result.frames} env steps with {self.result.expert_labels} expert "
            f"labels{where}: restore the expert and rerun with resume=<run dir>."
        )
        raise error

    def postfix(self) -> dict[str, Any]:
        """Figures for a progress bar."""
        recent = self.result.episode_lengths[-5:]
        return {
            "labels": self.result.expert_labels,
            "dataset": len(self.dataset),
            "episode": f"{sum(recent) / len(recent):.0f}" if recent else "-",
        }

    def train(self, progress: bool = False) -> TrainResult:
        """Collects until the collector stops (``total_frames``), with the steps above for every batch."""
        bar = _progress_bar(self.total_frames, self.result.frames) if progress else None
        start = time.perf_counter()
        try:
            for data in self.collector:
                self.store(data)
                fit = self.refit() if self.refit_due() else {}
                self.log(fit)
                self.stop_if_expert_failed()
                self.sync()
                self.result.wall_seconds += time.perf_counter() - start
                for callback in self.callbacks:  # not counted in the training time
                    callback(self)
                start = time.perf_counter()
                if self.run_dir is not None and (fit or self.finished):
                    self.save()
                if bar is not None:
                    bar.update(data.numel())
                    bar.set_postfix(self.postfix(), refresh=False)
        finally:
            if bar is not None:
                bar.close()
            self.collector.shutdown()
        return self.result

    # ---------------------------------------------------------------- checkpoints
    def save(self) -> None:
        """Writes the checkpoint of the run so far to ``run_dir/checkpoint/`` (the previous one kept)."""
        query = self.query if self.in_process else None
        state = {
            "format": _FORMAT,
            "num_envs": self.num_envs,
            "in_process": self.in_process,
            "num_workers": 1 if self.in_process else int(getattr(self.collector, "num_workers", 0) or 0),
            "result": self.result.to_dict(),
            "learner": self.learner.state_dict(),
            "gate": query.gate.state_dict() if query is not None else None,
            "expert": _controller_state(query.expert) if query is not None else None,
            "torch_rng": torch.get_rng_state(),
            "previous_executed": self._previous_executed,
            "labels_since_refit": self._labels_since_refit,
            "logger": self.logger.state_dict() if hasattr(self.logger, "state_dict") else None,
        }
        if self._snapshot is not None:
            state["env"] = self._snapshot.state()
        save_checkpoint(self.run_dir, state, extra_dirs={"dataset": self._dump_dataset})

    def _dump_dataset(self, path: Path) -> None:
        path.mkdir(parents=True, exist_ok=True)
        if len(self.dataset) > 0:
            self.dataset.dumps(path)

    def _restore(self, checkpoint: RunCheckpoint) -> None:
        if not self.in_process:
            raise ValueError(WORKERS_RESUME_ERROR)
        if self.num_envs != 1:
            raise ValueError(BATCHED_RESUME_ERROR)
        state = checkpoint.state
        self.result = TrainResult.from_dict(state["result"])
        self.learner.load_state_dict(state["learner"])
        self.query.gate.load_state_dict(state["gate"])
        if state["expert"] is not None:
            self.query.expert.load_controller_state(state["expert"])
        self._previous_executed = state["previous_executed"]
        self._labels_since_refit = int(state["labels_since_refit"])
        if self.result.expert_labels + self.result.self_labels > 0:
            self.dataset.loads(checkpoint.path / "dataset")  # the checkpoint loaded: checkpoint.prev/ after a fallback
        received = getattr(self.dataset, "rows_received", len(self.dataset))  # rows stored, evicted ones included
        if received != self.result.expert_labels + self.result.self_labels:
            warnings.warn(
                f"The resumed dataset has received {received} rows for {self.result.expert_labels} expert labels "
                f"and {self.result.self_labels} self-labels.",
                stacklevel=3,
            )
        torch.set_rng_state(state["torch_rng"])


def _controller_state(expert) -> dict[str, Any] | None:
    getter = getattr(expert, "state_dict_controller", None)
    return getter() if getter is not None else None


def _progress_bar(total: int, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="collection steps", unit="step")
