"""Reproduces the paper's Table 1 (and the same rows under the standard protocol), with extra baselines.

    python recipes/table1/table1.py                       # every row (docs/results.md), about an hour on 2 cores
    python recipes/table1/table1.py quick=true out=outputs/table1_quick   # smoke run of every row
    python recipes/table1/table1.py protocol=paper seeds=2 methods=[expert,random,state_il,state_devdagger] extra_methods=[]

Every (protocol, method, seed) is one run of ``recipes/devdagger/devdagger.py`` with a config of
``recipes/conf`` (see ``utils.METHODS``),
in its own worker process; finished runs are reused (``rerun=true`` reruns them). Writes, under
``out``: ``table1.md`` (mean balanced duration with a 95% interval, expert labels, the paper's
figures), ``table1.csv`` (every evaluation episode of every run), ``table1.json`` and
``figures/`` (Fig. 5, Fig. 7, learning curves, query rate and threshold).
"""
from __future__ import annotations

import os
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
    check_table_config,
    clear_runs,
    format_tables,
    make_figures,
    make_jobs,
    summarize_rows,
    write_csv,
    write_json,
)


@hydra.main(config_path=".", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    table = check_table_config(OmegaConf.to_container(cfg, resolve=True))
    out = table["out"]
    out.mkdir(parents=True, exist_ok=True)

    # one job per (protocol, method, seed)
    jobs = make_jobs(table)
    if table["rerun"]:
        clear_runs(jobs)
    print(f"{len(jobs)} runs on {table['workers']} worker(s); finished runs under {out / 'runs'} are reused.", flush=True)

    # run them, in parallel
    start = time.perf_counter()
    outcomes = run_jobs(jobs, conf=CONF, workers=table["workers"], threads=table["threads"],
                        keep_checkpoints=table["keep_checkpoints"])
    minutes = (time.perf_counter() - start) / 60
    failed = [o for o in outcomes.values() if o.error]
    reused = sum(o.reused for o in outcomes.values())

    # tables and figures
    rows = summarize_rows(jobs, outcomes)
    command = "python recipes/table1/table1.py " + " ".join(sys.argv[1:])
    header = (f"Measured {date.today().isoformat()} with `{command.strip()}`: {len(jobs)} runs "
              f"({reused} reused) in {minutes:.1f} min on {table['workers']} worker(s) of {table['threads']} thread(s).")
    text = format_tables(rows, header=header, extra_methods=table["extra_methods"])
    (out / "table1.md").write_text(text + "\n")
    write_csv(rows, out / "table1.csv")
    write_json(rows, out / "table1.json")
    figures = make_figures(rows, out, first_seed=table["first_seed"]) if table["figures"] else []
    print("\n" + text)
    print(f"wrote {out / 'table1.md'}, {out / 'table1.csv'}, {out / 'table1.json'}"
          + (f" and {len(figures)} figures under {out / 'figures'}" if figures else ""))
    for outcome in failed:
        print(f"\nFAILED {outcome.job.key} ({outcome.job.run_dir}):\n{outcome.error}", file=sys.stderr)
    if failed:
        raise SystemExit(f"{len(failed)} of {len(jobs)} runs failed (see above); the others are in the tables. "
                         "Run the same command again to retry only the failed ones.")


if __name__ == "__main__":
    main()
