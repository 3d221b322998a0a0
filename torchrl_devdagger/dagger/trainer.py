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
from torchrl_devdagger.dagger.checkpoint import _snapshot_refusal as snapshot_refusal
from torchrl_devdagger.dagger.checkpoint import save_checkpoint
from torchrl_devdagger.dagger.collectors import load_worker_query_states, sync_policy, worker_query_states
from torchrl_devdagger.dagger.dataset import LabelledReplayBuffer
from torchrl_devdagger.dagger.learners import NoviceLearner
from torchrl_devdagger.dagger.query_transform import ExpertQueryTransform
from torchrl_devdagger.dagger.requirements import (
    STEP_COUNT_KEY,
    check_gate_inputs,
    gate_input_keys,
    has_step_count,
    missing_step_count_message,
)
from torchrl_devdagger.dagger.resume import WORKERS_RESUME_ERROR, EnvSnapshot, RunCheckpoint, find_transform
from torchrl_devdagger.dagger.stats import TrainResult, time_ordered
from torchrl_devdagger.experts.reliable import ExpertUnavailableError

__all__ = ["DAggerTrainer", "RunCheckpoint", "TrainResult", "WORKERS_RESUME_ERROR", "BATCHED_RESUME_ERROR",
           "NOT_EXACT_RESUME_WARNING"]

_FORMAT = "torchrl-devdagger-checkpoint"

# No longer raised by the library: runs over several envs (a SerialEnv fleet) resume from the next episode
# start (DAggerTrainer.resume_exact is then False). Kept for the callers that import it.
BATCHED_RESUME_ERROR = (
    "resume is not supported for a run over several envs (collector.num_envs > 1, a batched env): exact "
    "resume needs the runtime state of every gymnasium env inside the SerialEnv and of its buffers, which "
    "the checkpoint does not hold yet. Rerun from scratch, or use collector.num_envs=1 for resumable runs "
    "(the checkpoints of a fleet run still hold the novice, the dataset, the gate and the results so far)."
)

NOT_EXACT_RESUME_WARNING = (
    "Resuming {where} from the next episode start, not bit-exactly: {why}. Every label of the checkpoint is kept "
    "(none is collected twice), the novice, dataset, gate, expert, RNG and counters are restored, and the "
    "interrupted episode is not continued (DAggerTrainer.resume_exact is False)."
)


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

    Before any env step the trainer checks the in-process env and novice: the env must write
    ``"step_count"`` (:func:`~torchrl_devdagger.dagger.ensure_step_counter`; :func:`make_collector`
    adds it), and a gate that reads the novice's std must get it from the novice
    (:func:`~torchrl_devdagger.dagger.check_gate_inputs`). Both raise a ``ValueError`` that says what is
    missing.

    Attributes:
        resume_exact (bool): whether this run is, as far as resumes go, the run an uninterrupted one
            would be: ``True`` for a new run and after exact resumes (a single GymEnv with an
            :class:`EnvSnapshot`), ``False`` once a resume continued from a new episode (any other env,
            or an env not restored with :meth:`RunCheckpoint.restore_env`). Kept in the checkpoints.
        resumes (int): how many times the run was resumed.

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
        if self.in_process:
            if not has_step_count(env):
                raise ValueError(missing_step_count_message("DAggerTrainer"))
            check_gate_inputs(self.query.gate, learner.policy, env, novice=learner)
        self._snapshot = find_transform(env, EnvSnapshot)
        self.resume_exact = True
        self.resumes = 0
        if self.query is not None:
            self.query.on_label = self._on_label
        # the score the query timeline records: the std the gate reads (the predictive std for gates with none)
        std_keys = [key for _, attribute, key in gate_input_keys(self.query.gate) if attribute == "std_key"] if self.query else []
        self._score_key = std_keys[0] if std_keys else "scale"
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
        if data.get(STEP_COUNT_KEY, None) is None:
            raise ValueError(missing_step_count_message("DAggerTrainer.store"))
        data = time_ordered(data, self.num_envs, self.result.frames)
        self.learner.observe(data)  # every step, labelled or not (a state-estimate novice keeps the frames)
        rows = self.dataset.extend_labelled(data)
        self._previous_executed, self._threshold, self._lengths = self.result.record(
            data, rows, self._previous_executed, score_key=self._score_key)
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
        """Whether a refit falls at this point of the run (every ``refit_every`` env steps and at the end) with new
        labels, or with new unlabelled data the learner wants to train on (:meth:`NoviceLearner.refit_wanted`) and
        at least one label in the dataset."""
        due = self.result.frames % self._refit_frames == 0 or self.finished
        if not due:
            return False
        return self._labels_since_refit > 0 or (len(self.dataset) > 0 and self.learner.refit_wanted())

    def refit(self) -> dict[str, Any]:
        """Refits the novice on the whole dataset; returns the fit's figures (``fit_seconds``, ``fit_ok``, ...)."""
        self._labels_since_refit = 0
        rows = self.dataset[:]  # one copy of the dataset per refit
        info = self.learner.refit(rows.get(self.input_key), rows.get("label"), rows=rows)
        self.result.record_refit(len(rows), info, self.learner.hyperparameters())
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
        if fit and self.result.refit_log:  # at a refit: the hyperparameters after it, per output
            for name, values in self.result.refit_log[-1].items():
                if name in ("outputscale", "noise", "prior_std"):
                    for j, value in enumerate(values):
                        scalars[f"novice/{name}" if len(values) == 1 else f"novice/{name}_{j}"] = float(value)
                elif name == "lengthscale" and values:
                    scalars["novice/lengthscale_min"], scalars["novice/lengthscale_max"] = min(values), max(values)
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
        workers = None if self.in_process else worker_query_states(self.collector)  # each worker's gate and expert
        state = {
            "format": _FORMAT,
            "num_envs": self.num_envs,
            "in_process": self.in_process,
            "num_workers": 1 if self.in_process else len(workers),
            "workers": workers,
            "result": self.result.to_dict(),
            "learner": self.learner.state_dict(),
            "gate": query.gate.state_dict() if query is not None else None,
            "expert": _controller_state(query.expert) if query is not None else None,
            "torch_rng": torch.get_rng_state(),
            "previous_executed": self._previous_executed,
            "labels_since_refit": self._labels_since_refit,
            "logger": self.logger.state_dict() if hasattr(self.logger, "state_dict") else None,
            "resume_exact": self.resume_exact,
            "resumes": self.resumes,
        }
        env_state = self._snapshot.state() if self._snapshot is not None and self.in_process else None
        if env_state is not None:
            state["env"] = env_state
        state["exact"] = env_state is not None  # a resume from this checkpoint continues the episode bit-exactly
        save_checkpoint(self.run_dir, state, extra_dirs={"dataset": self._dump_dataset})

    def _dump_dataset(self, path: Path) -> None:
        path.mkdir(parents=True, exist_ok=True)
        if len(self.dataset) > 0:
            self.dataset.dumps(path)

    def _restore(self, checkpoint: RunCheckpoint) -> None:
        if checkpoint.on_workers == self.in_process:
            ran, runs = ("on collector workers", "in-process") if self.in_process else ("in-process", "on collector workers")
            raise ValueError(
                f"The checkpoint {checkpoint.path} was written by a run {ran}; this trainer's collector runs {runs}: "
                "resume with the run's collector (collector.num_workers and collector.backend)."
            )
        if checkpoint.num_envs != self.num_envs:
            raise ValueError(
                f"The checkpoint {checkpoint.path} was written by a run over {checkpoint.num_envs} env(s); this "
                f"trainer collects from {self.num_envs} (num_envs): resume with the run's env."
            )
        state = checkpoint.state
        exact, why = self._resumes_exactly(checkpoint)
        if not exact:
            warnings.warn(NOT_EXACT_RESUME_WARNING.format(where=f"from {checkpoint.path}", why=why), stacklevel=3)
        self.resume_exact = checkpoint.resume_exact and exact
        self.resumes = int(state.get("resumes", 0)) + 1
        self.result = TrainResult.from_dict(state["result"])
        self.learner.load_state_dict(state["learner"])
        if self.in_process:
            self.query.gate.load_state_dict(state["gate"])
            if state["expert"] is not None:
                self.query.expert.load_controller_state(state["expert"])
        else:  # each worker's gate and expert as they were, the restored novice on every worker
            load_worker_query_states(self.collector, state["workers"])
            sync_policy(self.collector, self.learner.policy)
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

    def _resumes_exactly(self, checkpoint: RunCheckpoint) -> tuple[bool, str]:
        """Whether the collector's env continues the checkpoint's episode (and why not)."""
        if not self.in_process:
            return False, "the envs live in collector workers, whose runtime state a checkpoint does not hold"
        snapshot = self._snapshot
        if not checkpoint.exact:
            refusal = snapshot_refusal(self.env)
            return False, "the checkpoint holds no runtime state of the env (" + (
                refusal if refusal else "the run that wrote it had no EnvSnapshot transform") + ")"
        if snapshot is None:
            return False, "the env has no EnvSnapshot transform"
        if snapshot.restored:
            return True, ""
        if snapshot.armed and not snapshot.has_reset:
            return True, ""  # restored at the collector's first reset
        if snapshot.armed:  # armed after the collector's first reset: a later reset must not restore it
            snapshot.disarm()
            return False, "RunCheckpoint.restore_env(env) was called after the collector was built (its first reset)"
        return False, "RunCheckpoint.restore_env(env) was not called before the collector was built"


def _controller_state(expert) -> dict[str, Any] | None:
    getter = getattr(expert, "state_dict_controller", None)
    return getter() if getter is not None else None


def _progress_bar(total: int, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="collection steps", unit="step")
