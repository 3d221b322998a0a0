"""Kill -9 soak: many recipe runs killed at random points, each resumed, against one uninterrupted run.

Runs the state-based DevDAgger recipe once uninterrupted (the reference, timing when each of its
checkpoints appears), then ``--kills`` times: starts the same run and sends it ``SIGKILL`` at a
random time (seeded RNG) between its first checkpoint and a little after its last one as the
reference timed them, or (a ``--mid-write`` share of the kills) as soon as the write of a random
checkpoint after the first is in progress (``checkpoint.tmp/`` exists), and resumes it with
``resume=<run dir>``. A resumed run matches when its results.json (timings and config aside), the
rows of its final dataset (``collection_step`` unique, equal to the reference's) and its
``novice.pt`` equal the reference's. Prints one line a kill (where it aimed, where it landed, the
kill point: the frames of the newest complete checkpoint, whether it matched, its labels) and
``matched N/K``; exits 1 if a resumed run does not match. Not run in CI: about 15 s a kill on a
2-core machine (5 minutes for 20).

Usage: ``python bench/kill_resume_soak.py [--kills 20] [--seed 0] [--mid-write 0.3] [--frames 600]``
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "devdagger" / "devdagger.py"
# labels throughout the run (the quantile gate) with random-action noise; evaluation trimmed
OVERRIDES = [
    "protocol=paper", "protocol.eval_episodes=2", "progress=false", "logger=csv", "collector.refit_every=30",
    "gate=quantile", "gate.rate=0.05", "collector.random_action_prob=0.3", "diagnostics.episodes=0",
    "evaluation.baselines=false",
]


def _command(run_dir: Path, frames: int, *extra: str) -> list[str]:
    return [sys.executable, str(RECIPE), *OVERRIDES, f"collector.total_frames={frames}", f"hydra.run.dir={run_dir}", *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "SDL_VIDEODRIVER": "dummy", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def _frames(folder: Path) -> int | None:
    """Frames of the checkpoint in ``folder``, None if it is absent or being replaced."""
    try:
        return int(torch.load(folder / "checkpoint.pt", weights_only=True)["result"]["frames"])
    except Exception:
        return None


def _describe(run_dir: Path) -> str:
    """What a kill left: the checkpoint folders and the frames each holds."""
    parts = []
    for name in ("checkpoint", "checkpoint.prev", "checkpoint.tmp"):
        folder = run_dir / name
        if folder.exists():
            frames = _frames(folder)
            complete = "" if name != "checkpoint.tmp" else (", COMPLETE" if (folder / "COMPLETE").exists() else ", partial")
            parts.append(f"{name}={frames if frames is not None else '?'}{complete}")
    return " ".join(parts) or "no checkpoint"


class _Watch:
    """The frames of ``folder``'s checkpoint, read again only when its file changes (cheap to poll)."""

    def __init__(self, folder: Path):
        self.file, self.key, self.frames = folder / "checkpoint.pt", None, None

    def __call__(self) -> int | None:
        try:
            stat = self.file.stat()
        except OSError:
            return self.frames
        if (stat.st_mtime_ns, stat.st_size, stat.st_ino) != self.key:
            frames = _frames(self.file.parent)
            if frames is not None:
                self.key, self.frames = (stat.st_mtime_ns, stat.st_size, stat.st_ino), frames
        return self.frames


def _wait(proc: subprocess.Popen, until, timeout: float, pause: float = 0.002) -> None:
    deadline = time.time() + timeout
    while proc.poll() is None and time.time() < deadline and not until():
        time.sleep(pause)


def _timeline(run_dir: Path, frames: int, timeout: float) -> list[tuple[float, int]]:
    """Runs the reference; returns (seconds after its first checkpoint, frames) for each checkpoint seen."""
    proc = subprocess.Popen(_command(run_dir, frames), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(), text=True)
    watch, seen = _Watch(run_dir / "checkpoint"), []

    def record():
        done = watch()
        if done is not None and (not seen or done != seen[-1][1]):
            seen.append((time.perf_counter(), done))
        return False

    _wait(proc, record, timeout)
    stderr = proc.communicate()[1]
    if proc.returncode != 0 or not seen:
        sys.exit(f"the reference run failed:\n{stderr[-3000:]}")
    return [(t - seen[0][0], f) for t, f in seen]


def _kill(run_dir: Path, frames: int, *, after: float | None, write_after: int | None, timeout: float) -> tuple[str, int | None]:
    """Starts a run and SIGKILLs it ``after`` seconds after its first checkpoint, or during the
    first checkpoint write once its checkpoint holds ``write_after`` frames; returns (where it
    landed, frames of the newest complete checkpoint then)."""
    proc = subprocess.Popen(_command(run_dir, frames), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    current, tmp = run_dir / "checkpoint", run_dir / "checkpoint.tmp"
    try:
        watch = _Watch(current)
        if write_after is None:
            _wait(proc, lambda: watch() is not None, timeout)
            time.sleep(after)
        else:
            _wait(proc, lambda: (watch() or 0) >= write_after, timeout)
            _wait(proc, tmp.exists, timeout, pause=0.0002)  # a write lasts milliseconds
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
    if proc.returncode != -signal.SIGKILL:
        return f"not killed (exit {proc.returncode})", None
    newest = [f for f in (_frames(current), _frames(run_dir / "checkpoint.prev")) if f is not None]
    if (tmp / "COMPLETE").exists() and _frames(tmp) is not None:
        newest.append(_frames(tmp))
    if tmp.exists():
        where = "between renames" if not current.exists() and (tmp / "COMPLETE").exists() else "mid-write"
    else:
        where = "after the last checkpoint" if _frames(current) == frames else "between writes"
    return f"{where} ({_describe(run_dir)})", max(newest) if newest else None


def _rows(run_dir: Path) -> dict[str, torch.Tensor]:
    from torchrl_devdagger.dagger import LabelledReplayBuffer

    dump = run_dir / "checkpoint" / "dataset"
    meta = dump / "labelled_buffer.json"
    max_size = json.loads(meta.read_text()).get("max_size") if meta.exists() else None
    buffer = LabelledReplayBuffer(int(max_size or 100_000))
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its storage's "Initialized ..." line
    buffer.loads(dump)
    rows = buffer[:]
    return {key: rows[key] for key in rows.keys(include_nested=True, leaves_only=True)}


def _comparable(results: dict) -> dict:
    results = {k: v for k, v in results.items() if k != "config"}
    results["train"] = {k: v for k, v in results["train"].items() if k not in ("wall_seconds", "refit_seconds")}
    return results


def compare(reference: Path, run: Path) -> list[str]:
    """How ``run`` differs from ``reference`` (empty: it matches)."""
    from torchrl_devdagger.modules import GPPolicy

    if not (run / "results.json").exists():
        return ["no results.json"]
    expected, got = json.loads((reference / "results.json").read_text()), json.loads((run / "results.json").read_text())
    problems = []
    if got["expert_labels"] != expected["expert_labels"]:
        problems.append(f"expert_labels {got['expert_labels']} != {expected['expert_labels']}")
    if got["train"]["labels_per_batch"] != expected["train"]["labels_per_batch"]:
        problems.append("labels_per_batch differ")
    if got["novice"] != expected["novice"]:
        problems.append("novice evaluation differs")
    differing = sorted(k for k in set(_comparable(got)) | set(_comparable(expected)) if _comparable(got).get(k) != _comparable(expected).get(k))
    if differing:
        problems.append(f"results.json differs in {differing}")
    rows, expected_rows = _rows(run), _rows(reference)
    steps = rows["collection_step"]
    if steps.unique().numel() != steps.numel():
        problems.append("duplicated labels")
    if not torch.equal(steps, expected_rows["collection_step"]):
        lost = set(expected_rows["collection_step"].tolist()) - set(steps.tolist())
        problems.append(f"collection steps differ (lost {sorted(lost)[:10]})")
    elif any(not torch.equal(rows[k], expected_rows[k]) for k in expected_rows):
        problems.append("dataset rows differ")
    novice, expected_novice = GPPolicy.load(run / "novice.pt").state_dict(), GPPolicy.load(reference / "novice.pt").state_dict()
    if novice.keys() != expected_novice.keys() or any(not torch.equal(novice[k], v) for k, v in expected_novice.items()):
        problems.append("novice.pt differs")
    return problems


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill points (the runs use the recipe's seed 0)")
    parser.add_argument("--frames", type=int, default=600, help="collector.total_frames of each run")
    parser.add_argument("--mid-write", type=float, default=0.3, help="share of the kills aimed at a checkpoint write")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds a run may take")
    parser.add_argument("--workdir", type=Path, default=None, help="where the runs go (default: a temporary folder, removed)")
    args = parser.parse_args()

    rng = random.Random(args.seed)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="kill_resume_soak_"))
    workdir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    reference = workdir / "reference"
    timeline = _timeline(reference, args.frames, args.timeout)
    saved = [f for _, f in timeline]
    span = timeline[-1][0]
    labels = json.loads((reference / "results.json").read_text())["expert_labels"]
    print(f"reference: {args.frames} frames, {labels} expert labels, checkpoints seen at {saved} frames over "
          f"{span:.2f} s ({time.perf_counter() - start:.0f} s in all); {args.kills} kills, seed {args.seed}", flush=True)

    matched = 0
    for i in range(1, args.kills + 1):
        run_dir = workdir / f"kill{i:02d}"
        late = 1.1  # kills land up to 10 % of the training time after the last checkpoint
        for _ in range(8):  # a run that finished before the kill is drawn again, earlier
            shutil.rmtree(run_dir, ignore_errors=True)
            if rng.random() < args.mid_write and len(saved) > 1:
                after, write_after = None, rng.choice(saved[:-1])
                aim = f"the write after {write_after} frames"
            else:
                after, write_after = rng.uniform(0.0, span * late), None
                aim = f"{after:.2f} s after the first checkpoint"
            landed, newest = _kill(run_dir, args.frames, after=after, write_after=write_after, timeout=args.timeout)
            if newest is not None:
                break
            late = 0.5
        else:
            print(f"kill {i:2d}/{args.kills}: the run always finished before the kill ({landed})", flush=True)
            continue
        resumed = subprocess.run(_command(workdir / "unused", args.frames, f"resume={run_dir}"), cwd=ROOT,
                                 capture_output=True, text=True, env=_env(), timeout=args.timeout)
        if resumed.returncode != 0:
            last = resumed.stderr.strip().splitlines()[-1] if resumed.stderr.strip() else str(resumed.returncode)
            problems = [f"resume failed: {last}"]
        else:
            problems = compare(reference, run_dir)
        got = json.loads((run_dir / "results.json").read_text())["expert_labels"] if (run_dir / "results.json").exists() else "-"
        matched += not problems
        print(f"kill {i:2d}/{args.kills}: aimed at {aim}; landed {landed}; kill point {newest} frames: "
              f"matched {'yes' if not problems else 'NO'}, labels {got}/{labels}" + (f" ({'; '.join(problems)})" if problems else ""),
              flush=True)
    print(f"matched {matched}/{args.kills} ({time.perf_counter() - start:.0f} s)", flush=True)
    if args.workdir is None:
        shutil.rmtree(workdir, ignore_errors=True)
    sys.exit(0 if matched == args.kills else 1)


if __name__ == "__main__":
    main()
