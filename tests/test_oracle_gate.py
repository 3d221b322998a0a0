"""The oracle gate: it reads the expert's label at each step and asks where the novice's action costs the most."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from builders import query_env, recipe_cfg, run_recipe
from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.dagger import (
    EXPERT_LABEL_KEY,
    LabelBudgetGate,
    OracleGate,
    PacedGate,
    UncertaintyGate,
    WarmupGate,
    check_gate_inputs,
    mistake_costs,
)
from torchrl_devdagger.factories import make_gate


class ThetaExpert(TensorDictModuleBase):
    """Command = 10 * theta (push right where the pole leans right)."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["expert_action", "action"]

    def forward(self, td):
        command = 10 * td["observation"][..., 2:3]
        td.set("expert_action", command)
        td.set("action", (command.squeeze(-1) > 0).long())
        return td


class LeftPolicy(TensorDictModuleBase):
    """Always pushes left: its mean is -1, so it is wrong exactly where the expert's command is > 0."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["loc", "action"]

    def forward(self, td):
        td.set("loc", torch.full((1,), -1.0))
        td.set("action", torch.zeros((), dtype=torch.long))
        return td


def _step(loc, label) -> TensorDict:
    td = TensorDict(loc=torch.as_tensor(loc, dtype=torch.float32), batch_size=[len(loc)])
    td[EXPERT_LABEL_KEY] = torch.as_tensor(label, dtype=torch.float32)
    return td


def test_the_cost_is_the_calibration_metrics_mistake_cost_for_each_mapping():
    loc, label = [[0.3], [0.3], [-0.2]], [[1.0], [-0.05], [2.0]]
    assert OracleGate("discrete").cost(_step(loc, label)).tolist() == pytest.approx([0.0, 0.05, 2.0])
    loc, label = [[0.0, 0.4], [0.5, 0.5]], [[0.0, 0.0], [0.5, -0.5]]
    assert OracleGate("identity").cost(_step(loc, label)).tolist() == pytest.approx([0.2, 0.5])
    loc, label = [[0.9, 0.1, 0.0], [0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]
    assert OracleGate("argmax").cost(_step(loc, label)).tolist() == pytest.approx([1.0, 0.0])
    weighted, _ = mistake_costs(torch.tensor(loc), torch.tensor(label), "argmax")
    assert weighted.tolist() == pytest.approx([1.0, 0.0])


def test_the_plain_rule_asks_over_its_threshold_and_where_it_cannot_score():
    gate = OracleGate("discrete", threshold=0.1)
    decision = gate.decide(_step([[0.3], [0.3], [0.3], [math.nan]], [[1.0], [-0.05], [-2.0], [1.0]]))
    assert decision.query.tolist() == [False, False, True, True], "right; wrong but cheap; wrong and costly; broken mean"
    assert decision.threshold.tolist() == pytest.approx([0.1] * 4)
    no_label = TensorDict(loc=torch.ones(2, 1), batch_size=[2])
    assert gate.decide(no_label).query.all() and gate.log_ratio(no_label) is None
    assert gate.log_ratio(_step([[0.3]], [[1.0]])).item() == -math.inf, "a right action never ranks"
    fresh = OracleGate("discrete")  # the largest cost: none seen yet
    assert fresh.log_ratio(_step([[math.nan], [0.3]], [[1.0], [1.0]])).tolist() == [math.inf, -math.inf], \
        "a broken mean ranks first even before any mistake has been seen"


def test_paced_it_spends_the_budget_on_the_costliest_mistakes():
    torch.manual_seed(0)
    costs = torch.rand(400) * 1e-3  # far below the plain threshold: only the pacing makes it ask
    costs[torch.randperm(400)[:200]] = 0.0  # half the steps the novice is right
    gate = PacedGate(OracleGate("discrete", threshold=0.1), budget=20, steps=400)
    asked = [bool(gate.decide(_step([[1.0]], [[-float(c)]])).query) for c in costs]
    assert 16 <= sum(asked) <= 20
    chosen = costs[torch.tensor(asked)]
    assert (chosen > 0).all(), "never where the novice is right"
    assert chosen.mean() > 1.5 * costs[costs > 0].mean(), "it picks from the costly end"


def test_against_the_largest_cost_seen_the_paced_oracle_keeps_to_the_schedule_where_a_fixed_threshold_bursts():
    torch.manual_seed(1)
    costs = (torch.rand(1000) * 2.0).tolist()  # every mistake far over a fixed 0.1: the pacing must raise it first
    fixed = PacedGate(OracleGate("discrete", threshold=0.1), budget=40, steps=1000)
    largest = PacedGate(OracleGate("discrete"), budget=40, steps=1000)
    asked = {}
    for name, gate in (("fixed", fixed), ("largest", largest)):
        asked[name] = [bool(gate.decide(_step([[1.0]], [[-c]])).query) for c in costs]
    assert sum(asked["fixed"][:50]) >= 5, "a fixed threshold far below the costs: a burst at the start (schedule: 2)"
    assert sum(asked["fixed"][50:200]) <= 2, "and then a long wait (schedule: 6)"
    assert sum(asked["largest"][:50]) <= 3 and sum(asked["largest"][:200]) >= 6, "against the largest cost: on schedule"
    assert 36 <= sum(asked["largest"]) <= 40
    chosen = torch.tensor(costs)[torch.tensor(asked["largest"])]
    assert chosen.mean() > 1.5, f"from the costly end (mean cost 1.0): {float(chosen.mean()):.2f}"
    restored = OracleGate("discrete")
    restored.load_state_dict(largest.gate.state_dict())
    assert restored.largest == largest.gate.largest == pytest.approx(max(costs))


def test_the_query_transform_hands_it_the_label_for_the_decision_only():
    env = query_env(OracleGate("discrete", threshold=0.05), ThetaExpert(), seed=1)
    data = env.rollout(60, LeftPolicy(), break_when_any_done=False)
    theta = data["observation"][:, 2]
    queried = data["next", "expert_queried"].squeeze(-1)
    assert torch.equal(queried, 10 * theta > 0.05), "asks exactly where pushing left costs more than the threshold"
    assert queried.any() and not queried.all()
    assert EXPERT_LABEL_KEY not in data.keys(True, True) and EXPERT_LABEL_KEY not in data["next"].keys(True, True)
    wrapped = LabelBudgetGate(WarmupGate(PacedGate(OracleGate(), 5, 50), 2), 5)
    assert wrapped.reads_expert_label and not LabelBudgetGate(UncertaintyGate(), 5).reads_expert_label


def test_options_and_inputs_are_checked_naming_the_field():
    for options, field in (({"threshold": 0.0}, "gate.threshold"), ({"mapping": "sign"}, "gate.mapping"),
                           ({"threshold": None, "pace": False}, "gate.pace=true")):
        with pytest.raises(ValueError, match=field):
            RecipeConfig.from_dict({"gate": {"name": "oracle", **options}})
    with pytest.raises(ValueError, match="action mapping"):
        make_gate({"name": "oracle", "threshold": 0.1})
    gate = make_gate({"name": "oracle", "pace": True, "warmup_steps": 2}, action_mapping="identity", label_budget=9,
                     total_steps=90)
    assert isinstance(gate.gate.gate, PacedGate) and gate.gate.gate.gate.mapping == "identity"

    class NoMean(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["action"]

    with pytest.raises(ValueError, match="'loc'"):
        check_gate_inputs(OracleGate(), NoMean())


def test_a_paced_oracle_recipe_run_keeps_to_its_budget(tmp_path):
    results = run_recipe(recipe_cfg("gate=oracle", "gate.pace=true", "gate.warmup_steps=3", "collector.label_budget=12",
                                    "collector.total_frames=150"), tmp_path)
    assert results["config"]["gate"]["name"] == "oracle" and results["config"]["gate"]["mapping"] is None
    assert 3 + 0.8 * 9 <= results["expert_labels"] <= 12, results["expert_labels"]
