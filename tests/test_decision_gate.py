"""The decision-aware gate: it asks where the novice's action could flip, not wherever its std is large."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from builders import recipe_cfg, run_recipe
from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.dagger import DecisionGate, LabelBudgetGate, WarmupGate, wrong_action_probability
from torchrl_devdagger.factories import make_gate


def _phi(x: float) -> float:
    return 0.5 * (1 + math.erf(x / math.sqrt(2)))


def test_the_sign_probability_is_phi_of_minus_the_margin_over_the_std():
    loc, std = torch.tensor([[0.5], [-1.0], [0.0]]), torch.tensor([[1.0], [0.5], [2.0]])
    got = wrong_action_probability(loc, std, "discrete")
    assert got.tolist() == pytest.approx([_phi(-0.5), _phi(-2.0), 0.5])


def test_the_argmax_probability_reads_the_top_two_outputs_only():
    loc = torch.tensor([[3.0, 1.0, -5.0], [0.0, 0.1, 0.05]])
    std = torch.tensor([[0.6, 0.8, 100.0], [0.3, 0.4, 0.0]])
    got = wrong_action_probability(loc, std, "argmax")
    assert got[0] == pytest.approx(_phi(-2.0 / 1.0))  # outputs 0 and 1: margin 2, sqrt(0.36 + 0.64) = 1
    assert got[1] == pytest.approx(_phi(-0.05 / math.sqrt(0.16 + 0.0)))  # outputs 1 and 2 (0.1, 0.05)


def test_the_continuous_probability_is_the_largest_over_dims_and_certain_or_broken_stds_are_handled():
    std = torch.tensor([[0.05, 0.2], [0.0, 0.0], [math.nan, 0.1]])
    got = wrong_action_probability(torch.zeros(3, 2), std, "identity", tolerance=0.1)
    assert got[0] == pytest.approx(2 * _phi(-0.1 / 0.2))
    assert got[1] == 0.0 and got[2] == 1.0


def test_the_gate_asks_near_the_boundary_and_uncertain_only():
    gate = DecisionGate(p=0.1, mapping="discrete")
    td = TensorDict(loc=torch.tensor([[3.0], [0.2], [0.2]]), latent_scale=torch.tensor([[1.0], [1.0], [0.05]]), batch_size=[3])
    decision = gate.decide(td)
    assert decision.query.tolist() == [False, True, False]
    assert decision.threshold.tolist() == pytest.approx([0.1] * 3)
    assert gate.decide(TensorDict(batch_size=[2])).query.all(), "no novice entries: ask"


def test_bad_decision_options_are_refused_naming_the_field():
    for options, field in (({"p": 1.0}, "gate.p"), ({"p": -0.1}, "gate.p"), ({"mapping": "sign"}, "gate.mapping"),
                           ({"tolerance": 0.0}, "gate.tolerance"), ({"std": "total"}, "gate.std")):
        with pytest.raises(ValueError, match=field):
            RecipeConfig.from_dict({"gate": {"name": "decision", **options}})
    with pytest.raises(ValueError, match="action mapping"):
        make_gate({"name": "decision"})
    gate = make_gate({"name": "decision", "warmup_steps": 3}, action_mapping="argmax", label_budget=9)
    assert isinstance(gate, LabelBudgetGate) and isinstance(gate.gate, WarmupGate) and gate.gate.gate.mapping == "argmax"


def test_a_recipe_run_with_the_decision_gate_takes_the_tasks_mapping(tmp_path):
    results = run_recipe(recipe_cfg("gate=decision", "gate.warmup_steps=5", "collector.total_frames=90"), tmp_path)
    assert results["config"]["gate"]["name"] == "decision"
    assert 5 <= results["expert_labels"] < 90, "after the warm-up it asks only where the action may flip"
    thresholds = [t for t in results["train"]["thresholds"] if t is not None and not math.isnan(t)]
    assert thresholds and all(t == pytest.approx(0.1) for t in thresholds)


def test_margin_units_rank_as_the_probability_does_and_agree_with_the_plain_rule():
    loc = torch.tensor([[0.05], [0.5], [1.0], [-2.0], [0.0], [1.0]])
    std = torch.tensor([[0.5], [0.5], [1e-5], [0.1], [0.3], [0.0]])
    td = TensorDict(loc=loc, latent_scale=std, batch_size=[6])
    for mapping, p in (("discrete", 0.1), ("discrete", 0.3)):
        by_probability = DecisionGate(p=p, mapping=mapping).log_ratio(td)
        by_margin = DecisionGate(p=p, mapping=mapping, units="margin").log_ratio(td)
        plain = DecisionGate(p=p, mapping=mapping).decide(td).query
        assert ((by_margin > 0) == plain).all() and ((by_probability > 0) == plain).all()
        finite = torch.isfinite(by_margin[:4])
        assert finite.all() and (by_margin[:4].argsort() == by_probability[:4].argsort()).all()
    margin = DecisionGate(p=0.1, mapping="discrete", units="margin").log_ratio(td)
    assert by_probability[2] < -1e9, "far from the boundary log P underflows the pacing's reach"
    assert margin[2] == pytest.approx(math.log(1e-5) + math.log(-torch.special.ndtri(torch.tensor(0.1)).item()), rel=1e-6)
    assert margin[4] == math.inf and margin[5] == -math.inf, "on the boundary: ask; a certain action: never"


def test_margin_units_for_k_way_and_continuous_actions():
    loc = torch.tensor([[3.0, 1.0, -5.0], [0.0, 0.2, 1.0]])
    std = torch.tensor([[0.6, 0.8, 100.0], [0.3, 0.4, 1e-6]])
    got = DecisionGate(p=0.1, mapping="argmax", units="margin").log_ratio(TensorDict(loc=loc, latent_scale=std, batch_size=[2]))
    z = -torch.special.ndtri(torch.tensor(0.1, dtype=torch.float64)).item()
    assert got[0] == pytest.approx(math.log(1.0 / 2.0) + math.log(z))
    assert got[1] == pytest.approx(math.log(math.sqrt(0.4 ** 2 + 1e-12) / 0.8) + math.log(z))
    std = torch.tensor([[0.05, 0.2], [math.nan, 0.1]])
    got = DecisionGate(p=0.1, mapping="identity", tolerance=0.1, units="margin").log_ratio(
        TensorDict(loc=torch.zeros(2, 2), latent_scale=std, batch_size=[2]))
    z = -torch.special.ndtri(torch.tensor(0.05, dtype=torch.float64)).item()
    assert got[0] == pytest.approx(math.log(0.2 / 0.1) + math.log(z)) and got[1] == math.inf
    assert DecisionGate(p=0.0, mapping="discrete", units="margin").log_ratio(
        TensorDict(loc=torch.ones(2, 1), latent_scale=torch.tensor([[1e-9], [0.0]]), batch_size=[2])).tolist() == [math.inf, -math.inf]


def test_bad_units_are_refused_naming_the_field():
    for options in ({"units": "logit"}, {"units": "margin", "p": 0.6}):
        with pytest.raises(ValueError, match="gate.units|gate.p"):
            RecipeConfig.from_dict({"gate": {"name": "decision", **options}})
    with pytest.raises(ValueError, match="gate.units"):
        DecisionGate(p=0.5, mapping="argmax", units="margin")
    gate = make_gate({"name": "decision", "units": "margin", "pace": True, "warmup_steps": 2}, action_mapping="argmax",
                     label_budget=9, total_steps=100)
    while not isinstance(gate, DecisionGate):
        gate = gate.gate
    assert gate.units == "margin" and gate.mapping == "argmax"
