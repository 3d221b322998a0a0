"""Benchmark of :class:`torchrl_devdagger.modules.GPPolicy` against GPyTorch's own prediction path.

For n in {100, 1000, 3000} points of 4-d synthetic data (seeded) it measures

* the per-call latency of ``GPPolicy`` through the TensorDict module on one observation
  (the per-step DAgger call) and on a batch of 64, next to GPyTorch's naive
  ``likelihood(model(x))`` under ``gpytorch.settings.fast_pred_var()`` on the *same*
  fitted model (GPyTorch's caches warm; its inputs already standardized), with the ratio;
* the single-observation call next to its bare-arithmetic floor: one kernel row, the mean's
  dot product and one triangular solve in plain torch on float64 tensors of the same size
  (no module, no tensordict, no checks), measured interleaved with the call (target: within 2x);
* one-label ``extend`` followed by the call (the per-label DAgger step);
* the error of GPyTorch's ``fast_pred_var`` predictive std (LOVE above 800 points) against
  the exact std (GPPolicy, which the tests check against GPyTorch's exact posterior);
* the fit time from scratch and the warm refit after adding 1% new points;
* for n in {500, 1000, 2000} (``--append-sizes``): one-label ``ExactGPPredictor.append`` (4-d
  inputs, one output) next to a full rebuild of the same predictor, and their largest difference
  in the predictions (target: an append within 3 ms at n = 2000).

Latencies are medians over many repetitions after a warm-up. Run::

    python bench/gp_policy.py            # ~2-3 minutes on 2 CPU cores, single-threaded
    python bench/gp_policy.py --threads 0   # torch's default number of threads
    python bench/gp_policy.py --sizes 100 1000 --quick
    python bench/gp_policy.py --sizes --append-sizes 500 1000 2000   # the append benchmark only
"""
from __future__ import annotations

import argparse
import os
import time

import gpytorch
import torch
from tensordict import TensorDict

from torchrl_devdagger.modules import ExactGPPredictor, GPPolicy

from _timing import median_ms

F64 = torch.float64


def expert(X: torch.Tensor) -> torch.Tensor:
    """A smooth deterministic 'expert' R^4 -> R."""
    X = X.to(F64)
    return (torch.sin(1.5 * X[:, 0]) * torch.cos(X[:, 1]) + 0.5 * X[:, 2] - 0.2 * X[:, 3] ** 2).unsqueeze(-1)


def interleaved_ms(fns: dict, reps: int, rounds: int = 5, warmup: int = 20) -> dict:
    """Median wall time in ms of each callable in ``fns``, measured in ``rounds`` alternating blocks of
    ``reps // rounds`` calls (so that a change in the machine's load affects all of them alike)."""
    times = {k: [] for k in fns}
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    block = max(1, reps // rounds)
    for _ in range(rounds):
        for k, fn in fns.items():
            for _ in range(block):
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
    return {k: 1e3 * sorted(t)[len(t) // 2] for k, t in times.items()}


def bare_floor(X: torch.Tensor, gen: torch.Generator):
    """The bare arithmetic of one exact-GP query on ``n`` float64 training inputs ``X`` ``[n, d]``: one
    kernel row (exp of scaled squared distances), the mean's dot product and one triangular solve of the
    Cholesky factor against that row, in plain torch. Returns the zero-argument callable."""
    X = X.to(F64)
    n, d = X.shape
    w = torch.full((d,), -0.5, dtype=F64)  # -1 / (2 lengthscale^2)
    K = torch.exp(torch.cdist(X, X).square_() * w[0])
    K.diagonal().add_(1e-2)
    L = torch.linalg.cholesky(K).contiguous()  # the layout GPPolicy's predictor keeps
    alpha = torch.cholesky_solve(torch.randn(n, 1, generator=gen, dtype=F64), L).squeeze(-1)
    x = (torch.rand(d, generator=gen) * 4 - 2).to(F64)

    def floor():
        u = torch.mv((X - x).square_(), w).exp_()  # [n]
        mean = torch.dot(alpha, u)
        v = torch.linalg.solve_triangular(L, u.unsqueeze(-1), upper=False)
        return mean, v

    return floor


def bench_size(n: int, args) -> dict:
    gen = torch.Generator().manual_seed(n)
    X = torch.rand(n, 4, generator=gen) * 4 - 2
    Y = expert(X)
    extend_reps = 20
    policy = GPPolicy(4, 1, capacity=max(n + n // 50 + 1, 10) + extend_reps + 20)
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
    # the single-observation call interleaved with its bare-arithmetic floor on same-size tensors
    floor = bare_floor(policy.get_data()[0], gen)
    paired = interleaved_ms({"call": lambda: policy(td1), "floor": floor}, reps1)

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

    # the per-label DAgger step: extend by one label, then the next call (an incremental cache update)
    Xe = torch.rand(extend_reps + 5, 4, generator=gen) * 4 - 2
    Ye = expert(Xe)
    step_times, appends0 = [], policy.cache_appends
    for i in range(extend_reps + 5):
        t0 = time.perf_counter()
        policy.extend(Xe[i : i + 1], Ye[i : i + 1])
        policy(td1)
        step_times.append(time.perf_counter() - t0)
    step_appends = policy.cache_appends - appends0
    # the prediction cache (GPPolicy.predictor; a private attribute before the gp package split)
    predictor = policy.predictor if hasattr(type(policy), "predictor") else policy._predictor
    step_times = sorted(step_times[5:])
    return {
        "n": n,
        "ours1": ours1,
        "call_paired": paired["call"],
        "floor": paired["floor"],
        "step": 1e3 * step_times[len(step_times) // 2],
        "step_incremental": f"{step_appends}/{extend_reps + 5}",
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
        "cache_mb": predictor.memory_bytes() / 2**20 if predictor is not None else float("nan"),
    }


def bench_append(n: int, args) -> dict:
    """One-label ``ExactGPPredictor.append`` at ``n`` points against a full rebuild of the same predictor."""
    gen = torch.Generator().manual_seed(10_000 + n)
    reps = args.append_reps
    X = (torch.rand(n + reps, 4, generator=gen) * 4 - 2).to(F64)
    Y = expert(X)
    f64 = dict(dtype=F64)
    hyper = dict(
        input_mean=torch.zeros(4, **f64),
        input_std=torch.full((4,), 4 / 12**0.5, **f64),
        target_mean=Y[:n].mean(0),
        target_std=Y[:n].std(0),
        lengthscale=torch.full((1, 4), 0.7, **f64),
        outputscale=torch.ones(1, **f64),
        noise=torch.full((1,), 1e-3, **f64),
        constant=torch.zeros(1, **f64),
    )
    pred = ExactGPPredictor(X[:n], Y[:n], **hyper)
    times = []
    for i in range(n, n + reps):
        t0 = time.perf_counter()
        ok = pred.append(X[i : i + 1], Y[i : i + 1])
        times.append(time.perf_counter() - t0)
        assert ok, "append refused"
    rebuild_reps = 5 if n <= 1000 else 3
    rebuild = median_ms(lambda: ExactGPPredictor(X, Y, **hyper), rebuild_reps, warmup=1)
    full = ExactGPPredictor(X, Y, **hyper)
    xt = (torch.rand(256, 4, generator=gen) * 4 - 2).to(F64)
    diff = (pred.stacked(xt) - full.stacked(xt)).abs().max()
    return {
        "n": n,
        "append_median": 1e3 * sorted(times)[len(times) // 2],
        "append_mean": 1e3 * sum(times) / len(times),
        "rebuild": rebuild,
        "diff": float(diff),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="*", default=[100, 1000, 3000])
    parser.add_argument("--append-sizes", type=int, nargs="*", default=[500, 1000, 2000], help="n of the append benchmark")
    parser.add_argument("--append-reps", type=int, default=100, help="one-label appends per size (from n to n + reps points)")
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

    if rows:
        print_call_tables(rows, args)

    app = []
    for n in args.append_sizes:
        app.append(bench_append(n, args))
    if app:
        print()
        print(
            f"ExactGPPredictor: one-label append ({args.append_reps} in a row from n points) vs a full rebuild "
            "at n + reps, 4-d inputs, one output; target: append <= 3 ms at n = 2000"
        )
        header = f"{'n':>5} | {'append ms (median)':>18} {'(mean)':>8} | {'rebuild ms':>10} {'ratio':>7} | {'max |diff|':>10}"
        print(header)
        print("-" * len(header))
        for r in app:
            print(
                f"{r['n']:>5} | {r['append_median']:>18.3f} {r['append_mean']:>8.3f} | {r['rebuild']:>10.1f} "
                f"{r['rebuild'] / r['append_median']:>6.0f}x | {r['diff']:>10.1e}"
            )
    print(f"load average after the run: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - t_start:.0f} s")


def print_call_tables(rows: list, args) -> None:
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
    print()
    print("single observation: GPPolicy call vs its bare-arithmetic floor (measured interleaved; target: within 2x),")
    print("and one-label extend() + the next call (how many of those updated the cache incrementally)")
    header = (
        f"{'n':>5} | {'GPPolicy call ms':>16} {'floor ms':>9} {'ratio':>6} {'<= 2x':>5} | {'extend(1) + call ms':>19} "
        f"{'incremental':>11}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        ratio = r["call_paired"] / r["floor"]
        ok = "yes" if ratio <= 2 else "no"
        print(f"{r['n']:>5} | {r['call_paired']:>16.3f} {r['floor']:>9.3f} {ratio:>5.2f}x {ok:>5} | {r['step']:>19.3f} {r['step_incremental']:>11}")


if __name__ == "__main__":
    main()
