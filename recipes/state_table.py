"""The state-based comparison table: BC, vanilla DAgger, DevDAgger and controls over several seeds.

Each row is a recipe config (recipes/conf) run once per training seed; every run evaluates on its
own disjoint evaluation seeds. A row reports the mean balanced duration over all evaluation
episodes of all seeds with a 95% confidence interval, and the mean number of expert labels.

Usage::

    python recipes/state_table.py                          # paper protocol, 5 seeds
    python recipes/state_table.py --protocol standard --seeds 5
    python recipes/state_table.py --rows devdagger,bc_gp --seeds 2 --out table.md

Rows: devdagger, devdagger_no_mirror, devdagger_no_warmup, devdagger_paper, random_gate (at DevDAgger's measured query
rate), dagger_0.995, dagger_0.999, dagger_mlp, bc_gp, bc_gp_paper, bc_mlp. Runs go under --runs
(default outputs/state_table/).
"""
from __future__ import annotations

import argparse
import json
import warnings
from datetime import date
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_devdagger.evaluation import summarize
from torchrl_devdagger.recipe import run_recipe

CONF = Path(__file__).resolve().parent / "conf"

ROWS = {
    "devdagger": ("DevDAgger (this project's GP novice and gate)", "devdagger", []),
    "devdagger_no_mirror": ("DevDAgger without the mirror labels", "devdagger", ["novice.mirror=false"]),
    "devdagger_no_warmup": ("DevDAgger without the 20-step warm-up", "devdagger", ["gate.warmup_steps=0"]),
    "devdagger_paper": ("DevDAgger as in the paper (constant mean, predictive-std gate)", "devdagger",
                        ["novice=gp_paper", "gate=uncertainty_paper"]),
    "random_gate": ("Random gate at DevDAgger's query rate", "devdagger", ["gate=random"]),
    "dagger_0.995": ("Vanilla DAgger, gamma 0.995 (GP)", "dagger", ["gate.gamma=0.995"]),
    "dagger_0.999": ("Vanilla DAgger, gamma 0.999 (GP)", "dagger", ["gate.gamma=0.999"]),
    "dagger_mlp": ("Vanilla DAgger, gamma 0.995 (MLP, BCLoss)", "dagger", ["gate.gamma=0.995", "novice=mlp"]),
    "bc_gp": ("BC on expert demos (GP)", "bc", []),
    "bc_gp_paper": ("BC on expert demos (the paper's GP)", "bc", ["novice=gp_paper"]),
    "bc_mlp": ("BC on expert demos (MLP, BCLoss)", "bc", ["novice=mlp"]),
}


def run_row(recipe: str, overrides: list[str], seeds: int, runs: Path) -> list[dict]:
    results = []
    for seed in range(seeds):
        with initialize_config_dir(config_dir=str(CONF), version_base=None, job_name=recipe):
            cfg = compose(config_name=recipe, overrides=[*overrides, f"seed={seed}", "progress=false", "logger=none"])
        cfg = OmegaConf.to_container(cfg, resolve=True)
        run_dir = runs / "_".join([recipe, *[o.replace("=", "-") for o in overrides], f"seed{seed}"])
        results.append(run_recipe(cfg, run_dir))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocol", default="paper", choices=["paper", "standard"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--rows", default=",".join(ROWS))
    parser.add_argument("--runs", default="outputs/state_table")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    names = args.rows.split(",")
    for name in names:
        if name not in ROWS:
            raise ValueError(f"--rows: unknown row {name!r}; choose from {', '.join(ROWS)}.")
    runs = Path(args.runs) / args.protocol
    table, devdagger_rate = [], None
    expert_lengths, random_lengths = [], []
    for name in names:
        title, recipe, overrides = ROWS[name]
        overrides = [f"protocol={args.protocol}", *overrides]
        if name == "random_gate":
            if devdagger_rate is None:
                raise ValueError("--rows: random_gate needs the devdagger row before it (it copies its query rate).")
            overrides.append(f"gate.rate={devdagger_rate}")
        results = run_row(recipe, overrides, args.seeds, runs)
        stats = summarize([x for r in results for x in r["novice"]["episode_lengths"]])
        labels = sum(r["expert_labels"] for r in results) / len(results)
        forced = sum(r.get("forced_labels", 0) for r in results) / len(results)
        if name == "devdagger":
            devdagger_rate = sum(r["train"]["query_rate"] for r in results) / len(results)
        expert_lengths += [x for r in results for x in r["expert"]["episode_lengths"]]
        random_lengths += [x for r in results for x in r["random"]["episode_lengths"]]
        table.append((title, stats, labels, forced, results[0]["train"]["frames"]))
        print(f"{title}: {stats} with {labels:.1f} labels ({forced:.1f} forced)", flush=True)

    lines = [
        f"{args.protocol} protocol, {args.seeds} training seeds, measured {date.today().isoformat()} "
        f"(`python recipes/state_table.py --protocol {args.protocol} --seeds {args.seeds}`)",
        "",
        "| row | balanced duration (95% CI) | expert labels (of which warm-up) | collection steps |",
        "|---|---|---|---|",
    ]
    for title, stats, labels, forced, frames in table:
        lines.append(f"| {title} | {stats.mean_balanced_duration:.1f} +- {stats.ci95:.1f} "
                     f"(n={len(stats.episode_lengths)}) | {labels:.1f} ({forced:.1f}) | {frames} |")
    lines.append(f"| PID expert (same evaluation seeds) | {summarize(expert_lengths)} | - | - |")
    lines.append(f"| random policy (same evaluation seeds) | {summarize(random_lengths)} | - | - |")
    text = "\n".join(lines)
    print("\n" + text)
    if args.out:
        Path(args.out).write_text(text + "\n")
        (Path(args.out).with_suffix(".json")).write_text(json.dumps(
            [{"row": t, "mean": s.mean_balanced_duration, "ci95": s.ci95, "labels": lab, "forced_labels": f}
             for t, s, lab, f, _ in table], indent=2))


if __name__ == "__main__":
    main()
