"""Wall time of one label-efficiency cell as the benchmark runs it, against the same cell with a learning curve.

Since 2026-12-24 no cell evaluates a learning curve (``utils.UNREAD``: ``evaluation.curve_points=[]``; no cell
reads it, and it does not change the run). This script runs one cell both ways, alternating, in this process, and
prints the times, their ratio and whether the two give the same labels and normalized score.

Usage: ``python bench/label_efficiency_cell.py [--task lunar_lander] [--arm decision_paced] [--budget 100] [--seed 0]
[--reps 2] [--out outputs/bench_le_cell]``
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
import warnings
from pathlib import Path

from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "recipes"), str(ROOT / "recipes" / "label_efficiency")]
import utils as le  # noqa: E402
from jobs import Job, run_job  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--task", default="lunar_lander")
parser.add_argument("--arm", default="decision_paced")
parser.add_argument("--budget", type=int, default=100)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--reps", type=int, default=2, help="runs of each variant, alternating")
parser.add_argument("--out", default="outputs/bench_le_cell")


def main() -> None:
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    defaults = OmegaConf.to_container(OmegaConf.load(ROOT / "recipes" / "label_efficiency" / "config.yaml"))
    defaults.pop("hydra", None)  # the benchmark's own defaults (warm-up share, target, ...), this one cell
    cfg = le.check_config({**defaults, "tasks": [args.task], "arms": sorted({args.arm, "random"}),
                           "budgets": {args.task: [args.budget]}, "seeds": 1, "first_seed": args.seed, "workers": 1,
                           "threads": 1, "quick": False, "out": args.out})
    job = next(j for j in le.make_jobs(cfg) if j.key.split("/")[1] == args.arm)
    with_curve = tuple(o for o in job.overrides if o not in le.UNREAD)
    variants = {"cell (no curve)": job.overrides, "with the curve": with_curve}
    seconds = {name: [] for name in variants}
    outcome = {}
    for rep in range(args.reps):
        for name, overrides in variants.items():
            run_dir = Path(args.out) / f"{name.split()[0]}_{rep}"
            shutil.rmtree(run_dir, ignore_errors=True)
            start = time.perf_counter()
            results = run_job(Job(key=job.key, group=job.group, seed=job.seed, run_dir=str(run_dir), recipe=job.recipe,
                                  overrides=overrides), le.CONF)
            seconds[name].append(time.perf_counter() - start)
            outcome[name] = (results["expert_labels"], results["normalized_score"])
    best = {name: min(t) for name, t in seconds.items()}
    for name, t in seconds.items():
        print(f"{name:>16}: best {best[name]:.1f} s of {', '.join(f'{x:.1f}' for x in t)}; labels, score {outcome[name]}")
    print(f"ratio (no curve / with the curve, best of {args.reps}): {best['cell (no curve)'] / best['with the curve']:.2f}")
    print("same labels and score:", outcome["cell (no curve)"] == outcome["with the curve"])


if __name__ == "__main__":
    main()
