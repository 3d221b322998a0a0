"""Builders the tests share (the fixtures of ``conftest.py`` hand them out): recipe configs and runs, trainers
over TorchRL collectors, the cart-pole GP novice and query envs."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "recipes"))  # the recipes' multi-run helpers: compose, jobs, tables

from compose import CONF, compose, load_recipe  # noqa: E402

from torchrl_devdagger.config import collection_batch  # noqa: E402
from torchrl_devdagger.dagger import (  # noqa: E402
    DAggerTrainer,
    EnvSnapshot,
    ExpertQueryTransform,
    GPLearner,
    LabelledReplayBuffer,
    RunCheckpoint,
    UncertaintyGate,
    find_transform,
    MLPLearner,
    make_collector,
)
from torchrl.envs import EnvBase  # noqa: E402

from torchrl_devdagger.envs import make_cartpole_env  # noqa: E402
from torchrl_devdagger.experts import PIDExpert  # noqa: E402
from torchrl_devdagger.modules import FeatureScaling, GPPolicy  # noqa: E402

__all__ = ["CONF", "REPO", "QUIET", "QUICK", "TINY", "compose", "recipe_cfg", "run_recipe", "make_trainer", "cartpole_trainer",
           "run_until", "paper_feature", "cartpole_gp", "cartpole_mlp", "query_env", "reference_pid_labels", "run_script",
           "SCRIPT_TINY"]

# Recipe overrides. QUIET: no logger, no progress bar. QUICK: the paper protocol with its evaluation trimmed
# (2 episodes, no diagnostics, no learning curve or run figures), quiet. TINY: QUICK and 60 training steps, a
# config small enough for a unit test.
QUIET = ("logger=none", "progress=false")
QUICK = ("protocol=paper", "protocol.eval_episodes=2", "diagnostics.episodes=0", "evaluation.curve_points=[]",
         "evaluation.figures=false", *QUIET)
TINY = (*QUICK, "collector.total_frames=60")


def recipe_cfg(*overrides: str, recipe: str = "devdagger", base=TINY, **groups) -> dict:
    """``recipes/conf``'s ``recipe`` composed with ``base`` and then ``overrides`` (hydra overrides, the last one wins);
    ``groups``: plain values set into the composed config's groups afterwards (``collector={"num_workers": 2}``),
    for values hydra's override grammar would convert."""
    cfg = compose(recipe, [*base, *overrides])
    for group, values in groups.items():
        cfg[group].update(values)
    return cfg


def run_recipe(cfg, run_dir, *, resume: bool = False):
    """One run of ``recipes/devdagger/devdagger.py`` (``cfg``: a composed config or a RecipeConfig)."""
    if resume:
        cfg = {**cfg, "resume": str(run_dir)} if isinstance(cfg, dict) else cfg.replace(resume=str(run_dir))
    return load_recipe().run(cfg, run_dir)


def paper_feature() -> FeatureScaling:
    """The paper's cart-pole features: (theta * 100, theta_dot * 10)."""
    return FeatureScaling([2, 3], [100.0, 10.0])


def cartpole_gp(capacity: int = 5000, **options) -> GPPolicy:
    """The state novice the recipes use on cart-pole: a GP on :func:`paper_feature`."""
    return GPPolicy(2, 1, feature=paper_feature(), obs_shape=(4,), action_mapping="discrete", capacity=capacity, **options)


def cartpole_mlp(epochs: int, **options) -> MLPLearner:
    """An MLP novice on :func:`paper_feature` (the recipes' ``novice=mlp`` on cart-pole)."""
    return MLPLearner(2, 1, feature=paper_feature(), epochs=epochs, **options)


def query_env(gate=None, expert=None, *, seed: int = 0, max_steps: int = 100, query_options=None, **env_options):
    """A cart-pole env with an :class:`ExpertQueryTransform` (PID expert, uncertainty gate of alpha 0.7 by default);
    ``query_options``: the transform's keyword arguments (``execute_expert``, ``on_label``, ``on_expert_failure``)."""
    env = make_cartpole_env(max_steps=max_steps, seed=seed, **env_options)
    env.append_transform(ExpertQueryTransform(PIDExpert() if expert is None else expert,
                                              UncertaintyGate(0.7) if gate is None else gate, **(query_options or {})))
    return env


def make_trainer(env, learner=None, dataset=None, *, total_frames: int, refit_every: int = 30, run_dir=None,
                 resume: bool = False, trainer_class=DAggerTrainer, backend: str = "multiprocessing",
                 ray_init_config=None, **kwargs) -> DAggerTrainer:
    """A :class:`DAggerTrainer` (or ``trainer_class``) over a collector of ``env``.

    ``env`` an env: an in-process collector (resumable: an :class:`EnvSnapshot` is appended to a single env).
    ``env`` a list of env factories: one collector worker each, on ``backend`` (``ray_init_config`` for Ray).
    Default novice: the cart-pole GP; default dataset: 1000 rows.
    """
    learner = learner if learner is not None else GPLearner(cartpole_gp())
    dataset = dataset if dataset is not None else LabelledReplayBuffer(1000)
    if isinstance(env, EnvBase):
        num_envs, collector_options = max(1, env.batch_size.numel()), {}
        if num_envs == 1 and find_transform(env, EnvSnapshot) is None:
            env.append_transform(EnvSnapshot())
    else:
        num_envs, collector_options = len(env), {"backend": backend, "ray_init_config": ray_init_config}
    checkpoint = RunCheckpoint(run_dir) if resume else None
    if checkpoint is not None:
        checkpoint.restore_env(env)
    collector = make_collector(env, learner.policy, frames_per_batch=collection_batch(total_frames, refit_every, num_envs),
                               total_frames=total_frames - (checkpoint.frames if checkpoint is not None else 0),
                               **collector_options)
    return trainer_class(collector, learner, dataset, total_frames=total_frames, refit_every=refit_every, num_envs=num_envs,
                         run_dir=run_dir, checkpoint=checkpoint, **kwargs)


def cartpole_trainer(run_dir=None, *, frames: int, gate=None, expert=None, learner=None, dataset=None,
                     dataset_size: int = 1000, refit_every: int = 30, resume: bool = False, seed: int = 0,
                     **env_options) -> DAggerTrainer:
    """The in-process cart-pole run most tests train: torch seeded with ``seed``, then :func:`query_env` (``gate``,
    ``expert``, ``env_options``), the cart-pole GP novice (or ``learner``) and a ``dataset_size``-row dataset (or
    ``dataset``), through :func:`make_trainer`; ``resume``: from ``run_dir``'s checkpoint."""
    torch.manual_seed(seed)
    env = query_env(gate, expert, **env_options)
    learner = GPLearner(cartpole_gp()) if learner is None else learner
    dataset = LabelledReplayBuffer(dataset_size) if dataset is None else dataset
    return make_trainer(env, learner, dataset, total_frames=frames, refit_every=refit_every, run_dir=run_dir, resume=resume)


def run_until(trainer: DAggerTrainer, frames: int) -> DAggerTrainer:
    """The trainer's loop, stopped after ``frames`` env steps as a killed run would be (checkpoints after refits only)."""
    for data in trainer.collector:
        trainer.store(data)
        fit = trainer.refit() if trainer.refit_due() else {}
        trainer.sync()
        if trainer.run_dir is not None and (fit or trainer.finished):
            trainer.save()
        if trainer.frames >= frames:
            break
    trainer.collector.shutdown()
    return trainer


def reference_pid_labels(thetas, starts, kp=0.1, ki=0.01, kd=0.5):
    """The paper's PID (``u = 0.1 e + 0.01 I + 0.5 D`` on the pole angle), written out in numpy."""
    labels, integral, previous = [], 0.0, 0.0
    for theta, start in zip(thetas, starts):
        if start:
            integral, previous = 0.0, theta
        integral += theta
        labels.append(kp * theta + ki * integral + kd * (theta - previous))
        previous = theta
    return np.array(labels)


# The recipe script's tiny command-line overrides (paper protocol, 2 evaluation episodes, csv logs).
SCRIPT_TINY = ("protocol=paper", "protocol.eval_episodes=2", "progress=false", "logger=csv")


def run_script(recipe: str, run_dir: Path, *overrides: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python recipes/devdagger/devdagger.py --config-name=<recipe>`` with ``SCRIPT_TINY`` and ``overrides``, in ``run_dir``."""
    cmd = [sys.executable, str(REPO / "recipes" / "devdagger" / "devdagger.py"), f"--config-name={recipe}", *SCRIPT_TINY,
           f"hydra.run.dir={run_dir}", *overrides]
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)
