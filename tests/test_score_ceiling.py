"""The learned ceiling of a gate's score (torchrl_devdagger.evaluation.learned_ceiling) and its script."""
from __future__ import annotations

import json

import pytest
import torch

from builders import recipe_cfg, run_recipe  # noqa: F401  (puts recipes/ on the path)
from torchrl_devdagger.evaluation.learned_ceiling import plot_score_ceiling, previous_rows, score_ceiling


def test_previous_rows_moves_each_episode_one_step_and_repeats_its_first_row():
    values = torch.tensor([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [7.0, 70.0], [8.0, 80.0]])
    out = previous_rows(values, torch.tensor([4, 4, 4, 9, 9]))
    assert out.tolist() == [[1.0, 10.0], [1.0, 10.0], [2.0, 20.0], [7.0, 70.0], [7.0, 70.0]]
    assert values[1, 0] == 2.0  # the input is left as it was


def test_previous_rows_refuses_episodes_whose_rows_are_not_together():
    with pytest.raises(ValueError, match="not contiguous"):
        previous_rows(torch.zeros(4, 1), torch.tensor([0, 1, 0, 1]))


def _rows(n=3000, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=torch.float64)
    test = torch.arange(n) >= 2 * n // 3
    return x, test, g


def test_a_learnable_error_is_ranked_and_a_region_of_mistakes_captured_once_there_are_enough_labels():
    x, test, _ = _rows()
    error = (x[:, 0] - 0.5).abs() * 2 + 0.3 * x[:, 1]
    cost = torch.where((x[:, 0] > 0.85) & (x[:, 1] > 0.5), 1.0, 0.0).double()  # 7.5% of the rows, all the cost
    points = {(p["labelled"], p["target"]): p for p in score_ceiling(x, error, cost, test, sizes=[20, None], seed=1)}
    assert set(points) == {(20, "error"), (20, "cost"), (2000, "error"), (2000, "cost")}
    assert points[(2000, "error")]["spearman"] > 0.9
    assert points[(2000, "cost")]["capture"] > 0.9  # chance: 0.2
    assert points[(20, "error")]["spearman"] < points[(2000, "error")]["spearman"]


def test_an_error_that_the_inputs_do_not_determine_cannot_be_ranked():
    x, test, g = _rows(seed=3)
    error = torch.rand(x.shape[0], generator=g, dtype=torch.float64)
    cost = (torch.rand(x.shape[0], generator=g) < 0.15).double()
    for p in score_ceiling(x, error, cost, test, sizes=[None]):
        assert abs(p["spearman"]) < 0.1
        assert abs(p["capture"] - 0.2) < 0.08


def test_the_ceiling_is_the_same_for_the_same_seed_and_refuses_bad_data():
    x, test, _ = _rows(n=600)
    error, cost = x[:, 0], (x[:, 1] > 0.9).double()
    assert score_ceiling(x, error, cost, test, sizes=[50], seed=4) == score_ceiling(x, error, cost, test, sizes=[50], seed=4)
    bad = x.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="inputs holds non-finite"):
        score_ceiling(bad, error, cost, test)
    with pytest.raises(ValueError, match="non-negative"):
        score_ceiling(x, error, -cost - 1, test)
    with pytest.raises(ValueError, match="each side needs at least 2"):
        score_ceiling(x, error, cost, torch.ones(600, dtype=torch.bool))
    with pytest.raises(ValueError, match="cost has 5 rows"):
        score_ceiling(x, error, cost[:5], test)


def test_the_figure_draws_the_learned_curve_and_the_label_free_scores(tmp_path):
    x, test, _ = _rows(n=600)
    points = score_ceiling(x, x[:, 0], (x[:, 0] > 0.9).double(), test, sizes=[20, None])
    runs = {f"s{i}": {"points": points, "labels": 20, "label_free": {"std": {"spearman": 0.1, "capture": 0.2 + 0.1 * i}}}
            for i in range(3)}
    path = plot_score_ceiling(runs, tmp_path / "ceiling.png")
    assert path.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no runs"):
        plot_score_ceiling({}, tmp_path / "none.png")


@pytest.mark.slow
def test_the_script_measures_a_finished_run_and_refuses_a_folder_without_one(tmp_path):
    import score_ceiling as script

    run_dir = tmp_path / "run"
    run_recipe(recipe_cfg(), run_dir)  # a state novice, 60 steps
    out = tmp_path / "out"
    script.main([str(run_dir), "--episodes", "5", "--test-episodes", "2", "--sizes", "20,all", "--out", str(out)])
    report = json.loads((out / "score_ceiling.json").read_text())
    (run,) = report["runs"]
    assert run["inputs"] == "state"  # a state novice reads the state now
    assert [(p["labelled"], p["target"]) for p in run["points"]][:2] == [(20, "error"), (20, "cost")]
    assert run["points"][2]["labelled"] == run["rows"] - run["test_rows"] > 20
    assert run["oracle"]["|error| itself"]["spearman"] == 1.0
    assert set(run["label_free"]) == {"the gate's std", "P(wrong action)", "margin -|loc|"}
    assert (out / "score_ceiling.png").is_file()
    with pytest.raises(SystemExit, match="no results.json"):
        script.main([str(tmp_path / "empty"), "--out", str(out)])
    with pytest.raises(SystemExit, match="--test-episodes=5 is not allowed"):
        script.main([str(run_dir), "--episodes", "5", "--test-episodes", "5"])
    with pytest.raises(SystemExit, match="'1' is not allowed"):
        script.main([str(run_dir), "--sizes", "1,all"])
