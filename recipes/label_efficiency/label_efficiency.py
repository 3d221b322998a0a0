"""The label-efficiency benchmark: the task score against expert labels, for each way of choosing what to label,
at equal hard budgets (``collector.label_budget``), paired by seed.

    python recipes/label_efficiency/label_efficiency.py                        # every cell of config.yaml
    python recipes/label_efficiency/label_efficiency.py quick=true out=outputs/label_efficiency_quick   # smoke run
    python recipes/label_efficiency/label_efficiency.py tasks=[cartpole] arms=[uncertainty,random] seeds=3
    python recipes/label_efficiency/label_efficiency.py verify=true     # re-run 3 committed cells, say which match

Every (task, arm, budget, seed) is one run of ``recipes/devdagger/devdagger.py`` (``utils.ARMS``: the recipe and
gate of each arm), in its own worker process; finished runs are reused. Every run evaluates its novice, the
task's expert and a random policy on the same evaluation seeds (its ``normalized_score``). Writes, under ``out``:
``label_efficiency.csv`` (one row per run), ``label_efficiency.md`` and ``.json`` (per task and arm: the mean
score at each budget with its 95% interval, the area under score against log2(labels), the labels to reach
``target``, the paired area difference against ``random`` with a bootstrap 95% interval) and ``figures/<task>.png``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # utils; jobs, compose
from jobs import run_jobs  # noqa: E402
from utils import (  # noqa: E402
    CONF,
    check_config,
    compare,
    format_markdown,
    format_run_minutes,
    make_figures,
    make_jobs,
    reused_rows,
    unrecorded_overrides,
    run_minutes,
    run_row,
    summarize,
    verify_jobs,
    write_csv,
    write_json,
)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


@hydra.main(config_path=".", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    plain = OmegaConf.to_container(cfg, resolve=True)
    if plain.get("verify"):
        return verify(plain)
    bench = check_config(plain)
    out = bench["out"]
    out.mkdir(parents=True, exist_ok=True)

    # one job per (task, arm, budget, seed)
    jobs = make_jobs(bench)
    taken = reused_rows(bench["reuse"], jobs, bench["overrides"])  # cells of earlier benchmarks' csv files, not run again
    if bench["overrides"] and unrecorded_overrides(taken):
        print(f"warning: {unrecorded_overrides(taken)} reused rows do not record the overrides they were run with; "
              f"they are taken as they are, not with overrides={bench['overrides']!r}. Reuse only cells those "
              "overrides do not change.", flush=True)
    jobs = [j for j in jobs if j.key not in taken]
    for task, own in bench["arms_by_task"].items():
        if task in bench["tasks"]:
            print(f"{task}: its own arms (arms_by_task.{task}) {own}, not `arms`", flush=True)
    print(f"{len(jobs)} runs on {bench['workers']} worker(s), {len(taken)} rows taken from {bench['reuse']}; "
          f"finished runs under {out / 'runs'} are reused.", flush=True)

    # run them, in parallel
    start = time.perf_counter()
    outcomes = run_jobs(jobs, conf=CONF, workers=bench["workers"], threads=bench["threads"])
    minutes = (time.perf_counter() - start) / 60
    failed = [o for o in outcomes.values() if o.error]
    for o in failed:
        print(f"FAILED {o.job.key}:\n{o.error}", file=sys.stderr)

    # the per-run table, the summaries and the figures
    rows = [*taken.values(), *(run_row(o.job, o.results, bench["overrides"]) for o in outcomes.values() if o.results is not None)]
    write_csv(rows, out / "label_efficiency.csv")
    summary = summarize(rows, bench)
    parts = run_minutes(rows)  # each task's summed run time
    header = (f"# Label efficiency at equal budgets\n\n{date.today().isoformat()}, commit {_commit()}, "
              f"{len(rows)} runs ({sum(o.reused for o in outcomes.values()) + len(taken)} reused) in {minutes:.1f} min on "
              f"{bench['workers']} worker(s): `python recipes/label_efficiency/label_efficiency.py "
              + " ".join(sys.argv[1:]) + "`\n\n" + format_run_minutes(parts))
    (out / "label_efficiency.md").write_text(format_markdown(summary, bench, header))
    write_json(summary, bench, out / "label_efficiency.json", {"date": date.today().isoformat(), "commit": _commit(),
                                                                  "minutes": minutes, "runs": len(rows), "failed": len(failed),
                                                                  "run_minutes": parts})
    if bench["figures"]:
        make_figures(summary, bench, out / "figures")
    print((out / "label_efficiency.md").read_text())
    if failed:
        raise SystemExit(f"{len(failed)} run(s) failed (see above); the tables hold the others.")


def verify(plain: dict) -> None:
    """Re-runs ``verify_cells`` committed cells of ``reference`` from scratch and says which give the same numbers."""
    reference = Path(str(plain.get("reference", "docs/label_efficiency/default/label_efficiency.json")))
    out = Path(str(plain.get("out"))) / "verify"
    jobs, committed = verify_jobs(reference, int(plain.get("verify_cells", 3)), out)
    print(f"verify: re-running {len(jobs)} cell(s) of {reference} under {out}", flush=True)
    outcomes = run_jobs(jobs, conf=CONF, workers=int(plain.get("workers", 2)), threads=int(plain.get("threads", 1)))
    report = {}
    for key, outcome in sorted(outcomes.items()):
        report[key] = {"error": outcome.error} if outcome.error else compare(committed[key], outcome.results)
        print(f"{key}: " + ("FAILED" if outcome.error else ("matches" if report[key]["match"] else f"DIFFERS {report[key]}")))
    (out / "verify.json").write_text(json.dumps(report, indent=2))
    if not all(r.get("match") for r in report.values()):
        raise SystemExit("verify: some cells do not match (see above).")


if __name__ == "__main__":
    main()
