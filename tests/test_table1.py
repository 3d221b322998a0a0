"""The Table 1 reproduction: job runner, learning curves, table config, figures, and the quick mode end to end."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from builders import CONF, compose, run_recipe
from jobs import Job, gated_query_rate, run_jobs
from torchrl_devdagger.config import EvaluationConfig
from torchrl_devdagger.evaluation.curve import curve_frames

ROOT = Path(__file__).resolve().parent.parent
TABLE1 = ROOT / "recipes" / "table1"
TINY = ("protocol=paper", "protocol.train_frames=60", "protocol.eval_episodes=2", "diagnostics.episodes=0")


def _table1_utils():
    sys.path.insert(0, str(TABLE1))
    try:
        import utils  # recipes/table1/utils.py
    finally:
        sys.path.remove(str(TABLE1))
    return utils


# ---------------------------------------------------------------- learning curve
def test_curve_frames_round_up_to_batch_ends_and_drop_the_final_point():
    assert curve_frames([0.02, 0.05, 0.1, 1.0], 1000, 10) == [20, 50, 100]
    assert curve_frames([0.015, 0.016], 1000, 10) == [20]  # both fall on the same batch end
    with pytest.raises(ValueError, match="curve_points"):
        curve_frames([0.0], 1000, 10)


def test_evaluation_options_are_checked():
    assert EvaluationConfig.from_dict(None).to_dict() == {"baselines": True, "curve_points": [0.25, 0.5], "curve_episodes": 5,
                                                          "figures": True, "baseline_cache": None}
    with pytest.raises(ValueError, match="evaluation.curve_points"):
        EvaluationConfig.from_dict({"curve_points": [1.5]})
    with pytest.raises(ValueError, match="evaluation.baselines"):
        EvaluationConfig.from_dict({"baselines": "yes"})
    with pytest.raises(ValueError, match="curve_epsiodes"):
        EvaluationConfig.from_dict({"curve_epsiodes": 3})


@pytest.mark.slow
def test_learning_curve_does_not_change_the_run(tmp_path):
    """Evaluating during training (own envs, forked RNG) leaves labels, episodes and the final novice as they were."""
    def run(name, extra):
        cfg = compose("devdagger", [*TINY, "gate=random", "gate.rate=0.3", "collector.random_action_prob=0.2",
                                    "collector.refit_every=10", "progress=false", "logger=none", *extra])
        return run_recipe(cfg, tmp_path / name)

    plain = run("plain", ["evaluation.curve_points=[]"])
    curved = run("curved", ["evaluation.curve_points=[0.2,0.5]", "evaluation.curve_episodes=2", "evaluation.baselines=false"])
    assert curved["expert_labels"] == plain["expert_labels"]
    assert curved["train"]["episode_lengths"] == plain["train"]["episode_lengths"]
    assert curved["novice"]["episode_lengths"] == plain["novice"]["episode_lengths"]
    assert "expert" in plain and "expert" not in curved
    points = curved["curve"]
    assert [p["frames"] for p in points] == [20, 30, 60]  # 0.2 and 0.5 of 60 steps, on 10-step batch ends
    assert points[-1]["episodes"] == 2 and points[0]["episodes"] == 2
    assert [p["expert_labels"] for p in points] == sorted(p["expert_labels"] for p in points)


# ---------------------------------------------------------------- job runner
def test_gated_query_rate_leaves_the_warm_up_out():
    runs = [{"expert_labels": 30, "forced_labels": 20, "train": {"frames": 1000, "warmup_steps": 20}},
            {"expert_labels": 10, "forced_labels": 0, "train": {"frames": 1000}}]
    assert gated_query_rate(runs) == pytest.approx((10 / 980 + 10 / 1000) / 2)


@pytest.mark.slow
def test_run_jobs_reuses_results_passes_rates_and_survives_a_failing_job(tmp_path):
    jobs = [
        Job("dev/0", "dev", 0, str(tmp_path / "dev0"), "devdagger", TINY),
        Job("bad/0", "bad", 0, str(tmp_path / "bad0"), "devdagger", (*TINY, "gate.alpha=-1")),
        Job("rand/0", "rand", 0, str(tmp_path / "rand0"), "devdagger", (*TINY, "gate=random"), rate_from="dev"),
        Job("expert/0", "expert", 0, str(tmp_path / "expert0"), None, TINY, baseline="expert"),
    ]
    outcomes = run_jobs(jobs, conf=CONF, workers=1, progress=False)
    assert "gate.alpha" in outcomes["bad/0"].error and outcomes["bad/0"].results is None
    dev, rand, expert = (outcomes[k].results for k in ("dev/0", "rand/0", "expert/0"))
    assert dev["train"]["frames"] == 60 and len(dev["novice"]["episode_lengths"]) == 2
    assert expert["baseline"] == "expert" and expert["eval_seeds"] == dev["eval_seeds"]
    assert rand is not None and outcomes["rand/0"].job.overrides[-1].startswith("gate.rate=")
    assert not (tmp_path / "dev0" / "checkpoint").exists()  # removed once the run finished
    again = run_jobs(jobs[:1] + jobs[2:], conf=CONF, workers=1, progress=False)
    assert all(o.reused for o in again.values())  # the random run's recorded gate.rate is its group's, not compared
    assert again["dev/0"].results == dev and again["rand/0"].results["commit"] == rand["commit"]
    assert json.loads((tmp_path / "dev0" / "job.json").read_text())["overrides"] == list(TINY)
    other = Job("dev/0", "dev", 0, str(tmp_path / "dev0"), "devdagger", (*TINY, "novice.initial_noise=0.5"))
    with pytest.raises(ValueError, match=r"dev0 holds a run of another setting.*'novice.initial_noise=0.5'"):
        run_jobs([other], conf=CONF, workers=1, progress=False)
    assert (tmp_path / "dev0" / "results.json").exists()  # refused, nothing touched
    with pytest.raises(ValueError, match="duplicate"):
        run_jobs(jobs[:1] * 2, conf=CONF, workers=1, progress=False)
    with pytest.raises(ValueError, match="no jobs"):
        run_jobs(jobs[2:3], conf=CONF, workers=1, progress=False)


def test_run_jobs_checks_a_record_before_reusing_and_resuming(tmp_path):
    from jobs import run_job

    finished = tmp_path / "finished"
    finished.mkdir()
    (finished / "results.json").write_text(json.dumps({"marker": 1}))
    job = Job("a/0", "a", 0, str(finished), "devdagger", TINY)
    assert run_jobs([job], conf=CONF, workers=1, progress=False)["a/0"].results == {"marker": 1}  # no record: as before
    (finished / "job.json").write_text(json.dumps({"recipe": "bc", "baseline": None, "overrides": list(TINY)}))
    with pytest.raises(ValueError, match="recipe='bc'.*recipe='devdagger'"):
        run_jobs([job], conf=CONF, workers=1, progress=False)
    killed = tmp_path / "killed"  # a half-done run (no results.json yet) is not resumed with other overrides either
    killed.mkdir()
    (killed / "job.json").write_text(json.dumps({"recipe": "devdagger", "baseline": None, "overrides": ["gate=random"]}))
    with pytest.raises(ValueError, match=r"only there \['gate=random'\]"):
        run_job(Job("k/0", "k", 0, str(killed), "devdagger", TINY), CONF)
    (killed / "job.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read"):
        run_job(Job("k/0", "k", 0, str(killed), "devdagger", TINY), CONF)


# ---------------------------------------------------------------- table config
def test_table_config_is_checked_before_any_run(tmp_path):
    utils = _table1_utils()
    base = {"protocol": "both", "extra_protocol": "paper", "methods": ["state_devdagger"], "extra_methods": ["state_random_gate"],
            "seeds": 2, "extra_seeds": 1, "first_seed": 0, "workers": 1, "threads": 1, "curve_episodes": 5, "trials": None,
            "curve_points": [0.1], "out": str(tmp_path)}
    table = utils.check_table_config(base)
    jobs = utils.make_jobs(table)
    assert [j.key for j in jobs] == ["paper/state_devdagger/seed0", "paper/state_devdagger/seed1", "standard/state_devdagger/seed0",
                                     "standard/state_devdagger/seed1", "paper/state_random_gate/seed0"]
    assert jobs[-1].rate_from == "paper/state_devdagger" and "evaluation.curve_points=[0.1]" in jobs[0].overrides
    for field, value, match in (("protocol", "papers", "protocol='papers'"), ("methods", ["state_dagger"], "unknown method"),
                                ("seeds", 0, "seeds=0"), ("curve_points", [2.0], "curve_points"), ("device", "tpu", "device")):
        with pytest.raises(ValueError, match=match):
            utils.check_table_config({**base, field: value})
    with pytest.raises(ValueError, match="takes its query rate from state_devdagger"):
        utils.make_jobs(utils.check_table_config({**base, "methods": ["state_il"]}))
    quick = utils.check_table_config({**base, "quick": True})
    assert quick["seeds"] == 1 and quick["trials"] == 2


def test_learning_curve_and_query_rate_figures(tmp_path):
    from torchrl_devdagger.evaluation import plot_learning_curves, plot_query_rates

    path = plot_learning_curves({"State-based DevDAgger": [(20, 90.0), (21, 97.0)], "Visual IL": [(1000, 70.0)]},
                                tmp_path / "curves.png", reference={"PID expert": 97.0})
    assert path.stat().st_size > 10_000
    series = {"State-based DevDAgger": {"steps": [10, 20, 30], "rate": [1.0, 0.5, 0.0], "threshold": [float("nan"), 1e-3, 1e-3]}}
    assert plot_query_rates(series, tmp_path / "rate.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="non-finite"):
        plot_learning_curves({"x": [(1, float("nan"))]}, tmp_path / "bad.png")


# ---------------------------------------------------------------- the command, quick mode
@pytest.mark.slow
def test_table1_quick_mode_end_to_end(tmp_path):
    """`python recipes/table1/table1.py quick=true` writes both tables, the CSV of every trial and the figures."""
    out = tmp_path / "table1"
    command = [sys.executable, str(TABLE1 / "table1.py"), "quick=true", f"out={out}", "workers=2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy"}
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    text = (out / "table1.md").read_text()
    utils = _table1_utils()
    for name in ("state_il", "state_devdagger", "visual_il", "visual_dagger_0.995", "visual_dagger_0.999", "visual_devdagger"):
        title = utils.METHODS[name].title
        assert text.count(f"| {title} |") == 2, name  # paper and standard protocol
    assert "67.1 with 200" in text and "43.15 with 613.3" in text and "beyond the paper" in text
    with open(out / "table1.csv") as f:
        trials = list(csv.DictReader(f))
    summary = json.loads((out / "table1.json").read_text())
    assert len(trials) == sum(r["episodes"] for r in summary) and all(r["failed"] == 0 for r in summary)
    assert {t["protocol"] for t in trials} == {"paper", "standard"}
    for figure in ("fig5_state_uncertainty.png", "fig7_visual_latent_space.png", "learning_curves_paper.png",
                   "query_rate_paper.png", "learning_curves_standard.png"):
        assert (out / "figures" / figure).stat().st_size > 10_000, figure
    # a second run reuses every finished run
    again = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    runs = sum(r["runs"] for r in summary)
    assert again.returncode == 0 and f"{runs} runs ({runs} reused)" in (out / "table1.md").read_text()
