"""Benchmark of :class:`torchrl_devdagger.modules.GPPolicy` against GPyTorch's own prediction path.

For n in {100, 1000, 3000} points of 4-d synthetic data (seeded) it measures

* the per-call latency of ``GPPolicy`` through the TensorDict module on one observation
  (the per-step DAgger call) and on a batch of 64, next to GPyTorch's naive
  ``likelihood(model(x))`` under ``gpytorch.settings.fast_pred_var()`` on the *same*
  fitted model (GPyTorch's caches warm; its inputs already standardized), with the ratio;
* the error of GPyTorch's ``fast_pred_var`` predictive std (LOVE above 800 points) against
  the exact std (GPPolicy, which the tests check against GPyTorch's exact posterior);
* the fit time from scratch and the warm refit after adding 1% new points.

Latencies are medians over many repetitions after a warm-up. Run::

    python bench/gp_policy.py            # ~2-3 minutes on 2 CPU cores, single-threaded
    python bench/gp_policy.py --threads 0   # torch's default number of threads
    python bench/gp_policy.py --sizes 100 1000 --quick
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
    """A smooth deterministic 'expert' R^4 -> R."""
    X = X.to(F64)
    return (torch.sin(1.5 * X[:, 0]) * torch.cos(X[:, 1]) + 0.5 * X[:, 2] - 0.2 * X[:, 3] ** 2).unsqueeze(-1)


def bench_size(n: int, args) -> dict:
    gen = torch.Generator().manual_seed(n)
    X = torch.rand(n, 4, generator=gen) * 4 - 2
    Y = expert(X)
    policy = GPPolicy(4, 1, capacity=max(n + n // 50 + 1, 10))
    policy.set_data(X, Y)
    cold_iters = args.cold_iterations_large if n > 2000 else None
    t0 = time.perf_counter()
    cold = policy.fit(iterations=cold_iters)
    cold_s = time.perf_counter() - t0

    # warm refit after 1% new points from the same expert
    Xn = torch.rand(max(1, n // 100), 4, generator=gen) * 4 - 2
    policy.extend(Xn, expert(Xn))
    t0 = time.perf_counter()
    warm = policy.fit()
    warm_s = time.perf_counter() - t0

    reps1 = args.reps if n <= 1000 else max(50, args.reps // 4)
    reps64 = max(30, reps1 // 3)
    td1 = TensorDict(observation=torch.rand(4, generator=gen) * 4 - 2, batch_size=[])
    td64 = TensorDict(observation=torch.rand(64, 4, generator=gen) * 4 - 2, batch_size=[64])
    policy(td1)  # builds the cache once
    ours1 = median_ms(lambda: policy(td1), reps1)
    ours64 = median_ms(lambda: policy(td64), reps64)

    # GPyTorch on the same fitted model: policy.gp holds the standardized training data of the last fit
    model, likelihood = policy.gp, policy.likelihood
    model.set_train_data(policy.transform_inputs(policy.get_data()[0]), ((policy.get_data()[1] - policy.target_mean) / policy.target_std).T.contiguous(), strict=False)
    model.eval()
    likelihood.eval()
    z1 = policy.transform_inputs(td1["observation"].unsqueeze(0))
    z64 = policy.transform_inputs(td64["observation"])

    def gpy(z):
        with torch.no_grad(), gpytorch.settings.fast_pred_var():
            return likelihood(model(z))

    gpy(z1)  # builds GPyTorch's caches
    theirs1 = median_ms(lambda: gpy(z1), max(30, reps1 // 4), warmup=5)
    theirs64 = median_ms(lambda: gpy(z64), max(20, reps64 // 4), warmup=5)

    # std error of fast_pred_var (LOVE above max_cholesky_size=800) against the exact std
    zt = torch.rand(256, 4, generator=gen) * 4 - 2
    exact_std = policy.predict(zt.to(F64))[1].squeeze(-1)
    with torch.no_grad():
        love_std = gpy(policy.transform_inputs(zt)).variance.sqrt().squeeze(0) * policy.target_std
    err = (love_std - exact_std).abs()
    model.prediction_strategy = None  # drop GPyTorch's caches
    return {
        "n": n,
        "ours1": ours1,
        "theirs1": theirs1,
        "ours64": ours64,
        "theirs64": theirs64,
        "love_abs": float(err.max()),
        "love_rel": float((err / exact_std).max()),
        "cold_s": cold_s,
        "cold_evals": cold.evaluations,
        "cold_ok": cold.success,
        "cold_iters": cold_iters,
        "warm_s": warm_s,
        "warm_evals": warm.evaluations,
        "warm_ok": warm.success,
        "cache_mb": policy._predictor.memory_bytes() / 2**20 if policy._predictor is not None else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 3000])
    parser.add_argument("--reps", type=int, default=1000, help="repetitions of the single-observation call")
    parser.add_argument("--cold-iterations-large", type=int, default=15, help="L-BFGS iterations of the cold fit for n > 2000")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch.set_num_threads for the whole run, GPyTorch included (default 1: reproducible on shared "
        "machines, where multi-threaded BLAS is erratic; 0 keeps torch's default)",
    )
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args()
    if args.quick:
        args.reps = 200
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load = os.getloadavg()
    print(
        f"GPPolicy benchmark: torch {torch.__version__}, gpytorch {gpytorch.__version__}, "
        f"{os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, load average {load[0]:.2f} (1 min)"
    )
    t_start = time.perf_counter()
    rows = []
    for n in args.sizes:
        t0 = time.perf_counter()
        rows.append(bench_size(n, args))
        print(f"  n={n} done in {time.perf_counter() - t0:.1f} s", flush=True)

    header = (
        f"{'n':>5} | {'1 obs: GPPolicy':>15} {'GPyTorch':>9} {'ratio':>6} | {'64 obs: GPPolicy':>16} {'GPyTorch':>9} "
        f"{'ratio':>6} | {'LOVE std err abs':>16} {'(rel)':>8} | {'fit cold s (evals)':>19} | {'warm refit s (evals)':>20} | {'cache MB':>8}"
    )
    print()
    print("per-call latency in ms (median); GPyTorch = likelihood(model(x)) under fast_pred_var, caches warm")
    print(header)
    print("-" * len(header))
    for r in rows:
        cold = f"{r['cold_s']:.2f} ({r['cold_evals']}{'' if r['cold_ok'] else ' FAILED'})"
        if r["cold_iters"]:
            cold += "*"
        warm = f"{r['warm_s']:.2f} ({r['warm_evals']}{'' if r['warm_ok'] else ' FAILED'})"
        print(
            f"{r['n']:>5} | {r['ours1']:>15.3f} {r['theirs1']:>9.3f} {r['theirs1'] / r['ours1']:>5.1f}x | "
            f"{r['ours64']:>16.3f} {r['theirs64']:>9.3f} {r['theirs64'] / r['ours64']:>5.1f}x | "
            f"{r['love_abs']:>16.2e} {r['love_rel']:>8.1e} | {cold:>19} | {warm:>20} | {r['cache_mb']:>8.1f}"
        )
    if any(r["cold_iters"] for r in rows):
        print(f"* cold fit capped at {args.cold_iterations_large} L-BFGS iterations (--cold-iterations-large)")
    print(f"load average after the run: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
