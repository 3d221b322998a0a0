"""Many recipe runs in parallel worker processes: one job per (protocol, method, seed).

A :class:`Job` is one training run of a recipe config (``recipes/conf``, run by ``recipes/devdagger/devdagger.py``) or one evaluation of a
baseline policy (the PID expert, a random policy). :func:`run_jobs` runs them on a pool of
``spawn``-ed processes (one core each by default), longest first, and reuses every job whose
``results.json`` already exists (each run's output goes to its ``run.log``), so a killed table is continued by running it again. Each
run records what defines it (recipe, baseline, overrides) in its ``job.json``; a finished or half-done run whose
record differs from the job asking for it is refused, not reused. A job can
depend on a group of other jobs: its ``gate.rate`` is then set to the query rate that group
measured (a random or budgeted gate at DevDAgger's rate). A job can also spend another job's label
count (``count_from``, the paired control of one seed): its ``collector.label_budget`` is that
run's expert labels, its ``gate.warmup_steps`` that run's warm-up and its ``gate.rate`` that run's
post-warm-up query rate, so a paced random gate has the same warm-up and ends at the same count.
A job that fails does not stop the others; its error is returned with the results.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from compose import compose, load_recipe

from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.evaluation import evaluate_policy
from torchrl_devdagger.factories import eval_seeds, make_eval_env_fn, make_expert

__all__ = ["Job", "JobOutcome", "run_job", "run_jobs", "gated_query_rate", "count_overrides", "check_reusable", "BASELINES",
           "JOB_RECORD"]

BASELINES = ("expert", "random")
JOB_RECORD = "job.json"  # in each run folder: what defines the run, checked before it is reused or resumed


@dataclass(frozen=True)
class Job:
    """One run.

    Attributes:
        key: unique name, e.g. ``"paper/state_devdagger/seed0"``.
        group: the row it belongs to, e.g. ``"paper/state_devdagger"``.
        seed: the training seed (evaluation seeds follow from it).
        run_dir: where the run writes ``results.json`` (and its logs, ``novice.pt``).
        recipe: ``"bc"``, ``"dagger"`` or ``"devdagger"``; ``None`` for a baseline job.
        overrides: hydra overrides of the recipe config.
        baseline: ``"expert"`` or ``"random"`` for a baseline job (evaluated in the protocol's state env).
        rate_from: a group whose measured post-warm-up query rate this job takes as ``gate.rate``.
        count_from: the key of a job whose label count this job spends: ``collector.label_budget`` is that
            run's ``expert_labels``, ``gate.warmup_steps`` its warm-up and ``gate.rate`` its post-warm-up query
            rate (:func:`count_overrides`).
        cost: relative run time, for scheduling (longest first).
    """

    key: str
    group: str
    seed: int
    run_dir: str
    recipe: str | None = None
    overrides: tuple[str, ...] = ()
    baseline: str | None = None
    rate_from: str | None = None
    count_from: str | None = None
    cost: float = 1.0


@dataclass
class JobOutcome:
    job: Job
    results: dict[str, Any] | None
    error: str | None = None
    reused: bool = False
    seconds: float = 0.0


def gated_query_rate(results: Sequence[Mapping[str, Any]]) -> float:
    """Mean query rate after the warm-up: gated labels over the steps the gate decided."""
    rates = []
    for r in results:
        train = r["train"]
        # frames count env steps; a warm-up step of a fleet of N envs is N of them
        steps = train["frames"] - int(train.get("warmup_steps", 0)) * int(train.get("num_envs", 1))
        rates.append((r["expert_labels"] - r.get("forced_labels", 0)) / steps if steps > 0 else 0.0)
    return sum(rates) / len(rates) if rates else math.nan


def count_overrides(results: Mapping[str, Any]) -> tuple[str, str, str]:
    """The overrides that spend the label count of the run ``results`` with its warm-up.

    ``collector.label_budget`` is the run's ``expert_labels``, ``gate.warmup_steps`` its warm-up, and ``gate.rate``
    the labels after the warm-up over the steps after it (at least 1e-3; every warm-up step of each env is a
    label, whether or not the gate's rule would have asked): a random gate with ``gate.pace=true`` then lets the
    expert drive the same first steps, starts at the same pace and stops at the same count.

    Examples:
        >>> count_overrides({"expert_labels": 83, "forced_labels": 12, "train": {"frames": 1000, "warmup_steps": 20}})
        ('collector.label_budget=83', 'gate.warmup_steps=20', 'gate.rate=0.0642857')
    """
    labels = int(results["expert_labels"])
    train = results["train"]
    warmup = int(train.get("warmup_steps", 0))
    warmup_frames = warmup * int(train.get("num_envs", 1))  # a warm-up step of a fleet of N envs is N frames
    warmup_labels = min(labels, warmup_frames)
    steps = int(train["frames"]) - warmup_frames
    rate = max(1e-3, (labels - warmup_labels) / steps if steps > 0 else 0.0)
    return (f"collector.label_budget={labels}", f"gate.warmup_steps={warmup}",
            f"gate.rate={min(rate, 1.0):.6g}")


_DERIVED = {"rate_from": ("gate.rate=",), "count_from": ("gate.rate=", "collector.label_budget=", "gate.warmup_steps=")}


def _derived_prefixes(job: Job) -> tuple[str, ...]:
    """The overrides of ``job`` that come from other jobs' runs (not compared by :func:`check_reusable`)."""
    return tuple(p for name, prefixes in _DERIVED.items() if getattr(job, name) is not None for p in prefixes)


def _record(job: Job) -> dict[str, Any]:
    return {"recipe": job.recipe, "baseline": job.baseline, "overrides": list(job.overrides)}


def check_reusable(job: Job) -> None:
    """Refuses a run folder that holds another setting's run.

    A job's folder may already hold a run (finished: ``results.json``; killed: a checkpoint). It
    is reused only if its ``job.json`` records the same recipe, baseline and overrides as ``job``
    (a ``gate.rate`` that the job takes from its ``rate_from`` group, or the rate and budget it takes from
    its ``count_from`` job (with the warm-up), are not compared). A folder
    without a record (runs made before it existed) is reused as it is.

    Raises:
        ValueError: naming the folder, the recorded and the asked-for settings, and what to do.
    """
    path = Path(job.run_dir) / JOB_RECORD
    if not path.exists():
        return
    try:
        recorded = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read the run's record ({err!r}); delete {job.run_dir} to run it again.") from None
    asked = _record(job)
    derived = _derived_prefixes(job)  # overrides that come from other jobs' runs
    old, new = ([str(o) for o in r.get("overrides", []) if not str(o).startswith(derived)] for r in (recorded, asked))
    if (recorded.get("recipe"), recorded.get("baseline"), old) != (asked["recipe"], asked["baseline"], new):
        raise ValueError(
            f"{job.run_dir} holds a run of another setting, so it cannot be reused for {job.key}: it was made with "
            f"recipe={recorded.get('recipe')!r}, baseline={recorded.get('baseline')!r}, overrides only there "
            f"{[o for o in old if o not in new]}; this job asks for recipe={asked['recipe']!r}, "
            f"baseline={asked['baseline']!r}, overrides only here {[o for o in new if o not in old]}. "
            "Give each setting its own `out` folder, or delete the run folder to run it again.")


def _evaluate_baseline(job: Job, conf: Path) -> dict[str, Any]:
    cfg = RecipeConfig.from_dict(compose("devdagger", [*job.overrides, "logger=none"], conf))
    protocol = cfg.protocol
    seeds = eval_seeds(job.seed, protocol.eval_episodes)
    make_env = make_eval_env_fn(cfg, from_pixels=False)  # the state env
    start = time.perf_counter()
    if job.baseline == "expert":
        expert = make_expert(cfg.expert, cfg.task)
        stats = evaluate_policy(expert, make_env, seeds, protocol.max_steps, reset_policy=expert.reset)
    else:
        stats = evaluate_policy(None, make_env, seeds, protocol.max_steps)
    return {
        "protocol": protocol.name,
        "seed": job.seed,
        "baseline": job.baseline,
        "expert_labels": 0,
        "forced_labels": 0,
        "novice": stats.to_dict(),
        "train": {"frames": 0, "wall_seconds": 0.0, "eval_seconds": time.perf_counter() - start},
        "eval_seeds": seeds,
    }


def run_job(job: Job, conf: str | Path, *, threads: int = 1, keep_checkpoints: bool = False) -> dict[str, Any]:
    """Runs one job in this process (reusing its ``results.json`` if present) and returns its results.

    Checkpoints are removed once the run has written its results, unless ``keep_checkpoints``:
    they exist to resume a killed run, and a visual run's are hundreds of MB.
    """
    import warnings

    import torch

    run_dir = Path(job.run_dir)
    done = run_dir / "results.json"
    check_reusable(job)
    if done.exists():
        return json.loads(done.read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / JOB_RECORD).write_text(json.dumps(_record(job), indent=2))
    torch.set_num_threads(max(1, int(threads)))
    warnings.filterwarnings("ignore")
    if job.baseline is not None:
        if job.baseline not in BASELINES:
            raise ValueError(f"Job.baseline={job.baseline!r}: choose from {BASELINES}.")
        results = _evaluate_baseline(job, Path(conf))
        done.write_text(json.dumps(results, indent=2))
    else:
        overrides = [*job.overrides, f"seed={job.seed}", "progress=false", "logger=none", f"threads={max(1, int(threads))}"]
        if (run_dir / "checkpoint").exists() or (run_dir / "checkpoint.prev").exists():
            overrides.append(f"resume={run_dir}")  # a killed run continues where it stopped
        results = load_recipe().run(compose(job.recipe, overrides, Path(conf)), run_dir)
    if not keep_checkpoints:
        for name in ("checkpoint", "checkpoint.prev", "checkpoint.tmp"):
            shutil.rmtree(run_dir / name, ignore_errors=True)
    return results


@contextlib.contextmanager
def _output_to(path: Path):
    """Sends this process's stdout and stderr (file descriptors 1 and 2) to ``path`` meanwhile."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(path, "a") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def _run_job_in_worker(job: Job, conf: str, threads: int, keep_checkpoints: bool) -> tuple[dict[str, Any] | None, str | None, float]:
    """Runs ``job`` with its output in ``<run_dir>/run.log``; returns ``(results, error, seconds)``."""
    start = time.perf_counter()
    try:
        with _output_to(Path(job.run_dir) / "run.log"):
            results = run_job(job, conf, threads=threads, keep_checkpoints=keep_checkpoints)
        return results, None, time.perf_counter() - start
    except Exception:  # noqa: BLE001 - a failed job is reported, the others go on
        return None, traceback.format_exc(limit=8), time.perf_counter() - start


def run_jobs(
    jobs: Sequence[Job],
    *,
    conf: str | Path,
    workers: int = 2,
    threads: int = 1,
    keep_checkpoints: bool = False,
    progress: bool = True,
    on_done: Callable[[JobOutcome], None] | None = None,
) -> dict[str, JobOutcome]:
    """Runs ``jobs`` on ``workers`` processes (``workers=1``: in this process); returns outcomes by key.

    Jobs whose ``results.json`` exists are reused without starting a process. A job with
    ``rate_from`` waits until every job of that group has finished and gets ``gate.rate=<its
    measured post-warm-up query rate>`` (at least 1e-3); a job with ``count_from`` waits for that job
    and gets its :func:`count_overrides`. If a run it depends on failed, it fails too.

    Raises:
        ValueError: for duplicate keys, ``workers < 1``, a ``rate_from`` group or ``count_from`` key with no job,
            or a job whose folder holds a run of another setting (:func:`check_reusable`), before anything runs.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    import multiprocessing

    if int(workers) < 1:
        raise ValueError(f"workers={workers!r}: expected an integer >= 1.")
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("run_jobs: duplicate job keys: " + ", ".join(sorted({k for k in keys if keys.count(k) > 1})))
    groups: dict[str, list[str]] = {}
    for j in jobs:
        groups.setdefault(j.group, []).append(j.key)
    for j in jobs:
        if j.rate_from is not None and j.rate_from not in groups:
            raise ValueError(f"Job {j.key} takes its rate from {j.rate_from!r}, which has no jobs in this table.")
        if j.count_from is not None and j.count_from not in keys:
            raise ValueError(f"Job {j.key} spends the label count of {j.count_from!r}, which is not a job in this table; "
                             "add that job, or drop count_from.")
    for j in jobs:  # before anything runs: a folder holding another setting's run is an error, not a result
        check_reusable(j)

    outcomes: dict[str, JobOutcome] = {}
    pending = sorted(jobs, key=lambda j: -j.cost)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="runs", unit="run")

    def finish(outcome: JobOutcome) -> None:
        outcomes[outcome.job.key] = outcome
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(outcome.job.key + (" FAILED" if outcome.error else ""), refresh=True)
        if on_done is not None:
            on_done(outcome)

    def ready(job: Job) -> Job | None | str:
        """The job to run (with its rate), None if it must wait, or an error message."""
        if (job.rate_from is None and job.count_from is None) or (Path(job.run_dir) / "results.json").exists():
            return job
        if job.count_from is not None:
            if job.count_from not in outcomes:
                return None
            if outcomes[job.count_from].error:
                return f"its label count comes from {job.count_from}, which failed"
            derived = _derived_prefixes(job)  # the reference's figures replace any given here
            kept = tuple(o for o in job.overrides if not str(o).startswith(derived))
            return replace(job, overrides=(*kept, *count_overrides(outcomes[job.count_from].results)), count_from=None)
        members = groups[job.rate_from]
        if not all(k in outcomes for k in members):
            return None
        failed = [k for k in members if outcomes[k].error]
        if failed:
            return f"its rate comes from {job.rate_from}, whose runs {failed} failed"
        rate = max(1e-3, gated_query_rate([outcomes[k].results for k in members]))
        return replace(job, overrides=(*job.overrides, f"gate.rate={rate:.6g}"), rate_from=None)

    # Finished runs first, without a process.
    for job in list(pending):
        if (Path(job.run_dir) / "results.json").exists():
            pending.remove(job)
            finish(JobOutcome(job, json.loads((Path(job.run_dir) / "results.json").read_text()), reused=True))

    try:
        if workers == 1:
            while pending:
                for job in pending:
                    state = ready(job)
                    if state is not None:
                        break
                else:  # pragma: no cover - dependencies are always on earlier jobs' groups
                    raise RuntimeError("run_jobs: no job can run; dependency cycle.")
                pending.remove(job)
                if isinstance(state, str):
                    finish(JobOutcome(job, None, error=state))
                    continue
                results, error, seconds = _run_job_in_worker(state, str(conf), threads, keep_checkpoints)
                finish(JobOutcome(state, results, error, seconds=seconds))
            return outcomes
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=context) as pool:
            running: dict[Any, Job] = {}
            while pending or running:
                for job in list(pending):
                    if len(running) >= int(workers):
                        break
                    state = ready(job)
                    if state is None:
                        continue
                    pending.remove(job)
                    if isinstance(state, str):
                        finish(JobOutcome(job, None, error=state))
                        continue
                    running[pool.submit(_run_job_in_worker, state, str(conf), threads, keep_checkpoints)] = state
                if not running:
                    if pending and all(ready(j) is None for j in pending):  # pragma: no cover
                        raise RuntimeError("run_jobs: no job can run; dependency cycle.")
                    continue
                finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for future in finished:
                    job = running.pop(future)
                    try:
                        results, error, seconds = future.result()
                    except Exception:  # noqa: BLE001 - the worker process died
                        results, error, seconds = None, traceback.format_exc(limit=4), 0.0
                    finish(JobOutcome(job, results, error, seconds=seconds))
    finally:
        if bar is not None:
            bar.close()
    return outcomes
