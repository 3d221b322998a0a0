"""Hard label budgets: ``collector.label_budget`` caps a run's expert labels, warm-up included; once spent the
novice drives; a gate that stops asking earlier uses fewer."""
from __future__ import annotations

import pytest
from tensordict import TensorDict

from builders import recipe_cfg, run_recipe
from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.dagger import AlwaysQuery, LabelBudgetGate, NeverQuery, RandomGate, WarmupGate, split_budget
from torchrl_devdagger.factories import make_gate, make_training_env_fns


def test_the_budget_caps_a_fleet_lowest_envs_first_and_the_denied_envs_act_as_the_novice():
    gate = LabelBudgetGate(WarmupGate(AlwaysQuery(), 1), budget=5)
    td = TensorDict(batch_size=[3])
    decisions = [gate.decide(td) for _ in range(3)]
    assert [d.query.tolist() for d in decisions] == [[True] * 3, [True, True, False], [False] * 3]
    assert decisions[0].forced.tolist() == [False] * 3  # AlwaysQuery would have asked anyway
    assert decisions[1].denied.tolist() == [False, False, True]
    assert decisions[1].execute_expert.tolist() == [True, True, False]
    assert decisions[2].denied.all() and not decisions[2].execute_expert.any()
    assert gate.spent == 5 and gate.remaining == 0


def test_the_warmup_counts_against_the_budget():
    gate = LabelBudgetGate(WarmupGate(NeverQuery(), 4), budget=2)
    td = TensorDict(batch_size=[])
    queries = [bool(gate.decide(td).query) for _ in range(6)]
    assert queries == [True, True, False, False, False, False]
    assert gate.gate.step == 6, "the wrapped gate's state advances on every step"


def test_a_gate_that_asks_less_spends_less_and_the_state_round_trips():
    gate = LabelBudgetGate(RandomGate(0.1, seed=3), budget=1000)
    td = TensorDict(batch_size=[])
    first = [bool(gate.decide(td).query) for _ in range(50)]
    assert gate.spent == sum(first) < 1000
    state = gate.state_dict()
    later = [bool(gate.decide(td).query) for _ in range(30)]
    again = LabelBudgetGate(RandomGate(0.1, seed=99), budget=1000)
    again.load_state_dict(state)
    assert [bool(again.decide(td).query) for _ in range(30)] == later and again.spent == gate.spent


def test_a_bad_budget_is_refused_naming_the_field():
    with pytest.raises(ValueError, match="collector.label_budget"):
        RecipeConfig.from_dict({"collector": {"label_budget": -1}})
    with pytest.raises(ValueError, match="collector.label_budget"):
        RecipeConfig.from_dict({"collector": {"label_budget": "ten"}})
    with pytest.raises(TypeError, match="wraps a Gate"):
        LabelBudgetGate("uncertainty", 3)


def test_the_budget_splits_over_workers():
    assert split_budget(7, 3) == [3, 2, 2] and sum(split_budget(40, 4)) == 40
    cfg = RecipeConfig.from_dict({"collector": {"label_budget": 7, "num_workers": 2}})
    assert [fn.keywords["label_budget"] for fn in make_training_env_fns(cfg)] == [4, 3]
    assert isinstance(make_gate({"name": "uncertainty"}, label_budget=3), LabelBudgetGate)
    assert not isinstance(make_gate({"name": "uncertainty"}), LabelBudgetGate)


@pytest.mark.parametrize("recipe, budget", [("dagger", 25), ("devdagger", 7)])
def test_a_recipe_run_spends_at_most_its_budget_and_records_it(tmp_path, recipe, budget):
    results = run_recipe(recipe_cfg(f"collector.label_budget={budget}", "collector.total_frames=90", recipe=recipe), tmp_path)
    assert results["label_budget"] == budget
    assert results["expert_labels"] == budget, "vanilla DAgger and the warm-up (20 steps) both ask for more"
    timeline = results["train"]["query_timeline"]
    assert max(timeline["expert_labels"]) == budget and timeline["frames"][-1] == 90
    spent_at = next(f for f, n in zip(timeline["frames"], timeline["expert_labels"]) if n == budget)
    assert spent_at < 90, "the budget is spent before the end: the novice drives the rest"
    if recipe == "dagger":  # every visited state is asked for: the first `budget` steps are labelled, then none
        assert results["train"]["expert_steps"] <= budget
    assert results["config"]["collector"]["label_budget"] == budget
