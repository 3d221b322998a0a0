"""Pixel-pipeline throughput: this project's cart-pole pixel env against the naive TorchRL path.

Both run the same number of random-action steps of gymnasium's ``CartPole-v1`` with rendering,
in one process, on one core (``torch.set_num_threads(1)``), and produce the same observation: two
stacked 64 x 64 RGB frames.

- ours: :func:`torchrl_devdagger.envs.make_cartpole_env` (``from_pixels=True``): the uint8 frame is
  resized with antialiasing before it becomes float, then ``CatFrames`` stacks 64 x 64 frames.
- naive: ``ToTensorImage`` (float ``[3, 400, 600]``) + ``CatFrames`` at full resolution, then a
  resize of the stacked frames to 64 x 64 (TorchRL's ``Resize`` needs torchvision, which does not
  import beside this torch, so the same torch interpolation stands in for it).

Usage: ``python bench/pixel_pipeline.py [--steps 1000]``
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402
from torchrl.envs import CatFrames, Compose, GymEnv, StepCounter, ToTensorImage, TransformedEnv  # noqa: E402

from torchrl_devdagger.envs import ResizeFrames, make_cartpole_env  # noqa: E402


def make_naive_env(seed: int) -> TransformedEnv:
    env = TransformedEnv(
        GymEnv("CartPole-v1", from_pixels=True, pixels_only=False, categorical_action_encoding=True),
        Compose(
            StepCounter(),
            ToTensorImage(in_keys=["pixels"]),
            CatFrames(N=2, dim=-3, in_keys=["pixels"]),
            ResizeFrames(64, in_keys=["pixels"], channels_last=False),
        ),
    )
    env.set_seed(seed)
    return env


def steps_per_second(env, steps: int, seed: int) -> tuple[float, torch.Size]:
    generator = torch.Generator().manual_seed(seed)
    actions = torch.randint(2, (steps,), generator=generator)
    td = env.reset()
    for i in range(10):  # warm-up: first renders allocate pygame surfaces
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    start = time.perf_counter()
    for i in range(steps):
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    elapsed = time.perf_counter() - start
    return steps / elapsed, td["pixels"].shape


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)

    ours, ours_shape = steps_per_second(make_cartpole_env(from_pixels=True, seed=args.seed), args.steps, args.seed)
    naive, naive_shape = steps_per_second(make_naive_env(args.seed), args.steps, args.seed)
    assert ours_shape == naive_shape, (ours_shape, naive_shape)
    print(f"pixel pipeline, CartPole-v1, {args.steps} steps each, 1 thread, pixels {tuple(ours_shape)}")
    print(f"{'path':<44}{'steps/s':>10}")
    print(f"{'ours (resize uint8 -> float, CatFrames 64px)':<44}{ours:>10.1f}")
    print(f"{'naive (ToTensorImage + CatFrames full, resize)':<44}{naive:>10.1f}")
    print(f"ratio ours / naive: {ours / naive:.1f}x   target: ours >= 250 steps/s -> {'met' if ours >= 250 else 'NOT met'}")


if __name__ == "__main__":
    main()
