"""Wall time of one label-efficiency cell as the benchmark runs it (the baselines read from its cache), against the
same cell evaluating the expert and the random policy itself.

Since 2026-12-24 every cell sets ``evaluation.baseline_cache`` (``utils.baseline_cache``): the expert's and the random
policy's evaluations depend on the task and seed only, so in a benchmark only the first cell of each (task, seed)
evaluates them. This script fills the cache with one untimed run, then runs the cell both ways, alternating, in this
process, and prints the times, their ratio and whether the two give the same labels, normalized score and calibration.

Usage: ``python bench/label_efficiency_cell.py [--task lunar_lander] [--arm decision_paced] [--budget 100] [--seed 0]
[--reps 2] [--out outputs/bench_le_cell]``
"""
from __future__ import annotations

import argparse
import json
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
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = le.check_config({**defaults, "tasks": [args.task], "arms": sorted({args.arm, "random"}),
                           "budgets": {args.task: [args.budget]}, "seeds": 1, "first_seed": args.seed, "workers": 1,
                           "threads": 1, "quick": False, "out": str(out)})
    job = next(j for j in le.make_jobs(cfg) if j.key.split("/")[1] == args.arm)
    uncached = tuple(o for o in job.overrides if not o.startswith("evaluation.baseline_cache="))
    variants = {"cell (cached)": job.overrides, "no cache": uncached}

    def run(name: str, overrides: tuple[str, ...]) -> tuple[float, dict]:
        run_dir = out / name
        shutil.rmtree(run_dir, ignore_errors=True)
        start = time.perf_counter()
        results = run_job(Job(key=job.key, group=job.group, seed=job.seed, run_dir=str(run_dir), recipe=job.recipe,
                              overrides=overrides), le.CONF)
        return time.perf_counter() - start, results

    fill, _ = run("fill", job.overrides)  # the first cell of a (task, seed): it evaluates the baselines and keeps them
    print(f"the first cell (fills the cache): {fill:.1f} s")
    seconds = {name: [] for name in variants}
    outcome = {}
    for rep in range(args.reps):
        for name, overrides in variants.items():
            t, results = run(f"{name.split()[0]}_{rep}", overrides)
            seconds[name].append(t)
            outcome[name] = (results["expert_labels"], results["normalized_score"], results.get("calibration"),
                             results.get("baselines_cached"))
    best = {name: min(t) for name, t in seconds.items()}
    for name, t in seconds.items():
        print(f"{name:>14}: best {best[name]:.1f} s of {', '.join(f'{x:.1f}' for x in t)}; labels, score "
              f"{outcome[name][:2]}; baselines read from the cache: {outcome[name][3]}")
    print(f"ratio (cached / no cache, best of {args.reps}): {best['cell (cached)'] / best['no cache']:.2f}")
    same = json.dumps(outcome["cell (cached)"][:3], sort_keys=True) == json.dumps(outcome["no cache"][:3], sort_keys=True)
    print("same labels, score and calibration:", same)  # as text: a NaN figure (no error to rank) equals itself


if __name__ == "__main__":
    main()
