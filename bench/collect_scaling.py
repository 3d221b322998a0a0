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
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from torchrl_devdagger.dagger import make_collector  # noqa: E402
from torchrl_devdagger.envs import make_env  # noqa: E402
from torchrl_devdagger.experts import PIDExpert  # noqa: E402
from torchrl_devdagger.factories import (  # noqa: E402
    make_learner,
    make_protocol,
    make_training_env,
    make_training_env_fns,
    make_gate_from_config,
    make_expert_from_config,
)
from torchrl_devdagger.tables import CONF  # noqa: E402

GATE = {"name": "never"}
EXPERT = {"name": "pid"}


def make_novice(env_cfg: dict, protocol, seed: int = 0):
    """The novice of a run, conditioned on one expert episode (its data fixed, no fit)."""
    encoder = OmegaConf.to_container(OmegaConf.load(CONF / "encoder" / "state_aux.yaml"))
    novice = OmegaConf.to_container(OmegaConf.load(CONF / "novice" / "gp.yaml"))
    learner = make_learner(novice, env_cfg=env_cfg, encoder_cfg=encoder, device="cpu", seed=seed)
    env = make_env(env_cfg.get("name", "CartPole-v1"), max_steps=protocol.max_steps, seed=12345,
                   **{k: v for k, v in env_cfg.items() if k != "name"})
    data = env.rollout(protocol.max_steps, PIDExpert())
    env.close()
    key = "pixels" if env_cfg.get("from_pixels") else "observation"
    learner.module.set_data(data[key], data["expert_action"].to(torch.float64))
    return learner.policy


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
    protocol = make_protocol(OmegaConf.to_container(OmegaConf.load(CONF / "protocol" / "paper.yaml")))
    n = args.workers
    rows = []
    for name, env_cfg, frames in (
        ("state", {"name": "CartPole-v1"}, args.state_frames),
        ("pixels", {"name": "CartPole-v1", "from_pixels": True, "frame_size": 64, "frames": 2, "renderer": args.renderer},
         args.pixel_frames),
    ):
        policy = make_novice(env_cfg, protocol)
        single = make_training_env(env_cfg, protocol, make_expert_from_config(EXPERT), make_gate_from_config(GATE, seed=0), seed=0)
        start1, rate1 = throughput(single, policy, frames, args.batch_per_worker)
        fns = make_training_env_fns(env_cfg, protocol, EXPERT, GATE, seed=0, num_workers=n)
        startn, raten = throughput(fns, policy, frames, args.batch_per_worker * n)
        rows.append((name, f"1 (in-process)", start1, rate1, 1.0))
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
