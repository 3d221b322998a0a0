"""``gate.pace=true``: a gate's own score, with a threshold that keeps to the label budget's schedule."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from builders import recipe_cfg, run_recipe
from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.dagger import (DecisionGate, LabelBudgetGate, PacedGate, QuantileGate, RandomGate, UncertaintyGate,
                                      WarmupGate)
from torchrl_devdagger.factories import make_gate


def _std_td(value: float, batch: int = 1) -> TensorDict:
    return TensorDict(scale=torch.full((batch, 1), float(value)), prior_std=torch.ones(batch, 1), batch_size=[batch])


def _run(gate, values):
    return [bool(gate.decide(_std_td(v)).query) for v in values]


def test_a_threshold_nothing_crosses_is_lowered_until_the_budget_is_spent_over_the_whole_run():
    gate = PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=20, steps=400)
    stds = torch.rand(400, generator=torch.Generator().manual_seed(0)) * 0.5  # all below the plain threshold 1
    queries = _run(gate, stds.tolist())
    assert 18 <= sum(queries) <= 21, "the budget is spent although the plain rule never asks"
    quarters = [sum(queries[i:i + 100]) for i in range(0, 400, 100)]
    assert min(quarters) >= 3, f"the labels spread over the run, not in one burst: {quarters}"
    asked = stds[torch.tensor(queries)]
    assert asked.mean() > stds.mean() + 0.1, "the paced rule still picks the larger stds"


def test_a_burst_of_novel_states_spends_only_a_little_ahead_of_the_schedule():
    gate = LabelBudgetGate(PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=40, steps=400, slack=0.05),
                           budget=40)
    queries = _run(gate, [5.0] * 400)  # the plain rule would ask on every step
    first_half = sum(queries[:200])
    assert first_half <= 20 + 3 * 2, f"at most ~3 tau (tau = 2 labels) ahead of the schedule, got {first_half}"
    assert sum(queries) >= 38


@pytest.mark.parametrize("integral, low, high", [(0.05, 0.9, 1.0), (0.0, 0.0, 0.75)])
def test_the_integral_term_spends_a_budget_whose_scores_sit_orders_of_magnitude_below_the_threshold(integral, low, high):
    gate = PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=100, steps=2000, integral=integral)
    stds = 1e-6 * (1 + torch.rand(2000, generator=torch.Generator().manual_seed(3)))
    spent = sum(_run(gate, stds.tolist()))
    assert low * 100 <= spent <= high * 100, f"spent {spent} of 100 with integral={integral}"


def test_the_decision_score_ranks_in_log_space_far_below_float64():
    gate = DecisionGate(p=0.1, mapping="argmax")
    loc = torch.tensor([[60.0, 0.0, -1.0], [80.0, 0.0, -1.0]])
    td = TensorDict(loc=loc, latent_scale=torch.full((2, 3), 1.0), batch_size=[2])
    assert (gate.score(td) == 0).all(), "both probabilities underflow float64"
    log_ratio = gate.log_ratio(td)
    assert torch.isfinite(log_ratio).all() and log_ratio[0] > log_ratio[1]


def test_the_schedule_starts_after_the_warmup():
    inner = PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=30, steps=300)
    gate = WarmupGate(inner, 10)
    queries = _run(gate, [0.2] * 300)
    assert all(queries[:10]) and inner.start == (10, 10)
    assert 8 <= sum(queries[10:150]) <= 12, "half of the 20 labels after the warm-up by the middle of the rest"


def test_a_fleet_counts_env_steps_and_the_state_round_trips():
    gate = PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=12, steps=240)
    stds = torch.rand(60, 4, generator=torch.Generator().manual_seed(1)) * 0.5
    for row in stds[:30]:
        gate.decide(TensorDict(scale=row.reshape(4, 1), prior_std=torch.ones(4, 1), batch_size=[4]))
    assert gate.t == 120
    state = gate.state_dict()
    again = PacedGate(UncertaintyGate(alpha=1.0, std="predictive"), budget=12, steps=240)
    again.load_state_dict(state)
    for row in stds[30:]:
        td = TensorDict(scale=row.reshape(4, 1), prior_std=torch.ones(4, 1), batch_size=[4])
        assert torch.equal(gate.decide(td).query, again.decide(td).query)
    assert again.spent == gate.spent and 10 <= gate.spent <= 14


def test_the_decision_gate_paces_its_wrong_action_probability():
    gate = DecisionGate(p=0.1, mapping="discrete")
    td = TensorDict(loc=torch.tensor([[0.0], [3.0]]), latent_scale=torch.ones(2, 1), batch_size=[2])
    assert torch.allclose(gate.ratio(td), torch.tensor([5.0, 0.0013499 / 0.1], dtype=torch.float64), rtol=1e-3)
    paced = PacedGate(gate, budget=5, steps=100)
    locs = torch.linspace(-3, 3, 100)[torch.randperm(100, generator=torch.Generator().manual_seed(2))]
    asked = [float(loc) for loc in locs
             if bool(paced.decide(TensorDict(loc=loc.reshape(1, 1), latent_scale=torch.full((1, 1), 0.5),
                                             batch_size=[1])).query)]
    # the plain rule asks wherever |loc| < 0.64 (21 of the 100 states); paced, 5 of them
    assert 4 <= len(asked) <= 6 and max(abs(a) for a in asked) < 0.64, f"the states nearest the boundary: {asked}"


def test_the_quantile_gate_reports_the_log_ratio_of_the_step_it_has_just_decided():
    gate = QuantileGate(rate=0.1, window=100, min_history=10)
    assert gate.log_ratio(_std_td(1.0)) is None, "no decision yet: no threshold in force"
    gate.decide(_std_td(1.0))
    assert gate.log_ratio(_std_td(1.0)) is None, "the history still filling: no threshold in force"
    for value in torch.linspace(0.0, 1.0, 100):
        gate.decide(_std_td(float(value)))
    for value in (0.45, 1.8, float("nan")):
        td = _std_td(value)
        decision = gate.decide(td)
        threshold = float(decision.threshold[0])  # the 0.9 quantile of the last 100 stds, about 0.9
        log_ratio = gate.log_ratio(td)
        assert bool(log_ratio[0] >= 0) == bool(decision.query[0]), "the plain rule queries iff log_ratio >= 0"
        if value == value:
            assert torch.allclose(log_ratio, torch.tensor([value / threshold]).log(), rtol=1e-5)
        else:
            assert log_ratio[0] == float("inf"), "a non-finite std queries under the plain rule"
    assert gate.log_ratio(td) is None, "read once: the next step has its own decision"


def test_a_paced_quantile_gate_spreads_a_burst_the_plain_quantile_spends_at_once():
    # The novice drifts into novel states and its std keeps rising (an MLP ensemble between refits learns nothing
    # from the labels it gets): each step's std is the largest of the window, so the running quantile asks on all.
    noise = torch.rand(600, generator=torch.Generator().manual_seed(4)).mul(0.05).tolist()
    stds = [0.1 + n for n in noise[:300]] + [0.3 + 0.015 * i for i in range(40)] + [0.1 + n for n in noise[340:]]
    plain = LabelBudgetGate(QuantileGate(rate=0.02, window=200, min_history=10), budget=40)
    paced = LabelBudgetGate(PacedGate(QuantileGate(rate=0.02, window=200, min_history=10), budget=40, steps=600),
                            budget=40)
    plain_q, paced_q = _run(plain, stds), _run(paced, stds)
    assert sum(plain_q[300:340]) >= 20, f"the plain gate spends its budget in the drift: {sum(plain_q[300:340])}"
    assert sum(paced_q[300:340]) <= 6, f"paced: a few labels ahead of the schedule at most, got {sum(paced_q[300:340])}"
    assert sum(paced_q[450:]) >= 5, f"and labels are left for the rest of the run: {sum(paced_q[450:])}"


def test_a_paced_random_gate_spends_the_budget_a_bernoulli_one_falls_short_of_and_reads_nothing_from_the_step():
    # the label-efficiency benchmark's random arm: warm-up 2, rate (K - 2) / (steps - 2), capped at K = 8
    counts = {True: [], False: []}
    for seed in range(10):
        for pace in (True, False):
            gate = make_gate({"name": "random", "pace": pace, "rate": 6 / 998, "warmup_steps": 2}, seed=seed,
                             label_budget=8, total_steps=1000)
            counts[pace].append(sum(_run(gate, [0.1] * 1000)))
    assert min(counts[False]) <= 5, f"a Bernoulli count falls short of the budget on some seeds: {counts[False]}"
    assert min(counts[True]) >= 7 and max(counts[True]) == 8, f"paced: the budget, give or take one: {counts[True]}"
    # the same draws whatever the novice's outputs: the states asked are chosen by chance alone
    stds = torch.rand(1000, generator=torch.Generator().manual_seed(1)).tolist()
    a = _run(PacedGate(RandomGate(rate=0.01, seed=3), budget=20, steps=1000), [0.1] * 1000)
    b = _run(PacedGate(RandomGate(rate=0.01, seed=3), budget=20, steps=1000), stds)
    assert a == b and 18 <= sum(a) <= 22
    quarters = [sum(a[i:i + 250]) for i in range(0, 1000, 250)]
    assert min(quarters) >= 3, f"spread over the run: {quarters}"
    # the plain gate's rule and stream are unchanged by the score it now has
    plain, scored = RandomGate(rate=0.3, seed=5), RandomGate(rate=0.3, seed=5)
    assert _run(plain, [0.1] * 50) == (scored.log_ratio(TensorDict(batch_size=[50])) > 0).tolist()


def test_pacing_is_refused_where_it_cannot_work_naming_the_field():
    with pytest.raises(ValueError, match="gate.pace=true is not allowed with gate.name='beta_mixture'"):
        RecipeConfig.from_dict({"gate": {"name": "beta_mixture", "pace": True}})
    with pytest.raises(ValueError, match=r"gate.rate=0 with gate.pace=true is not allowed.*\(0, 1\]"):
        RecipeConfig.from_dict({"gate": {"name": "random", "pace": True, "rate": 0.0}})
    with pytest.raises(ValueError, match="collector.label_budget"):
        make_gate({"name": "uncertainty", "pace": True})
    with pytest.raises(ValueError, match="gate.pace_slack"):
        RecipeConfig.from_dict({"gate": {"name": "uncertainty", "pace": True, "pace_slack": 0}})
    with pytest.raises(ValueError, match="gate.fleet_budget"):
        RecipeConfig.from_dict({"gate": {"name": "uncertainty", "pace": True, "fleet_budget": 1}})
    with pytest.raises(TypeError, match="log_ratio"):
        PacedGate(LabelBudgetGate(UncertaintyGate(), 3), budget=3, steps=10)


def test_a_paced_recipe_run_spends_its_budget_where_the_plain_gate_would_not(tmp_path):
    plain = run_recipe(recipe_cfg("collector.label_budget=40", "collector.total_frames=200", "gate.alpha=5"), tmp_path / "plain")
    paced = run_recipe(recipe_cfg("collector.label_budget=40", "collector.total_frames=200", "gate.alpha=5",
                                  "gate.pace=true"), tmp_path / "paced")
    warmup = plain["config"]["gate"]["warmup_steps"]
    assert plain["expert_labels"] == warmup, "alpha=5: the plain rule never asks after the warm-up"
    assert warmup + 0.8 * (40 - warmup) <= paced["expert_labels"] <= 40, paced["expert_labels"]
    assert paced["config"]["gate"]["pace"] is True


def test_each_step_is_scored_once_and_a_quantile_history_written_once(monkeypatch):
    calls = {"decide": 0, "log_ratio": 0}
    for name in calls:
        original = getattr(DecisionGate, name)

        def counted(self, td, _original=original, _name=name):
            calls[_name] += 1
            return _original(self, td)

        monkeypatch.setattr(DecisionGate, name, counted)
    gate = PacedGate(DecisionGate(p=0.1, mapping="discrete"), budget=5, steps=50)
    td = TensorDict(loc=torch.tensor([[0.2]]), latent_scale=torch.tensor([[0.5]]), batch_size=[1])
    one_pass = [gate.decide(td) for _ in range(10)]
    assert calls == {"decide": 0, "log_ratio": 10}, f"one score per step, no plain decision beside it: {calls}"
    assert all(float(d.threshold[0]) > 0 for d in one_pass)
    quantile = QuantileGate(rate=0.1, window=100, min_history=10)
    paced = PacedGate(quantile, budget=5, steps=50)
    for value in torch.linspace(0.1, 1.0, 30):
        paced.decide(_std_td(float(value)))
    assert quantile.count == 30, f"the quantile history takes each step once: {quantile.count} writes for 30 steps"
