"""Builders the tests share (the fixtures of ``conftest.py`` hand them out): recipe configs and runs, trainers
over TorchRL collectors, the cart-pole GP novice and query envs."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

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
    make_collector,
)
from torchrl_devdagger.envs import make_cartpole_env  # noqa: E402
from torchrl_devdagger.experts import PIDExpert  # noqa: E402
from torchrl_devdagger.modules import FeatureScaling, GPPolicy  # noqa: E402

__all__ = ["CONF", "REPO", "TINY", "compose", "run_recipe", "make_trainer", "run_until", "cartpole_gp", "query_env",
           "reference_pid_labels", "run_script", "SCRIPT_TINY"]

# A recipe config small enough for a unit test (paper protocol, a few dozen steps, no figures).
TINY = ("protocol=paper", "collector.total_frames=60", "protocol.eval_episodes=2", "diagnostics.episodes=0",
        "logger=none", "progress=false")


def run_recipe(cfg, run_dir, *, resume: bool = False):
    """One run of ``recipes/devdagger/devdagger.py`` (``cfg``: a composed config or a RecipeConfig)."""
    if resume:
        cfg = {**cfg, "resume": str(run_dir)} if isinstance(cfg, dict) else cfg.replace(resume=str(run_dir))
    return load_recipe().run(cfg, run_dir)


def cartpole_gp(capacity: int = 5000, **options) -> GPPolicy:
    """The state novice the recipes use on cart-pole: a GP on (theta * 100, theta_dot * 10)."""
    return GPPolicy(2, 1, feature=FeatureScaling([2, 3], [100.0, 10.0]), obs_shape=(4,), action_mapping="discrete",
                    capacity=capacity, **options)


def query_env(gate=None, expert=None, *, seed: int = 0, max_steps: int = 100, **env_options):
    """A cart-pole env with an :class:`ExpertQueryTransform` (PID expert, uncertainty gate by default)."""
    env = make_cartpole_env(max_steps=max_steps, seed=seed, **env_options)
    env.append_transform(ExpertQueryTransform(expert or PIDExpert(), gate or UncertaintyGate(0.7)))
    return env


def make_trainer(env, learner=None, dataset=None, *, total_frames: int, refit_every: int = 30, run_dir=None,
                 resume: bool = False, **kwargs) -> DAggerTrainer:
    """A :class:`DAggerTrainer` over an in-process collector of ``env`` (resumable: an :class:`EnvSnapshot` is appended)."""
    learner = learner if learner is not None else GPLearner(cartpole_gp())
    dataset = dataset if dataset is not None else LabelledReplayBuffer(1000)
    num_envs = max(1, env.batch_size.numel())
    if num_envs == 1 and find_transform(env, EnvSnapshot) is None:
        env.append_transform(EnvSnapshot())
    checkpoint = RunCheckpoint(run_dir) if resume else None
    if checkpoint is not None:
        checkpoint.restore_env(env)
    collector = make_collector(env, learner.policy, frames_per_batch=collection_batch(total_frames, refit_every, num_envs),
                               total_frames=total_frames - (checkpoint.frames if checkpoint is not None else 0))
    return DAggerTrainer(collector, learner, dataset, total_frames=total_frames, refit_every=refit_every, num_envs=num_envs,
                         run_dir=run_dir, checkpoint=checkpoint, **kwargs)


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
