"""The recipes, end to end with tiny overrides, and their config checks (kill-and-resume: test_kill_resume.py)."""
from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from builders import recipe_cfg, run_recipe, run_script
from torchrl_devdagger.modules import GPPolicy


def _config(**changes):
    cfg = {
        "seed": 0,
        "protocol": {"name": "paper", "max_steps": 100, "eval_random_action_prob": 0.2, "eval_episodes": 2,
                     "train_frames": 60, "bc_demo_steps": 30},
        "novice": {"kind": "gp", "features": "paper", "mean": "constant", "mirror": False},
        "gate": {"name": "uncertainty", "alpha": 0.7, "std": "predictive"},
        "collector": {"total_frames": None, "refit_every": 30, "execute_expert": True},
        "task": {"name": "cartpole", "env": {"id": "CartPole-v1"}},
        "env": {},
        "expert": {"name": "pid"},
        "dataset": {"max_size": 500, "label_mode": "expert"},
        "logger": {"backend": "none"},
        "progress": False,
    }
    for dotted, value in changes.items():
        *parents, leaf = dotted.split("__")
        node = cfg
        for p in parents:
            node = node[p]
        node[leaf] = value
    return cfg


@pytest.mark.parametrize(
    "change,field",
    [
        ({"gate__alpha": 0.0}, "gate.alpha"),
        ({"gate__alpha": -0.5}, "gate.alpha"),
        ({"collector__refit_every": 0}, "collector.refit_every"),
        ({"gate__name": "ensemble"}, "gate.name"),
        ({"env__name": "Pendulum-v1"}, "env.name"),
        ({"task__expert": "pendulum_swingup"}, "task.expert"),
        ({"task__metric": "speed"}, "task.metric"),
        ({"protocol__name": "table9"}, "protocol.name"),
        ({"expert__name": "mpc"}, "expert.name"),
        ({"novice__kind": "svm"}, "novice.kind"),
    ],
)
def test_config_errors_fail_before_any_work(tmp_path, change, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        run_recipe(_config(**change), tmp_path / "run")
    assert not (tmp_path / "run").exists(), "nothing should be written for a bad config"


@pytest.mark.slow
def test_run_recipe_in_process_writes_results(tmp_path):
    results = run_recipe(_config(), tmp_path)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["expert_labels"] == results["expert_labels"] > 0
    for name in ("novice", "expert", "random"):
        assert len(on_disk[name]["episode_lengths"]) == 2
        assert 0 < on_disk[name]["mean_balanced_duration"] <= 100
    assert on_disk["train"]["frames"] == 60
    assert set(on_disk["eval_seeds"]).isdisjoint({0})
    novice = GPPolicy.load(tmp_path / "novice.pt")
    assert novice.n_data == results["expert_labels"]
    td = novice(TensorDict(observation=torch.tensor([[0.0, 0.0, 0.05, 0.0]]), batch_size=[1]))
    assert int(td["action"]) == 1  # leaning right: push right, as the PID does


@pytest.mark.slow
@pytest.mark.parametrize("recipe,extra", [
    ("devdagger", ["collector.total_frames=90"]),
    ("dagger", ["collector.total_frames=90", "gate.gamma=0.99"]),
    ("bc", ["protocol.bc_demo_steps=60"]),
    ("bc", ["protocol.bc_demo_steps=60", "novice=mlp", "novice.epochs=50"]),
])
def test_recipe_end_to_end(tmp_path, recipe, extra):
    proc = run_script(recipe, tmp_path, *extra)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert {"expert_labels", "novice", "expert", "random"} <= set(results)
    for name in ("novice", "expert", "random"):
        assert {"mean_balanced_duration", "ci95", "episode_lengths"} <= set(results[name])
    assert "balanced duration" in proc.stdout
    assert (tmp_path / "novice.pt").exists() and (tmp_path / "logs").exists()
    if recipe == "dagger":
        assert results["expert_labels"] == 90, "vanilla DAgger labels every visited state"
    if recipe == "bc":
        assert results["expert_labels"] == 60 and results["train"]["expert_steps"] == 60


def test_tensorboard_logger_writes_the_runs_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    base = ("protocol=paper", "protocol.eval_episodes=2", "diagnostics.episodes=0", "progress=false")
    cfg = recipe_cfg("logger=tensorboard", "collector.total_frames=60", base=base)
    results = run_recipe(cfg, tmp_path)
    events = sorted((tmp_path / "logs").rglob("events.out.tfevents.*"))
    assert events, "no tensorboard event file under logs/"
    tags = set()
    for path in events:
        accumulator = EventAccumulator(str(path.parent))
        accumulator.Reload()
        tags |= set(accumulator.Tags()["scalars"])
    assert "eval/novice_balanced_duration" in tags
    accumulator = EventAccumulator(str(events[0].parent))
    accumulator.Reload()
    [event] = accumulator.Scalars("eval/novice_balanced_duration")
    assert event.value == pytest.approx(results["novice"]["mean_balanced_duration"])
