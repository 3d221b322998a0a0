"""Benchmark of the visual novice: :class:`GPPolicy` with a :class:`PixelEncoder` feature on 6 x 64 x 64 stacks.

It measures, on synthetic two-frame stacks of a moving square (seeded; the cost does not depend on
the content):

* the per-step novice call (TensorDict in, loc/scale/action out) on one ``[6, 64, 64]`` observation
  with ``n`` training points (default 1000), median over a few hundred calls on different
  observations: the training latents and the Cholesky factor are cached, so a call encodes one
  frame stack and does one ``O(n^2)`` triangular solve;
* the naive baseline, side by side: encoding the whole training set at every call (what a
  DKL model does when the feature extractor sits inside the GP's ``forward``, as in GPyTorch's DKL
  examples, whose eval-mode call runs the train inputs through it with the test input), plus the
  exact posterior built from those latents, and the ratio;
* a forward pass of the encoder alone on one observation;
* deep-kernel refit seconds (:func:`~torchrl_devdagger.modules.fit_deep_kernel` with the default
  :class:`~torchrl_devdagger.modules.DeepKernelFit`) at n = 300, 600 and 1000 (``--refit-sizes``): the
  first fit of a fresh policy and a warm refit after 30 more points (what a DevDAgger loop does every
  30 steps).

Run::

    python bench/visual_policy.py                 # ~1-2 minutes on 2 CPU cores, single-threaded
    python bench/visual_policy.py --threads 0     # torch's default number of threads
    python bench/visual_policy.py --quick --architecture spectral_residual
"""
from __future__ import annotations

import argparse
import os
import time

import torch
from tensordict import TensorDict

from torchrl_devdagger.modules import ExactGPPredictor, GPPolicy, PixelEncoder, fit_deep_kernel

from _timing import median_ms


def moving_squares(n: int, gen: torch.Generator, size: int = 64, sq: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """``[n, 6, size, size]`` stacks (previous frame, current frame) of a bright square, and a label ``[n, 1]``."""
    pos = torch.rand(n, 2, generator=gen)
    vel = (torch.rand(n, 2, generator=gen) - 0.5) * 0.1
    r = torch.arange(size)

    def frame(p):
        ij = (p.clamp(0, 1) * (size - sq)).round().long()
        rows = (r >= ij[:, 1:2]) & (r < ij[:, 1:2] + sq)
        cols = (r >= ij[:, 0:1]) & (r < ij[:, 0:1] + sq)
        mask = (rows.unsqueeze(-1) & cols.unsqueeze(-2)).float()
        return (0.1 + 0.8 * mask).unsqueeze(1).expand(-1, 3, size, size)

    X = torch.cat([frame(pos - vel), frame(pos)], 1).contiguous()
    Y = (torch.sin(6.28 * pos[:, 0]) + 0.5 * pos[:, 1] + 3.0 * vel[:, 0]).unsqueeze(-1).double()
    return X, Y


def make_policy(n: int, args, gen: torch.Generator, extra: int = 0) -> tuple[GPPolicy, torch.Tensor, torch.Tensor]:
    X, Y = moving_squares(n + extra, gen)
    torch.manual_seed(n)  # the encoder's initial weights
    enc = PixelEncoder(args.latent, architecture=args.architecture)
    policy = GPPolicy(args.latent, feature=enc, capacity=n + extra, in_keys=["pixels"])
    policy.set_data(X[:n], Y[:n])
    return policy, X, Y


def naive_call(policy: GPPolicy, obs: torch.Tensor) -> torch.Tensor:
    """Encodes the whole training set and the observation, builds the exact posterior, predicts."""
    enc = policy.feature.eval()  # prediction uses the encoder in eval mode (batch-norm running statistics)
    X, Y = policy.get_data()
    with torch.no_grad():
        F = torch.cat([enc(X[i : i + 1024]) for i in range(0, X.shape[0], 1024)]).double()
        f = enc(obs.unsqueeze(0)).double()
        hp = {k: v.detach() for k, v in policy.gp.hyperparameters().items()}
        pred = ExactGPPredictor(
            F, Y, input_mean=policy.input_mean, input_std=policy.input_std, target_mean=policy.target_mean,
            target_std=policy.target_std, **hp,
        )
        return pred(f)[0]


def bench_call(args) -> dict:
    gen = torch.Generator().manual_seed(0)
    policy, X, Y = make_policy(args.n, args, gen)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    fit = fit_deep_kernel(policy)
    fit_s = time.perf_counter() - t0
    obs_pool, _ = moving_squares(64, gen)
    tds = [TensorDict(pixels=o, batch_size=[]) for o in obs_pool]
    state = {"i": 0}

    def step():
        state["i"] = (state["i"] + 1) % len(tds)
        return policy(tds[state["i"]])

    policy(tds[0])  # builds the cache (already valid after the fit)
    rebuilds = policy.cache_rebuilds
    step_ms = median_ms(step, args.reps, warmup=10)
    assert policy.cache_rebuilds == rebuilds, "the per-step call must not rebuild the cache"
    enc = policy.feature.eval()
    with torch.no_grad():
        enc_ms = median_ms(lambda: enc(obs_pool[state["i"] % 64].unsqueeze(0)), args.reps, warmup=10)
        encode_all_ms = median_ms(lambda: enc(X[: args.n]), max(3, args.reps // 60), warmup=1)
    policy.feature.train()
    naive_ms = median_ms(lambda: naive_call(policy, obs_pool[0]), max(3, args.reps // 60), warmup=1)
    # the naive call predicts the same thing
    loc_naive = naive_call(policy, obs_pool[0])
    loc = policy.predict(obs_pool[0])[0].double()
    assert torch.allclose(loc_naive.reshape(-1), loc.reshape(-1), rtol=1e-4, atol=1e-5), (loc_naive, loc)
    return dict(step_ms=step_ms, enc_ms=enc_ms, encode_all_ms=encode_all_ms, naive_ms=naive_ms, fit=fit, fit_s=fit_s)


def bench_refit(n: int, args) -> dict:
    gen = torch.Generator().manual_seed(n)
    policy, X, Y = make_policy(n, args, gen, extra=30)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    kw = {} if args.batch_size is None else {"batch_size": args.batch_size}
    cold = fit_deep_kernel(policy, **kw)
    cold_s = time.perf_counter() - t0
    policy.extend(X[n:], Y[n:])
    t0 = time.perf_counter()
    warm = fit_deep_kernel(policy, **kw)
    warm_s = time.perf_counter() - t0
    if not (cold.success and warm.success):
        raise RuntimeError(f"refit failed: {cold.message} / {warm.message}")
    return dict(n=n, cold_s=cold_s, warm_s=warm_s, cold=cold, warm=warm)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=1000, help="training points of the per-step call benchmark")
    parser.add_argument("--refit-sizes", type=int, nargs="*", default=[300, 600, 1000])
    parser.add_argument("--batch-size", type=int, default=None, help="DeepKernelFit.batch_size (default: its default)")
    parser.add_argument("--skip-call", action="store_true", help="only the refit table")
    parser.add_argument("--reps", type=int, default=300, help="repetitions of the single-observation call")
    parser.add_argument("--latent", type=int, default=4)
    parser.add_argument("--architecture", default="plain", choices=["plain", "spectral_residual"])
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch.set_num_threads for the whole run (default 1: reproducible on shared machines; 0 keeps "
        "torch's default). GPPolicy itself never changes torch's threads.",
    )
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args()
    if args.quick:
        args.reps = min(args.reps, 100)
    if args.threads:
        torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    load = os.getloadavg()
    print(
        f"visual novice: PixelEncoder({args.latent}, architecture={args.architecture!r}) + exact GP, 6x64x64 stacks; "
        f"{os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, load average {load[0]:.2f} (1 min)"
    )
    call = None if args.skip_call else bench_call(args)
    print()
    if call is not None:
        print_call(call, args)
    print("deep-kernel refit, DeepKernelFit() defaults" + ("" if args.batch_size is None else f" but batch_size={args.batch_size}") + " (seconds)")
    header = f"{'n':>6} | {'first fit':>9} | {'of which joint':>14} | {'steps':>5} | {'GP-only loss':>12} | {'warm refit (+30)':>16} | {'of which joint':>14} | {'steps':>5} | {'GP-only loss':>12}"
    print(header)
    print("-" * len(header))
    for n in args.refit_sizes:
        r = bench_refit(n, args)
        print(
            f"{n:6d} | {r['cold_s']:9.1f} | {r['cold'].joint_seconds:14.1f} | {r['cold'].iterations:5d} | {r['cold'].loss:12.3f} | "
            f"{r['warm_s']:16.1f} | {r['warm'].joint_seconds:14.1f} | {r['warm'].iterations:5d} | {r['warm'].loss:12.3f}",
            flush=True,
        )
    if call is not None:
        print(f"(the per-step benchmark's own first fit at n = {args.n}: {call['fit_s']:.1f} s)")
    print(f"load average after the run: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - t_start:.0f} s")


def print_call(call: dict, args) -> None:
    print(f"per-step call, n = {args.n} training points, one [6, 64, 64] observation (median ms)")
    header = f"{'cached (GPPolicy)':>18} | {'naive: encode all + posterior':>30} | {'ratio':>6} | {'encoder alone, 1 obs':>20} | {'encoder, all n':>14}"
    print(header)
    print("-" * len(header))
    print(
        f"{call['step_ms']:18.2f} | {call['naive_ms']:30.1f} | {call['naive_ms'] / call['step_ms']:5.0f}x | "
        f"{call['enc_ms']:20.2f} | {call['encode_all_ms']:14.1f}"
    )
    print()


if __name__ == "__main__":
    main()
