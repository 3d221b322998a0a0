"""Speed of the state-based DevDAgger loop: steps/s and where the time goes.

Runs a 1000-step DevDAgger collection (paper protocol env, PID expert, the recipe's GP novice and
gate configs, refit every 30 steps) inside TorchRL's collector, timing each part with wrappers around the policy call, the
gate, the expert and the refit. "env + loop" is the rest: the gymnasium step, TorchRL's
transforms, the collector and the trainer's bookkeeping.

Usage: ``python bench/devdagger_loop.py [--frames 1000] [--seed 0] [--novice gp] [--gate uncertainty]``
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from compose import compose  # noqa: E402

from torchrl_devdagger.config import collection_batch  # noqa: E402
from torchrl_devdagger.dagger import DAggerTrainer, ExpertQueryTransform, LabelledReplayBuffer, make_collector  # noqa: E402
from torchrl_devdagger.envs import make_cartpole_env  # noqa: E402
from torchrl_devdagger.experts import PIDExpert  # noqa: E402
from torchrl_devdagger.factories import make_gate, make_learner  # noqa: E402

REFIT_EVERY = 30


class Timed:
    """Wraps a callable and adds up the seconds spent in it."""

    def __init__(self, fn):
        self.fn, self.seconds, self.calls = fn, 0.0, 0

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            self.calls += 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--novice", default="gp", help="the recipe's novice=<name> (recipes/conf/novice: gp, gp_paper)")
    parser.add_argument("--gate", default="uncertainty", help="the recipe's gate=<name> (recipes/conf/gate)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.manual_seed(args.seed)

    cfg = compose("devdagger", [f"novice={args.novice}", f"gate={args.gate}"])  # the recipe's novice and gate configs
    expert = PIDExpert()
    gate = make_gate(cfg["gate"], seed=args.seed)
    env = make_cartpole_env(max_steps=100, seed=args.seed)
    env.append_transform(ExpertQueryTransform(expert, gate))
    learner = make_learner(cfg["novice"])
    policy_timer = Timed(learner.policy.forward)
    learner.policy.forward = policy_timer
    gate_timer = Timed(gate.decide)
    gate.decide = gate_timer
    expert_timer = Timed(expert.forward)
    expert.forward = expert_timer
    refit_timer = Timed(learner.refit)
    learner.refit = refit_timer
    condition_timer = Timed(learner.condition)
    learner.condition = condition_timer

    start = time.perf_counter()  # the collector's construction (its first reset) counts, as in a run
    collector = make_collector(env, learner.policy, frames_per_batch=collection_batch(args.frames, REFIT_EVERY),
                               total_frames=args.frames)
    trainer = DAggerTrainer(collector, learner, LabelledReplayBuffer(5000), total_frames=args.frames, refit_every=REFIT_EVERY)
    result = trainer.train(progress=False)
    wall = time.perf_counter() - start

    parts = {
        "policy call (GP novice)": policy_timer,
        "gate": gate_timer,
        "expert (every step)": expert_timer,
        "conditioning on new labels": condition_timer,
        "refit (hyperparameters)": refit_timer,
    }
    accounted = sum(t.seconds for t in parts.values())
    print(f"state DevDAgger, {result.frames} collection steps, {result.expert_labels} labels, "
          f"{result.refits} refits, torch threads {torch.get_num_threads()}")
    print(f"wall {wall:.2f} s  ->  {result.frames / wall:.0f} steps/s   (target: <= 10 s for 1000 steps)")
    print(f"{'part':<30}{'seconds':>9}{'share':>8}{'calls':>7}{'ms/call':>9}")
    for name, timer in parts.items():
        print(f"{name:<30}{timer.seconds:>9.2f}{timer.seconds / wall:>8.0%}{timer.calls:>7}"
              f"{1e3 * timer.seconds / max(timer.calls, 1):>9.3f}")
    rest = wall - accounted
    print(f"{'env + loop (the rest)':<30}{rest:>9.2f}{rest / wall:>8.0%}")


if __name__ == "__main__":
    main()
