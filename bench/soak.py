"""Soak test of a long state-based DAgger run with a bounded dataset: does memory stay flat?

Runs ``--frames`` (default 100 000) collection steps of cart-pole (standard protocol env: 500-step
episodes, PID expert) inside TorchRL's collector through :class:`~torchrl_devdagger.dagger.DAggerTrainer`,
with the dataset capped at ``--max-size`` rows (default 2000) and ``--when-full`` (default
``drop_oldest``; or ``drop_lowest_std``), checkpoints written after every refit to a temporary run
folder, and prints the peak resident set size (``VmHWM``; psutil is not needed), the current one
(``VmRSS``), the number of live Python objects and the length of the trainer's per-batch lists at
``--report-at`` steps (default 10k, 50k and 100k), then the RSS growth between the last two. At the
end it reloads the last checkpoint's dataset and checks its size and ``collection_step`` order.

The cadence is chosen to finish in under ~10 minutes on 2 busy cores, and says what is measured:

* ``--gate always`` (default): vanilla DAgger's labelling, the expert labels every visited state,
  so the cap is reached after ``max_size`` steps and ~98% of the labels are evicted later; the
  novice drives (``--expert-drives`` lets the expert drive instead: 500-step episodes). ``--gate
  uncertainty`` is DevDAgger's gate (few labels: the cap may never be reached).
* the GP novice is the recipe's (``novice=gp``) without the mirror, without
  online conditioning (``condition_online=false``: between refits it does not change), and sparse
  above ``--max-exact-points`` (default 1000) points: the SGPR GP on ``--inducing-points`` (256)
  inducing inputs, ``O(M^2)`` per query whatever the dataset size. The collection loop itself (env,
  transforms, PID, collector) costs 2-4.5 ms a step on 2 cores, depending on their load; an exact GP at
  ``n = 2000`` adds ~2 ms a query (``--max-exact-points 0``: ~7 ms a step on busy cores), and online
  conditioning an ``O(n^2)`` Cholesky append per label, ~0.1 s at ``n = 2000`` (``--condition-online``:
  hours with ``--gate always``).
* refits every ``--refit-every`` steps (default 5000: 20 refits), each ``--fit-iterations`` L-BFGS
  iterations (default 5); an exact fit maximizes the MLL of ``--fit-subset`` random points (500).

Its capacity is checked before the run (``GPLearner.check_capacity``). Run::

    python bench/soak.py                                   # 4 minutes (2.3 ms a step) to ~8 on 2 busy cores
    python bench/soak.py --when-full drop_lowest_std
    python bench/soak.py --frames 20000 --report-at 5000 10000 20000 --refit-every 2000   # smoke run
"""
from __future__ import annotations

import argparse
import gc
import resource
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from compose import compose  # noqa: E402

from torchrl_devdagger.config import collection_batch  # noqa: E402
from torchrl_devdagger.dagger import DAggerTrainer, EnvSnapshot, ExpertQueryTransform, LabelledReplayBuffer, make_collector  # noqa: E402
from torchrl_devdagger.envs import make_cartpole_env  # noqa: E402
from torchrl_devdagger.experts import PIDExpert  # noqa: E402
from torchrl_devdagger.factories import make_dataset, make_gate, make_learner  # noqa: E402

LISTS = ("episode_lengths", "thresholds", "query_rates", "labels_per_batch")


def memory_mb() -> tuple[float, float]:
    """``(peak, current)`` resident set size of this process in MB, from ``/proc/self/status``."""
    fields = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS"):
                fields[key] = int(value.split()[0]) / 1024  # kB
    except OSError:
        pass
    peak = fields.get("VmHWM", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return peak, fields.get("VmRSS", float("nan"))


def list_bytes(values: list) -> int:
    """Bytes held by a list of Python numbers: the list and its elements."""
    return sys.getsizeof(values) + sum(sys.getsizeof(v) for v in values)


class Reporter:
    """A trainer callback: records memory and the result lists when the run passes each of ``at`` steps."""

    def __init__(self, at: list[int]):
        self.at = sorted(at)
        self.rows: list[dict] = []
        self.start = time.perf_counter()

    def __call__(self, trainer: DAggerTrainer) -> None:
        if not self.at or trainer.result.frames < self.at[0]:
            return
        while self.at and trainer.result.frames >= self.at[0]:
            self.at.pop(0)
        gc.collect()
        peak, rss = memory_mb()
        result = trainer.result
        self.rows.append({
            "steps": result.frames,
            "wall_s": time.perf_counter() - self.start,
            "peak_mb": peak,
            "rss_mb": rss,
            "objects": len(gc.get_objects()),
            "dataset": len(trainer.dataset),
            "evicted": trainer.dataset.evicted,
            "gp_points": getattr(trainer.learner.module, "n_data", float("nan")),
            "labels": result.expert_labels,
            "episodes": len(result.episode_lengths),
            "list_items": sum(len(getattr(result, name)) for name in LISTS),
            "list_kb": sum(list_bytes(getattr(result, name)) for name in LISTS) / 1024,
        })
        print(f"  {result.frames} steps: peak RSS {peak:.1f} MB, {self.rows[-1]['wall_s']:.0f} s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--report-at", type=int, nargs="+", default=[10_000, 50_000, 100_000])
    parser.add_argument("--max-size", type=int, default=2000)
    parser.add_argument("--when-full", default="drop_oldest", choices=["drop_oldest", "drop_lowest_std"])
    parser.add_argument("--gate", default="always", help="the recipe's gate=<name> (recipes/conf/gate: always, uncertainty, random, ...)")
    parser.add_argument("--expert-drives", action="store_true", help="the expert's action is executed where it labels")
    parser.add_argument("--refit-every", type=int, default=5000)
    parser.add_argument("--fit-iterations", type=int, default=5)
    parser.add_argument("--fit-subset", type=int, default=500)
    parser.add_argument("--max-exact-points", type=int, default=1000, help="above it the GP is sparse (SGPR); 0: always exact")
    parser.add_argument("--inducing-points", type=int, default=256)
    parser.add_argument("--condition-online", action="store_true")
    parser.add_argument("--no-checkpoints", action="store_true", help="do not write checkpoints after each refit")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.manual_seed(args.seed)

    cfg = compose("devdagger", [f"gate={args.gate}", "novice=gp"])  # the recipe's gate and GP novice configs
    gate = make_gate(cfg["gate"], seed=args.seed)
    env = make_cartpole_env(max_steps=500, seed=args.seed)
    env.append_transform(ExpertQueryTransform(PIDExpert(), gate, execute_expert=args.expert_drives))
    if not args.no_checkpoints:
        env.append_transform(EnvSnapshot())  # the checkpoints hold the env's state, as a recipe run's do
    novice_cfg = dict(cfg["novice"])
    novice_cfg.update(
        mirror=False, condition_online=args.condition_online, fit_iterations=args.fit_iterations,
        warm_fit_iterations=args.fit_iterations, fit_subset=args.fit_subset,
        max_exact_points=args.max_exact_points or None, inducing_points=args.inducing_points,
    )
    probe = make_learner({**novice_cfg, "capacity": 1})
    novice_cfg["capacity"] = probe.required_capacity(args.max_size, args.refit_every, args.frames)
    learner = make_learner(novice_cfg)
    dataset = make_dataset({"max_size": args.max_size, "when_full": args.when_full}, total_frames=args.frames,
                           learner=learner, labels_between_refits=args.refit_every)
    reporter = Reporter(args.report_at)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = None if args.no_checkpoints else Path(tmp) / "run"
        print(f"soak: {args.frames} steps, gate={args.gate}, {'expert' if args.expert_drives else 'novice'} drives, "
              f"dataset.max_size={args.max_size} ({args.when_full}), GP capacity {novice_cfg['capacity']}, refit every "
              f"{args.refit_every} steps ({args.fit_iterations} L-BFGS iterations, fit_subset={args.fit_subset}), "
              f"max_exact_points={args.max_exact_points or None} (inducing_points={args.inducing_points}), "
              f"condition_online={args.condition_online}, checkpoints={'no' if run_dir is None else 'yes'}, "
              f"torch threads {torch.get_num_threads()}", flush=True)
        start = time.perf_counter()  # the collector's construction (its first reset) counts, as in a run
        collector = make_collector(env, learner.policy, frames_per_batch=collection_batch(args.frames, args.refit_every),
                                   total_frames=args.frames)
        trainer = DAggerTrainer(collector, learner, dataset, total_frames=args.frames, refit_every=args.refit_every,
                                run_dir=run_dir, callbacks=[reporter])
        result = trainer.train(progress=False)
        wall = time.perf_counter() - start
        check = "-"
        if run_dir is not None:
            reloaded = LabelledReplayBuffer(args.max_size, when_full=args.when_full)
            reloaded.loads(run_dir / "checkpoint" / "dataset")
            steps = reloaded.ordered_rows()["collection_step"]
            live = trainer.dataset.ordered_rows()["collection_step"]
            ok = len(reloaded) == len(trainer.dataset) and torch.equal(steps, live) and bool((steps.diff() > 0).all())
            check = f"{'ok' if ok else 'MISMATCH'} ({len(reloaded)} rows, steps {int(steps[0])}..{int(steps[-1])}, evicted {reloaded.evicted})"

    print()
    print(f"{'steps':>8} {'wall s':>7} {'peak RSS MB':>12} {'RSS MB':>8} {'objects':>9} {'dataset':>8} {'evicted':>8} "
          f"{'GP pts':>7} {'labels':>7} {'episodes':>9} {'list items':>11} {'lists kB':>9}")
    for row in reporter.rows:
        print(f"{row['steps']:>8} {row['wall_s']:>7.0f} {row['peak_mb']:>12.1f} {row['rss_mb']:>8.1f} {row['objects']:>9} "
              f"{row['dataset']:>8} {row['evicted']:>8} {row['gp_points']:>7} {row['labels']:>7} {row['episodes']:>9} "
              f"{row['list_items']:>11} {row['list_kb']:>9.1f}")
    if len(reporter.rows) >= 2:
        a, b = reporter.rows[-2], reporter.rows[-1]
        print(f"\nRSS growth {a['steps']} -> {b['steps']} steps: {b['rss_mb'] - a['rss_mb']:+.1f} MB (peak "
              f"{b['peak_mb'] - a['peak_mb']:+.1f} MB, live objects {b['objects'] - a['objects']:+d}, result lists "
              f"{b['list_kb'] - a['list_kb']:+.1f} kB)")
    print(f"wall {wall:.0f} s ({1e3 * wall / max(result.frames, 1):.2f} ms/step), {result.refits} refits "
          f"({result.refit_seconds:.0f} s), {result.expert_labels} labels, dataset {len(trainer.dataset)} rows; "
          f"checkpoint dataset reload: {check}")


if __name__ == "__main__":
    main()
