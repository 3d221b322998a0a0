"""The label-efficiency benchmark (recipes/label_efficiency): its jobs, summaries and a quick run of every cell."""
from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import subprocess
import sys

import pytest

from builders import REPO

if str(REPO / "recipes") not in sys.path:
    sys.path.insert(0, str(REPO / "recipes"))  # jobs, compose
# under its own name: recipes/table1/utils.py is "utils" to the Table 1 tests
_spec = importlib.util.spec_from_file_location("label_efficiency_utils", REPO / "recipes" / "label_efficiency" / "utils.py")
le = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(le)

BASE = {"tasks": ["cartpole"], "arms": list(le.ARMS), "budgets": {"cartpole": [2, 4, 8]}, "seeds": 2, "first_seed": 0,
        "workers": 1, "threads": 1, "target": 0.9, "quick": False, "figures": False, "warmup_fraction": 0.25}


def test_the_runs_last_as_long_as_their_tasks_protocol():
    assert le.total_frames("cartpole", False) == 1000 and le.total_frames("cartpole", True) == 120
    assert le.total_frames("pendulum_swingup", False) > 0


def test_the_area_and_the_labels_to_the_target():
    assert le.area([2, 4, 8], [1.0, 1.0, 1.0]) == 1.0
    assert le.area([2, 4, 8], [0.0, 0.5, 1.0]) == pytest.approx(0.5)
    assert le.labels_to_reach([2, 4, 8], [0.5, 0.8, 1.0], 0.9) == pytest.approx(2 ** 2.5)
    assert le.labels_to_reach([2, 4], [0.5, 0.8], 0.9) is None
    assert le.labels_to_reach([2, 4], [0.95, 1.0], 0.9) == 2


def test_every_arm_runs_under_the_budget_with_the_same_warmup_and_the_rate_that_spends_it(tmp_path):
    cfg = le.check_config({**BASE, "out": str(tmp_path)})
    jobs = le.make_jobs(cfg)
    assert len(jobs) == len(le.ARMS) * 3 * 2
    frames = le.total_frames("cartpole", False)
    for job in jobs:
        task, arm, budget, seed = job.key.split("/")
        k = int(budget[1:])
        assert f"collector.label_budget={k}" in job.overrides and "protocol=paper" in job.overrides
        # no cell reads a learning curve, and it does not change the run (test_table1): none is evaluated
        assert "evaluation.curve_points=[]" in job.overrides
        if arm in le.GATED:
            assert f"gate.warmup_steps={k // 4}" in job.overrides
        if arm in le.RATED:
            rate = float(next(o for o in job.overrides if o.startswith("gate.rate="))[10:])
            assert rate == pytest.approx((k - k // 4) / (frames - k // 4), rel=1e-5)
        if arm == "bc":
            assert f"protocol.bc_demo_steps={k}" in job.overrides and job.recipe == "bc"
    assert len({j.run_dir for j in jobs}) == len(jobs)


def test_the_pixel_task_runs_the_visual_novice_and_leaves_out_the_state_only_ensemble(tmp_path):
    cfg = le.check_config({**BASE, "tasks": ["cartpole_pixels"], "budgets": {"cartpole_pixels": [50]}, "out": str(tmp_path)})
    jobs = le.make_jobs(cfg)
    assert {j.key.split("/")[1] for j in jobs} == set(le.ARMS) - {"ensemble", "ensemble_random", "ensemble_paced"}
    assert all("env.from_pixels=true" in j.overrides and "task=cartpole" in j.overrides for j in jobs)
    bc = next(j for j in jobs if j.recipe == "bc")
    assert "protocol.visual_bc_demo_steps=50" in bc.overrides


def test_a_task_can_run_its_own_arms(tmp_path):
    cfg = le.check_config({**BASE, "tasks": ["cartpole", "cartpole_pixels"], "budgets": {"cartpole": [2], "cartpole_pixels": [4]},
                           "arms_by_task": {"cartpole_pixels": ["uncertainty", "random"]}, "out": str(tmp_path)})
    arms = {}
    for job in le.make_jobs(cfg):
        arms.setdefault(job.key.split("/")[0], set()).add(job.key.split("/")[1])
    assert arms == {"cartpole": set(le.ARMS), "cartpole_pixels": {"uncertainty", "random"}}
    rows = [{"task": "cartpole_pixels", "arm": a, "budget": 4, "seed": 0, "expert_labels": 3, "normalized_score": 0.5}
            for a in ("uncertainty", "random")]
    summary = le.summarize(rows, {**cfg, "tasks": ["cartpole_pixels"]})
    assert set(summary["cartpole_pixels"]) == {"uncertainty", "random"}
    for bad in ({"cartpole_pixels": ["uncertainty"]}, {"cartpole_pixels": ["oracle", "random"]}, {"atari": ["random"]}):
        with pytest.raises(ValueError, match="arms_by_task"):
            le.check_config({**BASE, "arms_by_task": bad, "out": str(tmp_path)})


def test_extra_overrides_reach_every_run_after_the_arms_own(tmp_path):
    extra = ["novice.outputscale_lower_bound=0.5", "+env.fast_render=true"]
    jobs = le.make_jobs(le.check_config({**BASE, "overrides": extra, "out": str(tmp_path)}))
    assert all(tuple(j.overrides[-2:]) == tuple(extra) for j in jobs)
    plain = le.make_jobs(le.check_config({**BASE, "out": str(tmp_path)}))
    assert all(tuple(a.overrides[:-2]) == tuple(b.overrides) for a, b in zip(jobs, plain))


def test_reused_rows_must_record_the_same_overrides(tmp_path):
    """A csv row records the benchmark overrides it ran with; reuse refuses one run with others, takes the rest."""
    jobs = le.make_jobs(le.check_config({**BASE, "arms": ["uncertainty", "random"], "out": str(tmp_path)}))
    job = next(j for j in jobs if j.key == "cartpole/random/b2/seed0")
    results = {"metric": "balanced_duration", "expert_labels": 2, "normalized_score": 0.5,
               "novice": {"mean_balanced_duration": 60.0}, "commit": "abc"}
    extra = ["+novice.mean_weight_prior_std=1.0"]
    le.write_csv([le.run_row(job, results, extra)], tmp_path / "with.csv")
    le.write_csv([le.run_row(job, results)], tmp_path / "without.csv")
    taken = le.reused_rows([tmp_path / "with.csv"], jobs, extra)
    assert list(taken) == [job.key] and taken[job.key]["normalized_score"] == 0.5
    assert le.unrecorded_overrides(taken) == 0
    with pytest.raises(ValueError, match=r"cartpole/random/b2/seed0.*mean_weight_prior_std.*overrides=\[\]"):
        le.reused_rows([tmp_path / "with.csv"], jobs, [])
    with pytest.raises(ValueError, match="without.csv"):
        le.reused_rows([tmp_path / "without.csv"], jobs, extra)
    # a csv written before the column: taken as it is, and counted for the warning
    rows = list(csv.DictReader(open(tmp_path / "without.csv")))
    with open(tmp_path / "old.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[c for c in rows[0] if c != "overrides"])
        writer.writeheader()
        writer.writerow({k: v for k, v in rows[0].items() if k != "overrides"})
    old = le.reused_rows([tmp_path / "old.csv"], jobs, extra)
    assert list(old) == [job.key] and le.unrecorded_overrides(old) == 1


def test_bad_benchmark_options_are_refused_naming_the_field(tmp_path):
    for change, field in (({"arms": ["uncertainty", "oracle"]}, "arms"), ({"arms": ["uncertainty"]}, "random arm"),
                          ({"tasks": ["atari"]}, "tasks"), ({"budgets": {"cartpole": [0, 4]}}, "budgets.cartpole"),
                          ({"seeds": 0}, "seeds"), ({"warmup_fraction": 1.0}, "warmup_fraction"),
                          ({"overrides": "novice.mean=constant"}, "overrides"), ({"overrides": ["novice"]}, "overrides"),
                          ({"overrides": ["collector.label_budget=3"]}, "collector.label_budget"),
                          ({"overrides": ["gate=always"]}, "sets gate")):
        with pytest.raises(ValueError, match=field):
            le.check_config({**BASE, **change, "out": str(tmp_path)})


def _rows(arm: str, scores: dict[int, list[float]]):
    return [{"task": "cartpole", "arm": arm, "budget": b, "seed": s, "expert_labels": b, "normalized_score": v}
            for b, values in scores.items() for s, v in enumerate(values)]


def test_the_paired_difference_against_random_is_signed_and_has_an_interval():
    cfg = {**BASE, "arms": ["uncertainty", "random"]}
    rows = _rows("uncertainty", {2: [0.6, 0.7, 0.8], 4: [0.9, 1.0, 0.95], 8: [1.0, 1.0, 1.0]})
    rows += _rows("random", {2: [0.2, 0.3, 0.1], 4: [0.5, 0.6, 0.4], 8: [0.9, 1.0, 0.8]})
    summary = le.summarize(rows, cfg)["cartpole"]
    versus = summary["uncertainty"]["area_vs_random"]
    assert versus["seeds"] == 3 and versus["mean"] > 0 and 0 < versus["ci95"][0] <= versus["mean"] <= versus["ci95"][1]
    assert summary["uncertainty"]["labels_to_target"] < 4 < summary["random"]["labels_to_target"] <= 8
    assert summary["random"]["budgets"][2]["score"] == pytest.approx(0.2)
    text = le.format_markdown({"cartpole": summary}, cfg, "# header")
    assert "| random |" in text and "(reference)" in text and "K=8" in text


def test_the_paired_interval_does_not_depend_on_the_order_the_rows_came_in():
    areas = {5: 0.9, 6: 0.2, 7: 0.7, 8: 1.0, 9: 0.4}
    reference = {s: 0.5 for s in areas}
    shuffled = {s: areas[s] for s in (8, 6, 9, 5, 7)}
    first, second = le.paired_difference(areas, reference), le.paired_difference(shuffled, reference)
    assert first == second and first["ci95"][0] < first["mean"] < first["ci95"][1]
    # the bootstrap draws by position: with the rows in another order an unsorted pairing gives another interval
    assert le.bootstrap_ci([areas[s] - 0.5 for s in shuffled]) != tuple(first["ci95"])


def test_every_arm_is_also_compared_with_the_paced_random_control_when_it_runs(tmp_path):
    cfg = {**BASE, "arms": ["uncertainty", "random", "random_paced"]}
    rows = _rows("uncertainty", {2: [0.6, 0.7, 0.8], 4: [0.9, 1.0, 0.95], 8: [1.0, 1.0, 1.0]})
    rows += _rows("random", {2: [0.2, 0.3, 0.1], 4: [0.5, 0.6, 0.4], 8: [0.9, 1.0, 0.8]})
    rows += _rows("random_paced", {2: [0.7, 0.8, 0.9], 4: [1.0, 1.0, 1.0], 8: [1.0, 1.0, 1.0]})
    summary = le.summarize(rows, cfg)["cartpole"]
    assert summary["uncertainty"]["area_vs_random"]["mean"] > 0 > summary["uncertainty"]["area_vs_random_paced"]["mean"]
    assert summary["random"]["area_vs_random_paced"]["mean"] < 0 and "area_vs_random_paced" not in summary["random_paced"]
    text = le.format_markdown({"cartpole": summary}, cfg, "# header")
    header = next(line for line in text.splitlines() if line.startswith("| arm |"))
    assert header.endswith("| vs random_paced |") and text.count("(reference)") == 2
    row = next(line for line in text.splitlines() if line.startswith("| random_paced |"))
    assert row.count("|") == header.count("|")
    # without the arm, the table keeps its columns
    plain = le.format_markdown({"cartpole": le.summarize(rows[:18], {**BASE, "arms": ["uncertainty", "random"]})["cartpole"]},
                               cfg, "# header")
    assert "vs random_paced" not in plain
    jobs = le.make_jobs(le.check_config({**BASE, "arms": ["random", "random_paced"], "out": str(tmp_path)}))
    paced = next(j for j in jobs if "/random_paced/" in j.key)
    assert "gate.pace=true" in paced.overrides and any(o.startswith("gate.rate=") for o in paced.overrides)


def test_the_committed_config_runs_the_paced_random_control_on_every_state_task(tmp_path):
    import yaml  # omegaconf's dependency

    cfg = yaml.safe_load((REPO / "recipes" / "label_efficiency" / "config.yaml").read_text())
    cfg.pop("hydra")
    checked = le.check_config({**cfg, "out": str(tmp_path)})
    assert set(checked["tasks"]) >= {"cartpole", "mountain_car", "cartpole_pixels"}
    for task in checked["tasks"]:
        arms = le.task_arms(checked, task)
        assert "random" in arms and set(arms) <= set(le.ARMS), (task, arms)
        # a pixel cell is minutes: the pixels keep their four arms, the state tasks spend the budget's count too
        assert ("random_paced" in arms) == (task not in le.PIXEL_TASKS), (task, arms)
    jobs = le.make_jobs(checked)
    expected = sum(len(le.task_arms(checked, t)) * len(checked["budgets"][t]) * checked["seeds"] for t in checked["tasks"])
    assert len(jobs) == expected == 1160  # README.md and docs/label_efficiency give this count
    assert sum("/random_paced/" in j.key for j in jobs) == 90


def test_the_run_time_of_each_task_is_summed_from_its_runs():
    rows = [{"task": "cartpole", "run_seconds": 30.0}, {"task": "cartpole", "run_seconds": 90.0},
            {"task": "mountain_car", "run_seconds": None}, {"task": "mountain_car", "run_seconds": 60.0}]
    parts = le.run_minutes(rows)
    assert parts == {"cartpole": {"minutes": 2.0, "runs": 2, "untimed": 0}, "mountain_car": {"minutes": 1.0, "runs": 2, "untimed": 1}}
    assert le.format_run_minutes(parts).endswith("cartpole 2.0 min (2 runs), mountain_car 1.0 min (2 runs, 1 untimed).")
    old = le.run_minutes([{"task": "cartpole", "run_seconds": None}])
    assert "cartpole not timed (1 runs" in le.format_run_minutes(old)


@pytest.mark.slow
def test_the_quick_benchmark_runs_every_arm_from_the_command_line(tmp_path):
    out = tmp_path / "le"
    proc = subprocess.run([sys.executable, str(REPO / "recipes/label_efficiency/label_efficiency.py"), "quick=true",
                           "tasks=[cartpole]", f"arms=[{','.join(le.ARMS)}]", "workers=2", f"out={out}"], cwd=REPO, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "label_efficiency.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["arm"] for r in rows} == set(le.ARMS) and len(rows) == len(le.ARMS) * 2
    for r in rows:
        assert int(r["expert_labels"]) <= int(r["budget"]) and r["task"] == "cartpole" and r["metric"] == "balanced_duration"
        assert math.isfinite(float(r["normalized_score"])) and float(r["run_seconds"]) > 0
    summary = json.loads((out / "label_efficiency.json").read_text())
    assert summary["run_minutes"]["cartpole"]["runs"] == len(rows) and summary["run_minutes"]["cartpole"]["untimed"] == 0
    # the baselines are evaluated once per (task, seed): every other cell read them from out/baselines
    cached = [json.loads(p.read_text())["baselines_cached"] for p in (out / "runs").rglob("results.json")]
    assert sum("expert" in c for c in cached) >= len(rows) - 2 and list((out / "baselines").glob("expert-*.json"))
    assert summary["runs"] == len(rows) and "area_vs_random" in summary["summary"]["cartpole"]["uncertainty"]
    assert (out / "figures" / "cartpole.png").stat().st_size > 1000
    assert "# Label efficiency" in (out / "label_efficiency.md").read_text()

    # verify=true re-runs committed cells from scratch: the same seed gives the same numbers
    again = tmp_path / "again"
    proc = subprocess.run([sys.executable, str(REPO / "recipes/label_efficiency/label_efficiency.py"), "verify=true",
                           "verify_cells=2", f"reference={out / 'label_efficiency.json'}", f"out={again}"], cwd=REPO,
                          capture_output=True, text=True, timeout=600, env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    report = json.loads((again / "verify" / "verify.json").read_text())
    assert len(report) == 2 and all(r["match"] for r in report.values()), report
