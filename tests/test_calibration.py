"""Tests of the calibration figures, held-out state collection and plots (torchrl_devdagger.evaluation)."""
from __future__ import annotations

import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest
import torch
from tensordict import TensorDict

from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.evaluation.calibration import capture_at, mistake_costs
from torchrl_devdagger.evaluation import (
    auroc,
    calibration_report,
    collect_heldout_states,
    coverage,
    format_calibration,
    nearest_neighbour_distance,
    plot_calibration,
    plot_latent_space,
    plot_uncertainty_map,
    project_2d,
    rankdata,
    spearman,
)
from torchrl_devdagger.experts import PIDExpert
from torchrl_devdagger.factories import make_feature
from torchrl_devdagger.modules import GPPolicy

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _make_env(seed: int):
    return make_cartpole_env(max_steps=100, seed=seed)


@pytest.fixture(scope="module")
def state_novice():
    """A paper-feature GP fitted on 2 noisy expert episodes, and held-out states from 4 other seeds."""
    torch.manual_seed(0)
    train = collect_heldout_states(_make_env, [0, 1], 100, expert=PIDExpert())
    heldout = collect_heldout_states(_make_env, [100, 101, 102, 103], 100, expert=PIDExpert())
    policy = GPPolicy(2, 1, feature=make_feature("paper"), obs_shape=(4,))
    policy.set_data(train["observation"], train["expert_action"])
    assert policy.fit().success
    return policy, train, heldout


# ------------------------------------------------------------------ rank statistics
def test_rankdata_average_ties():
    x = torch.tensor([3.0, 1.0, 3.0, 2.0, 3.0])
    assert rankdata(x).tolist() == [4.0, 1.0, 4.0, 2.0, 4.0]


def test_spearman_known_cases():
    x = torch.arange(10.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    # hand computed: ranks x = 1,2,3,4 ; y = 1, 2.5, 2.5, 4 -> r = 4.5 / sqrt(5 * 4.5)
    assert spearman(torch.tensor([1.0, 2, 3, 4]), torch.tensor([0.0, 5, 5, 9])) == pytest.approx(4.5 / math.sqrt(22.5))
    assert math.isnan(spearman(x, torch.ones(10)))


def test_spearman_and_auroc_match_scipy_sklearn():
    stats = pytest.importorskip("scipy.stats")
    metrics = pytest.importorskip("sklearn.metrics")
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 8, (200,), generator=g).double()  # many ties
    y = x + torch.randn(200, generator=g, dtype=torch.float64) * 3
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x.numpy(), y.numpy()).statistic, abs=1e-12)
    labels = torch.rand(200, generator=g) < 0.4
    scores = torch.round(y)  # ties again
    assert auroc(scores, labels) == pytest.approx(metrics.roc_auc_score(labels.numpy(), scores.numpy()), abs=1e-12)


def test_auroc_known_cases():
    assert auroc(torch.tensor([0.1, 0.2, 0.8, 0.9]), torch.tensor([0, 0, 1, 1])) == 1.0
    assert auroc(torch.tensor([0.9, 0.8, 0.2, 0.1]), torch.tensor([0, 0, 1, 1])) == 0.0
    assert auroc(torch.tensor([0.5, 0.5, 0.5, 0.5]), torch.tensor([0, 1, 0, 1])) == 0.5
    # pairs (pos, neg): (0.35, 0.1) win, (0.35, 0.4) loss, (0.8, *) 2 wins -> 3 / 4
    assert auroc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([False, False, True, True])) == 0.75
    with pytest.raises(ValueError, match="at least one of each"):
        auroc(torch.tensor([0.1, 0.2]), torch.tensor([1, 1]))


def test_rank_statistics_invariant_to_monotone_transforms():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(100, generator=g, dtype=torch.float64) + 0.1
    y = x + 0.3 * torch.rand(100, generator=g, dtype=torch.float64)
    labels = y > y.median()
    assert spearman(torch.log(x), torch.exp(3 * y)) == pytest.approx(spearman(x, y), abs=1e-12)
    assert auroc(x**3 + 7, labels) == pytest.approx(auroc(x, labels), abs=1e-12)


def test_coverage_of_calibrated_gaussian():
    g = torch.Generator().manual_seed(2)
    std = torch.rand(20000, generator=g, dtype=torch.float64) * 2 + 0.1
    error = torch.randn(20000, generator=g, dtype=torch.float64) * std
    assert coverage(error, std, 1.0) == pytest.approx(0.683, abs=0.015)
    assert coverage(error, std, 2.0) == pytest.approx(0.954, abs=0.01)


def test_nearest_neighbour_distance():
    ref = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    q = torch.tensor([[0.0, 1.0], [3.0, 4.0], [6.0, 8.0]])
    assert nearest_neighbour_distance(q, ref).tolist() == [1.0, 0.0, 5.0]


@pytest.mark.parametrize(
    "call",
    [
        lambda: spearman(torch.tensor([1.0, float("nan")]), torch.tensor([1.0, 2.0])),
        lambda: auroc(torch.tensor([0.1, float("inf")]), torch.tensor([0, 1])),
        lambda: coverage(torch.tensor([float("nan")]), torch.ones(1)),
        lambda: nearest_neighbour_distance(torch.tensor([[float("nan"), 0.0]]), torch.zeros(1, 2)),
        lambda: plot_calibration(torch.tensor([1.0, float("nan")]), torch.ones(2), "/nonexistent/x.png"),
        lambda: plot_latent_space(torch.tensor([[0.0, float("inf")]]), torch.zeros(1, 4), "/nonexistent/x.png"),
    ],
)
def test_non_finite_inputs_are_refused(call):
    with pytest.raises(ValueError, match="non-finite"):
        call()


# ------------------------------------------------------------------ held-out collection
def test_heldout_deterministic_and_labels_match_fresh_pid():
    a = collect_heldout_states(_make_env, [7, 8], 100, expert=PIDExpert(), behaviour_random_prob=0.3)
    b = collect_heldout_states(_make_env, [7, 8], 100, expert=PIDExpert(), behaviour_random_prob=0.3)
    assert a.shape == b.shape and bool((a == b).all())
    assert a["random_action"].any() and not a["random_action"].all()
    assert set(a["episode"].tolist()) == {0, 1}
    # a fresh PID fed the recorded episodes step by step gives the same labels
    pid = PIDExpert()
    for e in range(2):
        rows = a[a["episode"] == e]
        assert rows["step_count"][0].item() == 0
        pid.reset()
        for t in range(rows.shape[0]):
            td = pid(TensorDict(observation=rows["observation"][t], step_count=rows["step_count"][t], batch_size=[]))
            assert td["expert_action"].item() == pytest.approx(rows["expert_action"][t].item(), abs=1e-7)
    # the executed action is the expert's sign wherever it was not replaced
    kept = ~a["random_action"].squeeze(-1)
    assert torch.equal(a["action"][kept], (a["expert_action"][kept, 0] > 0).long())
    c = collect_heldout_states(_make_env, [7, 8], 100, expert=PIDExpert(), behaviour_random_prob=0.0)
    assert not c["random_action"].any()
    with pytest.raises(ValueError, match="behaviour_random_prob"):
        collect_heldout_states(_make_env, [7], 100, expert=PIDExpert(), behaviour_random_prob=1.5)
    with pytest.raises(ValueError, match="seeds"):
        collect_heldout_states(_make_env, [], 100, expert=PIDExpert())


# ------------------------------------------------------------------ calibration report on a real state GP
def test_calibration_report_state_gp(state_novice):
    policy, train, heldout = state_novice
    report = calibration_report(policy, heldout, train_states=train["observation"])
    assert report["n"] == heldout.shape[0]
    for key in ("spearman_std_error", "auroc_far_near", "coverage_1sigma", "coverage_2sigma",
                "mean_abs_error", "mean_std", "near_threshold", "far_threshold"):
        assert math.isfinite(report[key]), key
    assert report["auroc_far_near"] > 0.6
    assert report["near_threshold"] < report["far_threshold"]
    assert report["n_near"] > 0 and report["n_far"] > 0
    assert 0.0 <= report["coverage_1sigma"] <= report["coverage_2sigma"] <= 1.0
    assert report["std"] == "scale"
    assert report["mistakes"] == round((1 - report["action_agreement"]) * report["n"])
    for key in ("capture_at_10", "capture_at_20", "capture_unweighted_at_20", "capture_decision_at_20"):
        assert report[key] is not None and (math.isnan(report[key]) or 0.0 <= report[key] <= 1.0), key
    if report["mistakes"]:
        assert report["capture_at_10"] <= report["capture_at_20"]
    # train_states defaults to the policy's own (state) inputs; the TensorDict path agrees with predict
    assert calibration_report(policy, heldout)["auroc_far_near"] == pytest.approx(report["auroc_far_near"])
    via_td = calibration_report(policy, heldout, input_key=None)
    assert via_td["coverage_1sigma"] == pytest.approx(report["coverage_1sigma"])
    latent = calibration_report(policy, heldout, std="latent_scale")
    assert latent["std"] == "latent_scale" and latent["mean_std"] < report["mean_std"]
    line = format_calibration(report)
    assert "AUROC" in line and "spearman" in line and "\n" not in line
    # held-out states from the novice's own behaviour carry the expert's labels too
    own = collect_heldout_states(_make_env, [200], 100, expert=PIDExpert(), behaviour=policy)
    assert math.isfinite(calibration_report(policy, own)["coverage_2sigma"])


def test_calibration_report_of_a_novice_without_labels_has_no_distance_figures(state_novice):
    policy, train, heldout = state_novice
    report = calibration_report(policy, heldout, train_states=train["observation"][:0])  # a run that took no label
    assert math.isnan(report["auroc_far_near"]) and math.isnan(report["spearman_std_distance"])
    assert report["n_near"] == report["n_far"] == 0 and report["n_train"] == 0
    assert math.isfinite(report["coverage_1sigma"]) and report["n"] == heldout.shape[0]


def test_calibration_report_refuses_bad_input(state_novice):
    policy, train, heldout = state_novice
    bad = heldout[:20].clone()
    bad["expert_action"][3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        calibration_report(policy, bad)
    with pytest.raises(ValueError, match="std"):
        calibration_report(policy, heldout, std="variance")
    with pytest.raises(ValueError, match="far_fraction"):
        calibration_report(policy, heldout, far_fraction=0.7)
    with pytest.raises(ValueError, match="no entry"):
        calibration_report(policy, heldout.exclude("expert_action"))


# ------------------------------------------------------------------ plots
def _is_png(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == PNG_MAGIC and os.path.getsize(path) > 1000


@pytest.mark.slow
def test_plots_write_pngs(tmp_path, state_novice):
    policy, train, heldout = state_novice
    g = torch.Generator().manual_seed(3)
    states = heldout["observation"]
    latents = torch.cat([states[:, 2:] * 10, torch.randn(states.shape[0], 2, generator=g)], 1)
    assert _is_png(plot_latent_space(latents, states, tmp_path / "latent4.png", title="4-d latent"))
    assert _is_png(plot_latent_space(latents[:, :2], states, tmp_path / "latent2.png"))
    assert _is_png(plot_uncertainty_map(policy, tmp_path / "map.png", grid_size=20))
    loc, scale, _ = policy.predict(states)
    out = plot_calibration(scale, loc - heldout["expert_action"], tmp_path / "sub" / "calibration.png")
    assert _is_png(out)
    xy, labels = project_2d(latents)
    assert xy.shape == (states.shape[0], 2) and labels[0].startswith("PC1")


def test_capture_at_k_a_random_score_captures_k_and_an_oracle_all():
    generator = torch.Generator().manual_seed(0)
    cost = torch.rand(20000, generator=generator) * (torch.rand(20000, generator=generator) < 0.1)
    random_score = torch.rand(20000, generator=generator)
    assert capture_at(random_score, cost, 0.2) == pytest.approx(0.2, abs=0.02)
    assert capture_at(cost, cost, 0.2) == 1.0  # the mistakes are 10% of the rows: the top 20% holds them all
    assert math.isnan(capture_at(random_score, torch.zeros(20000), 0.2))
    with pytest.raises(ValueError, match="k=0"):
        capture_at(random_score, cost, 0)
    with pytest.raises(ValueError, match="non-finite"):
        capture_at(torch.tensor([math.nan, 1.0]), torch.ones(2), 0.5)


def test_mistake_costs_weigh_a_wrong_action_by_what_it_costs():
    weighted, unweighted = mistake_costs(torch.tensor([[0.2], [-0.1], [0.3]]), torch.tensor([[-0.5], [-2.0], [0.01]]))
    assert weighted.tolist() == pytest.approx([0.5, 0.0, 0.0]) and unweighted.tolist() == [1.0, 0.0, 0.0]
    loc = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.7, 0.1]])
    target = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    weighted, unweighted = mistake_costs(loc, target, "argmax")
    assert weighted.tolist() == [1.0, 0.0] and unweighted.tolist() == [1.0, 0.0]
    weighted, unweighted = mistake_costs(torch.tensor([[0.0, 0.4], [0.0, 0.0]]), torch.zeros(2, 2), "identity")
    assert weighted.tolist() == pytest.approx([0.2, 0.0]) and unweighted.tolist() == [1.0, 0.0]
