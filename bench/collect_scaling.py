"""Collection throughput on 1 and N workers: TorchRL's in-process, multi-process and Ray collectors.

The same DAgger collection the recipes run (cart-pole at the paper's 100-step cap, the PID expert
in the :class:`~torchrl_devdagger.dagger.ExpertQueryTransform`, the GP novice acting), with the
novice held fixed (conditioned on one expert episode, no refits) and a gate that never queries,
so only collection is timed: env steps, rendering (pixels), the novice's call and the expert's.

- 1 worker: TorchRL's :class:`~torchrl.collectors.Collector` in this process, one thread;
- N workers: :class:`~torchrl.collectors.MultiSyncCollector` (``collector.num_workers=N``), one
  thread each (``--ray``: also TorchRL's Ray collector, ``collector.backend=ray``).

Steps/s are measured from the first batch to the last (the workers' start-up, printed apart, is
excluded), for the state novice and the visual one (two stacked 64 x 64 frames, the CNN-GP).
Speed-up = N-worker steps/s / 1-worker steps/s, side by side in the same run. On a machine with
C cores the speed-up is bounded by min(N, C).

Usage: ``python bench/collect_scaling.py [--workers 2] [--state-frames 4000] [--pixel-frames 1200] [--ray] [--renderer gymnasium]``
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from compose import compose  # noqa: E402

from torchrl_devdagger.config import RecipeConfig  # noqa: E402
from torchrl_devdagger.dagger import make_collector  # noqa: E402
from torchrl_devdagger.envs import make_cartpole_env  # noqa: E402
from torchrl_devdagger.experts import PIDExpert  # noqa: E402
from torchrl_devdagger.factories import (  # noqa: E402
    make_expert,
    make_gate,
    make_learner,
    make_training_env,
    make_training_env_fns,
)

# the paper protocol's env (100-step episodes), the PID expert, a gate that never queries, the recipe's GP novice
# (novice=gp) and the visual one's encoder (encoder=state_aux)
OVERRIDES = ["protocol=paper", "expert.name=pid", "gate=never", "novice=gp", "encoder=state_aux", "seed=0"]


def run_config(env_overrides: list[str], workers: int, frames: int) -> RecipeConfig:
    """The run's config: the recipe's, on ``workers`` collector workers, with the env ``env_overrides``.

    Its ``collector.total_frames`` only has to pass the config's check (a multiple of the workers): the
    collectors here are built for ``frames`` steps.
    """
    total = workers * max(1, frames // workers)
    return RecipeConfig.from_dict(compose("devdagger", [*OVERRIDES, *env_overrides, f"collector.num_workers={workers}",
                                                        f"collector.total_frames={total}"]))


def make_novice(cfg: RecipeConfig, seed: int = 0):
    """The novice of a run, conditioned on one expert episode (its data fixed, no fit)."""
    learner = make_learner(cfg.novice, env=cfg.env, encoder=cfg.encoder, device="cpu", seed=seed)
    env = make_cartpole_env(max_steps=cfg.protocol.max_steps, seed=12345, **cfg.env.env_kwargs())
    data = env.rollout(cfg.protocol.max_steps, PIDExpert())
    env.close()
    learner.module.set_data(data[cfg.input_key], data["expert_action"].to(torch.float64))
    return learner.policy


def _one_thread(make_env):
    """A worker's env factory, run with one torch thread (the workers are the parallelism)."""
    torch.set_num_threads(1)
    return make_env()


def worker_env_fns(cfg: RecipeConfig) -> list:
    """The workers' env factories (picklable), each setting its worker's torch threads to one."""
    return [functools.partial(_one_thread, fn) for fn in make_training_env_fns(cfg)]


def throughput(env, policy, frames: int, frames_per_batch: int, backend: str = "multiprocessing") -> tuple[float, float]:
    """(start-up seconds, steps/s from the first batch to the last)."""
    t0 = time.perf_counter()
    collector = make_collector(env, policy, frames_per_batch=frames_per_batch, total_frames=frames, backend=backend)
    try:
        iterator = iter(collector)
        first = next(iterator)
        t1 = time.perf_counter()
        steps = 0
        for data in iterator:
            steps += data.numel()
        t2 = time.perf_counter()
    finally:
        collector.shutdown()
    del first
    return t1 - t0, steps / (t2 - t1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--state-frames", type=int, default=4000)
    parser.add_argument("--pixel-frames", type=int, default=1200)
    parser.add_argument("--batch-per-worker", type=int, default=50, help="env steps per worker per batch")
    parser.add_argument("--renderer", default="gymnasium", choices=("gymnasium", "fast"))
    parser.add_argument("--ray", action="store_true", help="also time TorchRL's Ray collector")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    n = args.workers
    rows = []
    for name, env_overrides, frames in (
        ("state", ["task=cartpole"], args.state_frames),
        ("pixels", ["task=cartpole", "env.from_pixels=true", "env.frame_size=64", "env.frames=2",
                    f"env.renderer={args.renderer}", *(["env.crop=null"] if args.renderer == "fast" else [])],
                   args.pixel_frames),
    ):
        single_cfg, cfg = run_config(env_overrides, 1, frames), run_config(env_overrides, n, frames)
        policy = make_novice(single_cfg)
        single = make_training_env(single_cfg, make_expert(single_cfg.expert, single_cfg.task), make_gate(single_cfg.gate, seed=0))
        start1, rate1 = throughput(single, policy, frames, args.batch_per_worker)
        fns = worker_env_fns(cfg)
        startn, raten = throughput(fns, policy, frames, args.batch_per_worker * n)
        rows.append((name, "1 (in-process)", start1, rate1, 1.0))
        rows.append((name, f"{n} (multiprocessing)", startn, raten, raten / rate1))
        if args.ray:
            import ray

            startr, rater = throughput(fns, policy, frames, args.batch_per_worker * n, backend="ray")
            ray.shutdown()
            rows.append((name, f"{n} (ray)", startr, rater, rater / rate1))
        print(f"{name}: done", flush=True)
    print(f"\ncollection throughput, {os.cpu_count()} CPU cores, {args.batch_per_worker} steps per worker per batch, "
          f"renderer {args.renderer}")
    print(f"{'input':<8} {'workers':<22} {'start-up s':>10} {'steps/s':>10} {'speed-up':>9}")
    for name, workers, start, rate, speedup in rows:
        print(f"{name:<8} {workers:<22} {start:>10.1f} {rate:>10.0f} {speedup:>8.2f}x")


if __name__ == "__main__":
    main()
