"""Table 1's extra rows: the ThriftyDAgger-style quantile gate and the EnsembleDAgger-style ensemble novice."""
from __future__ import annotations

import copy
import io
import json
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_devdagger.dagger import EnsembleLearner, QuantileGate, WarmupGate, make_gate
from builders import compose, paper_feature, recipe_cfg, run_recipe
from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger import factories
from torchrl_devdagger.factories import make_learner
from torchrl_devdagger.modules import MLPEnsemble


def _steps(values: torch.Tensor, key: str = "scale"):
    """One gate input per row of ``values`` (``[calls, envs]``), one action dim."""
    for row in values:
        yield TensorDict({key: row.unsqueeze(-1)}, batch_size=row.shape)


def _run(gate, values, key="scale"):
    decisions = [gate.decide(td) for td in _steps(values, key)]
    return torch.stack([d.query for d in decisions]), torch.stack([d.threshold for d in decisions])


# ------------------------------------------------------------------ quantile gate
def test_quantile_gate_tracks_the_target_rate_on_a_stationary_stream():
    generator = torch.Generator().manual_seed(0)
    values = torch.randn(1500, 4, generator=generator).exp()  # log-normal stds, 4 envs a call
    gate = QuantileGate(rate=0.1, std="predictive", window=200)
    query, threshold = _run(gate, values)
    assert query[0].all() and torch.isnan(threshold[0]).all(), "no history yet: query"
    rate = query[200:].float().mean().item()
    assert abs(rate - 0.1) < 0.015, rate
    # The threshold is the distribution's 0.9 quantile, exp(1.2816) = 3.60.
    assert threshold[200:, 0].median().item() == pytest.approx(math.exp(1.2816), rel=0.1)
    assert torch.equal(threshold[-1], threshold[-1, :1].expand(4)), "one threshold for all envs of a call"


def test_quantile_gate_threshold_follows_a_shift_of_the_std():
    generator = torch.Generator().manual_seed(1)
    low = torch.rand(400, 2, generator=generator)
    values = torch.cat([low, 10 * torch.rand(400, 2, generator=generator)])  # the stds grow tenfold
    gate = QuantileGate(rate=0.05, std="latent", window=100)
    query, threshold = _run(gate, values, key="latent_scale")
    before, after = threshold[399, 0].item(), threshold[-1, 0].item()
    assert before == pytest.approx(0.95, abs=0.05)
    assert after == pytest.approx(9.5, abs=0.5), "once the window holds only new stds"
    assert query[400:420].float().mean() > 0.5, "right after the shift most stds exceed the old threshold"
    assert abs(query[-200:].float().mean().item() - 0.05) < 0.03


def test_quantile_gate_queries_missing_and_non_finite_stds_without_recording_them():
    gate = QuantileGate(rate=0.5, window=10, min_history=3)
    decision = gate.decide(TensorDict(batch_size=[2]))  # no novice output
    assert decision.query.all() and gate.count == 0
    decision = gate.decide(TensorDict(scale=torch.tensor([[1.0], [math.nan]]), batch_size=[2]))
    assert decision.query.all() and torch.isnan(decision.threshold).all(), "1 finite value < min_history"
    decision = gate.decide(TensorDict(scale=torch.tensor([[2.0], [math.inf]]), batch_size=[2]))
    assert decision.query.all() and torch.isnan(decision.threshold).all(), "2 finite values < min_history"
    assert int(torch.isfinite(gate.history).sum()) == 2
    decision = gate.decide(TensorDict(scale=torch.tensor([[0.5], [math.nan]]), batch_size=[2]))
    torch.testing.assert_close(decision.threshold, torch.full((2,), 1.0))  # median of 1, 2, 0.5
    assert decision.query.tolist() == [False, True]


def test_quantile_gate_with_several_action_dims_uses_the_largest_std():
    gate = QuantileGate(rate=0.5, window=4, min_history=1)
    gate.decide(TensorDict(scale=torch.tensor([[0.0, 1.0], [0.0, 3.0]]), batch_size=[2]))
    decision = gate.decide(TensorDict(scale=torch.tensor([[2.5, 0.0], [0.0, 0.1]]), batch_size=[2]))
    assert decision.query.tolist() == [True, False]  # median of 1, 3, 2.5, 0.1 is 1.75


def test_quantile_gate_state_dict_round_trip_continues_identically():
    generator = torch.Generator().manual_seed(2)
    values = torch.rand(300, 3, generator=generator)
    gate = QuantileGate(rate=0.1, window=50)
    _run(gate, values[:120])
    buffer = io.BytesIO()
    torch.save(gate.state_dict(), buffer)  # what a checkpoint holds: plain tensors and ints
    buffer.seek(0)
    restored = QuantileGate(rate=0.1, window=50)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    expected_query, expected_threshold = _run(gate, values[120:])
    query, threshold = _run(restored, values[120:])
    assert torch.equal(query, expected_query) and torch.equal(threshold, expected_threshold)
    wrapped = WarmupGate(QuantileGate(rate=0.1, window=50), steps=5)
    _run(wrapped, values[:10])
    other = WarmupGate(QuantileGate(rate=0.1, window=50), steps=5)
    other.load_state_dict(copy.deepcopy(wrapped.state_dict()))
    assert torch.equal(_run(other, values[10:60])[1], _run(wrapped, values[10:60])[1])


@pytest.mark.parametrize("options,field", [
    ({"rate": 0.0}, "gate.rate"),
    ({"rate": 1.5}, "gate.rate"),
    ({"rate": "often"}, "gate.rate"),
    ({"rate": 0.1, "std": "epistemic"}, "gate.std"),
    ({"rate": 0.1, "window": 0}, "gate.window"),
    ({"rate": 0.1, "window": 2.5}, "gate.window"),
    ({"rate": 0.1, "min_history": 0}, "gate.min_history"),
    ({"rate": 0.1, "window": 5, "min_history": 6}, "gate.min_history"),
    ({"rate": 0.1, "alpha": 0.7}, "gate.name='quantile'"),
])
def test_quantile_gate_options_are_checked(options, field):
    with pytest.raises(ValueError, match=field):
        make_gate("quantile", **options)


def test_quantile_gate_from_config_with_warmup():
    gate = factories.make_gate({"name": "quantile", "rate": 0.03, "std": "latent", "window": 200, "warmup_steps": 20}, seed=0)
    assert isinstance(gate, WarmupGate) and gate.steps == 20
    assert isinstance(gate.gate, QuantileGate) and gate.gate.std_key == "latent_scale" and gate.gate.rate == 0.03


# ------------------------------------------------------------------ ensemble novice
def _states(n, generator, spread=0.05):
    return torch.randn(n, 4, generator=generator) * spread


def _labels(x):
    return 0.3 * x[:, 2:3] + 0.05 * x[:, 3:4]  # a linear, odd expert (PD-like), commands ~1e-2


def test_ensemble_one_batched_forward_matches_each_member():
    ensemble = MLPEnsemble(2, 1, members=4, num_cells=(8, 8), feature=paper_feature())
    x = torch.randn(6, 4)
    out = ensemble(x)
    assert out.shape == (4, 6, 1)
    for m in range(4):  # member m alone: its own layers in a plain loop
        h = ensemble.feature(x)
        for i, layer in enumerate(ensemble.layers):
            h = h @ layer.weight[m] + layer.bias[m]
            h = torch.tanh(h) if i < len(ensemble.layers) - 1 else h
        torch.testing.assert_close(out[m], h)
    per_member = ensemble.forward_members(x.expand(4, 6, 4))
    torch.testing.assert_close(per_member, out)
    assert ensemble(torch.zeros(4)).shape == (4, 1), "a single observation: no batch dim"
    with pytest.raises(ValueError, match="novice.members"):
        MLPEnsemble(2, 1, members=1)


def test_ensemble_std_is_larger_far_from_the_data():
    generator = torch.Generator().manual_seed(0)
    learner = EnsembleLearner(2, 1, feature=paper_feature(), epochs=200, seed=0)
    x = _states(200, generator)
    info = learner.refit(x, _labels(x))
    assert info["fit_ok"] == 1.0
    near = learner.policy(TensorDict(observation=_states(100, generator), batch_size=[100]))
    far = learner.policy(TensorDict(observation=_states(100, generator, spread=0.5), batch_size=[100]))
    assert far["scale"].median() > 5 * near["scale"].median()
    torch.testing.assert_close(near["scale"], near["latent_scale"])
    # The mean is in command units and follows the expert on its data.
    y = _labels(near["observation"])
    assert ((near["loc"] > 0) == (y > 0)).float().mean() > 0.9
    torch.testing.assert_close(near["action"], (near["loc"] > 0).long().squeeze(-1))


@pytest.mark.parametrize("mirror", [False, True])
def test_ensemble_mirror_generalizes_to_the_mirror_half_of_the_state_space(mirror):
    generator = torch.Generator().manual_seed(3)
    x = _states(200, generator).abs()  # only states with theta, theta_dot > 0
    probe = -_states(100, generator).abs()  # the other half
    learner = EnsembleLearner(2, 1, feature=paper_feature(), epochs=200, mirror=mirror, seed=0)
    learner.refit(x, _labels(x))
    loc = learner.policy(TensorDict(observation=probe, batch_size=[100]))["loc"]
    error = ((loc - _labels(probe)).abs().mean() / _labels(probe).abs().mean()).item()
    if mirror:  # ~0.03: the mirror rows are training data
        assert error < 0.1
        assert learner.rescale.mean.abs().item() < 1e-9, "labels standardized on the mirrored set: mean 0"
    else:  # ~0.4: an extrapolation
        assert error > 0.2


def test_ensemble_members_see_different_resamples():
    generator = torch.Generator().manual_seed(4)
    learner = EnsembleLearner(2, 1, feature=paper_feature(), epochs=5, seed=7)
    x = _states(50, generator)
    before = learner.generator.get_state()
    learner.refit(x, _labels(x))
    assert not torch.equal(before, learner.generator.get_state())
    again = EnsembleLearner(2, 1, feature=paper_feature(), epochs=5, seed=7)
    again.refit(x, _labels(x))
    probe = TensorDict(observation=x, batch_size=[50])
    assert torch.equal(again.policy(probe.clone())["loc"], learner.policy(probe.clone())["loc"]), "seeded"


def test_ensemble_state_dict_round_trip_gives_identical_outputs_and_next_refit():
    generator = torch.Generator().manual_seed(5)
    x1, x2 = _states(60, generator), _states(90, generator)
    learner = EnsembleLearner(2, 1, feature=paper_feature(), epochs=30, mirror=True, seed=1)
    learner.refit(x1, _labels(x1))
    buffer = io.BytesIO()
    torch.save(learner.state_dict(), buffer)  # as the trainer's checkpoint (weights_only load)
    buffer.seek(0)
    restored = EnsembleLearner(2, 1, feature=paper_feature(), epochs=30, mirror=True, seed=99)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    probe = TensorDict(observation=_states(20, generator, spread=0.3), batch_size=[20])
    a, b = learner.policy(probe.clone()), restored.policy(probe.clone())
    for key in ("loc", "scale", "latent_scale", "action"):
        assert torch.equal(a[key], b[key]), key
    x = torch.cat([x1, x2])
    info_a, info_b = learner.refit(x, _labels(x)), restored.refit(x, _labels(x))
    assert info_a["fit_loss"] == info_b["fit_loss"]
    a, b = learner.policy(probe.clone()), restored.policy(probe.clone())
    assert torch.equal(a["loc"], b["loc"]) and torch.equal(a["scale"], b["scale"])


def test_make_learner_builds_the_ensemble_from_its_yaml():
    cfg = compose("devdagger", ["novice=ensemble"])["novice"]
    learner = make_learner(cfg, seed=3)
    assert isinstance(learner, EnsembleLearner) and learner.members == 5 and learner.mirror and learner.seed == 3
    assert [layer.weight.shape[-1] for layer in learner.ensemble.layers] == [32, 32, 1]
    out = learner.policy(TensorDict(observation=torch.zeros(4), batch_size=[]))
    assert out["loc"].shape == out["scale"].shape == (1,) and out["action"].shape == ()
    with pytest.raises(ValueError, match="novice.members"):
        make_learner({**cfg, "members": 1})
    with pytest.raises(ValueError, match="state inputs"):
        make_learner(cfg, env={"from_pixels": True})


# ------------------------------------------------------------------ recipes
# On builders.TINY's quick paper protocol, with 90 training steps.
THRIFTY = ["gate=quantile", "gate.rate=0.03", "collector.total_frames=90"]
ENSEMBLE = ["novice=ensemble", "gate=quantile", "gate.std=predictive", "gate.rate=0.03", "collector.total_frames=90"]


@pytest.mark.parametrize("overrides", [THRIFTY, ENSEMBLE], ids=["devdagger_quantile", "ensemble_quantile"])
def test_recipe_end_to_end(tmp_path, overrides):
    results = run_recipe(recipe_cfg(*overrides), tmp_path)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["expert_labels"] == results["expert_labels"]
    assert 20 <= results["expert_labels"] <= 90, "the 20 warm-up steps are labelled, and no more than the steps"
    assert results["train"]["frames"] == 90 and results["train"]["refits"] >= 1
    assert math.isfinite(results["train"]["thresholds"][-1]), "the quantile threshold is reported"
    assert len(results["novice"]["episode_lengths"]) == 2
    refits = on_disk["train"]["refit_log"]  # one entry per refit; hyperparameters for the GP novice only
    assert len(refits) == results["train"]["refits"] and all(r["dataset_size"] >= 20 for r in refits)
    if "novice=ensemble" in overrides:
        assert "outputscale" not in refits[-1] and "novice_hyperparameters" not in on_disk
    else:
        assert refits[-1]["outputscale"] == on_disk["novice_hyperparameters"]["outputscale"]
    if "novice=ensemble" in overrides:  # novice.pt: the ensemble's state dict
        novice = make_learner(recipe_cfg(*overrides)["novice"])
        novice.module.load_state_dict(torch.load(tmp_path / "novice.pt", weights_only=True))
        assert novice.module.rescale.std.item() < 0.1, "fitted to the expert's command units"
    else:
        assert (tmp_path / "novice.pt").exists()


def test_config_checks_for_the_baselines(tmp_path):
    cfg = recipe_cfg(*ENSEMBLE)
    with pytest.raises(ValueError, match="state inputs"):
        RecipeConfig.from_dict({**cfg, "env": {**cfg["env"], "from_pixels": True}})
    with pytest.raises(ValueError, match="gate.name='uncertainty'"):
        RecipeConfig.from_dict(recipe_cfg("novice=ensemble", "collector.total_frames=90"))
    with pytest.raises(ValueError, match=r"gate\.rate"):
        RecipeConfig.from_dict({**cfg, "gate": {**cfg["gate"], "rate": 0.0}})
    with pytest.raises(ValueError, match=r"novice\.members"):
        RecipeConfig.from_dict({**cfg, "novice": {**cfg["novice"], "members": 1}})
    RecipeConfig.from_dict(cfg)
    RecipeConfig.from_dict(recipe_cfg(*THRIFTY))
