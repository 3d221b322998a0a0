"""Scaling of :class:`torchrl_devdagger.modules.GPPolicy` with the number of points: exact GP vs sparse (SGPR).

For n points of 4-d synthetic data (seeded; default n in {1000, 2000, 5000, 10000, 20000}) it measures,
for the exact GP (only up to ``--exact-max``, default 5000: its fit and cache build are ``O(n^3)`` in time
and ``O(n^2)`` in memory) and for the sparse GP (``max_exact_points`` below n, ``--inducing`` inducing
inputs, default 512):

* the cold fit from the default hyperparameters, capped at ``--fit-iterations`` L-BFGS iterations
  (default 10, the same cap for both), with its number of objective evaluations and the time per
  evaluation (exact MLL ``O(n^3)`` against the SGPR bound ``O(n M^2)``);
* the prediction-cache build (``O(n^3)`` against ``O(n M^2)``);
* the per-call latency through the TensorDict module on one observation (the per-step DAgger call)
  and on a batch of 64 (``O(n^2)`` against ``O(M^2)`` per predictive variance);
* where both exist, the median ratio and the largest relative difference of the sparse predictive std
  to/from the exact one on 256 test points in the data's box (each GP with its own fitted
  hyperparameters), and the largest mean difference over the label std.

The exact/sparse ratios are printed from the same run. Latencies are medians (``bench/_timing.py``).
Run::

    python bench/gp_scaling.py            # ~5 minutes on 2 CPU cores, single-threaded
    python bench/gp_scaling.py --quick    # smoke run: n in {500, 1000, 2000}, 128 inducing inputs
    python bench/gp_scaling.py --sizes 1000 5000 --exact-max 1000 --inducing 256
"""
from __future__ import annotations

import argparse
import os
import time

import gpytorch
import torch
from tensordict import TensorDict

from torchrl_devdagger.modules import GPPolicy

from _timing import median_ms

F64 = torch.float64


def expert(X: torch.Tensor) -> torch.Tensor:
    """A smooth deterministic 'expert' R^4 -> R (that of bench/gp_policy.py)."""
    X = X.to(F64)
    return (torch.sin(1.5 * X[:, 0]) * torch.cos(X[:, 1]) + 0.5 * X[:, 2] - 0.2 * X[:, 3] ** 2).unsqueeze(-1)


def bench_policy(policy: GPPolicy, X, Y, args, gen) -> dict:
    policy.set_data(X, Y)
    t0 = time.perf_counter()
    fit = policy.fit(iterations=args.fit_iterations)
    fit_s = time.perf_counter() - t0
    td1 = TensorDict(observation=torch.rand(4, generator=gen) * 4 - 2, batch_size=[])
    td64 = TensorDict(observation=torch.rand(64, 4, generator=gen) * 4 - 2, batch_size=[64])
    policy.invalidate_cache()
    t0 = time.perf_counter()
    policy(td1)  # builds the cache
    build_s = time.perf_counter() - t0
    one = median_ms(lambda: policy(td1), args.reps)
    batch = median_ms(lambda: policy(td64), max(30, args.reps // 5))
    return {
        "fit_s": fit_s,
        "evals": fit.evaluations,
        "fit_ok": fit.success,
        "eval_s": fit_s / max(1, fit.evaluations),
        "build_s": build_s,
        "one_ms": one,
        "batch_ms": batch,
        "cache_mb": policy.predictor.memory_bytes() / 2**20,
        "sparse": policy.sparse,
    }


def bench_size(n: int, args) -> dict:
    gen = torch.Generator().manual_seed(n)
    X = torch.rand(n, 4, generator=gen) * 4 - 2
    Y = expert(X)
    row: dict = {"n": n, "exact": None}
    xt = torch.rand(256, 4, generator=gen) * 4 - 2
    if n <= args.exact_max:
        exact = GPPolicy(4, 1, capacity=n)
        row["exact"] = bench_policy(exact, X, Y, args, gen)
        exact_pred = exact.predict(xt)
        del exact
    sparse = GPPolicy(4, 1, capacity=n, max_exact_points=args.inducing, inducing_points=args.inducing)
    row["sparse"] = bench_policy(sparse, X, Y, args, gen)
    if row["exact"] is not None:
        loc_s, scale_s, _ = sparse.predict(xt)
        loc_e, scale_e, _ = exact_pred
        row["std_rel"] = float(((scale_s - scale_e).abs() / scale_e).max())
        row["std_ratio"] = float((scale_s / scale_e).median())
        row["mean_err"] = float((loc_s - loc_e).abs().max() / Y.std())
    return row


def _fmt_fit(r: dict) -> str:
    return f"{r['fit_s']:.2f} ({r['evals']}{'' if r['fit_ok'] else ' FAILED'})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000, 5000, 10000, 20000])
    parser.add_argument("--exact-max", type=int, default=5000, help="largest n for the exact GP (O(n^3) fit/cache)")
    parser.add_argument("--inducing", type=int, default=512, help="inducing inputs of the sparse GP (M)")
    parser.add_argument("--fit-iterations", type=int, default=10, help="L-BFGS iteration cap of the cold fits (both GPs)")
    parser.add_argument("--reps", type=int, default=300, help="repetitions of the single-observation call")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch.set_num_threads for the whole run (default 1: reproducible on shared machines; 0 keeps torch's default)",
    )
    parser.add_argument("--quick", action="store_true", help="smoke run: n in {500, 1000, 2000}, 128 inducing inputs, fewer repetitions")
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.inducing, args.exact_max, args.reps, args.fit_iterations = [500, 1000, 2000], 128, 2000, 100, 5
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load = os.getloadavg()
    print(
        f"GPPolicy scaling benchmark: torch {torch.__version__}, gpytorch {gpytorch.__version__}, {os.cpu_count()} CPUs, "
        f"torch threads {torch.get_num_threads()}, load average {load[0]:.2f} (1 min); exact GP up to n = {args.exact_max}, "
        f"sparse GP with M = {args.inducing} inducing inputs; cold fits capped at {args.fit_iterations} L-BFGS iterations"
    )
    t_start = time.perf_counter()
    rows = []
    for n in args.sizes:
        t0 = time.perf_counter()
        rows.append(bench_size(n, args))
        print(f"  n={n} done in {time.perf_counter() - t0:.1f} s", flush=True)

    print()
    print("fit: seconds (objective evaluations) and seconds per evaluation; cache: first-call build in s; per-call latency in ms (median)")
    header = (
        f"{'n':>6} | {'mode':>6} | {'fit s (evals)':>14} {'s/eval':>7} | {'cache s':>7} | {'1 obs ms':>8} | "
        f"{'64 obs ms':>9} | {'cache MB':>8}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        for mode in ("exact", "sparse"):
            x = r[mode]
            if x is None:
                print(f"{r['n']:>6} | {mode:>6} | {'(not run: n > --exact-max)':>50}")
                continue
            print(
                f"{r['n']:>6} | {mode:>6} | {_fmt_fit(x):>14} {x['eval_s']:>7.3f} | {x['build_s']:>7.3f} | "
                f"{x['one_ms']:>8.3f} | {x['batch_ms']:>9.3f} | {x['cache_mb']:>8.1f}"
            )
    print()
    print("exact / sparse ratios (same run) and the sparse GP's error against the exact one")
    header = (
        f"{'n':>6} | {'s/eval':>7} | {'cache':>7} | {'1 obs':>6} | {'64 obs':>6} | {'std sparse/exact median':>23} | "
        f"{'max std rel diff':>16} | {'max mean diff / label std':>25}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        e, s = r["exact"], r["sparse"]
        if e is None:
            print(f"{r['n']:>6} | {'exact not run':>7}")
            continue
        print(
            f"{r['n']:>6} | {e['eval_s'] / s['eval_s']:>6.1f}x | {e['build_s'] / s['build_s']:>6.1f}x | "
            f"{e['one_ms'] / s['one_ms']:>5.1f}x | {e['batch_ms'] / s['batch_ms']:>5.1f}x | {r['std_ratio']:>23.3f} | {r['std_rel']:>16.3f} | "
            f"{r['mean_err']:>25.4f}"
        )
    print(f"load average after the run: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
