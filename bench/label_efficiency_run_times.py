"""How long each task of a finished label-efficiency benchmark took, from its run folders.

Per task: the runs, their summed run time (``results.json``'s ``run_seconds``; for runs made before that field, the
time from the birth of ``run.log`` to the last write of ``results.json``, where the file system records births) and
the wall-clock span from the first run's start to the last run's end. On W workers a part's wall time is about its
summed time / W; the spans overlap where two tasks' runs were running side by side.

Usage: ``python bench/label_efficiency_run_times.py outputs/label_efficiency``
"""
from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path


def run_times(out: Path) -> dict[str, dict[str, float]]:
    parts: dict[str, dict[str, float]] = {}
    for results in sorted((out / "runs").glob("*/*/*/*/results.json")):
        task = results.relative_to(out / "runs").parts[0]
        end = results.stat().st_mtime
        seconds = json.loads(results.read_text()).get("run_seconds")
        birth = _birth(results.parent / "run.log")
        if seconds is None and birth is not None:
            seconds = end - birth
        start = birth if birth is not None else end - (seconds or 0.0)
        part = parts.setdefault(task, {"runs": 0, "seconds": 0.0, "untimed": 0, "start": start, "end": end})
        part["runs"] += 1
        if seconds is None:
            part["untimed"] += 1
        else:
            part["seconds"] += seconds
        part["start"], part["end"] = min(part["start"], start), max(part["end"], end)
    return parts


def _birth(path: Path) -> float | None:
    """The birth time of ``path`` from ``stat -c %W`` (GNU stat), or None where it is not recorded or missing."""
    if not path.exists():
        return None
    try:
        value = int(subprocess.run(["stat", "-c", "%W", str(path)], capture_output=True, text=True, check=True).stdout)
    except (OSError, ValueError, subprocess.SubprocessError):
        return None
    return float(value) if value > 0 else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the benchmark's `out` folder (it holds runs/)")
    args = parser.parse_args()
    parts = run_times(args.out)
    if not parts:
        raise SystemExit(f"{args.out}/runs holds no finished run (results.json).")
    total = 0.0
    for task, p in parts.items():
        total += p["seconds"]
        print(f"{task:>18}: {p['runs']:4.0f} runs, summed {p['seconds'] / 60:6.1f} min"
              + (f" ({p['untimed']:.0f} untimed)" if p["untimed"] else "")
              + f", span {(p['end'] - p['start']) / 60:6.1f} min")
    start, end = min(p["start"] for p in parts.values()), max(p["end"] for p in parts.values())
    print(f"{'all':>18}: {sum(p['runs'] for p in parts.values()):4.0f} runs, summed {total / 60:6.1f} min, "
          f"span {(end - start) / 60:6.1f} min")


if __name__ == "__main__":
    main()
