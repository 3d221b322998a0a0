"""The label-efficiency benchmark: the task score against expert labels, for each way of choosing what to label,
at equal hard budgets (``collector.label_budget``), paired by seed.

    python recipes/label_efficiency/label_efficiency.py                        # every cell of config.yaml
    python recipes/label_efficiency/label_efficiency.py quick=true out=outputs/label_efficiency_quick   # smoke run
    python recipes/label_efficiency/label_efficiency.py tasks=[cartpole] arms=[uncertainty,random] seeds=3

Every (task, arm, budget, seed) is one run of ``recipes/devdagger/devdagger.py`` (``utils.ARMS``: the recipe and
gate of each arm), in its own worker process; finished runs are reused. Every run evaluates its novice, the
task's expert and a random policy on the same evaluation seeds (its ``normalized_score``). Writes, under ``out``:
``label_efficiency.csv`` (one row per run), ``label_efficiency.md`` and ``.json`` (per task and arm: the mean
score at each budget with its 95% interval, the area under score against log2(labels), the labels to reach
``target``, the paired area difference against ``random`` with a bootstrap 95% interval) and ``figures/<task>.png``.
"""
from __future__ import annotations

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
from utils import CONF, check_config, format_markdown, make_figures, make_jobs, run_row, summarize, write_csv, write_json  # noqa: E402


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


@hydra.main(config_path=".", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    bench = check_config(OmegaConf.to_container(cfg, resolve=True))
    out = bench["out"]
    out.mkdir(parents=True, exist_ok=True)

    # one job per (task, arm, budget, seed)
    jobs = make_jobs(bench)
    print(f"{len(jobs)} runs on {bench['workers']} worker(s); finished runs under {out / 'runs'} are reused.", flush=True)

    # run them, in parallel
    start = time.perf_counter()
    outcomes = run_jobs(jobs, conf=CONF, workers=bench["workers"], threads=bench["threads"])
    minutes = (time.perf_counter() - start) / 60
    failed = [o for o in outcomes.values() if o.error]
    for o in failed:
        print(f"FAILED {o.job.key}:\n{o.error}", file=sys.stderr)

    # the per-run table, the summaries and the figures
    rows = [run_row(o.job, o.results) for o in outcomes.values() if o.results is not None]
    write_csv(rows, out / "label_efficiency.csv")
    summary = summarize(rows, bench)
    header = (f"# Label efficiency at equal budgets\n\n{date.today().isoformat()}, commit {_commit()}, "
              f"{len(rows)} runs ({sum(o.reused for o in outcomes.values())} reused) in {minutes:.1f} min on "
              f"{bench['workers']} worker(s): `python recipes/label_efficiency/label_efficiency.py "
              + " ".join(sys.argv[1:]) + "`")
    (out / "label_efficiency.md").write_text(format_markdown(summary, bench, header))
    write_json(summary, bench, out / "label_efficiency.json", {"date": date.today().isoformat(), "commit": _commit(),
                                                                  "minutes": minutes, "runs": len(rows), "failed": len(failed)})
    if bench["figures"]:
        make_figures(summary, bench, out / "figures")
    print((out / "label_efficiency.md").read_text())
    if failed:
        raise SystemExit(f"{len(failed)} run(s) failed (see above); the tables hold the others.")


if __name__ == "__main__":
    main()
