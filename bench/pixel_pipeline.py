"""Pixel-pipeline throughput: this project's cart-pole pixel env against the naive TorchRL path.

Both run the same number of random-action steps of gymnasium's ``CartPole-v1`` with rendering,
in one process, on one core (``torch.set_num_threads(1)``), and produce the same observation: two
stacked 64 x 64 RGB frames.

- ours: :func:`torchrl_devdagger.envs.make_cartpole_env` (``from_pixels=True``): the uint8 frame is
  resized with antialiasing before it becomes float, then ``CatFrames`` stacks 64 x 64 frames.
- naive: ``ToTensorImage`` (float ``[3, 400, 600]``) + ``CatFrames`` at full resolution, then a
  resize of the stacked frames to 64 x 64 (TorchRL's ``Resize`` needs torchvision, which does not
  import beside this torch, so the same torch interpolation stands in for it).
- fast: ``make_cartpole_env(from_pixels=True, renderer="fast")``: ``RenderFrames`` draws the 64 x 64
  frame from the state (:func:`torchrl_devdagger.envs.render_cartpole`), gymnasium renders nothing.

Then the renderers alone, in frames/s: gymnasium's ``render()`` + ``ResizeFrames`` (one frame a
call), and ``render_cartpole`` for one state a call and for a batch of 64 states a call
(frames/s = 64 x calls/s; target >= 5000 frames/s on one thread).

Usage: ``python bench/pixel_pipeline.py [--steps 1000] [--quick]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402
from torchrl.envs import CatFrames, Compose, GymEnv, StepCounter, ToTensorImage, TransformedEnv  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import median_ms  # noqa: E402

from torchrl_devdagger.envs import ResizeFrames, make_cartpole_env, render_cartpole  # noqa: E402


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


def random_states(n: int, seed: int) -> torch.Tensor:
    """``n`` valid cart-pole states (|x| < 2.4, |theta| < 0.21)."""
    generator = torch.Generator().manual_seed(seed)
    states = torch.randn(n, 4, generator=generator)
    states[:, 0] = (torch.rand(n, generator=generator) * 2 - 1) * 2.39
    states[:, 2] = (torch.rand(n, generator=generator) * 2 - 1) * 0.209
    return states


def renderer_frames_per_second(reps: int, seed: int) -> dict[str, float]:
    """frames/s of gymnasium's render + ResizeFrames and of render_cartpole (B = 1 and B = 64)."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    states = random_states(64, seed)
    env = CartPoleEnv(render_mode="rgb_array")
    env.reset(seed=seed)
    resize = ResizeFrames(64)
    gym_states = iter(states.double().numpy().tolist() * (reps + 40))

    def gymnasium_frame():
        env.state = gym_states.__next__()
        return resize._apply_transform(torch.from_numpy(env.render()))

    singles = iter(list(states) * (reps + 40))
    result = {
        "gymnasium": 1e3 / median_ms(gymnasium_frame, reps),
        "fast B=1": 1e3 / median_ms(lambda: render_cartpole(next(singles)), reps),
        "fast B=64": 64e3 / median_ms(lambda: render_cartpole(states), reps),
    }
    env.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="200 steps and 100 renderer calls per path")
    args = parser.parse_args()
    if args.quick:
        args.steps = min(args.steps, 200)
    torch.set_num_threads(1)

    ours, ours_shape = steps_per_second(make_cartpole_env(from_pixels=True, seed=args.seed), args.steps, args.seed)
    naive, naive_shape = steps_per_second(make_naive_env(args.seed), args.steps, args.seed)
    fast, fast_shape = steps_per_second(
        make_cartpole_env(from_pixels=True, renderer="fast", seed=args.seed), args.steps, args.seed
    )
    assert ours_shape == naive_shape == fast_shape, (ours_shape, naive_shape, fast_shape)
    print(f"pixel pipeline, CartPole-v1, {args.steps} steps each, 1 thread, pixels {tuple(ours_shape)}")
    print(f"{'path':<44}{'steps/s':>10}")
    print(f"{'ours (resize uint8 -> float, CatFrames 64px)':<44}{ours:>10.1f}")
    print(f"{'naive (ToTensorImage + CatFrames full, resize)':<44}{naive:>10.1f}")
    print(f"ratio ours / naive: {ours / naive:.1f}x   target: ours >= 250 steps/s -> {'met' if ours >= 250 else 'NOT met'}")
    print(f"{'fast (RenderFrames from state, CatFrames)':<44}{fast:>10.1f}")
    print(f"ratio fast / ours: {fast / ours:.1f}x")

    rates = renderer_frames_per_second(100 if args.quick else 500, args.seed)
    print("renderers alone, 64 x 64 RGB frames, 1 thread")
    print(f"{'renderer':<44}{'frames/s':>10}")
    print(f"{'gymnasium render() + ResizeFrames, 1 a call':<44}{rates['gymnasium']:>10.1f}")
    print(f"{'render_cartpole, 1 state a call':<44}{rates['fast B=1']:>10.1f}")
    print(f"{'render_cartpole, 64 states a call':<44}{rates['fast B=64']:>10.1f}")
    met = "met" if rates["fast B=64"] >= 5000 else "NOT met"
    print(
        f"ratio fast B=64 / gymnasium: {rates['fast B=64'] / rates['gymnasium']:.1f}x, "
        f"fast B=1 / gymnasium: {rates['fast B=1'] / rates['gymnasium']:.1f}x   "
        f"target: fast B=64 >= 5000 frames/s -> {met}"
    )


if __name__ == "__main__":
    main()
