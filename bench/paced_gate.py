"""The paced gate's per-step decision: one pass over the wrapped gate's score against ``decide`` then ``log_ratio``.

    python bench/paced_gate.py            # about 10 s
    python bench/paced_gate.py --reps 20000

For the uncertainty, decision and oracle gates under ``PacedGate`` (one env, one output, the per-step call of a
collector), it times the one-pass path (``log_ratio_and_threshold``) beside the path before it (the wrapped gate's
``decide`` and then ``log_ratio``, each computing the score), interleaved in the same process, and checks that both
give the same queries and thresholds over a seeded run of steps. It prints the median microseconds and the ratio.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import median_ms  # noqa: E402

from torchrl_devdagger.dagger import EXPERT_LABEL_KEY, DecisionGate, OracleGate, PacedGate, UncertaintyGate  # noqa: E402


class TwoPass:
    """The wrapped gate without ``log_ratio_and_threshold``: PacedGate calls its ``decide`` and then ``log_ratio``."""

    def __init__(self, gate):
        self.gate = gate
        self.decides_takeover = gate.decides_takeover
        self.reads_expert_label = gate.reads_expert_label

    def decide(self, td):
        return self.gate.decide(td)

    def log_ratio(self, td):
        return self.gate.log_ratio(td)

    def state_dict(self):
        return {}


def steps(n: int, seed: int = 0) -> list[TensorDict]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        scale = torch.rand(1, 1, generator=g) * 0.5
        td = TensorDict(loc=torch.randn(1, 1, generator=g) * 0.3, scale=scale, latent_scale=scale * 0.8,
                        prior_std=torch.ones(1, 1), latent_prior_std=torch.full((1, 1), 0.9), batch_size=[1])
        td[EXPERT_LABEL_KEY] = torch.randn(1, 1, generator=g) * 0.3
        out.append(td)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    data = steps(400)
    gates = {
        "uncertainty": lambda: UncertaintyGate(0.7),
        "decision": lambda: DecisionGate(0.1, "discrete"),
        "oracle": lambda: OracleGate("discrete"),
    }
    print(f"{'gate':<12} {'one pass':>10} {'two passes':>11} {'ratio':>7}  same decisions")
    for name, make in gates.items():
        one, two = PacedGate(make(), budget=40, steps=400), PacedGate(TwoPass(make()), budget=40, steps=400)
        same = True
        for td in data:
            a, b = one.decide(td), two.decide(td)
            same &= bool(torch.equal(a.query, b.query)) and bool(torch.equal(a.threshold, b.threshold))
        td = data[0]
        big_one = PacedGate(make(), budget=10**6, steps=10**7)
        big_two = PacedGate(TwoPass(make()), budget=10**6, steps=10**7)
        t_one, t_two = [], []
        for _ in range(5):  # interleaved rounds: a load change hits both paths
            t_one.append(median_ms(lambda: big_one.decide(td), args.reps // 5))
            t_two.append(median_ms(lambda: big_two.decide(td), args.reps // 5))
        a, b = 1e3 * sorted(t_one)[2], 1e3 * sorted(t_two)[2]
        print(f"{name:<12} {a:>8.1f}us {b:>9.1f}us {a / b:>7.2f}  {same}")
        if not same or not math.isfinite(a / b):
            raise SystemExit(f"{name}: the two paths disagree")


if __name__ == "__main__":
    main()
