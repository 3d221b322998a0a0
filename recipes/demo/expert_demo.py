"""Rolls the PID expert out on the pixel cart-pole and prints how long it balances and how fast.

Usage: ``python recipes/demo/expert_demo.py [--episodes 5] [--max-steps 500]``
"""
from __future__ import annotations

import argparse
import time

import torch

from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import PIDExpert


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    env = make_cartpole_env(from_pixels=True, max_steps=args.max_steps, seed=args.seed)
    expert = PIDExpert()
    lengths, steps, start = [], 0, time.perf_counter()
    for _ in range(args.episodes):
        data = env.rollout(args.max_steps, expert)
        lengths.append(data.shape[0])
        steps += data.shape[0]
    elapsed = time.perf_counter() - start
    print(f"PID expert on CartPole-v1 from pixels {tuple(data['pixels'].shape[1:])}, {args.episodes} episodes")
    print(f"balanced duration: mean {sum(lengths) / len(lengths):.1f} / {args.max_steps}  (episodes: {lengths})")
    print(f"pixel pipeline: {steps / elapsed:.0f} steps/s (render + resize + stack + expert)")


if __name__ == "__main__":
    main()
