"""Comparison tables: a row's paired random control at the gate's label count, seed by seed (recipes/tables.py, jobs.py)."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from builders import CONF
from jobs import Job, count_overrides, run_jobs
from tables import Row, format_table_markdown, make_table_jobs, paired_t_interval, run_dir_of, run_table, write_table

TINY = ("protocol=paper", "protocol.train_frames=60", "protocol.eval_episodes=2", "diagnostics.episodes=0")


def test_count_overrides_give_a_paced_random_gate_the_runs_count_warm_up_and_rate():
    run = {"expert_labels": 57, "forced_labels": 14, "train": {"frames": 1000, "warmup_steps": 20}}  # 6 warm-up labels the rule wanted
    budget, warmup, rate = count_overrides(run)
    assert budget == "collector.label_budget=57" and warmup == "gate.warmup_steps=20"
    # the rate over the post-warm-up steps asks the gated labels: warm-up plus rate * steps is the count
    assert 20 + float(rate.split("=")[1]) * (1000 - 20) == pytest.approx(57, abs=1e-3)
    assert count_overrides({"expert_labels": 20, "forced_labels": 20, "train": {"frames": 1000, "warmup_steps": 20}})[2] == \
        "gate.rate=0.001"  # a gate that asked nothing after its warm-up: the smallest rate the paced gate starts from


def test_paired_t_interval_matches_scipy():
    from scipy import stats

    d = [3.1, -1.2, 4.4, 0.5, 2.0]
    r = paired_t_interval(d)
    low, high = stats.t.interval(0.95, len(d) - 1, loc=sum(d) / len(d), scale=stats.sem(d))
    assert r["mean"] == pytest.approx(sum(d) / 5) and r["ci95"] == pytest.approx([low, high]) and r["seeds"] == 5
    assert all(math.isnan(x) for x in paired_t_interval([2.0])["ci95"])
    with pytest.raises(ValueError, match="share no seed"):
        paired_t_interval([])


def _fake(run_dir, lengths, labels, *, forced=20, frames=1000, calibration=None):
    run_dir.mkdir(parents=True)
    (run_dir / "results.json").write_text(json.dumps({
        "expert_labels": labels, "forced_labels": forced, "novice": {"episode_lengths": lengths},
        "expert": {"episode_lengths": [100, 100]}, "random": {"episode_lengths": [20, 22]},
        "train": {"frames": frames, "warmup_steps": forced, "query_rate": labels / frames, "wall_seconds": 90.0},
        "calibration": calibration or {},
    }))


ROWS = {
    "gate": Row("the gate", "devdagger", ("env.from_pixels=true",)),
    "gate_random": Row("its random control", "devdagger", ("env.from_pixels=true", "gate=random", "gate.pace=true"), control_of="gate"),
    "other": Row("another gate", "devdagger", ("gate=decision",)),
}


def test_a_control_row_reports_its_gate_row_minus_itself_paired_by_seed(tmp_path):
    scores = {"gate": {0: [90, 100], 1: [60, 80], 2: [100, 100]}, "gate_random": {0: [80, 80], 1: [70, 70], 2: [95, 99]}}
    for job in make_table_jobs(ROWS, ["gate", "gate_random"], protocol="paper", seeds=range(3), runs=tmp_path):
        name, seed = job.group, job.seed
        _fake(Path(job.run_dir), scores[name][seed], 40 + seed,
              calibration={"spearman_std_error": 0.1 * (seed + 1), "capture_at_20": 0.3})
        assert (job.count_from == f"gate/seed{seed}") == (name == "gate_random")
    gate, control = run_table(ROWS, ["gate", "gate_random"], protocol="paper", seeds=range(3), runs=tmp_path, progress=False)
    per_seed = [sum(scores["gate"][s]) / 2 - sum(scores["gate_random"][s]) / 2 for s in range(3)]
    assert gate.versus is None and control.versus["differences"] == pytest.approx(per_seed)
    assert control.versus["mean"] == pytest.approx(sum(per_seed) / 3)
    assert control.versus["ci95"] == pytest.approx(paired_t_interval(per_seed)["ci95"])
    text = format_table_markdown([gate, control], header="h", calibration=True)
    low, high = control.versus["ci95"]
    assert f"{control.versus['mean']:+.1f} [{low:+.1f}, {high:+.1f}]" in text and "gate row minus this control" in text
    assert "| 0.30 / - |" in text  # capture@20 of the std; P(wrong action) not measured
    write_table([gate, control], text, tmp_path / "t.md")
    saved = json.loads((tmp_path / "t.json").read_text())
    assert saved[1]["versus"]["differences"] == pytest.approx(per_seed) and saved[0]["labels_per_seed"] == [40, 41, 42]


def test_table_rows_are_checked_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match=r"gate_random is the paired control of 'gate'.*add it to --rows"):
        make_table_jobs(ROWS, ["gate_random"], protocol="paper", seeds=range(1), runs=tmp_path)
    with pytest.raises(ValueError, match="unknown row 'nope'"):
        make_table_jobs(ROWS, ["nope"], protocol="paper", seeds=range(1), runs=tmp_path)
    job = Job("c/0", "c", 0, str(tmp_path / "c0"), "devdagger", TINY, count_from="missing/0")
    with pytest.raises(ValueError, match="spends the label count of 'missing/0'"):
        run_jobs([job], conf=CONF, workers=1, progress=False)
    assert not (tmp_path / "c0").exists()
    bad = {"bad": Row("a bad row", "devdagger", (*TINY[1:], "gate.alpha=-1"))}
    with pytest.raises(RuntimeError, match=r"(?s)bad/seed0 \(.*run\.log\):\n.*gate\.alpha=-1\.0 is not allowed"):
        run_table(bad, ["bad"], protocol="paper", seeds=range(1), runs=tmp_path, progress=False)
    # the folder names carry the row's overrides (not the derived budget), so a finished table is found again
    assert run_dir_of(ROWS["gate"], 3, tmp_path).name == "devdagger_env.from_pixels-true_seed3"


@pytest.mark.slow
def test_a_count_from_job_spends_its_references_label_count_and_warm_up(tmp_path):
    gate = Job("dev/0", "dev", 0, str(tmp_path / "dev0"), "devdagger", (*TINY, "gate.warmup_steps=10", "gate.alpha=0.3"))
    control = Job("ctl/0", "ctl", 0, str(tmp_path / "ctl0"), "devdagger", (*TINY, "gate=random", "gate.pace=true",
                                                                               "gate.warmup_steps=0"), count_from="dev/0")
    bad = Job("bad/0", "bad", 0, str(tmp_path / "bad0"), "devdagger", (*TINY, "gate.alpha=-1"))
    orphan = Job("orphan/0", "orphan", 0, str(tmp_path / "orphan0"), "devdagger", (*TINY, "gate=random", "gate.pace=true"),
                 count_from="bad/0")
    outcomes = run_jobs([gate, control, bad, orphan], conf=CONF, workers=1, progress=False)
    dev, ctl = outcomes["dev/0"].results, outcomes["ctl/0"].results
    assert dev["expert_labels"] > 10  # the gate asked beyond its 10-step warm-up
    assert ctl["expert_labels"] == dev["expert_labels"]
    assert ctl["train"]["warmup_steps"] == 10  # the reference's warm-up replaced the row's own
    recorded = json.loads((tmp_path / "ctl0" / "job.json").read_text())["overrides"]
    assert f"collector.label_budget={dev['expert_labels']}" in recorded and "gate.warmup_steps=0" not in recorded
    assert "bad/0, which failed" in outcomes["orphan/0"].error and not (tmp_path / "orphan0").exists()
    again = run_jobs([gate, control], conf=CONF, workers=1, progress=False)
    assert all(o.reused for o in again.values())  # the derived budget, warm-up and rate are not compared
    assert again["ctl/0"].results["novice"]["episode_lengths"] == ctl["novice"]["episode_lengths"]


def test_every_visual_table_row_composes_and_each_control_runs_its_gate_rows_novice():
    from builders import compose
    from torchrl_devdagger.config import RecipeConfig
    from visual_table import ROWS as VISUAL

    fake = {"expert_labels": 60, "forced_labels": 20, "train": {"frames": 1000, "warmup_steps": 20}}
    controls = 0
    for key, row in VISUAL.items():
        overrides = ["protocol=paper", *row.overrides]
        if row.control_of is not None:
            controls += 1
            reference = VISUAL[row.control_of]
            assert [o for o in row.overrides if not o.startswith("gate")] == \
                [o for o in reference.overrides if not o.startswith("gate")], key  # the same novice and collection
            overrides += count_overrides(fake)
        cfg = RecipeConfig.from_dict(compose(row.recipe, overrides))
        assert cfg.env.from_pixels, key
        if row.control_of is not None:
            assert (cfg.gate.name, cfg.gate.pace, cfg.collector.label_budget, cfg.gate.warmup_steps) == ("random", True, 60, 20), key
        else:
            assert cfg.gate.name != "random", key
    assert controls >= 7
