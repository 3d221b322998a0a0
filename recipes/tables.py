"""Multi-seed comparison tables: each row is a recipe config run once per training seed.

Every run evaluates on its own disjoint evaluation seeds. A row reports the mean balanced duration
over all evaluation episodes of all its seeds with a 95% confidence interval, the mean number of
expert labels, and (GP novices) the mean calibration figures of the novice's std. A row can be the
paired control of another (``Row.control_of``): run seed by seed at that row's label count, it
reports the other row's balanced duration minus its own with a 95% t interval over the seeds. The
scripts ``recipes/state_table.py`` and ``recipes/visual_table.py`` are this module over their rows;
the runs go to :func:`jobs.run_jobs` (``--workers`` processes, a killed table continues where it
stopped).
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Any

from compose import CONF
from jobs import Job, run_jobs

from torchrl_devdagger.evaluation import EvalStats, summarize

__all__ = ["Row", "RowResult", "make_table_jobs", "paired_t_interval", "run_dir_of", "run_table", "summarize_row",
           "format_table_markdown", "write_table", "table_cli"]

CALIBRATION_FIELDS = ("spearman_std_error", "auroc_far_near", "coverage_1sigma", "coverage_2sigma", "capture_at_20",
                      "capture_decision_at_20")


@dataclass(frozen=True)
class Row:
    """One table row: a title, the recipe (``bc``, ``dagger``, ``devdagger``) and its hydra overrides.

    Attributes:
        copy_query_rate: ``gate.rate`` is the mean post-warm-up query rate of the first DevDAgger row listed
            before this one (over its seeds).
        control_of: the key of another row of the table: this row is its paired control, run once per seed
            with that seed's label count (``collector.label_budget`` its expert labels, ``gate.rate`` its
            post-warm-up query rate; put ``gate=random`` and ``gate.pace=true`` in ``overrides``), and it
            reports that row's balanced duration minus its own, paired by seed, with a 95% t interval.
    """

    title: str
    recipe: str
    overrides: tuple[str, ...] = ()
    copy_query_rate: bool = False
    control_of: str | None = None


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
    versus: dict[str, Any] | None = None  # a control row: its reference row minus it, paired by seed


def _mean(values: Sequence[float]) -> float:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return sum(values) / len(values) if values else math.nan


def paired_t_interval(differences: Sequence[float]) -> dict[str, Any]:
    """The mean of paired ``differences`` (one per seed) with its 95% Student-t interval over the seeds.

    Examples:
        >>> r = paired_t_interval([1.0, 3.0, 2.0])
        >>> r["mean"], [round(x, 3) for x in r["ci95"]], r["seeds"]
        (2.0, [-0.484, 4.484], 3)
    """
    from scipy.stats import t

    d = [float(x) for x in differences]
    n = len(d)
    if n == 0:
        raise ValueError("paired_t_interval: no differences; the two rows share no seed.")
    mean = sum(d) / n
    if n < 2:
        return {"mean": mean, "ci95": [math.nan, math.nan], "seeds": n, "differences": d}
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
    half = float(t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return {"mean": mean, "ci95": [mean - half, mean + half], "seeds": n, "differences": d}


def run_dir_of(row: Row, seed: int, runs: Path, extra: Sequence[str] = ()) -> Path:
    """The folder of ``row``'s run of ``seed``: its recipe and overrides (``=`` and ``/`` replaced), then the seed."""
    return runs / "_".join([row.recipe, *[o.replace("=", "-").replace("/", "-") for o in (*row.overrides, *extra)], f"seed{seed}"])


def summarize_row(row: Row, results: Sequence[Mapping[str, Any]]) -> RowResult:
    """One row's figures over its runs' ``results.json`` (one per seed)."""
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
        runs=list(results),
    )


def _seed_score(results: Mapping[str, Any]) -> float:
    return summarize(results["novice"]["episode_lengths"]).mean_balanced_duration


def make_table_jobs(rows: Mapping[str, Row], names: Sequence[str], *, protocol: str, seeds: Sequence[int], runs: Path,
                    extra: Sequence[str] = ()) -> list[Job]:
    """One :class:`~jobs.Job` per (row, seed), under ``runs/<protocol>``, keyed ``"<row>/seed<seed>"``.

    Raises:
        ValueError: for an unknown row, a ``copy_query_rate`` row with no DevDAgger row before it, or a
            ``control_of`` row whose reference is not among ``names``.
    """
    for name in names:
        if name not in rows:
            raise ValueError(f"rows: unknown row {name!r}; choose from {', '.join(rows)}.")
    jobs, rate_group = [], None
    for name in names:
        row = rows[name]
        if row.copy_query_rate and rate_group is None:
            raise ValueError(f"rows: {name} copies a DevDAgger row's query rate; put that row before it.")
        if row.control_of is not None and row.control_of not in names:
            raise ValueError(f"rows: {name} is the paired control of {row.control_of!r}, which is not in the table; "
                             f"add it to --rows ({', '.join(names)}).")
        overrides = (f"protocol={protocol}", *row.overrides)
        for seed in seeds:
            jobs.append(Job(
                key=f"{name}/seed{seed}", group=name, seed=seed,
                run_dir=str(run_dir_of(Row(row.title, row.recipe, overrides), seed, runs / protocol, extra)),
                recipe=row.recipe, overrides=(*overrides, *extra),
                rate_from=rate_group if row.copy_query_rate else None,
                count_from=f"{row.control_of}/seed{seed}" if row.control_of is not None else None,
            ))
        if row.recipe == "devdagger" and not row.copy_query_rate and row.control_of is None and rate_group is None:
            rate_group = name
    return jobs


def run_table(
    rows: Mapping[str, Row], names: Sequence[str], *, protocol: str, seeds: Sequence[int], runs: Path,
    extra: Sequence[str] = (), progress: bool = True, conf: Path = CONF, workers: int = 1,
) -> list[RowResult]:
    """Runs the named rows' seeds on ``workers`` processes (:func:`jobs.run_jobs`; finished runs are reused).

    A ``copy_query_rate`` row takes the first DevDAgger row's measured rate; a ``control_of`` row spends its
    reference row's label count seed by seed and carries the paired difference (``RowResult.versus``).

    Raises:
        ValueError: see :func:`make_table_jobs`.
        RuntimeError: when runs failed, after the others finished; it names them and their ``run.log``.
    """
    jobs = make_table_jobs(rows, names, protocol=protocol, seeds=seeds, runs=runs, extra=extra)
    outcomes = run_jobs(jobs, conf=conf, workers=workers, progress=progress)
    failed = [o for o in outcomes.values() if o.error]
    if failed:
        raise RuntimeError("table runs failed (the finished ones are kept; run the table again to continue):\n" + "\n".join(
            f"{o.job.key} ({o.job.run_dir}/run.log):\n{o.error}" for o in failed))
    out = {}
    for name in names:
        row = rows[name]
        result = summarize_row(row, [outcomes[f"{name}/seed{seed}"].results for seed in seeds])
        if row.control_of is not None:
            result.versus = paired_t_interval([
                _seed_score(outcomes[f"{row.control_of}/seed{seed}"].results) - _seed_score(outcomes[f"{name}/seed{seed}"].results)
                for seed in seeds])
        out[name] = result
        if progress:
            cal = result.calibration
            extra_text = f", Spearman {cal['spearman_std_error']:.2f}, AUROC {cal['auroc_far_near']:.2f}" if cal else ""
            versus = _versus_text(result.versus)
            print(f"{row.title}: {result.stats} with {result.labels:.1f} labels{extra_text} "
                  f"({result.train_minutes:.1f} min a run){'; ' + row.control_of + ' minus this: ' + versus if versus else ''}",
                  flush=True)
    return [out[name] for name in names]


def _versus_text(versus: Mapping[str, Any] | None) -> str:
    if not versus:
        return ""
    low, high = versus["ci95"]
    return f"{versus['mean']:+.1f} [{low:+.1f}, {high:+.1f}]"


def format_table_markdown(results: Sequence[RowResult], *, header: str, calibration: bool = False) -> str:
    """The rows as a markdown table, PID expert and random policy (same evaluation seeds) last.

    A control row's last column is its reference row minus it, paired by seed (95% t interval).
    """
    controls = any(r.row.control_of is not None for r in results)
    cols = "| row | balanced duration (95% CI) | expert labels (of which warm-up) | minutes a run |"
    sep = "|---|---|---|---|"
    if calibration:
        cols += " Spearman(std, error) | AUROC far/near | coverage 1 / 2 sigma | capture@20 std / P(wrong) |"
        sep += "---|---|---|---|"
    if controls:
        cols += " gate row minus this control (paired, 95% t) |"
        sep += "---|"
    lines = [header, "", cols, sep]
    for r in results:
        line = (f"| {r.row.title} | {r.stats.mean_balanced_duration:.1f} +- {r.stats.ci95:.1f} "
                f"(n={len(r.stats.episode_lengths)}) | {r.labels:.1f} ({r.forced:.1f}) | {r.train_minutes:.1f} |")
        if calibration:
            c = r.calibration
            line += (f" {_f(c, 'spearman_std_error')} | {_f(c, 'auroc_far_near')} | "
                     f"{_f(c, 'coverage_1sigma')} / {_f(c, 'coverage_2sigma')} | "
                     f"{_f(c, 'capture_at_20')} / {_f(c, 'capture_decision_at_20')} |" if c else " - | - | - | - |")
        if controls:
            line += f" {_versus_text(r.versus) or '-'} |"
        lines.append(line)
    expert = summarize([x for r in results for run in r.runs for x in run["expert"]["episode_lengths"]])
    random = summarize([x for r in results for run in r.runs for x in run["random"]["episode_lengths"]])
    pad = (" - | - | - | - |" if calibration else "") + (" - |" if controls else "")
    lines.append(f"| PID expert (same evaluation seeds) | {expert} | - | - |{pad}")
    lines.append(f"| random policy (same evaluation seeds) | {random} | - | - |{pad}")
    return "\n".join(lines)


def _f(calibration: Mapping[str, float], key: str) -> str:
    value = calibration.get(key, math.nan)
    return f"{value:.2f}" if math.isfinite(value) else "-"


def write_table(results: Sequence[RowResult], text: str, out: str | Path) -> None:
    """Writes the markdown table and a JSON of its figures beside it."""
    out = Path(out)
    out.write_text(text + "\n")
    out.with_suffix(".json").write_text(json.dumps(
        [{"row": r.row.title, "mean": r.stats.mean_balanced_duration, "ci95": r.stats.ci95, "labels": r.labels,
          "forced_labels": r.forced, "calibration": r.calibration, "minutes": r.train_minutes,
          "labels_per_seed": [run["expert_labels"] for run in r.runs],
          "score_per_seed": [_seed_score(run) for run in r.runs], "versus": r.versus} for r in results],
        indent=2))


def today() -> str:
    return date.today().isoformat()


def table_cli(rows: Mapping[str, Row], *, script: str, description: str, default_runs: str, conf: Path, label: str = "") -> None:
    """The command line of a table script: ``--protocol --seeds --first-seed --rows --runs --workers --device --out``."""
    import argparse
    import warnings

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--protocol", default="paper", choices=["paper", "standard"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--rows", default=",".join(rows), help=f"comma-separated, from: {', '.join(rows)}")
    parser.add_argument("--runs", default=default_runs)
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, one process and one thread each")
    parser.add_argument("--device", default="cpu", help="cpu | cuda: where the novices live")
    parser.add_argument("--out", default=None, help="also write the markdown table here (and a .json beside it)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    extra = [f"device={args.device}"] if args.device != "cpu" else []
    names = args.rows.split(",")
    results = run_table(rows, names, protocol=args.protocol, seeds=seeds, runs=Path(args.runs), extra=extra, conf=conf,
                        workers=args.workers)
    command = f"python {script} --protocol {args.protocol} --seeds {args.seeds}"
    if args.first_seed:
        command += f" --first-seed {args.first_seed}"
    if args.rows != ",".join(rows):
        command += f" --rows {args.rows}"
    if args.workers != 1:
        command += f" --workers {args.workers}"
    commits = sorted({str(run.get("commit", "unknown"))[:7] for r in results for run in r.runs})
    header = (f"{args.protocol} protocol{label}, seeds {seeds.start}-{seeds.stop - 1}, measured {today()}, runs at "
              f"{', '.join(commits)} (`{command}`)")
    text = format_table_markdown(results, header=header, calibration=True)
    print("\n" + text)
    if args.out:
        write_table(results, text, args.out)
