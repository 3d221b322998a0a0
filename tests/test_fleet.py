"""Fleet querying: N envs share one expert with a budget of K queries per collection step."""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv

from torchrl_devdagger.dagger import (
    BetaMixtureGate,
    ExpertQueryTransform,
    FleetGate,
    GPLearner,
    LabelledReplayBuffer,
    NeverQuery,
    QuantileGate,
    RandomGate,
    UncertaintyGate,
    WarmupGate,
)
from torchrl_devdagger.config import RecipeConfig, collection_batch
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import PIDExpert
from torchrl_devdagger.factories import make_gate, training_env_seeds

from builders import QUICK, cartpole_gp, make_trainer, recipe_cfg, reference_pid_labels, run_recipe


def _step(std, prior=None):
    std = torch.as_tensor(std, dtype=torch.float32).reshape(-1, 1)
    prior = torch.ones_like(std) if prior is None else torch.as_tensor(prior, dtype=torch.float32).reshape(-1, 1)
    return TensorDict(scale=std, prior_std=prior, batch_size=[std.shape[0]])


# ------------------------------------------------------------------ FleetGate
def test_budget_one_of_eight_queries_only_the_highest_ratio_env():
    td = _step([0.9, 0.2, 1.5, 0.8, 3.0, 0.1, 2.9, 0.75])  # alpha 0.7: envs 0, 2, 3, 4, 6, 7 flagged
    inner = UncertaintyGate(0.7).decide(td)
    assert int(inner.query.sum()) == 6
    decision = FleetGate(UncertaintyGate(0.7), budget=1).decide(td)
    assert decision.query.tolist() == [i == 4 for i in range(8)]
    assert torch.equal(decision.execute_expert, decision.query)
    assert decision.denied.tolist() == [i in (0, 2, 3, 6, 7) for i in range(8)]
    torch.testing.assert_close(decision.threshold, inner.threshold)
    top3 = FleetGate(UncertaintyGate(0.7), budget=3).decide(td)
    assert top3.query.nonzero().squeeze(-1).tolist() == [2, 4, 6]


def test_budget_not_reached_leaves_the_decision_unchanged():
    td = _step([0.9, 0.2, 0.1, 0.8, 0.3, 0.1, 0.2, 0.5])  # 2 flagged, budget 3
    inner = UncertaintyGate(0.7).decide(td)
    decision = FleetGate(UncertaintyGate(0.7), budget=3).decide(td)
    assert torch.equal(decision.query, inner.query) and torch.equal(decision.execute_expert, inner.execute_expert)
    assert decision.denied is None
    nothing = FleetGate(UncertaintyGate(0.7), budget=1).decide(_step([0.1] * 8))
    assert not nothing.query.any()


def test_ratio_uses_each_envs_own_threshold():
    # env 0 has the largest std but a large prior (ratio 2.0 / (0.7 * 2.5) = 1.14);
    # env 1 has a smaller std against a small prior (0.5 / (0.7 * 0.3) = 2.38): env 1 wins.
    td = _step([2.0, 0.5, 0.8, 0.1], prior=[2.5, 0.3, 1.0, 1.0])
    decision = FleetGate(UncertaintyGate(0.7), budget=1).decide(td)
    assert decision.query.tolist() == [False, True, False, False]
    assert decision.denied.tolist() == [True, False, True, False]


def test_ties_go_to_the_lowest_env_index():
    decision = FleetGate(UncertaintyGate(0.7), budget=2).decide(_step([0.5, 0.9, 0.9, 0.9, 0.9]))
    assert decision.query.tolist() == [False, True, True, False, False]
    # no novice output (no std): every env is flagged with no ratio; the first ones win
    missing = FleetGate(UncertaintyGate(0.7), budget=2).decide(TensorDict(batch_size=[4]))
    assert missing.query.tolist() == [True, True, False, False]


def test_quantile_gate_before_its_history_is_full_ranks_by_std():
    gate = FleetGate(QuantileGate(rate=0.1, window=50, min_history=100 // 2), budget=1)
    decision = gate.decide(_step([0.3, 0.7, 0.5, 0.1]))  # quantile not ready: all flagged, threshold nan
    assert decision.query.tolist() == [False, True, False, False]
    assert torch.isnan(decision.threshold).all()


def test_warmup_spends_exactly_the_budget_and_flags_forced_queries():
    gate = WarmupGate(FleetGate(UncertaintyGate(0.7), budget=2), steps=2)
    first = gate.decide(_step([0.1, 0.9, 0.2, 0.3, 0.1, 0.6]))  # one env (1) flagged: env 5 filled in by ratio
    assert first.query.tolist() == [False, True, False, False, False, True]
    assert torch.equal(first.execute_expert, first.query)
    assert first.forced.tolist() == [False, False, False, False, False, True]
    second = gate.decide(_step([0.9, 0.9, 0.9, 0.8, 0.1, 0.1]))  # four flagged, budget 2
    assert second.query.tolist() == [True, True, False, False, False, False]
    assert not second.forced.any() and second.denied.tolist() == [False, False, True, True, False, False]
    after = gate.decide(_step([0.1, 0.9, 0.2, 0.3, 0.1, 0.6]))  # warm-up over: the rule, capped
    assert after.query.tolist() == [False, True, False, False, False, False] and after.forced is None


def test_state_dict_delegates_to_the_wrapped_gate():
    gate = FleetGate(QuantileGate(rate=0.25, window=10, min_history=2), budget=1)
    for value in (0.1, 0.5, 0.9):
        gate.decide(_step([value, value / 2]))
    state = gate.state_dict()
    assert state.keys() == gate.gate.state_dict().keys() and state["count"] == 3
    other = FleetGate(QuantileGate(rate=0.25, window=10, min_history=2), budget=1)
    other.load_state_dict(state)
    td = _step([0.6, 0.95])
    assert torch.equal(other.decide(td.clone()).query, gate.decide(td.clone()).query)


@pytest.mark.parametrize("budget", [0, -1, 1.5, True, "two"])
def test_budget_is_checked(budget):
    with pytest.raises(ValueError, match=r"gate\.fleet_budget"):
        FleetGate(UncertaintyGate(0.7), budget=budget)


def test_gates_without_a_std_are_refused():
    for gate in (NeverQuery(), BetaMixtureGate(0.99), RandomGate(0.1)):
        with pytest.raises(TypeError, match=r"gate\.fleet_budget"):
            FleetGate(gate, 1)
    with pytest.raises(TypeError, match="WarmupGate"):
        FleetGate(WarmupGate(UncertaintyGate(0.7), 5), 1)
    with pytest.raises(ValueError, match=r"gate\.fleet_budget"):
        make_gate({"name": "beta_mixture", "gamma": 0.99, "fleet_budget": 1}, seed=0)


def test_gate_config_wraps_warmup_outside_the_fleet():
    gate = make_gate({"name": "uncertainty", "alpha": 0.7, "warmup_steps": 5, "fleet_budget": 2}, seed=0)
    assert isinstance(gate, WarmupGate) and isinstance(gate.gate, FleetGate) and gate.gate.budget == 2
    plain = make_gate({"name": "uncertainty", "alpha": 0.7, "fleet_budget": None}, seed=0)
    assert isinstance(plain, UncertaintyGate)


# ------------------------------------------------------------------ config checks
@pytest.mark.parametrize("overrides,field", [
    (["collector.num_envs=0"], "collector.num_envs"),
    (["collector.num_envs=1001"], "collector.num_envs"),
    (["collector.num_envs=8", "collector.total_frames=100"], "collector.total_frames"),
    (["gate.fleet_budget=0"], "gate.fleet_budget"),
    (["gate=beta_mixture", "+gate.fleet_budget=1"], "gate.fleet_budget"),
])
def test_fleet_config_errors(overrides, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        RecipeConfig.from_dict(recipe_cfg(*overrides, base=QUICK))


def test_collection_batch_is_whole_collection_steps():
    assert collection_batch(1000, 30, 1) == 10  # one env: gcd(refit_every, total_frames), as before
    assert collection_batch(160, 30, 8) == 32  # refit every ceil(30 / 8) = 4 steps: batches of 4 steps
    assert collection_batch(1000, 30, 8) == 8
    assert training_env_seeds(3, 1) == [3] and training_env_seeds(3, 4) == [3000, 3001, 3002, 3003]


# ------------------------------------------------------------------ the loop over N envs
def test_pid_labels_are_right_per_env_of_a_fleet():
    n = 3
    makers = [functools.partial(make_cartpole_env, max_steps=25, seed=10 + i) for i in range(n)]
    env = TransformedEnv(SerialEnv(n, makers), ExpertQueryTransform(PIDExpert(), RandomGate(0.3, seed=0)))
    data = env.rollout(70, break_when_any_done=False)  # random actions: episodes end at different steps
    env.close()
    assert data.shape == (n, 70)
    for i in range(n):
        thetas = data[i]["observation"][:, 2].numpy()
        starts = (data[i]["step_count"].squeeze(-1) == 0).numpy()
        queried = data[i]["next", "expert_queried"].squeeze(-1).numpy()
        assert starts.sum() >= 2 and queried.sum() > 5
        labels = data[i]["next", "expert_action"].squeeze(-1).numpy()
        np.testing.assert_allclose(labels[queried], reference_pid_labels(thetas, starts)[queried], rtol=1e-5, atol=1e-7)


def _train(env, frames=90):
    torch.manual_seed(0)
    env.append_transform(ExpertQueryTransform(PIDExpert(), WarmupGate(UncertaintyGate(0.7, std="latent", prior="total"), 10)))
    trainer = make_trainer(env, GPLearner(cartpole_gp()), LabelledReplayBuffer(200), total_frames=frames, refit_every=30)
    return trainer, trainer.train()


def test_a_batch_of_one_env_trains_as_the_single_env():
    single, a = _train(make_cartpole_env(max_steps=100, seed=0))
    batched, b = _train(TransformedEnv(SerialEnv(1, [functools.partial(make_cartpole_env, max_steps=100, seed=0)])))
    assert b.frames == a.frames == 90 and b.num_envs == a.num_envs == 1
    assert b.labels_per_batch == a.labels_per_batch and b.expert_labels == a.expert_labels
    assert b.context_switches == a.context_switches and b.episode_lengths == a.episode_lengths
    assert b.labels_per_env == a.labels_per_env == [a.expert_labels]
    torch.testing.assert_close(batched.dataset[:]["observation"], single.dataset[:]["observation"])


def test_single_env_runs_are_unchanged_by_the_fleet_options(tmp_path):
    base = run_recipe(recipe_cfg("evaluation.baselines=false"), tmp_path / "default")  # TINY: 60 steps
    explicit = run_recipe(recipe_cfg("evaluation.baselines=false", "collector.num_envs=1", "gate.fleet_budget=1"),
                          tmp_path / "fleet_of_one")
    for key in ("labels_per_batch", "episode_lengths", "expert_steps", "context_switches", "refits"):
        assert explicit["train"][key] == base["train"][key], key
    assert explicit["expert_labels"] == base["expert_labels"] > 0
    assert explicit["novice"]["episode_lengths"] == base["novice"]["episode_lengths"]
    assert base["train"]["labels_per_env"] == [base["expert_labels"]] and base["train"]["num_envs"] == 1


@pytest.mark.slow
def test_devdagger_recipe_with_eight_envs_and_a_budget_of_one(tmp_path):
    warmup = 5
    cfg = recipe_cfg("collector.num_envs=8", "gate.fleet_budget=1", "collector.total_frames=160", f"gate.warmup_steps={warmup}",
                     base=QUICK)
    results = run_recipe(cfg, tmp_path)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    train = on_disk["train"]
    assert train["frames"] == 160 and train["num_envs"] == 8 and len(train["env_seeds"]) == 8
    assert on_disk["expert_labels"] == results["expert_labels"] >= warmup
    assert on_disk["forced_labels"] <= warmup
    # at most one label per collection step (8 env steps), warm-up included
    assert train["max_labels_per_step"] <= 1
    assert sum(train["labels_per_batch"]) == on_disk["expert_labels"] <= 160 // 8
    dataset = LabelledReplayBuffer(160)
    dataset.loads(tmp_path / "checkpoint" / "dataset")
    steps = (dataset[:]["collection_step"] // 8).tolist()
    assert len(steps) == on_disk["expert_labels"] and len(set(steps)) == len(steps)
    assert set(range(warmup)) <= set(steps), "each warm-up step spends the budget"
    # per-env figures, summing to the totals
    for key in ("labels_per_env", "novice_steps_per_env", "novice_share_per_env", "denied_per_env"):
        assert len(train[key]) == 8, key
    assert sum(train["labels_per_env"]) == on_disk["expert_labels"]
    assert sum(train["novice_steps_per_env"]) == train["frames"] - train["expert_steps"]
    assert train["novice_share_per_env"] == pytest.approx([n / 20 for n in train["novice_steps_per_env"]])
    assert sum(train["denied_per_env"]) == train["denied_queries"] >= 7  # step 0: all 8 at the prior, 1 served
    assert len(on_disk["novice"]["episode_lengths"]) == 2  # evaluation stays single-env
    # a fleet's run resumes from its checkpoint (from the next episode starts: not bit-exact), losing no label
    with pytest.warns(UserWarning, match="not bit-exactly"):
        resumed = run_recipe(cfg, tmp_path, resume=True)
    assert resumed["resume_exact"] is False and on_disk["resume_exact"] is True
    assert resumed["expert_labels"] == on_disk["expert_labels"] and resumed["train"]["frames"] == train["frames"]
