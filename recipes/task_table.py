"""The per-task table: expert, random, BC, vanilla DAgger and DevDAgger with the GP and the ensemble novice.

Each row is a recipe config (``recipes/conf``) run once per training seed on ``--task``; every run
evaluates its novice, the task's expert and a random policy on the same evaluation seeds. A row
reports the task's return (mean over all evaluation episodes of all seeds, with a 95% interval), the
normalized score (novice - random) / (expert - random) (per seed on its own evaluation seeds, then
the mean over seeds with a 95% interval over seeds), the success rate where the task has one, and
the mean number of expert labels. A run whose ``results.json`` exists under ``--runs`` is reused.

Usage::

    python recipes/task_table.py --task pendulum_swingup                    # 5 seeds, every row
    python recipes/task_table.py --task mountain_car --seeds 2 --rows dagger_gp,devdagger_gp
    python recipes/task_table.py --task lunar_lander --out docs/tasks/lunar_lander.md

Rows: bc_gp, dagger_gp, devdagger_gp, bc_ensemble, dagger_ensemble, devdagger_ensemble (the ensemble's
spread under the quantile gate). Runs go under --runs (default outputs/task_table/<task>/).
"""
from __future__ import annotations

import argparse
import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path

from compose import CONF, compose, load_recipe
from tables import Row, today

from torchrl_devdagger.config.env import PROTOCOLS
from torchrl_devdagger.evaluation import mean_ci95

TASKS = ("pendulum_swingup", "mountain_car", "lunar_lander", "cartpole", "continuous_cartpole")
ENSEMBLE = ("novice=ensemble",)
ROWS = {
    "bc_gp": Row("BC on expert demos (GP)", "bc"),
    "dagger_gp": Row("Vanilla DAgger, gamma 0.995 (GP)", "dagger", ("gate.gamma=0.995",)),
    "devdagger_gp": Row("DevDAgger (GP, uncertainty gate)", "devdagger"),
    "bc_ensemble": Row("BC on expert demos (ensemble)", "bc", ENSEMBLE),
    "dagger_ensemble": Row("Vanilla DAgger, gamma 0.995 (ensemble)", "dagger", (*ENSEMBLE, "gate.gamma=0.995")),
    "devdagger_ensemble": Row("DevDAgger-style (ensemble spread, quantile gate)", "devdagger", (*ENSEMBLE, "gate=quantile")),
}


def run_dir(runs: Path, row: Row, seed: int) -> Path:
    return runs / "_".join([row.recipe, *[o.replace("=", "-").replace("/", "-") for o in row.overrides], f"seed{seed}"])


def run_row(task: str, row: Row, seeds: Sequence[int], runs: Path, extra: Sequence[str] = ()) -> list[dict]:
    """The row's runs, one per seed (a finished run's ``results.json`` is reused)."""
    results = []
    for seed in seeds:
        folder = run_dir(runs, row, seed)
        done = folder / "results.json"
        if done.exists():
            results.append(json.loads(done.read_text()))
            continue
        overrides = [f"task={task}", *row.overrides, *extra, f"seed={seed}", "progress=false", "logger=none"]
        results.append(load_recipe().run(compose(row.recipe, overrides, CONF), folder))
    return results


def _fmt(mean: float, half: float, digits: int = 1) -> str:
    return "-" if not math.isfinite(mean) else f"{mean:.{digits}f} +- {half:.{digits}f}"


def summarize_row(results: list[dict], policy: str = "novice") -> dict:
    returns = [x for r in results for x in r[policy]["returns"]]
    scores = [r["normalized_score"] for r in results if policy == "novice" and "normalized_score" in r]
    rates = [r[policy].get("success_rate") for r in results]
    return {
        "return": mean_ci95(returns),
        "normalized_score": mean_ci95(scores) if scores else (math.nan, math.nan),
        "success_rate": sum(rates) / len(rates) if rates and None not in rates else None,
        "labels": sum(r["expert_labels"] for r in results) / len(results) if policy == "novice" else 0.0,
        "minutes": sum(r["train"]["wall_seconds"] for r in results) / 60 / len(results) if policy == "novice" else 0.0,
        "episodes": len(returns),
    }


def format_markdown(task: str, summaries: list[tuple[str, dict]], header: str) -> str:
    lines = [header, "", "| row | return (95% CI) | normalized score (95% CI over seeds) | success | expert labels | training minutes a run |",
             "|---|---|---|---|---|---|"]
    for title, s in summaries:
        success = "-" if s["success_rate"] is None else f"{s['success_rate']:.0%}"
        lines.append(f"| {title} | {_fmt(*s['return'])} (n={s['episodes']}) | {_fmt(*s['normalized_score'], digits=2)} | "
                     f"{success} | {s['labels']:.1f} | {s['minutes']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, choices=TASKS)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, from: {', '.join(ROWS)}")
    parser.add_argument("--runs", default="outputs/task_table")
    parser.add_argument("--out", default=None, help="also write the markdown table here (and a .json beside it)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    names = args.rows.split(",")
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise SystemExit(f"--rows: unknown row(s) {unknown}; choose from {', '.join(ROWS)}.")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    runs = Path(args.runs) / args.task
    summaries, every = [], []
    for name in names:
        results = run_row(args.task, ROWS[name], seeds, runs)
        every += results
        s = summarize_row(results)
        summaries.append((ROWS[name].title, s))
        print(f"{ROWS[name].title}: return {_fmt(*s['return'])}, normalized {_fmt(*s['normalized_score'], digits=2)}, "
              f"{s['labels']:.1f} labels ({s['minutes']:.1f} min a run)", flush=True)
    # the expert and random policy of the first row's runs (every run evaluates them on its own seeds)
    first = run_row(args.task, ROWS[names[0]], seeds, runs)
    summaries.append(("expert (same evaluation seeds)", summarize_row(first, "expert")))
    summaries.append(("random policy (same evaluation seeds)", summarize_row(first, "random")))
    command = f"python recipes/task_table.py --task {args.task} --seeds {args.seeds}"
    if args.first_seed:
        command += f" --first-seed {args.first_seed}"
    if args.rows != ",".join(ROWS):
        command += f" --rows {args.rows}"
    commits = sorted({r.get("commit", "not recorded") for r in every})
    protocol = every[0]["protocol"] if every else "?"
    steps = PROTOCOLS[protocol].max_steps if protocol in PROTOCOLS else "?"
    header = (f"{args.task}, {protocol} protocol ({steps}-step episodes), seeds {seeds.start}-{seeds.stop - 1}, "
              f"measured {today()} (`{command}`; commit {', '.join(commits)})")
    text = format_markdown(args.task, summaries, header)
    print("\n" + text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
        out.with_suffix(".json").write_text(json.dumps([{"row": t, **s} for t, s in summaries], indent=2))


if __name__ == "__main__":
    main()
