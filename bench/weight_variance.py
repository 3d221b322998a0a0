"""What the linear mean's weight variance (``GPConfig.mean_weight_prior_std``) costs on the per-step call.

For n in {100, 1000, 2000} points of seeded 2-d data (the state novice's feature count) it fits one
``GPPolicy`` with ``mean=linear``, copies its state into a second with ``mean_weight_prior_std=1.0``
(the same data and hyperparameters), and measures, interleaved in the same process:

* the single-observation call through the TensorDict module (the per-step DAgger call), with and
  without the weights' variance, and their ratio;
* a one-label ``extend`` followed by the call (the per-label step of a run conditioning online),
  with and without, and their ratio.

Run::

    python bench/weight_variance.py              # ~1 minute on 2 CPU cores, single-threaded
    python bench/weight_variance.py --sizes 100 --reps 500
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from torchrl_devdagger.modules import GPPolicy

from gp_policy import interleaved_ms

F64 = torch.float64
OPTIONS = dict(mean="linear", mean_bias=False, input_normalization="none", target_scale=1.0)


def bench_size(n: int, reps: int, extends: int) -> dict:
    gen = torch.Generator().manual_seed(n)
    X = torch.rand(n, 2, generator=gen) * 4 - 2
    Y = (0.8 * X[:, :1] + 0.3 * X[:, 1:] + 0.05 * torch.sin(3 * X[:, :1])).to(F64)
    capacity = n + 2 * extends + 10
    plain = GPPolicy(2, 1, capacity=capacity, **OPTIONS)
    plain.set_data(X, Y)
    assert plain.fit().success
    weighted = GPPolicy(2, 1, capacity=capacity, mean_weight_prior_std=1.0, **OPTIONS)
    weighted.load_state_dict(plain.state_dict())
    td1 = TensorDict(observation=torch.rand(2, generator=gen) * 4 - 2, batch_size=[])
    plain(td1), weighted(td1)  # build the caches
    call = interleaved_ms({"plain": lambda: plain(td1), "weighted": lambda: weighted(td1)}, reps)

    new = torch.rand(2 * extends, 1, 2, generator=gen) * 4 - 2
    counter = {"plain": 0, "weighted": 0}

    def extend_and_call(policy, key):
        x = new[counter[key] % new.shape[0]]
        counter[key] += 1
        policy.extend(x, (0.8 * x[:, :1]).to(F64))
        return policy(td1)

    step = interleaved_ms(
        {"plain": lambda: extend_and_call(plain, "plain"), "weighted": lambda: extend_and_call(weighted, "weighted")},
        extends, rounds=5, warmup=2,
    )
    return dict(n=n, call=call, extend=step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="*", default=[100, 1000, 2000])
    parser.add_argument("--reps", type=int, default=2000, help="single-observation calls per variant")
    parser.add_argument("--extends", type=int, default=50, help="one-label extends per variant")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    print("| n | call, plain | call, weight variance | ratio | extend + call, plain | extend + call, weight variance | ratio |")
    print("|---|---|---|---|---|---|---|")
    for n in args.sizes:
        r = bench_size(n, args.reps, args.extends)
        c, e = r["call"], r["extend"]
        print(
            f"| {n} | {c['plain']:.3f} ms | {c['weighted']:.3f} ms | {c['weighted'] / c['plain']:.2f}x "
            f"| {e['plain']:.3f} ms | {e['weighted']:.3f} ms | {e['weighted'] / e['plain']:.2f}x |"
        )


if __name__ == "__main__":
    main()
