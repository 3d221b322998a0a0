"""BC, vanilla DAgger and DevDAgger on cart-pole, from the state or from pixels: one script, three configs.

Usage (from the repository root; any config field can be overridden, hydra style)::

    python recipes/devdagger/devdagger.py                              # DevDAgger, standard protocol, seed 0
    python recipes/devdagger/devdagger.py protocol=paper seed=3
    python recipes/devdagger/devdagger.py --config-name=dagger         # vanilla DAgger (beta-mixture gate)
    python recipes/devdagger/devdagger.py --config-name=bc             # behaviour cloning on expert demos
    python recipes/devdagger/devdagger.py env.from_pixels=true         # the visual novice (CNN + GP)
    python recipes/devdagger/devdagger.py -m seed=0,1,2,3,4 protocol=paper
    python recipes/devdagger/devdagger.py resume=outputs/devdagger/<run>   # continue a killed run

The configs are ``recipes/conf/{devdagger,dagger,bc}.yaml`` over ``recipes/conf/base.yaml``; every field
is documented in :mod:`torchrl_devdagger.config`. A run writes ``results.json``, ``novice.pt``, ``logs/``
and ``checkpoint/`` to its run folder (hydra's run dir).
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import torch

from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.dagger import DAggerTrainer, EnvSnapshot, GPLearner, RunCheckpoint, check_gate_inputs, make_collector
from torchrl_devdagger.evaluation import BaselineCache, evaluate_policy, normalized_score, plot_learning_curve, plot_query_timeline
from torchrl_devdagger.evaluation.curve import LearningCurve, curve_frames
from torchrl_devdagger.evaluation.diagnostics import run_diagnostics
from torchrl_devdagger.factories import (
    eval_seeds,
    make_dataset,
    make_eval_env_fn,
    make_expert,
    make_gate,
    make_learner,
    make_logger,
    make_success_fn,
    make_training_env,
    make_training_env_fns,
    probe,
    training_env_seeds,
)


def run(cfg: RecipeConfig | dict, run_dir: str | Path) -> dict[str, Any]:
    """Trains a novice as ``cfg`` says (a :class:`RecipeConfig` or a mapping of its groups), evaluates it
    beside the expert and a random policy, and writes the results to ``run_dir``."""
    started = time.perf_counter()
    cfg = cfg if isinstance(cfg, RecipeConfig) else RecipeConfig.from_dict(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    checkpoint = RunCheckpoint(run_dir) if cfg.resume else None

    # ---- make the expert and gate (in the env), the novice, the dataset and the logger
    interface = probe(cfg.task, cfg.env)  # the task's label and action shapes, from one reset and one expert call
    # a resume from an episode start (no env snapshot) gives the envs new seeds: no replay of the first episodes
    resumes = int(checkpoint.state.get("resumes", 0)) + 1 if checkpoint is not None and not checkpoint.exact else 0
    if cfg.collector.in_process:
        seeds = training_env_seeds(cfg.seed, cfg.collector.num_envs, resumes)
        gate = make_gate(cfg.gate, seed=cfg.seed, label_budget=cfg.collector.label_budget,
                         action_mapping=interface.action_mapping, total_steps=cfg.total_frames)
        env = make_training_env(cfg, make_expert(cfg.expert, cfg.task), gate, seeds=seeds, interface=interface)
        env.append_transform(EnvSnapshot())  # what a checkpoint needs to resume exactly
        if checkpoint is not None:
            checkpoint.restore_env(env)  # the collector's first reset continues the killed run's episode
    else:
        env = make_training_env_fns(cfg, resumes=resumes)  # one picklable factory per worker
    learner = make_learner(cfg.novice, env=cfg.env, encoder=cfg.encoder, task=cfg.task, interface=interface,
                           device=cfg.device, seed=cfg.seed, gate=cfg.gate)
    if not cfg.collector.in_process:  # in-process, DAggerTrainer checks the env's gate itself
        check_gate_inputs(make_gate(cfg.gate, seed=cfg.seed, action_mapping=interface.action_mapping), learner.policy,
                          novice=learner)
    pairs_key = getattr(learner, "pairs_key", None)
    dataset = make_dataset(cfg.dataset, input_key=cfg.input_key, total_frames=cfg.total_frames,
                           extra_keys=(pairs_key,) if pairs_key is not None else (), learner=learner,
                           labels_between_refits=cfg.labels_between_refits)
    logger = make_logger(cfg.logger, run_dir)
    make_eval_env = make_eval_env_fn(cfg)
    seeds = eval_seeds(cfg.seed, cfg.protocol.eval_episodes)
    success = make_success_fn(cfg.task)  # the task's success rule (None: it has none)

    # ---- make the collector: TorchRL's, running the novice; the env's query transform labels
    collector = make_collector(
        env, learner.policy, frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.total_frames - (checkpoint.frames if checkpoint is not None else 0),
        backend=cfg.collector.backend, policy_device=cfg.device if cfg.device != "cpu" else None,
        ray_init_config=cfg.collector.ray_init_config,
    )
    trainer = DAggerTrainer(
        collector, learner, dataset, total_frames=cfg.total_frames, refit_every=cfg.refit_every,
        num_envs=cfg.collector.all_envs, input_key=cfg.input_key, logger=logger, run_dir=run_dir,
        checkpoint=checkpoint,
    )
    curve = None
    if cfg.evaluation.curve_points:
        at = curve_frames(cfg.evaluation.curve_points, cfg.total_frames, cfg.frames_per_batch)
        curve = LearningCurve(make_eval_env, eval_seeds(cfg.seed, cfg.evaluation.curve_episodes), cfg.protocol.max_steps, at,
                              success=success)

    # ---- collect: labels to the dataset, a refit when due, weights to the workers, log, checkpoint
    bar = _progress_bar(cfg.total_frames, trainer.frames) if cfg.progress else None
    start = time.perf_counter()
    try:
        for data in collector:
            trainer.store(data)  # the batch's labels, in time order
            fit = trainer.refit() if trainer.refit_due() else {}  # the novice on the whole dataset
            trainer.log(fit)
            trainer.stop_if_expert_failed()  # an expert that gave up: checkpoint every label, then raise
            trainer.sync()  # the refitted (or conditioned) novice to the collector's workers
            trainer.result.wall_seconds += time.perf_counter() - start
            if curve is not None:
                curve(trainer)  # not counted in the training time; never draws from the global RNG
            start = time.perf_counter()
            if fit or trainer.finished:
                trainer.save()  # batches without a refit change nothing a resume could lose
            if bar is not None:
                bar.update(data.numel())
                bar.set_postfix(trainer.postfix(), refresh=False)
    finally:
        if bar is not None:
            bar.close()
        collector.shutdown()
    train = trainer.result

    # ---- evaluate the novice, the expert and a random policy on the same seeds, disjoint from training
    max_steps = cfg.protocol.max_steps
    stats = {"novice": evaluate_policy(learner.policy, make_eval_env, seeds, max_steps, success=success)}
    commit = _git_commit()
    baselines = _baseline_cache(cfg, seeds, commit)  # the same in every run of this task, env, protocol, seed and commit
    if cfg.evaluation.baselines:
        def evaluate_expert():
            expert = make_expert(cfg.expert, cfg.task)
            return evaluate_policy(expert, make_eval_env, seeds, max_steps, reset_policy=getattr(expert, "reset", None),
                                   success=success)

        stats["expert"] = baselines.get("expert", evaluate_expert)
        stats["random"] = baselines.get("random", lambda: evaluate_policy(None, make_eval_env, seeds, max_steps, success=success))
    if logger is not None:
        for name, s in stats.items():
            logger.log_scalar(f"eval/{name}_balanced_duration", s.mean_balanced_duration, step=train.frames)
            logger.log_scalar(f"eval/{name}_return", s.mean_return, step=train.frames)

    # ---- results: results.json (last, and whole: it marks a finished run) and novice.pt
    results = _results(cfg, train, stats, seeds, commit)
    results["resume_exact"] = trainer.resume_exact  # False after a resume from an episode start (not a snapshot)
    if isinstance(learner, GPLearner):
        results["calibration"] = run_diagnostics(cfg, learner, dataset, run_dir, interface, cache=baselines)
        results["novice_hyperparameters"] = learner.hyperparameters()
        learner.module.save(run_dir / "novice.pt")  # atomic: a temporary file, then a rename
    else:
        _write_atomically(run_dir / "novice.pt", lambda path: torch.save(learner.module.state_dict(), path))
    results["baselines_cached"] = list(baselines.hits)  # what was read from evaluation.baseline_cache
    results["run_seconds"] = time.perf_counter() - started  # this call's wall time, evaluations included (not a resume's earlier part)
    _write_atomically(run_dir / "results.json", lambda path: path.write_text(json.dumps(results, indent=2)))
    if cfg.evaluation.figures:  # the task metric against labels, and the labels and gate score against steps
        plot_learning_curve(results, run_dir / "curves.png", metric=_metric_key(cfg))
        plot_query_timeline(train.query_timeline, run_dir / "queries.png")
    if cfg.collector.in_process:
        env.close(raise_if_closed=False)  # the collector may have closed it
    return results


def _results(cfg: RecipeConfig, train, stats, seeds, commit: str) -> dict[str, Any]:
    """The run's ``results.json``: labels, the evaluations, the collection's figures and the config."""
    novice = stats["novice"]
    final = {"frames": train.frames, "expert_labels": train.expert_labels, "mean_balanced_duration": novice.mean_balanced_duration,
             "ci95": novice.ci95, "mean_return": novice.mean_return, "return_ci95": novice.return_ci95,
             "episodes": len(novice.episode_lengths)}
    if novice.success_rate is not None:
        final["success_rate"] = novice.success_rate
    extra = {}
    if "expert" in stats:  # paired: the three policies on the same evaluation seeds
        extra["normalized_score"] = normalized_score(novice, stats["expert"], stats["random"])
    return {
        "commit": commit,
        "task": cfg.task.name,
        "metric": cfg.task.metric,
        "protocol": cfg.protocol.name,
        "seed": cfg.seed,
        "expert_labels": train.expert_labels,
        "label_budget": cfg.collector.label_budget,
        "forced_labels": train.forced_labels,
        "self_labels": train.self_labels,
        **{name: s.to_dict() for name, s in stats.items()},
        **extra,
        "train": {
            **{k: getattr(train, k) for k in ("frames", "expert_steps", "context_switches", "refits", "failed_fits",
                                               "refit_seconds", "episode_lengths", "thresholds", "labels_per_batch",
                                               "num_envs", "labels_per_env", "novice_steps_per_env", "denied_queries",
                                               "denied_per_env", "max_labels_per_step", "episode_returns",
                                               "query_timeline", "refit_log")},
            "wall_seconds": train.wall_seconds,
            "query_rate": train.expert_labels / max(train.frames, 1),
            "warmup_steps": cfg.gate.warmup_steps,
            "num_workers": cfg.collector.num_workers,
            "backend": "in-process" if cfg.collector.in_process else cfg.collector.backend,
            "env_seeds": training_env_seeds(cfg.seed, cfg.collector.all_envs),
            "novice_share_per_env": train.novice_share_per_env(),
        },
        "curve": [*train.curve, final],
        "eval_seeds": seeds,
        "config": cfg.to_dict(),
    }


def _baseline_cache(cfg: RecipeConfig, seeds, commit: str) -> BaselineCache:
    """``evaluation.baseline_cache``, keyed by everything the baselines' evaluations depend on (the commit for the code)."""
    # the protocol's fields the evaluation envs read (make_eval_env_fn), not its training budgets (a BC run's demo steps)
    protocol = {k: getattr(cfg.protocol, k) for k in ("max_steps", "eval_random_action_prob")}
    fields = {"task": cfg.task.to_dict(), "expert": cfg.expert.to_dict(), "env": cfg.env.to_dict(),
              "protocol": protocol, "device": cfg.device, "seeds": list(seeds), "commit": commit}
    return BaselineCache(cfg.evaluation.baseline_cache, fields)


def _metric_key(cfg: RecipeConfig) -> str:
    return "mean_balanced_duration" if cfg.task.metric == "balanced_duration" else "mean_return"


def format_table(results: dict[str, Any]) -> str:
    """The run's evaluation table as aligned text, in the task's metric (``results["metric"]``)."""
    by_return = results.get("metric", "balanced_duration") == "return"
    mean, ci = ("mean_return", "return_ci95") if by_return else ("mean_balanced_duration", "ci95")
    success = any(results.get(name, {}).get("success_rate") is not None for name in ("novice", "expert", "random"))
    rows = [("policy", "return" if by_return else "balanced duration", "95% CI", "episodes", "expert labels")
            + (("success",) if success else ())]
    for name in ("novice", "expert", "random"):
        if name in results:
            s = results[name]
            labels = str(results["expert_labels"]) if name == "novice" else "-"
            row = (name, f"{s[mean]:.1f}", f"+-{s[ci]:.1f}", str(len(s["episode_lengths"])), labels)
            rows.append(row + ((f"{s['success_rate']:.0%}" if s.get("success_rate") is not None else "-",) if success else ()))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) for row in rows)


def _git_commit() -> str:
    """The commit of the code that ran (``+dirty`` with uncommitted changes), or ``unknown`` outside a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def _write_atomically(path: Path, write) -> None:
    """``write(tmp)`` then an atomic rename to ``path``: a kill leaves the old file or the new one, never half of one."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _progress_bar(total: int, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="collection steps", unit="step")


def main() -> None:
    """The hydra entry point: composes the config (``--config-name`` picks bc, dagger or devdagger) and runs it."""
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import DictConfig, OmegaConf

    from torchrl_devdagger.config.store import register_configs

    register_configs()
    if os.getcwd() not in sys.path:  # a task's own factories (task.env._target_, ...) may live where the run starts
        sys.path.insert(0, os.getcwd())

    @hydra.main(config_path="../conf", config_name="devdagger", version_base=None)
    def app(dict_cfg: DictConfig) -> None:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        cfg = RecipeConfig.from_dict(OmegaConf.to_container(dict_cfg, resolve=True))
        run_dir = cfg.resume or HydraConfig.get().runtime.output_dir
        results = run(cfg, run_dir)
        train, name = results["train"], HydraConfig.get().job.config_name
        steps = (f"{train['frames']} collection steps" if train["num_envs"] == 1 else
                 f"{train['frames']} env steps ({train['frames'] // train['num_envs']} collection steps of {train['num_envs']} envs)")
        print(f"\n{name}, {results['protocol']} protocol, seed {results['seed']}: {steps} in {train['wall_seconds']:.1f} s")
        print(format_table(results))
        if "normalized_score" in results:
            print(f"normalized score (novice - random) / (expert - random): {results['normalized_score']:.2f}")
        if train["num_envs"] > 1:
            print(f"{train['num_envs']} envs: expert labels per env {train['labels_per_env']}, novice-step share per env "
                  f"{[round(x, 2) for x in train['novice_share_per_env']]}, {train['denied_queries']} queries denied by the budget")
        print(f"run folder: {run_dir}")

    app()


if __name__ == "__main__":
    main()
