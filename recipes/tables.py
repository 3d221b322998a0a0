"""Multi-seed comparison tables: each row is a recipe config run once per training seed.

Every run evaluates on its own disjoint evaluation seeds. A row reports the mean balanced duration
over all evaluation episodes of all its seeds with a 95% confidence interval, the mean number of
expert labels, and (GP novices) the mean calibration figures of the novice's std. The scripts
``recipes/state_table.py`` and ``recipes/visual_table.py`` are this module over their rows (run one
after the other, in this process; ``recipes/table1`` runs many in parallel).
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Any

from compose import CONF, compose, load_recipe

from torchrl_devdagger.evaluation import EvalStats, summarize

__all__ = ["Row", "RowResult", "run_row", "run_table", "format_table_markdown", "write_table", "table_cli"]

CALIBRATION_FIELDS = ("spearman_std_error", "auroc_far_near", "coverage_1sigma", "coverage_2sigma")


@dataclass(frozen=True)
class Row:
    """One table row: a title, the recipe (``bc``, ``dagger``, ``devdagger``) and its hydra overrides."""

    title: str
    recipe: str
    overrides: tuple[str, ...] = ()
    copy_query_rate: bool = False  # gate.rate = the devdagger row's measured query rate


@dataclass
class RowResult:
    row: Row
    stats: EvalStats
    labels: float
    forced: float
    frames: int
    query_rate: float
    calibration: dict[str, float] = field(default_factory=dict)
    train_minutes: float = 0.0
    runs: list[dict[str, Any]] = field(default_factory=list)


def _mean(values: Sequence[float]) -> float:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return sum(values) / len(values) if values else math.nan


def run_row(row: Row, *, seeds: Sequence[int], runs: Path, extra: Sequence[str] = (), conf: Path = CONF) -> RowResult:
    """Runs ``row`` once per seed (a finished run's ``results.json`` is reused) and summarizes it."""
    results = []
    for seed in seeds:
        overrides = [*row.overrides, *extra, f"seed={seed}", "progress=false", "logger=none"]
        run_dir = runs / "_".join([row.recipe, *[o.replace("=", "-").replace("/", "-") for o in (*row.overrides, *extra)], f"seed{seed}"])
        done = run_dir / "results.json"
        if done.exists():
            results.append(json.loads(done.read_text()))
            continue
        results.append(load_recipe().run(compose(row.recipe, overrides, conf), run_dir))
    calibration = {k: _mean([r.get("calibration", {}).get(k) for r in results]) for k in CALIBRATION_FIELDS}
    return RowResult(
        row=row,
        stats=summarize([x for r in results for x in r["novice"]["episode_lengths"]]),
        labels=_mean([r["expert_labels"] for r in results]),
        forced=_mean([r.get("forced_labels", 0) for r in results]),
        frames=int(results[0]["train"]["frames"]),
        query_rate=_mean([r["train"]["query_rate"] for r in results]),
        calibration=calibration if any(math.isfinite(v) for v in calibration.values()) else {},
        train_minutes=_mean([r["train"]["wall_seconds"] / 60 for r in results]),
        runs=results,
    )


def run_table(
    rows: Mapping[str, Row], names: Sequence[str], *, protocol: str, seeds: Sequence[int], runs: Path,
    extra: Sequence[str] = (), progress: bool = True, conf: Path = CONF,
) -> list[RowResult]:
    """Runs the named rows in order; a ``copy_query_rate`` row takes the last measured DevDAgger rate."""
    for name in names:
        if name not in rows:
            raise ValueError(f"rows: unknown row {name!r}; choose from {', '.join(rows)}.")
    out, rate = [], None
    for name in names:
        row = rows[name]
        overrides = (f"protocol={protocol}", *row.overrides)
        if row.copy_query_rate:
            if rate is None:
                raise ValueError(f"rows: {name} copies a DevDAgger row's query rate; put that row before it.")
            overrides = (*overrides, f"gate.rate={rate}")
        result = run_row(Row(row.title, row.recipe, overrides), seeds=seeds, runs=runs / protocol, extra=extra, conf=conf)
        result.row = row
        if row.recipe == "devdagger" and not row.copy_query_rate and rate is None:
            rate = result.query_rate
        out.append(result)
        if progress:
            cal = result.calibration
            extra_text = f", Spearman {cal['spearman_std_error']:.2f}, AUROC {cal['auroc_far_near']:.2f}" if cal else ""
            print(f"{row.title}: {result.stats} with {result.labels:.1f} labels{extra_text} "
                  f"({result.train_minutes:.1f} min a run)", flush=True)
    return out


def format_table_markdown(results: Sequence[RowResult], *, header: str, calibration: bool = False) -> str:
    """The rows as a markdown table, PID expert and random policy (same evaluation seeds) last."""
    cols = "| row | balanced duration (95% CI) | expert labels (of which warm-up) | minutes a run |"
    sep = "|---|---|---|---|"
    if calibration:
        cols += " Spearman(std, error) | AUROC far/near | coverage 1 / 2 sigma |"
        sep += "---|---|---|"
    lines = [header, "", cols, sep]
    for r in results:
        line = (f"| {r.row.title} | {r.stats.mean_balanced_duration:.1f} +- {r.stats.ci95:.1f} "
                f"(n={len(r.stats.episode_lengths)}) | {r.labels:.1f} ({r.forced:.1f}) | {r.train_minutes:.1f} |")
        if calibration:
            c = r.calibration
            line += (f" {c['spearman_std_error']:.2f} | {c['auroc_far_near']:.2f} | "
                     f"{c['coverage_1sigma']:.2f} / {c['coverage_2sigma']:.2f} |" if c else " - | - | - |")
        lines.append(line)
    expert = summarize([x for r in results for run in r.runs for x in run["expert"]["episode_lengths"]])
    random = summarize([x for r in results for run in r.runs for x in run["random"]["episode_lengths"]])
    pad = " - | - | - |" if calibration else ""
    lines.append(f"| PID expert (same evaluation seeds) | {expert} | - | - |{pad}")
    lines.append(f"| random policy (same evaluation seeds) | {random} | - | - |{pad}")
    return "\n".join(lines)


def write_table(results: Sequence[RowResult], text: str, out: str | Path) -> None:
    """Writes the markdown table and a JSON of its figures beside it."""
    out = Path(out)
    out.write_text(text + "\n")
    out.with_suffix(".json").write_text(json.dumps(
        [{"row": r.row.title, "mean": r.stats.mean_balanced_duration, "ci95": r.stats.ci95, "labels": r.labels,
          "forced_labels": r.forced, "calibration": r.calibration, "minutes": r.train_minutes} for r in results],
        indent=2))


def today() -> str:
    return date.today().isoformat()


def table_cli(rows: Mapping[str, Row], *, script: str, description: str, default_runs: str, conf: Path, label: str = "") -> None:
    """The command line of a table script: ``--protocol --seeds --first-seed --rows --runs --device --out``."""
    import argparse
    import warnings

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--protocol", default="paper", choices=["paper", "standard"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--rows", default=",".join(rows), help=f"comma-separated, from: {', '.join(rows)}")
    parser.add_argument("--runs", default=default_runs)
    parser.add_argument("--device", default="cpu", help="cpu | cuda: where the novices live")
    parser.add_argument("--out", default=None, help="also write the markdown table here (and a .json beside it)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    extra = [f"device={args.device}"] if args.device != "cpu" else []
    names = args.rows.split(",")
    results = run_table(rows, names, protocol=args.protocol, seeds=seeds, runs=Path(args.runs), extra=extra, conf=conf)
    command = f"python {script} --protocol {args.protocol} --seeds {args.seeds}"
    if args.first_seed:
        command += f" --first-seed {args.first_seed}"
    if args.rows != ",".join(rows):
        command += f" --rows {args.rows}"
    header = (f"{args.protocol} protocol{label}, seeds {seeds.start}-{seeds.stop - 1}, measured {today()} "
              f"(`{command}`)")
    text = format_table_markdown(results, header=header, calibration=True)
    print("\n" + text)
    if args.out:
        write_table(results, text, args.out)
