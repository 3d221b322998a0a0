"""Benchmark of the per-step call of a visual novice whose feature is an ensemble of K state estimators.

The state-estimate novice (``encoder.members=K``): a GP with a linear mean on a 2-d estimate from
``[6, 64, 64]`` frame stacks, ``n`` labels (default 300). For K = 1 (one :class:`PixelEncoder`, the
baseline), and K = 3 and 5 (:class:`EncoderEnsemble`), side by side in one run, it times:

* the per-step novice call (TensorDict in, loc/scale/action out), median over a few hundred calls on
  different observations: K encoder passes and one GP call on the K estimates (the mixture);
* the naive alternative: K separate single-encoder policies, one call each (K GP calls instead of one;
  each GP's training inputs are its own member's), and the mixture's moments taken from their outputs.

It prints each time and its ratio to K = 1, and the ensemble's speed-up over the naive path. Run::

    python bench/encoder_ensemble.py              # ~1 minute on 2 CPU cores, single-threaded
    python bench/encoder_ensemble.py --members 3 8 --n 1000
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from torchrl_devdagger.modules import EncoderEnsemble, GPPolicy, PixelEncoder
from torchrl_devdagger.modules.gp.prediction import mixture_moments

from _timing import median_ms


def _policy(feature, X, Y) -> GPPolicy:
    policy = GPPolicy(2, 1, feature=feature, obs_shape=(6, 64, 64), capacity=X.shape[0], in_keys=["pixels"],
                      mean="linear", mean_bias=False, input_normalization="none")
    policy.set_data(X, Y)
    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300, help="labels in the GP")
    parser.add_argument("--members", type=int, nargs="+", default=[3, 5])
    parser.add_argument("--reps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    X = torch.rand(args.n, 6, 64, 64, generator=gen)
    Y = torch.randn(args.n, 1, generator=gen).double() * 0.004
    pool = [TensorDict(pixels=o, batch_size=[]) for o in torch.rand(64, 6, 64, 64, generator=gen)]
    torch.manual_seed(0)
    encoders = [PixelEncoder(2).eval() for _ in range(max(args.members))]

    def per_step(policies) -> float:
        state = {"i": 0}

        def step():
            state["i"] = (state["i"] + 1) % len(pool)
            outs = [p(pool[state["i"]].clone()) for p in policies]
            if len(outs) > 1:  # the naive path's mixture
                mixture_moments(torch.stack([torch.stack([o["loc"], o["scale"], o["scale"]]) for o in outs], 1))
            return outs

        for p in policies:
            p(pool[0].clone())  # builds each cache
        return median_ms(step, args.reps, warmup=10)

    base = per_step([_policy(encoders[0], X, Y)])
    print(f"per-step call, n={args.n}, threads={torch.get_num_threads()}")
    print(f"{'K':>3} {'ensemble ms':>12} {'x K=1':>7} {'naive ms':>9} {'naive / ensemble':>17}")
    print(f"{1:>3} {base:>12.3f} {1.0:>7.2f} {'':>9} {'':>17}")
    for k in args.members:
        ensemble_ms = per_step([_policy(EncoderEnsemble(encoders[:k]).eval(), X, Y)])
        naive_ms = per_step([_policy(e, X, Y) for e in encoders[:k]])
        print(f"{k:>3} {ensemble_ms:>12.3f} {ensemble_ms / base:>7.2f} {naive_ms:>9.3f} {naive_ms / ensemble_ms:>17.2f}")


if __name__ == "__main__":
    main()
