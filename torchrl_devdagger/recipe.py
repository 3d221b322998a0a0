"""One DAgger-family run from a recipe config: make env, novice, collector; train; evaluate; write.

``recipes/bc``, ``recipes/dagger`` and ``recipes/devdagger`` are this function under three
configs (their gate and budget differ, nothing else), so it is written once, here, and reads
top to bottom.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchrl_devdagger.dagger import DAggerTrainer, GPLearner
from torchrl_devdagger.dagger.trainer import BATCHED_RESUME_ERROR, WORKERS_RESUME_ERROR, collection_batch
from torchrl_devdagger.evaluation import EvalStats, evaluate_policy
from torchrl_devdagger.evaluation.curve import LearningCurve, curve_frames
from torchrl_devdagger.factories import (
    check_config,
    collection_budget,
    env_options,
    evaluation_options,
    novice_input_key,
    make_dataset,
    make_eval_env_fn,
    make_expert_from_config,
    make_gate_from_config,
    make_learner,
    make_protocol,
    make_training_env,
    make_training_env_fns,
    num_envs_option,
    training_env_seeds,
    workers_options,
)

__all__ = ["run_recipe", "run_diagnostics", "eval_seeds", "make_logger", "format_table", "hydra_entry_point"]

# Evaluation seeds live far from training seeds (a training run of seed s uses env seed s).
EVAL_SEED_OFFSET = 1_000_000


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """The evaluation seeds of training seed ``seed``: disjoint from every training seed."""
    return [EVAL_SEED_OFFSET + 1000 * int(seed) + i for i in range(int(episodes))]


def make_logger(cfg: Mapping[str, Any] | None, run_dir: Path, state: Mapping[str, Any] | None = None):
    """A TorchRL logger writing under ``run_dir/logs`` (``backend``: csv, tensorboard, wandb or none)."""
    from torchrl.record.loggers import get_logger

    from torchrl_devdagger._validation import check_choice

    backend = check_choice("logger.backend", (cfg or {}).get("backend", "csv"), ("csv", "tensorboard", "wandb", "none"))
    if backend == "none":
        return None
    name = (cfg or {}).get("exp_name", "devdagger")
    return get_logger(backend, logger_name=str(run_dir / "logs"), experiment_name=name, state_dict=state)


def format_table(results: Mapping[str, Any]) -> str:
    """The run's evaluation table as aligned text."""
    rows = [("policy", "balanced duration", "95% CI", "episodes", "expert labels")]
    for name in ("novice", "expert", "random"):
        if name not in results:
            continue
        stats = results[name]
        labels = str(results["expert_labels"]) if name == "novice" else "-"
        rows.append(
            (name, f"{stats['mean_balanced_duration']:.1f}", f"+-{stats['ci95']:.1f}", str(len(stats["episode_lengths"])), labels)
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) for row in rows)


# Held-out states of the calibration diagnostics: seeds disjoint from training and evaluation.
CALIBRATION_SEED_OFFSET = 2_000_000


def run_diagnostics(cfg, protocol, learner, dataset, run_dir: Path, *, seed: int) -> dict[str, Any]:
    """Calibration of the novice's std on held-out states (printed, returned for results.json), and figures.

    The held-out states are ``diagnostics.episodes`` expert episodes in which a uniformly random
    action replaces the expert's with probability ``diagnostics.random_action_prob`` (so they reach
    states the training data does not cover), labelled by a PID that sees every step. With
    ``diagnostics.figures=true`` the run folder also gets ``calibration.png``, ``latent_space.png``
    (visual novices: the paper's Fig. 7) and ``uncertainty_map.png`` (state novices: Fig. 5).
    """
    from torchrl_devdagger.envs import make_env
    from torchrl_devdagger.evaluation import (
        calibration_report,
        collect_heldout_states,
        format_calibration,
        plot_calibration,
        plot_latent_space,
        plot_uncertainty_map,
    )

    diag = cfg.get("diagnostics") or {}
    episodes = int(diag.get("episodes", 10))
    if episodes <= 0:
        return {}
    options = env_options(cfg.get("env"))
    name = (cfg.get("env") or {}).get("name", "CartPole-v1")
    input_key = novice_input_key(cfg.get("env"))
    seeds = [CALIBRATION_SEED_OFFSET + 1000 * seed + i for i in range(episodes)]
    heldout = collect_heldout_states(
        lambda s: make_env(name, max_steps=protocol.max_steps, seed=s, **options),
        seeds,
        protocol.max_steps,
        expert=make_expert_from_config(cfg.get("expert")),
        behaviour_random_prob=float(diag.get("random_action_prob", 0.2)),
    )
    gp = learner.module
    train_states = dataset[:].get("observation") if len(dataset) else None
    train_labels = dataset[:].get("label") if len(dataset) else None
    if train_states is not None and getattr(learner, "mirror", False):
        # the GP holds the mirrored states too
        train_states, train_labels = torch.cat([train_states, -train_states]), torch.cat([train_labels, -train_labels])
    # Rank figures (Spearman, AUROC) for the std the gate reads; coverage for the predictive std
    # (the latent std leaves the noise out, so it cannot cover the labels).
    gate_std = "latent_scale" if (cfg.get("gate") or {}).get("std") == "latent" else "scale"
    report = calibration_report(gp, heldout, train_states=train_states, input_key=input_key, std=gate_std)
    if gate_std != "scale":
        predictive = calibration_report(gp, heldout, train_states=train_states, input_key=input_key, std="scale")
        report.update({k: predictive[k] for k in ("coverage_1sigma", "coverage_2sigma", "mean_std")})
        report["coverage_std"] = "scale"
    print("calibration:", format_calibration(report))
    if diag.get("figures", False):
        with torch.no_grad():
            loc, scale, _ = gp.predict(heldout.get(input_key))
        error = (loc - heldout.get("expert_action")).abs()
        plot_calibration(scale.reshape(-1), error.reshape(-1), run_dir / "calibration.png")
        if input_key == "pixels":
            plot_latent_space(gp.transform_inputs(heldout.get("pixels")), heldout.get("observation"), run_dir / "latent_space.png")
        elif train_states is not None:
            # the grid spans the held-out states too, beyond the training data
            held = heldout.get("observation").to(torch.float64)
            span = {name: (float(torch.cat([held[:, i], train_states[:, i].double()]).min()),
                           float(torch.cat([held[:, i], train_states[:, i].double()]).max())) for name, i in (("theta", 2), ("theta_dot", 3))}
            plot_uncertainty_map(gp, run_dir / "uncertainty_map.png", train_states=train_states, train_labels=train_labels, std=gate_std,
                                 theta_range=span["theta"], theta_dot_range=span["theta_dot"])
    return report


def run_recipe(cfg: Mapping[str, Any], run_dir: str | Path, *, resume: bool = False) -> dict[str, Any]:
    """Trains a novice as ``cfg`` says, evaluates it beside the expert and a random policy, writes results.

    Writes ``results.json``, ``novice.pt`` (``GPPolicy.load`` reads it back; for an MLP novice a
    state dict), the logs and the checkpoints to ``run_dir``, and returns the results.
    """
    check_config(cfg)
    evaluation = evaluation_options(cfg.get("evaluation"))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    seed = int(cfg.get("seed", 0))
    torch.manual_seed(seed)
    protocol = make_protocol(cfg["protocol"])
    collector_cfg = cfg.get("collector", {}) or {}
    num_envs = num_envs_option(collector_cfg)  # > 1: a fleet of envs sharing the expert
    workers = workers_options(collector_cfg)  # > 1 worker, or ray: TorchRL's multi-process / Ray collector
    in_process = workers["num_workers"] == 1 and workers["backend"] == "multiprocessing"
    if resume and not in_process:
        raise ValueError(WORKERS_RESUME_ERROR)
    if resume and num_envs > 1:
        raise ValueError(BATCHED_RESUME_ERROR)
    all_envs = num_envs * workers["num_workers"]
    total_frames, refit_every = collection_budget(cfg, protocol)
    device = cfg.get("device") or "cpu"
    input_key = novice_input_key(cfg.get("env"))

    # make env (with expert and gate), or one env factory per worker; novice, dataset, logger
    env_kwargs = dict(
        execute_expert=bool(collector_cfg.get("execute_expert", True)),
        random_action_prob=float(collector_cfg.get("random_action_prob") or 0.0),
        num_envs=num_envs,
    )
    if in_process:
        expert = make_expert_from_config(cfg.get("expert"))
        gate = make_gate_from_config(cfg.get("gate", {}), seed=seed)
        env = make_training_env(cfg.get("env"), protocol, expert, gate, seed=seed, **env_kwargs)
    else:
        env = make_training_env_fns(cfg.get("env"), protocol, cfg.get("expert"), cfg.get("gate", {}), seed=seed,
                                    num_workers=workers["num_workers"], **env_kwargs)
    learner = make_learner(cfg.get("novice", {}), env_cfg=cfg.get("env"), encoder_cfg=cfg.get("encoder"), device=device, seed=seed)
    pairs_key = getattr(learner, "pairs_key", None)
    dataset = make_dataset(cfg.get("dataset"), input_key=input_key, total_frames=total_frames,
                           extra_keys=(pairs_key,) if pairs_key is not None else (),
                           learner=learner, labels_between_refits=all_envs * -(-refit_every // all_envs))
    logger = make_logger(cfg.get("logger"), run_dir)
    make_eval_env = make_eval_env_fn(cfg.get("env"), protocol)
    seeds = eval_seeds(seed, protocol.eval_episodes)
    callbacks = []
    if evaluation["curve_points"]:
        at = curve_frames(evaluation["curve_points"], total_frames, collection_batch(total_frames, refit_every, all_envs))
        curve_seeds = eval_seeds(seed, evaluation["curve_episodes"])
        callbacks.append(LearningCurve(make_eval_env, curve_seeds, protocol.max_steps, at))

    # collect and refit inside TorchRL's collector
    trainer = DAggerTrainer(
        env, learner, dataset,
        total_frames=total_frames, refit_every=refit_every, input_key=input_key,
        policy_device=device if device != "cpu" else None, logger=logger, run_dir=run_dir, progress=bool(cfg.get("progress", True)), resume=resume, callbacks=callbacks,
        backend=workers["backend"], ray_init_config=workers["ray_init_config"],
    )
    start = time.perf_counter()
    train = trainer.train()
    train_seconds = time.perf_counter() - start

    # evaluate novice, expert and random policy on the same, disjoint seeds
    stats: dict[str, EvalStats] = {
        "novice": evaluate_policy(learner.policy, make_eval_env, seeds, protocol.max_steps),
    }
    if evaluation["baselines"]:
        eval_expert = make_expert_from_config(cfg.get("expert"))
        stats["expert"] = evaluate_policy(eval_expert, make_eval_env, seeds, protocol.max_steps, reset_policy=eval_expert.reset)
        stats["random"] = evaluate_policy(None, make_eval_env, seeds, protocol.max_steps)
    final = {"frames": train.frames, "expert_labels": train.expert_labels,
             "mean_balanced_duration": stats["novice"].mean_balanced_duration, "ci95": stats["novice"].ci95,
             "episodes": len(stats["novice"].episode_lengths)}

    results = {
        "protocol": protocol.name,
        "seed": seed,
        "expert_labels": train.expert_labels,
        "forced_labels": train.forced_labels,
        "self_labels": train.self_labels,
        **{name: s.to_dict() for name, s in stats.items()},
        "train": {
            "frames": train.frames,
            "expert_steps": train.expert_steps,
            "context_switches": train.context_switches,
            "refits": train.refits,
            "failed_fits": train.failed_fits,
            "refit_seconds": train.refit_seconds,
            "wall_seconds": train_seconds,
            "query_rate": train.expert_labels / max(train.frames, 1),
            "warmup_steps": int((cfg.get("gate") or {}).get("warmup_steps") or 0),
            "episode_lengths": train.episode_lengths,
            "thresholds": train.thresholds,
            "labels_per_batch": train.labels_per_batch,
            # the fleet (collector.num_envs): per-env figures, each list summing to its total
            "num_envs": train.num_envs,
            "num_workers": workers["num_workers"],
            "backend": "in-process" if in_process else workers["backend"],
            "env_seeds": training_env_seeds(seed, all_envs),
            "labels_per_env": train.labels_per_env,
            "novice_steps_per_env": train.novice_steps_per_env,
            "novice_share_per_env": train.novice_share_per_env(),
            "denied_queries": train.denied_queries,
            "denied_per_env": train.denied_per_env,
            "max_labels_per_step": train.max_labels_per_step,
        },
        "curve": [*train.curve, final],
        "eval_seeds": seeds,
        "config": dict(cfg),
    }
    if isinstance(learner, GPLearner):
        results["calibration"] = run_diagnostics(cfg, protocol, learner, dataset, run_dir, seed=seed)
        learner.module.save(run_dir / "novice.pt")  # atomic: a temporary file, then a rename
        results["novice_hyperparameters"] = {
            "outputscale": learner.module.outputscale.tolist(),
            "noise": learner.module.noise.tolist(),
            "lengthscale": learner.module.lengthscale.reshape(-1).tolist(),
            "prior_std": learner.module.prior_std.tolist(),
        }
    else:
        _write_atomically(run_dir / "novice.pt", lambda path: torch.save(learner.module.state_dict(), path))
    # results.json last, and whole: its presence marks a finished run (jobs.run_job reuses it)
    _write_atomically(run_dir / "results.json", lambda path: path.write_text(json.dumps(results, indent=2)))
    if logger is not None:
        for name, s in stats.items():
            logger.log_scalar(f"eval/{name}_balanced_duration", s.mean_balanced_duration, step=train.frames)
    if in_process:
        env.close(raise_if_closed=False)  # the collector may have closed it (a SerialEnv refuses a second close)
    return results


def _write_atomically(path: Path, write) -> None:
    """``write(tmp)`` then an atomic rename to ``path``: a kill leaves the old file or the new one, never half of one."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def hydra_entry_point(config_name: str, config_dir: str | Path) -> None:
    """Runs the recipe ``config_name`` of ``config_dir`` as a hydra app (the recipes' ``__main__``).

    ``resume=<run dir>`` continues that run in its own folder; otherwise the run goes to hydra's
    run dir. Prints the evaluation table.
    """
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import DictConfig, OmegaConf

    @hydra.main(config_path=str(Path(config_dir).resolve()), config_name=config_name, version_base=None)
    def main(cfg: DictConfig) -> None:
        resume = cfg.get("resume")
        run_dir = resume or HydraConfig.get().runtime.output_dir
        results = run_recipe(OmegaConf.to_container(cfg, resolve=True), run_dir, resume=bool(resume))
        train = results["train"]
        steps = (f"{train['frames']} collection steps" if train.get("num_envs", 1) == 1 else
                 f"{train['frames']} env steps ({train['frames'] // train['num_envs']} collection steps of {train['num_envs']} envs)")
        print(f"\n{config_name}, {results['protocol']} protocol, seed {results['seed']}: "
              f"{steps} in {train['wall_seconds']:.1f} s")
        print(format_table(results))
        if train.get("num_envs", 1) > 1:
            print(f"{train['num_envs']} envs: expert labels per env {train['labels_per_env']}, "
                  f"novice-step share per env {[round(x, 2) for x in train['novice_share_per_env']]}, "
                  f"{train['denied_queries']} queries denied by the budget")
        print(f"run folder: {run_dir}")

    main()
